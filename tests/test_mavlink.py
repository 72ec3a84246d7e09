"""VehicleLink (MAVSDK v4, native) really connected to MockPx4 (pymavlink) over loopback UDP.

Every test picks a free port on 127.0.0.1, runs under a hard asyncio timeout and stops the
link and the mock it started. Waits are polls of a condition with a deadline, never a sleep
that hopes.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav2

from companion.io.mavlink.commands import map_outputs, statustext_chunks
from companion.io.mavlink.link import VehicleLink, policy_warnings
from companion.io.mavlink.state import StateTracker, target_vz_down
from companion.sitl.mock_px4 import MockPx4
from companion.telemetry import VehicleState

TEST_TIMEOUT_S = 30.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def run(coro_fn: Callable[[], Awaitable[None]]) -> None:
    async def bounded() -> None:
        async with asyncio.timeout(TEST_TIMEOUT_S):
            await coro_fn()

    asyncio.run(bounded())


async def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)


class Recorder:
    def __init__(self) -> None:
        self.states: list[VehicleState] = []
        self.outputs: list[tuple[float, tuple[float, ...]]] = []

    def on_state(self, state: VehicleState) -> None:
        self.states.append(state)

    def on_outputs(self, t: float, values: tuple[float, ...]) -> None:
        self.outputs.append((t, values))


@contextlib.contextmanager
def mock_px4(port: int, **kwargs: Any) -> Iterator[MockPx4]:
    mock = MockPx4(port, **kwargs)
    mock.start()
    try:
        yield mock
    finally:
        mock.stop()


@contextlib.asynccontextmanager
async def running(link: VehicleLink) -> AsyncIterator[VehicleLink]:
    task = asyncio.create_task(link.run(), name="vehicle-link")
    try:
        yield link
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def make_link(port: int, rec: Recorder, **kwargs: Any) -> VehicleLink:
    return VehicleLink(
        f"udpin://127.0.0.1:{port}",
        on_state=rec.on_state,
        on_outputs=rec.on_outputs,
        reconnect_max_s=kwargs.pop("reconnect_max_s", 0.5),
        **kwargs,
    )


def flying(mock: MockPx4) -> None:
    mock.set_state(armed=True, landed_state=mav2.MAV_LANDED_STATE_IN_AIR, relative_alt_m=12.5,
                   climb_m_s=-1.5, mode="POSCTL")  # fmt: skip


# -- the pure parts ----------------------------------------------------------------------
def test_statustext_short_is_one_message_with_id_zero() -> None:
    assert statustext_chunks("motor 2 fault", 7) == [("motor 2 fault", 0, 0)]


def test_statustext_long_is_chunked_with_one_id_and_sequence() -> None:
    text = "x" * 49 + "y" * 50 + "z" * 3
    chunks = statustext_chunks(text, 9)
    assert [c[0] for c in chunks] == ["x" * 49 + "y", "y" * 49 + "z", "zz"]
    assert {c[1] for c in chunks} == {9}
    assert [c[2] for c in chunks] == [0, 1, 2]


def test_statustext_exact_multiple_ends_with_an_empty_chunk() -> None:
    chunks = statustext_chunks("a" * 100, 3)
    assert [len(c[0]) for c in chunks] == [50, 50, 0]


def test_statustext_non_ascii_is_replaced() -> None:
    assert statustext_chunks("T=40\u00b0C", 1)[0][0] == "T=40?C"


def test_map_outputs_scales_clips_and_marks_missing() -> None:
    raw = [0.0, 4095.5, 8191.0, 9000.0, math.nan]
    got = map_outputs(5, raw, (2, 1, 0, 3, 4, 7), (0.0, 8191.0))
    assert got[:4] == (1.0, 0.5, 0.0, 1.0)
    assert math.isnan(got[4])  # NaN output: PX4's stopped motor
    assert math.isnan(got[5])  # beyond active


def test_map_outputs_pwm_range() -> None:
    assert map_outputs(1, [1500.0], (0,), (1000.0, 2000.0)) == (0.5,)


def test_policy_warnings_advisory_is_silent() -> None:
    assert policy_warnings("advisory", {"CBRK_FLIGHTTERM": None}) == []


def test_policy_warnings_terminate_with_default_breaker() -> None:
    (w,) = policy_warnings("terminate", {"CBRK_FLIGHTTERM": 121212.0, "COM_PARACHUTE": 0.0})
    assert "CBRK_FLIGHTTERM is 121212" in w
    assert "failure detector" in w


def test_policy_warnings_terminate_with_breaker_closed_is_silent() -> None:
    assert policy_warnings("terminate", {"CBRK_FLIGHTTERM": 0.0}) == []


def test_policy_warnings_parachute_without_com_parachute() -> None:
    got = policy_warnings("parachute", {"CBRK_FLIGHTTERM": 121212.0, "COM_PARACHUTE": 0.0})
    assert len(got) == 1
    assert "COM_PARACHUTE is 0" in got[0]


def test_policy_warnings_unread_parameters_are_named() -> None:
    got = policy_warnings("graded", {"CBRK_FLIGHTTERM": None, "COM_PARACHUTE": None})
    assert any("CBRK_FLIGHTTERM could not be read" in w for w in got)
    assert any("COM_PARACHUTE could not be read" in w for w in got)


def test_policy_warnings_unknown_policy() -> None:
    assert "not one this service knows" in policy_warnings("yolo", {})[-1]


def test_state_tracker_stamps_with_the_newest_arrival_and_ages_out_height() -> None:
    tracker = StateTracker()
    tracker.armed(10.0, True)
    tracker.landed(10.1, "IN_AIR")
    tracker.position(10.2, 15.0)
    tracker.velocity(10.2, 2.0)  # NED down 2 m/s: falling
    state = tracker.snapshot(10.3)
    assert state is not None
    assert (state.t, state.armed, state.in_air) == (10.2, True, True)
    assert (state.height_m, state.vertical_speed_m_s, state.height_source) == (15.0, -2.0, "home")
    assert tracker.snapshot(10.4) is None  # unchanged: not emitted again
    forced = tracker.snapshot(10.4, force=True)
    assert forced is not None
    assert forced.t == 10.2
    old = tracker.snapshot(11.5)  # position 1.3 s old: unknown
    assert old is not None
    assert math.isnan(old.height_m)
    assert math.isnan(old.vertical_speed_m_s)
    assert old.height_source == ""


def test_state_tracker_carries_the_commanded_vertical_speed() -> None:
    """Issue 27, finding 1: the vertical speed PX4 commands reaches the stage (a commanded
    descent is not a fall); unknown and aged out it is NaN, which blocks the silent-ESC rule."""
    tracker = StateTracker()
    tracker.velocity(10.0, 4.0)
    s = tracker.snapshot(10.0)
    assert s is not None
    assert math.isnan(s.commanded_vertical_speed_m_s)
    tracker.commanded(10.1, 4.0)  # NED down 4 m/s: a commanded 4 m/s descent
    s = tracker.snapshot(10.1)
    assert s is not None
    assert s.commanded_vertical_speed_m_s == -4.0
    s = tracker.snapshot(11.5, force=True)
    assert s is not None
    assert math.isnan(s.commanded_vertical_speed_m_s)


def test_target_vz_down_reads_position_target_local_ned() -> None:
    class Msg:
        def __init__(self, text: str) -> None:
            self.fields_json = text

    assert target_vz_down(Msg('{"type_mask": 3551, "vz": 4.0}')) == 4.0
    assert math.isnan(target_vz_down(Msg('{"type_mask": 32, "vz": 4.0}')))  # vz ignored
    assert math.isnan(target_vz_down(Msg('{"vz": null}')))
    assert math.isnan(target_vz_down(Msg("not json")))
    assert math.isnan(target_vz_down(object()))


def test_state_tracker_distance_sensor_within_its_range_only() -> None:
    tracker = StateTracker(use_distance_sensor=True)
    tracker.position(1.0, 30.0)
    tracker.distance(1.0, 45.0, 0.1, 40.0)  # out of range: ignored
    state = tracker.snapshot(1.0)
    assert state is not None
    assert (state.height_m, state.height_source) == (30.0, "home")
    tracker.distance(1.1, 3.2, 0.1, 40.0)
    state = tracker.snapshot(1.1)
    assert state is not None
    assert (state.height_m, state.height_source) == (3.2, "distance_sensor")


def test_link_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="output_range"):
        VehicleLink("udpin://127.0.0.1:1", output_range=(10.0, 10.0))
    with pytest.raises(ValueError, match="system_id"):
        VehicleLink("udpin://127.0.0.1:1", system_id=0)


def test_not_connected_before_run() -> None:
    async def body() -> None:
        link = VehicleLink("udpin://127.0.0.1:1")
        assert not link.connected
        assert await link.command("terminate", timeout_s=0.1) == (
            "not_connected",
            "no MAVLink link to the vehicle",
        )
        assert await link.statustext("hello") is False
        assert await link.read_params(["CBRK_FLIGHTTERM"]) == {"CBRK_FLIGHTTERM": None}
        assert (await link.command("explode", timeout_s=0.1))[0] == "failed"

    run(body)


# -- against the mock ----------------------------------------------------------------------
def test_connect_and_state() -> None:
    port = free_port()
    rec = Recorder()

    async def body() -> None:
        with mock_px4(port) as mock:
            flying(mock)
            async with running(make_link(port, rec)) as link:
                t0 = time.monotonic()

                def arrived() -> bool:
                    s = rec.states[-1] if rec.states else None
                    return (
                        s is not None
                        and s.armed
                        and s.in_air
                        and abs(s.height_m - 12.5) < 0.01
                        and abs(s.vertical_speed_m_s + 1.5) < 0.01
                        and s.mode == "POSCTL"
                    )

                await wait_for(arrived, 10.0, "the flying state")
                assert link.connected
                # the commanded vertical speed (POSITION_TARGET_LOCAL_NED) reaches the state
                mock.set_state(commanded_climb_m_s=-4.0, climb_m_s=-4.0)
                await wait_for(
                    lambda: rec.states[-1].commanded_vertical_speed_m_s == -4.0,
                    5.0,
                    "the commanded descent",
                )
                s = rec.states[-1]
                assert s.height_source == "home"
                assert s.t <= time.monotonic()
                # landed and disarmed reach the stage too
                mock.set_state(armed=False, landed_state=mav2.MAV_LANDED_STATE_ON_GROUND)
                await wait_for(
                    lambda: not rec.states[-1].armed and not rec.states[-1].in_air, 5.0, "landed"
                )
                stats = link.stats
                assert stats["connects"] == 1
                assert stats["reconnects"] == 0
                print(f"connect: {stats['last_connect_s']:.3f} s, state flowing after "
                      f"{time.monotonic() - t0:.3f} s")  # fmt: skip

    run(body)


def test_outputs_mapped_per_channel_at_the_requested_rate() -> None:
    port = free_port()
    rec = Recorder()

    async def body() -> None:
        with mock_px4(port, throttle=lambda t: [0.0, 4095.5, 8191.0, 9000.0]) as mock:
            link = make_link(port, rec, output_channels=(3, 2, 1, 0, 5), output_rate_hz=50.0)
            async with running(link):
                await wait_for(lambda: len(rec.outputs) >= 5, 10.0, "5 output messages")
                _, values = rec.outputs[-1]
                assert values[:4] == (1.0, 1.0, 0.5, 0.0)
                assert math.isnan(values[4])  # channel 5 is beyond `active`
                assert mock.message_intervals[mav2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS] == (
                    pytest.approx(0.02)
                )
                assert link.stats["outputs"] >= 5

    run(body)


def test_no_outputs_requested_without_channels() -> None:
    port = free_port()
    rec = Recorder()

    async def body() -> None:
        with mock_px4(port) as mock:
            async with running(make_link(port, rec)) as link:
                await wait_for(lambda: link.connected and len(rec.states) > 3, 10.0, "states")
                assert mav2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS not in mock.message_intervals
                assert rec.outputs == []

    run(body)


def test_commands_accepted_with_their_parameters() -> None:
    port = free_port()
    rec = Recorder()

    async def body() -> None:
        with mock_px4(port) as mock:
            flying(mock)
            async with running(make_link(port, rec)) as link:
                await wait_for(lambda: link.connected, 10.0, "connection")
                trips = {}
                for kind in ("terminate", "parachute", "land"):
                    t0 = time.monotonic()
                    result, detail = await link.command(kind, timeout_s=2.0)
                    trips[kind] = time.monotonic() - t0
                    assert result == "accepted", (kind, detail)
                sent = {c[1]: c for c in mock.commands}
                assert sent[mav2.MAV_CMD_DO_FLIGHTTERMINATION][2][0] == 1.0
                assert sent[mav2.MAV_CMD_DO_FLIGHTTERMINATION][3] == mav2.MAV_RESULT_ACCEPTED
                assert sent[mav2.MAV_CMD_DO_PARACHUTE][2][0] == 2.0
                assert mav2.MAV_CMD_NAV_LAND in sent
                print("command round trips (s):", {k: round(v, 4) for k, v in trips.items()})

    run(body)


def test_commands_denied() -> None:
    port = free_port()
    rec = Recorder()
    denied = {mav2.MAV_CMD_DO_PARACHUTE: mav2.MAV_RESULT_DENIED,
              mav2.MAV_CMD_NAV_LAND: mav2.MAV_RESULT_DENIED}  # fmt: skip

    async def body() -> None:
        with mock_px4(port, command_results=denied) as mock:
            mock.set_state(armed=False)  # PX4 denies termination while disarmed
            async with running(make_link(port, rec)) as link:
                await wait_for(lambda: link.connected, 10.0, "connection")
                result, detail = await link.command("parachute", timeout_s=2.0)
                assert (result, "MAV_RESULT_DENIED (2) from component 161") == (result, detail)
                assert result == "denied"
                assert (await link.command("terminate", timeout_s=2.0))[0] == "denied"
                assert (await link.command("land", timeout_s=2.0))[0] == "denied"
                results = {c[1]: c[3] for c in mock.commands}
                assert results[mav2.MAV_CMD_DO_FLIGHTTERMINATION] == mav2.MAV_RESULT_DENIED

    run(body)


def test_parachute_without_a_parachute_times_out() -> None:
    port = free_port()
    rec = Recorder()

    async def body() -> None:
        with mock_px4(port, parachute=False):
            async with running(make_link(port, rec)) as link:
                await wait_for(lambda: link.connected, 10.0, "connection")
                result, detail = await link.command("parachute", timeout_s=0.3)
                assert result == "timeout", detail
                assert link.stats["command_timeouts"] == 1

    run(body)


def test_command_times_out_when_the_peer_is_gone_then_not_connected() -> None:
    port = free_port()
    rec = Recorder()

    async def body() -> None:
        with mock_px4(port) as mock:
            flying(mock)
            async with running(make_link(port, rec)) as link:
                await wait_for(lambda: link.connected, 10.0, "connection")
                mock.pause()
                assert (await link.command("terminate", timeout_s=0.3))[0] == "timeout"
                assert not any(c[1] == mav2.MAV_CMD_DO_FLIGHTTERMINATION for c in mock.commands)
                await wait_for(lambda: not link.connected, 8.0, "the loss noticed")
                assert (await link.command("terminate", timeout_s=0.3))[0] == "not_connected"

    run(body)


def test_link_paused_then_resumed_reconnects_and_state_flows() -> None:
    port = free_port()
    rec = Recorder()

    async def body() -> None:
        with mock_px4(port) as mock:
            flying(mock)
            async with running(make_link(port, rec)) as link:
                await wait_for(lambda: link.connected, 10.0, "connection")
                # a state before the pause: connected is the heartbeat's, the first state can
                # come later on a loaded machine (seen once: no state at all before the pause)
                await wait_for(lambda: bool(rec.states), 10.0, "a first state")
                mock.pause()
                await wait_for(lambda: not link.connected, 8.0, "the loss noticed")
                stale = rec.states[-1]
                assert time.monotonic() - stale.t > 1.0  # the stamp shows the silence
                mock.set_state(relative_alt_m=20.0)
                resumed = time.monotonic()
                mock.resume()
                await wait_for(lambda: link.connected, 10.0, "reconnection")
                await wait_for(
                    lambda: rec.states[-1].t > resumed and abs(rec.states[-1].height_m - 20) < 0.01,
                    5.0,
                    "fresh state after the reconnect",
                )
                stats = link.stats
                assert stats["reconnects"] == 1
                assert stats["link_losses"] == 1
                assert (await link.command("terminate", timeout_s=2.0))[0] == "accepted"

    run(body)


def test_statustext_arrives_and_long_text_is_split() -> None:
    port = free_port()
    rec = Recorder()
    long_text = "companion: motor 3 propeller fault confirmed, e_rpm 0.41 > 0.12, action parachute"

    async def body() -> None:
        with mock_px4(port) as mock:
            async with running(make_link(port, rec)) as link:
                await wait_for(lambda: link.connected, 10.0, "connection")
                assert await link.statustext("companion online", "info")
                assert await link.statustext(long_text, "critical")
                assert not await link.statustext("x", "loud")  # unknown severity
                await wait_for(lambda: len(mock.statustexts) >= 3, 5.0, "3 STATUSTEXT")
                assert mock.statustexts[0] == (mav2.MAV_SEVERITY_INFO, "companion online")
                chunks = mock.statustexts[1:]
                assert {sev for sev, _ in chunks} == {mav2.MAV_SEVERITY_CRITICAL}
                assert "".join(text for _, text in chunks) == long_text
                assert len(chunks) == 2

    run(body)


def test_read_params_and_policy_warnings() -> None:
    port = free_port()
    rec = Recorder()
    params = {"CBRK_FLIGHTTERM": 0, "COM_PARACHUTE": 1, "FD_FAIL_R": 45.5}

    async def body() -> None:
        with mock_px4(port, params=params):
            async with running(make_link(port, rec)) as link:
                await wait_for(lambda: link.connected, 10.0, "connection")
                got = await link.read_params(
                    ["CBRK_FLIGHTTERM", "COM_PARACHUTE", "FD_FAIL_R", "NO_SUCH_P"], timeout_s=1.0
                )
                assert got == {"CBRK_FLIGHTTERM": 0.0, "COM_PARACHUTE": 1.0, "FD_FAIL_R": 45.5,
                               "NO_SUCH_P": None}  # fmt: skip
                assert policy_warnings("graded", got) == []
        with mock_px4(port) as mock:  # PX4's defaults, read by a second link in this process
            assert mock.state.armed is False
            async with running(make_link(port, rec)) as link:
                await wait_for(lambda: link.connected, 10.0, "connection")
                got = await link.read_params(["CBRK_FLIGHTTERM", "COM_PARACHUTE"])
                assert got == {"CBRK_FLIGHTTERM": 121212.0, "COM_PARACHUTE": 0.0}
                assert len(policy_warnings("graded", got)) == 2

    run(body)


def test_garbage_datagrams_do_not_break_the_link() -> None:
    port = free_port()
    rec = Recorder()

    async def body() -> None:
        with mock_px4(port, throttle=lambda t: [4095.5] * 4) as mock:
            flying(mock)
            link = make_link(port, rec, output_channels=(0, 1, 2, 3))
            async with running(link):
                await wait_for(lambda: link.connected and bool(rec.outputs), 10.0, "outputs")
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
                    for i in range(500):
                        payload = os.urandom(1 + i % 280)
                        if i % 50 == 0:  # a MAVLink 2 start byte with a lying length
                            payload = b"\xfd\xff" + payload
                        junk.sendto(payload, ("127.0.0.1", port))
                n_states, n_outputs = len(rec.states), len(rec.outputs)
                await wait_for(
                    lambda: len(rec.states) > n_states + 5 and len(rec.outputs) > n_outputs + 5,
                    5.0,
                    "state and outputs after the garbage",
                )
                assert link.connected
                assert rec.outputs[-1][1] == (0.5, 0.5, 0.5, 0.5)
                assert (await link.command("terminate", timeout_s=2.0))[0] == "accepted"
                assert mock.rx_garbage == 0  # the junk went to the companion, not the mock

    run(body)


def test_two_links_in_one_process_at_once() -> None:
    ports = (free_port(), free_port())
    recs = (Recorder(), Recorder())

    async def body() -> None:
        with mock_px4(ports[0]) as a, mock_px4(ports[1]) as b:
            a.set_state(relative_alt_m=3.0)
            b.set_state(relative_alt_m=30.0)
            async with running(make_link(ports[0], recs[0])), running(make_link(ports[1], recs[1])):
                await wait_for(
                    lambda: all(r.states and r.states[-1].height_source == "home" for r in recs),
                    10.0,
                    "both links streaming",
                )
                assert recs[0].states[-1].height_m == pytest.approx(3.0)
                assert recs[1].states[-1].height_m == pytest.approx(30.0)

    run(body)


def test_a_home_mavsdk_would_abort_on_is_replaced_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Issue 27, finding 9 (the rule; tests/test_service_process.py runs the real process):
    MAVSDK aborts the process when ``$HOME/.cache/mavsdk/...`` cannot be looked at
    (permission denied); such a home is replaced by $CACHE_DIRECTORY, else $STATE_DIRECTORY,
    else a new temporary directory, with one warning; a usable, missing or file home is kept
    (MAVSDK runs without its cache there)."""
    import logging  # noqa: PLC0415

    from companion.io.mavlink import home  # noqa: PLC0415

    log = logging.getLogger("test.home")
    usable = tmp_path / "usable"
    usable.mkdir()
    for ok in (str(usable), str(tmp_path / "missing"), "/etc/passwd", ""):
        env = {"HOME": ok}
        assert home.ensure_usable_home(log, env) is None
        assert env == {"HOME": ok}
    # an OSError other than "not found" is what std::filesystem::status throws on; EACCES is
    # seen only by a user without the permission, ELOOP by anyone (root included)
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    assert home.home_problem(str(loop)) is not None
    cache = tmp_path / "cache"
    cache.mkdir()
    env = {"HOME": str(loop), "CACHE_DIRECTORY": str(cache), "STATE_DIRECTORY": str(usable)}
    with caplog.at_level("WARNING", logger="test.home"):
        assert home.ensure_usable_home(log, env) == str(cache)
    assert env["HOME"] == str(cache)
    assert "cannot be used by MAVSDK" in caplog.text
    env = {"HOME": str(loop), "STATE_DIRECTORY": str(usable)}
    assert home.ensure_usable_home(log, env) == str(usable)
    env = {"HOME": str(loop)}
    new = home.ensure_usable_home(log, env)
    assert new is not None
    assert Path(new).is_dir()
    assert home.home_problem(new) is None
    Path(new).rmdir()
