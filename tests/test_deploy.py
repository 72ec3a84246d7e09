"""deploy/: the installer against a temporary root, the systemd unit (systemd-analyze), the
networkd, mavlink-router and mosquitto configurations (a real mosquitto with TLS), and the PX4
parameter files."""

from __future__ import annotations

import asyncio
import os
import re
import shutil
import socket
import ssl
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from conftest import REPO, require, require_tool

DEPLOY = REPO / "deploy"
INSTALL = DEPLOY / "install.sh"
UNIT = DEPLOY / "systemd" / "companion.service"
PX4_PARAMS = sorted((REPO / "params" / "px4").glob("*.params"))
# A documentation address (RFC 5737): nothing is ever sent to it by these tests.
GCS = "192.0.2.10"
# The exposure score docs/operator.md states; lower is better, and it must not get worse.
SECURITY_SCORE_MAX = 1.2

# What a --root install puts where: destination -> source (None: made by the installer).
EXPECTED: dict[str, Path | None] = {
    "etc/systemd/system/companion.service": UNIT,
    "etc/systemd/network/80-can.network": DEPLOY / "network" / "80-can.network",
    "etc/mosquitto/conf.d/companion.conf": DEPLOY / "mosquitto" / "companion.conf",
    "etc/mosquitto/companion.acl": DEPLOY / "mosquitto" / "companion.acl",
    "etc/mosquitto/companion-local.acl": DEPLOY / "mosquitto" / "companion-local.acl",
    "etc/mavlink-router/main.conf": None,
    "etc/companion/x500_v1.toml": REPO / "params" / "x500_v1.toml",
    "opt/companion/share/doc/operator.md": REPO / "docs" / "operator.md",
    **{f"opt/companion/share/px4/{p.name}": p for p in PX4_PARAMS},
}


def run_install(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(INSTALL), *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        check=False,
    )


def snapshot(root: Path) -> dict[str, tuple[int, bytes]]:
    return {
        str(p.relative_to(root)): (p.stat().st_mtime_ns, p.read_bytes())
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


# ---- install.sh ---------------------------------------------------------------------------


def test_dry_run_prints_every_action_and_changes_nothing(tmp_path: Path) -> None:
    result = run_install("--dry-run", "--root", str(tmp_path), "--gcs", GCS)
    assert result.returncode == 0, result.stderr
    assert list(tmp_path.iterdir()) == [], "a dry run created files"
    out = result.stdout
    for dest in EXPECTED:
        assert f"would install /{dest} " in out, dest
    for command in (
        "apt-get install",
        "useradd --system",
        "COMPANION_NATIVE=1",
        "pip install",
        "systemctl enable",
        "networkctl reload",
        "companion run --check",
    ):
        assert command in out, command
    assert re.search(r"^would run: .*useradd .*companion$", out, re.M)


def test_dry_run_on_the_real_root_runs_no_command(tmp_path: Path) -> None:
    # Every command that could change the system is replaced by a stub that records its call:
    # a dry run without --root must print them and call none.
    stubs = tmp_path / "stubs"
    stubs.mkdir()
    calls = tmp_path / "calls.log"
    for name in (
        "apt-get",
        "useradd",
        "systemctl",
        "networkctl",
        "git",
        "meson",
        "ninja",
        "install",
        "python3",
        "env",
        "pip",
    ):
        stub = stubs / name
        stub.write_text(f'#!/bin/sh\necho "{name} $*" >> "{calls}"\nexit 1\n')
        stub.chmod(0o755)
    env = {**os.environ, "PATH": f"{stubs}:{os.environ['PATH']}"}
    result = run_install("--dry-run", env=env)
    assert result.returncode == 0, result.stderr
    assert not calls.exists(), calls.read_text()
    assert "would install /etc/systemd/system/companion.service" in result.stdout


def test_root_install_puts_every_file_in_place_and_a_second_run_changes_nothing(
    tmp_path: Path,
) -> None:
    first = run_install("--root", str(tmp_path), "--gcs", GCS)
    assert first.returncode == 0, first.stderr
    assert f"{len(EXPECTED)} file(s) to change, 0 already in place" in first.stdout
    installed = snapshot(tmp_path)
    assert set(installed) == set(EXPECTED)
    for dest, source in EXPECTED.items():
        if source is not None:
            assert installed[dest][1] == source.read_bytes(), dest
    router = (tmp_path / "etc/mavlink-router/main.conf").read_text()
    assert f"\nAddress={GCS}\n" in router
    assert "Address=GCS_ADDRESS" not in router
    # nothing outside the root was asked of the system
    assert "would run: apt-get install" in first.stdout
    assert "would run: systemctl enable" in first.stdout

    second = run_install("--root", str(tmp_path), "--gcs", GCS)
    assert second.returncode == 0, second.stderr
    assert f"0 file(s) to change, {len(EXPECTED)} already in place" in second.stdout
    assert snapshot(tmp_path) == installed, "the second run rewrote files"


def test_reinstall_keeps_the_operators_files_and_replaces_its_own(tmp_path: Path) -> None:
    assert run_install("--root", str(tmp_path)).returncode == 0
    params = tmp_path / "etc/companion/x500_v1.toml"
    unit = tmp_path / "etc/systemd/system/companion.service"
    params.write_text(params.read_text() + "\n# edited by the operator\n")
    unit.write_text("stale\n")
    again = run_install("--root", str(tmp_path), "--gcs", GCS)
    assert again.returncode == 0, again.stderr
    assert params.read_text().endswith("# edited by the operator\n")
    assert "kept /etc/companion/x500_v1.toml" in again.stdout
    assert unit.read_bytes() == UNIT.read_bytes()
    # main.conf is the operator's too: a later --gcs does not overwrite it
    assert "Address=127.0.0.1\n" in (tmp_path / "etc/mavlink-router/main.conf").read_text()
    assert "kept /etc/mavlink-router/main.conf" in again.stdout
    assert "warning: no --gcs" not in again.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--vehicle", "no_such_vehicle"], "no parameters file"),
        (["--vehicle", "../etc"], "letters, digits"),
        (["--gcs", "ground.local"], "an IPv4 address"),
        (["--root"], "--root needs a directory"),
        (["--frobnicate"], "unknown option --frobnicate"),
    ],
)
def test_bad_options_are_refused_with_their_reason(
    tmp_path: Path, args: list[str], message: str
) -> None:
    full = [*args, "--root", str(tmp_path)] if args != ["--root"] else args
    result = run_install("--dry-run", *full)
    assert result.returncode == 2
    assert message in result.stderr
    assert list(tmp_path.iterdir()) == []


def test_install_sh_is_shellcheck_clean() -> None:
    shellcheck = shutil.which("shellcheck")
    require_tool(shellcheck is not None, "shellcheck", "apt-get install -y shellcheck")
    assert shellcheck is not None
    result = subprocess.run(
        [shellcheck, str(INSTALL)], capture_output=True, text=True, timeout=60, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr


# ---- the systemd unit ---------------------------------------------------------------------


def unit_entries(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) per line; keys repeat in systemd units, so no dict."""
    entries: list[tuple[str, str, str]] = []
    section = ""
    for line in text.splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        entries.append((section, key, value))
    return entries


def verifiable_copy(tmp_path: Path) -> Path:
    """The unit with ExecStart pointing at an executable that exists here.

    `systemd-analyze verify` checks that ExecStart's program exists and is executable, and
    /opt/companion/venv/bin/companion exists only on an installed Pi. Everything else in the
    file is verified as shipped (test_verify_of_the_shipped_unit_only_misses_the_binary).
    """
    exe = Path(sys.executable).parent / "companion"
    program = exe if exe.exists() else Path(sys.executable)
    text = UNIT.read_text().replace(
        "ExecStart=/opt/companion/venv/bin/companion ", f"ExecStart={program} "
    )
    assert str(program) in text
    copy = tmp_path / "companion.service"
    copy.write_text(text)
    return copy


def systemd_analyze(*args: str) -> subprocess.CompletedProcess[str]:
    tool = shutil.which("systemd-analyze")
    require_tool(tool is not None, "systemd-analyze", "apt-get install -y systemd")
    assert tool is not None
    return subprocess.run([tool, *args], capture_output=True, text=True, timeout=120, check=False)


def test_systemd_analyze_verify_prints_nothing(tmp_path: Path) -> None:
    # verify only warns (exit 0) on unknown keys and bad values: any output is a failure
    result = systemd_analyze("verify", str(verifiable_copy(tmp_path)))
    assert (result.returncode, result.stdout, result.stderr) == (0, "", "")


def test_verify_of_the_shipped_unit_only_misses_the_binary(tmp_path: Path) -> None:
    copy = tmp_path / "companion.service"
    shutil.copy(UNIT, copy)
    result = systemd_analyze("verify", str(copy))
    lines = (result.stdout + result.stderr).strip().splitlines()
    assert lines == [
        "companion.service: Command /opt/companion/venv/bin/companion is not executable: "
        "No such file or directory"
    ]


def test_security_exposure_stays_at_or_below_the_stated_score(tmp_path: Path) -> None:
    result = systemd_analyze("security", "--offline=yes", str(verifiable_copy(tmp_path)))
    match = re.search(r"Overall exposure level for companion\.service: (\d+\.\d+)", result.stdout)
    assert match, result.stdout + result.stderr
    assert float(match.group(1)) <= SECURITY_SCORE_MAX
    operator = (REPO / "docs" / "operator.md").read_text()
    assert f"exposure level {SECURITY_SCORE_MAX}" in operator


def test_unit_has_the_service_contract() -> None:
    entries = set(unit_entries(UNIT.read_text()))
    for entry in [
        ("Service", "Type", "notify"),
        ("Service", "NotifyAccess", "main"),
        ("Service", "WatchdogSec", "3s"),
        ("Service", "Restart", "on-failure"),
        ("Service", "StateDirectory", "companion"),
        # MAVSDK's home when the user's own is unusable (issue 27, finding 9)
        ("Service", "CacheDirectory", "companion"),
        ("Service", "User", "companion"),
        ("Service", "CapabilityBoundingSet", ""),
        ("Service", "ProtectSystem", "strict"),
        ("Service", "NoNewPrivileges", "yes"),
        ("Service", "RestrictAddressFamilies", "AF_UNIX AF_INET AF_INET6 AF_CAN AF_NETLINK"),
        ("Service", "SystemCallFilter", "@system-service"),
        ("Service", "MemoryMax", "256M"),
        ("Unit", "StartLimitBurst", "5"),
    ]:
        assert entry in entries, entry
    # the broker and the router may fail without taking the detection down with them
    assert not any(key in ("Requires", "BindsTo") for _, key, _ in entries)


# ---- networkd, mavlink-router, mosquitto --------------------------------------------------


def test_can_network_brings_can0_up_at_1_mbit_listen_only() -> None:
    entries = set(unit_entries((DEPLOY / "network" / "80-can.network").read_text()))
    assert {
        ("Match", "Name", "can0"),
        ("CAN", "BitRate", "1M"),
        ("CAN", "ListenOnly", "yes"),
        ("Link", "RequiredForOnline", "no"),
    } <= entries
    shipped = tomllib.loads((REPO / "params" / "x500_v1.toml").read_text())
    assert shipped["can"]["bus"] == "socketcan:can0"


def test_mavlink_router_serves_companion_and_the_ground_only() -> None:
    text = (DEPLOY / "mavlink-router" / "main.conf").read_text()
    # mavlink-router takes no comment after a value: every # starts its line
    assert all(line.startswith("#") for line in text.splitlines() if "#" in line)
    entries = set(unit_entries(text))
    assert ("General", "TcpServerPort", "0") in entries
    assert {
        ("UartEndpoint px4", "Device", "/dev/ttyAMA0"),
        ("UartEndpoint px4", "Baud", "921600"),
    } <= entries
    assert {
        ("UdpEndpoint companion", "Mode", "Normal"),
        ("UdpEndpoint companion", "Address", "127.0.0.1"),
    } <= entries
    assert ("UdpEndpoint gcs", "Address", "GCS_ADDRESS") in entries
    assert not any(k == "Mode" and v.lower() == "server" for _, k, v in entries)
    # the port companion's shipped params listen on is the one the router sends to
    url = tomllib.loads((REPO / "params" / "x500_v1.toml").read_text())["mavlink"]["url"]
    port = next(v for s, k, v in entries if s == "UdpEndpoint companion" and k == "Port")
    assert url == f"udpin://127.0.0.1:{port}"
    link = params_by_name()
    assert link["SER_TEL2_BAUD"] == 921600
    assert link["MAV_1_CONFIG"] == 102


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def wait_for_port(port: int, proc: subprocess.Popen[bytes], deadline_s: float = 10.0) -> None:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"mosquitto exited with {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"mosquitto did not listen on {port} within {deadline_s} s")


def make_tls_files(d: Path) -> None:
    """The CA and server certificate, as companion.conf's comment makes them (for 127.0.0.1)."""

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    openssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-sha256",
        "-days",
        "2",
        "-nodes",
        "-subj",
        "/CN=companion test CA",
        "-keyout",
        "ca.key",
        "-out",
        "ca.crt",
    )
    openssl(
        "req",
        "-newkey",
        "rsa:2048",
        "-sha256",
        "-nodes",
        "-subj",
        "/CN=127.0.0.1",
        "-keyout",
        "server.key",
        "-out",
        "server.csr",
    )
    (d / "server.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    openssl(
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.crt",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-days",
        "2",
        "-sha256",
        "-extfile",
        "server.ext",
        "-out",
        "server.crt",
    )


def test_mosquitto_config_serves_companion_on_loopback_and_the_ground_over_tls(
    tmp_path: Path,
) -> None:
    aiomqtt = require("aiomqtt", "the MQTT client (a runtime dependency)")
    for tool in ("mosquitto", "mosquitto_passwd", "openssl"):
        require_tool(shutil.which(tool) is not None, tool, "apt-get install -y mosquitto openssl")
    etc = tmp_path / "etc"
    (etc / "certs").mkdir(parents=True)
    make_tls_files(etc / "certs")
    subprocess.run(
        ["mosquitto_passwd", "-c", "-b", str(etc / "companion.passwd"), "ground", "s3cret"],
        check=True,
        capture_output=True,
        timeout=30,
    )
    for acl in ("companion.acl", "companion-local.acl"):
        shutil.copy(DEPLOY / "mosquitto" / acl, etc / acl)
    local, tls = free_port(), free_port()
    conf = (DEPLOY / "mosquitto" / "companion.conf").read_text()
    assert "listener 1883 127.0.0.1\n" in conf
    assert "listener 8883\n" in conf
    conf = conf.replace("/etc/mosquitto/", f"{etc}/")
    conf = conf.replace("listener 1883 127.0.0.1\n", f"listener {local} 127.0.0.1\n")
    # the test binds loopback only; on the Pi the TLS listener takes every interface
    conf = conf.replace("listener 8883\n", f"listener {tls} 127.0.0.1\n")
    # as root mosquitto would switch to the mosquitto user, who cannot read tmp_path
    (tmp_path / "test.conf").write_text("user root\nlog_dest stderr\n" + conf)
    log = (tmp_path / "mosquitto.log").open("wb")
    proc = subprocess.Popen(
        ["mosquitto", "-c", str(tmp_path / "test.conf")], stdout=log, stderr=subprocess.STDOUT
    )
    try:
        wait_for_port(local, proc)
        wait_for_port(tls, proc)
        tls_params = aiomqtt.TLSParameters(
            ca_certs=str(etc / "certs" / "ca.crt"), cert_reqs=ssl.CERT_REQUIRED
        )

        async def scenario() -> None:
            # companion: anonymous on loopback, publishes a retained status
            async with aiomqtt.Client("127.0.0.1", local, timeout=5) as companion:
                await companion.publish("companion/test/online", b"true", qos=1, retain=True)
            # the ground station: TLS + password, reads it
            async with aiomqtt.Client(
                "127.0.0.1",
                tls,
                username="ground",
                password="s3cret",
                tls_params=tls_params,
                timeout=5,
            ) as ground:
                await ground.subscribe("companion/test/#", qos=1)
                async with asyncio.timeout(5):
                    async for message in ground.messages:
                        assert message.payload == b"true"
                        break
            # without the password, or without TLS, the ground port refuses
            with pytest.raises(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", tls, tls_params=tls_params, timeout=5):
                    pass
            with pytest.raises(aiomqtt.MqttError):
                async with aiomqtt.Client(
                    "127.0.0.1", tls, username="ground", password="s3cret", timeout=2
                ):
                    pass

        asyncio.run(scenario())
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        log.close()


# ---- PX4 parameter files ------------------------------------------------------------------

# MAV_PARAM_TYPE: 1-8 integers (UINT8 .. INT64), 9 REAL32, 10 REAL64. PX4 uses 6 and 9.
INTEGER_TYPES = {1, 2, 3, 4, 5, 6, 7, 8}
REAL_TYPES = {9, 10}


def parse_params(path: Path) -> list[tuple[str, int | float, int, bool]]:
    """(name, value, type, preceded by a comment) per parameter line of a QGC .params file."""
    rows: list[tuple[str, int | float, int, bool]] = []
    previous = ""
    for number, line in enumerate(path.read_text().splitlines(), 1):
        where = f"{path.name}:{number}"
        if line.startswith("#") or not line.strip():
            previous = line
            continue
        fields = line.split("\t")
        assert len(fields) == 5, f"{where}: 5 tab-separated fields, got {fields}"
        vehicle, component, name, value, kind = fields
        assert (vehicle, component) == ("1", "1"), where
        assert re.fullmatch(r"[A-Z][A-Z0-9_]{0,15}", name), f"{where}: PX4 name {name!r}"
        type_code = int(kind)
        assert type_code in INTEGER_TYPES | REAL_TYPES, f"{where}: type {kind}"
        parsed: int | float = int(value) if type_code in INTEGER_TYPES else float(value)
        rows.append((name, parsed, type_code, previous.startswith("#")))
        previous = line
    return rows


def params_by_name() -> dict[str, int | float]:
    values: dict[str, int | float] = {}
    for path in PX4_PARAMS:
        for name, value, _, _ in parse_params(path):
            assert name not in values, f"{name} set twice"
            values[name] = value
    return values


def test_px4_params_files_parse_and_every_value_is_explained() -> None:
    assert {p.name for p in PX4_PARAMS} >= {
        "dronecan_escs.params",
        "companion_link.params",
        "termination.params",
        "logging.params",
        "parachute_mavlink.params",
    }
    for path in PX4_PARAMS:
        rows = parse_params(path)
        assert rows, path.name
        for name, _, _, explained in rows:
            # a run of lines under one comment (UAVCAN_EC_FUNC1..4) counts as explained
            assert explained or name[:-1] in {r[0][:-1] for r in rows if r[3]}, name


def test_px4_params_have_the_values_companion_relies_on() -> None:
    p = params_by_name()
    assert p["UAVCAN_ENABLE"] == 3
    assert p["UAVCAN_BITRATE"] == 1_000_000
    assert [p[f"UAVCAN_EC_FUNC{i}"] for i in range(1, 5)] == [101, 102, 103, 104]
    assert all(p[f"UAVCAN_EC_MAX{i}"] == 8191 for i in range(1, 5))
    assert (p["MAV_1_CONFIG"], p["MAV_1_MODE"], p["SER_TEL2_BAUD"]) == (102, 2, 921_600)
    assert int(p["SDLOG_PROFILE"]) & 0b10001 == 0b10001  # default set + high rate
    assert p["COM_PARACHUTE"] == 1
    assert p["CBRK_FLIGHTTERM"] in (0, 121212)
