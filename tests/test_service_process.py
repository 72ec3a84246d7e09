"""`companion run` as its own process, as on the Pi: its CAN traffic from this process over
loopback TCP (socketcand, companion/sitl/socketcand_relay.py), MAVSDK to the mock PX4 over
loopback UDP. kill -9 loses at most the recorder's last line, and the restarted service does
not send the latched action again; a bad params file is refused with its message and exit code.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav2

from companion.io.logs.flight_export import export
from companion.io.logs.input_log import read_input_log
from companion.io.logs.recording import read_recording
from companion.sitl.mock_px4 import MockPx4
from companion.sitl.rt_aircraft import RealTimeAircraft, write_params
from companion.sitl.socketcand_relay import SocketcandRelay

TERMINATE = mav2.MAV_CMD_DO_FLIGHTTERMINATION
FAULT_AT = 6.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def start_service(params: Path, state: Path, log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "STATE_DIRECTORY": str(state)}
    with log.open("ab") as err:  # the child keeps its own descriptor
        return subprocess.Popen(
            [sys.executable, "-m", "companion", "run", "--params", str(params)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )


async def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.05)


def restarted_and_confirmed(log: Path) -> bool:
    """The second power-on has judged a fresh confirmation of the stopped motor latched and
    has connected to the vehicle (the log holds both runs: the first connected once)."""
    text = log.read_text(errors="replace")
    latched = "fault (motor 2): no action (latched)" in text
    return latched and text.count('"msg":"mavlink connected') >= 2


def test_kill_9_loses_at_most_a_line_and_the_restart_does_not_resend(tmp_path: Path) -> None:
    port = free_udp_port()
    state = tmp_path / "state"
    log = tmp_path / "service.log"
    terminations: list[int] = []

    async def main() -> None:
        async with RealTimeAircraft(conditions={2: ("motor_stop", FAULT_AT)}) as aircraft:
            with SocketcandRelay(aircraft.bus()) as relay:
                params = write_params(
                    tmp_path,
                    mavlink_port=port,
                    mqtt_url=None,
                    bus=f"socketcand:127.0.0.1:{relay.port}/can0",
                )
                with MockPx4(port) as mock:
                    mock.set_state(
                        armed=True,
                        landed_state=mav2.MAV_LANDED_STATE_IN_AIR,
                        relative_alt_m=20.0,
                    )

                    def sent() -> int:
                        return sum(1 for c in mock.commands if c[1] == TERMINATE)

                    proc = start_service(params, state, log)
                    try:
                        await wait_for(lambda: sent() >= 1, FAULT_AT + 15, "the termination")
                        await wait_for((state / "latch.json").is_file, 2, "the latch file")
                        await asyncio.sleep(0.3)
                        proc.send_signal(signal.SIGKILL)
                        proc.wait(timeout=10)
                        # the restarted service sees the same stopped motor, and must not act
                        again = start_service(params, state, log)
                        try:
                            await wait_for(lambda: relay.clients >= 1, 20, "the reconnect")
                            # the restart has confirmed the stopped motor afresh and knows the
                            # vehicle: a command it would send goes out now (was a fixed 8 s)
                            await wait_for(
                                lambda: restarted_and_confirmed(log), 20, "a fresh confirmation"
                            )
                            await asyncio.sleep(1.0)
                        finally:
                            again.send_signal(signal.SIGTERM)
                            again.wait(timeout=20)
                        assert again.returncode == 0, log.read_text()[-3000:]
                    finally:
                        if proc.poll() is None:
                            proc.kill()
                            proc.wait()
                    terminations.append(sent())
                    assert relay.client_sends == 0  # the service never transmitted on CAN

    asyncio.run(asyncio.wait_for(main(), 90))
    assert terminations == [1], log.read_text()[-3000:]
    text = log.read_text()
    assert "Traceback" not in text
    assert "latched" in text  # the restart said why it will not act
    logs = sorted((tmp_path / "recordings").glob("*.flight"))
    assert len(logs) == 2  # one per power-on
    csv, _, torn = export(logs[0], tmp_path / "exported")  # a torn tail is skipped, no error
    assert torn <= 1
    killed = read_recording(csv)
    assert len(killed) > 1000
    assert "fault" in set(killed["state"][killed["motor"] == 2].tolist())
    with read_input_log(logs[0]) as records:
        n = sum(1 for _ in records)
        assert records.skipped <= 1
    assert n > 1000


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[response]\npolicy = 'explode'\n", "policy"),
        ("[vehicle]\nn_motors = 6\n", "n_motors"),
        ("[nonsense]\nx = 1\n", "nonsense"),
        ("[mqtt]\nstatus_hz = 50\n", "status_hz"),
        ("not toml [", "TOML"),
    ],
)
def test_a_bad_params_file_gives_its_message_and_exit_78(
    tmp_path: Path, text: str, needle: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    r = subprocess.run(
        [sys.executable, "-m", "companion", "run", "--params", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert r.returncode == 78, r.stderr
    assert "Traceback" not in r.stderr
    assert str(path) in r.stderr
    assert needle in r.stderr


def test_check_prints_the_effective_configuration() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "companion", "run", "--check"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert "[response]" in r.stdout
    assert 'policy = "advisory"' in r.stdout
    assert ": OK" in r.stdout


def _run_params(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", "run", "--params", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env={**os.environ, "STATE_DIRECTORY": str(path.parent / "state")},
    )


def test_a_params_file_that_is_not_utf8_exits_78_naming_the_file(tmp_path: Path) -> None:
    """Issue 27, finding 7: a params file in Latin-1 gave a traceback and exit 1 (systemd
    restart-loops); now exit 78 (the unit's RestartPreventExitStatus) and one error line.
    (config.params.read_toml's ConfigError already fixed this part on the tree this work
    started from: the test holds it end to end; the next test is the part that failed.)"""
    path = tmp_path / "latin1.toml"
    path.write_bytes('[vehicle]\nname = "x500_caf\xe9"\n'.encode("latin-1"))
    r = _run_params(path)
    assert r.returncode == 78, r.stderr
    assert "Traceback" not in r.stderr
    assert r.stderr.startswith(f"companion run: error: {path}: ")
    assert "UTF-8" in r.stderr


@pytest.mark.parametrize(
    ("what", "mqtt", "needle"),
    [
        # the password file is read by the service's start: it gave exit 1 (a restart loop)
        ("password", 'username = "u"\npassword_file = "pw"\n', "password_file"),
        # a CA file the ssl module refuses: MqttConfigError at start, exit 1 before
        ("tls", 'url = "mqtts://127.0.0.1:8883"\ntls_ca = "pw"\n', "TLS CA file"),
    ],
)
def test_every_params_error_found_at_start_exits_78(
    tmp_path: Path, what: str, mqtt: str, needle: str
) -> None:
    """Issue 27, finding 7: a file the params name that the service's start refuses (a
    password file that is not UTF-8, a CA file that is no certificate) was exit 1 with an
    error that did not name the params file; now 78 and ``companion run: error: FILE: ...``."""
    (tmp_path / "pw").write_bytes(b"\xff\xfe secret\n")
    path = tmp_path / f"{what}.toml"
    path.write_text(f"[mqtt]\n{mqtt}[recorder]\nenabled = false\n[can]\nbus = 'virtual:t'\n")
    r = _run_params(path)
    assert r.returncode == 78, r.stderr
    assert "Traceback" not in r.stderr
    assert r.stderr.startswith(f"companion run: error: {path}: "), r.stderr
    assert needle in r.stderr


def _as_nobody() -> list[str]:
    """A command prefix that runs a child as an unprivileged user: root reads any directory,
    so the unreadable home needs a user that cannot. (util-linux's setpriv: subprocess's own
    ``user=`` cannot exec this interpreter, whose real path is under root's home.)"""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root without setpriv: no unprivileged user to test with")
    return [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups"]


def test_the_service_starts_when_home_is_unreadable(tmp_path: Path) -> None:
    """Issue 27, finding 9: with ``$HOME`` not accessible (a system user's home behind
    ProtectHome=yes) MAVSDK's native library threw from std::filesystem and the whole
    ``companion run`` died of SIGABRT (exit 134) at its first connect. Now it warns, points
    MAVSDK at a usable home, connects to the (mock) PX4 on loopback and stops cleanly."""
    port = free_udp_port()
    shared_dir = Path(tempfile.mkdtemp(prefix="companion-home-test-"))  # the child's own files
    try:
        shared_dir.chmod(0o777)
        locked = tmp_path / "home"  # tmp_path is root's, mode 700; and this one mode 000
        locked.mkdir()
        locked.chmod(0)
        params = write_params(shared_dir, mavlink_port=port, mqtt_url=None, policy="advisory")
        params.chmod(0o644)
        log = shared_dir / "service.log"
        env = {**os.environ, "HOME": str(locked), "STATE_DIRECTORY": str(shared_dir / "state")}
        env.pop("CACHE_DIRECTORY", None)
        with MockPx4(port), log.open("wb") as err:
            proc = subprocess.Popen(
                [*_as_nobody(), sys.executable, "-m", "companion", "run", "--params", str(params)],
                env=env, cwd="/", stdout=subprocess.DEVNULL, stderr=err,
            )  # fmt: skip
            try:
                deadline = time.monotonic() + 30
                while "mavlink connected" not in log.read_text(errors="replace"):
                    assert proc.poll() is None, log.read_text(errors="replace")[-3000:]
                    assert time.monotonic() < deadline, log.read_text(errors="replace")[-3000:]
                    time.sleep(0.1)
                time.sleep(0.5)
                assert proc.poll() is None, log.read_text(errors="replace")[-3000:]
                proc.send_signal(signal.SIGTERM)
                proc.wait(timeout=20)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
        text = log.read_text(errors="replace")
        assert proc.returncode == 0, text[-3000:]
        assert "cannot be used by MAVSDK" in text
        assert "terminate called" not in text
    finally:
        for p in shared_dir.rglob("*"):
            with contextlib.suppress(OSError):
                p.chmod(0o700)
        shutil.rmtree(shared_dir, ignore_errors=True)


ACTION_COMMANDS = {
    mav2.MAV_CMD_DO_FLIGHTTERMINATION,
    mav2.MAV_CMD_DO_PARACHUTE,
    mav2.MAV_CMD_NAV_LAND,
}


def test_advisory_keeps_a_confirmed_fault_across_kill_9(tmp_path: Path) -> None:
    """Issue 27, finding 6: in advisory the latch was saved only when a policy acts, so a
    crash (kill -9) after a confirmed fault left nothing: the restarted service started every
    motor at ``starting`` and said nothing of it. Now the fault is in the state directory's
    advisory record before the crash, the restart reports it (log) and, still advisory,
    sends nothing."""
    port = free_udp_port()
    state = tmp_path / "state"
    log = tmp_path / "service.log"
    record = state / "advisory.json"
    sent: list[int] = []

    async def main() -> None:
        async with RealTimeAircraft(conditions={2: ("motor_stop", FAULT_AT)}) as aircraft:
            with SocketcandRelay(aircraft.bus()) as relay:
                params = write_params(
                    tmp_path, mavlink_port=port, mqtt_url=None, policy="advisory",
                    bus=f"socketcand:127.0.0.1:{relay.port}/can0",
                )  # fmt: skip
                with MockPx4(port) as mock:
                    mock.set_state(
                        armed=True,
                        landed_state=mav2.MAV_LANDED_STATE_IN_AIR,
                        relative_alt_m=20.0,
                    )
                    proc = start_service(params, state, log)
                    try:
                        await wait_for(record.is_file, FAULT_AT + 15, "the advisory record")
                        proc.send_signal(signal.SIGKILL)
                        proc.wait(timeout=10)
                        again = start_service(params, state, log)
                        try:
                            await wait_for(
                                lambda: "a previous run (policy advisory" in log.read_text(),
                                20,
                                "the restart's report",
                            )
                            await wait_for(lambda: relay.clients >= 1, 20, "the reconnect")
                            await asyncio.sleep(3.0)
                        finally:
                            again.send_signal(signal.SIGTERM)
                            again.wait(timeout=20)
                        assert again.returncode == 0, log.read_text()[-3000:]
                    finally:
                        if proc.poll() is None:
                            proc.kill()
                            proc.wait()
                    sent.extend(c[1] for c in mock.commands if c[1] in ACTION_COMMANDS)

    asyncio.run(asyncio.wait_for(main(), 90))
    text = log.read_text()
    assert sent == [], text[-3000:]  # advisory, before and after the crash
    assert "Traceback" not in text
    assert "motor 2: fault" in record.read_text()
    (line,) = [x for x in text.splitlines() if "a previous run (policy advisory" in x]
    assert "motor 2: fault" in line
    assert not (state / "latch.json").exists()  # a report, not a latch
