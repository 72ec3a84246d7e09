"""The demo's speed check (companion/demo/speed_check.py) and the simulated aircraft's frame
stamps (companion/sitl/esc_nodes.py, mock_vehicle.py): real time equals virtual time.

The decision is tested on injected lag measurements (no timed assertion on this machine's
speed); the stamps and the retry on a short real-time run each, bounded.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import time
from typing import Any

import can
import pytest

from companion.demo import speed_check
from companion.demo.scenario import DemoError, DemoOptions, check_options, run_demo
from companion.demo.speed_check import LagProbe, SpeedDecision, decide, measure
from companion.io.dronecan import Decoder, EscStatus, RawCommand, feed_message
from companion.io.dronecan.can_bus import open_bus
from companion.sitl.esc_nodes import WallClock
from companion.sitl.mock_vehicle import MockVehicle, VehicleBus, demo_mission


def lags(speed_ratio: float, *, spike_at: float | None = None) -> list[tuple[float, float]]:
    """(vehicle time, lag) of 100 Hz control periods from 0 to 4.5 s of a simulator holding
    ``speed_ratio`` of its clock's pace (1: keeping up), with a 0.12 s pause at ``spike_at``
    that recovers in 0.1 s."""
    out = []
    for k in range(451):
        t = k * 0.01
        lag = t * (1.0 / speed_ratio - 1.0) + 0.0005
        if spike_at is not None and spike_at <= t < spike_at + 0.1:
            lag += 0.12 * (1.0 - (t - spike_at) / 0.1)
        out.append((t, lag))
    return out


# -- the measurement -------------------------------------------------------------------------


def test_a_simulator_that_keeps_up_is_measured_as_holding_its_speed() -> None:
    probe = measure(lags(1.0), 5.0)
    assert probe is not None
    assert probe.vehicle_s == pytest.approx(speed_check.PROBE_TO_S - speed_check.PROBE_FROM_S)
    assert probe.lag_s == pytest.approx(0.0005)
    assert probe.held_speed == pytest.approx(5.0)


def test_a_pause_that_recovers_is_not_a_speed_the_machine_cannot_hold() -> None:
    # a garbage collection's 0.12 s in the probe: the largest lag shows it, the sustained
    # one (the probe's last 0.5 s) does not
    probe = measure(lags(1.0, spike_at=3.0), 1.0)
    assert probe is not None
    assert probe.lag_max_s == pytest.approx(0.1205)
    assert probe.lag_s == pytest.approx(0.0005)
    assert decide(1.0, probe).held


def test_a_simulator_falling_behind_is_measured_at_the_pace_it_held() -> None:
    # at 20x the simulator computes 3 vehicle seconds per 20 clock seconds
    probe = measure(lags(3.0 / 20.0), 20.0)
    assert probe is not None
    assert probe.lag_s > 10.0
    assert probe.held_speed == pytest.approx(3.0)


def test_no_measurement_before_the_probe_ends() -> None:
    assert measure(lags(1.0)[:350], 1.0) is None  # up to 3.49 s of vehicle time
    assert measure([], 1.0) is None


# -- the decision ------------------------------------------------------------------------------


def probe(speed: float, lag_s: float, held_speed: float) -> LagProbe:
    """A probe over 2 s of flight at ``speed`` that held ``held_speed``."""
    return LagProbe(speed, 2.0, 2.0 * speed / held_speed, lag_s, lag_s)


def test_a_held_speed_is_kept_silently() -> None:
    d = decide(5.0, probe(5.0, speed_check.LAG_BOUND_S, 5.0))
    assert d == SpeedDecision(True, 5.0, "")


def test_a_speed_not_held_is_lowered_from_the_measurement_saying_so() -> None:
    d = decide(20.0, probe(20.0, 24.4, 2.95))
    assert not d.held
    assert d.speed == pytest.approx(2.3)  # 80 % of 2.95, two digits, rounded down
    for words in ("--speed 20", "24.40 s behind", "held 2.95x", "at 2.3x instead", "0.05 s"):
        assert words in d.message, (words, d.message)


def test_real_time_itself_is_lowered_when_the_machine_cannot_hold_it() -> None:
    d = decide(1.0, probe(1.0, 0.4, 0.7))
    assert d.speed == pytest.approx(0.56)
    assert "--speed 1" in d.message


def test_the_lowered_speed_comes_from_the_measurement_not_a_cap() -> None:
    fast = decide(200.0, probe(200.0, 3.0, 150.0))
    assert fast.speed == pytest.approx(120.0)
    assert decide(8.0, probe(8.0, 0.2, 7.5)).speed == pytest.approx(6.0)


def test_the_demo_refuses_after_the_last_attempt() -> None:
    d = decide(20.0, probe(2.3, 0.9, 1.1), attempt=speed_check.MAX_ATTEMPTS)
    assert not d.held
    assert d.speed is None
    assert "Refused after 3 measurements" in d.message
    assert "at 2.3x" in d.message
    assert "held 1.10x" in d.message


def test_a_simulator_that_did_not_advance_is_refused() -> None:
    frozen = LagProbe(5.0, 2.0, math.inf, 30.0, 30.0)
    assert frozen.held_speed == 0.0
    d = decide(5.0, frozen)
    assert d.speed is None
    assert "Refused" in d.message


def test_no_fixed_speed_limit_in_the_options() -> None:
    check_options(DemoOptions(speed=50.0))
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(DemoError, match="--speed"):
            check_options(DemoOptions(speed=bad))


# -- the stamps ------------------------------------------------------------------------------


def test_a_stalled_process_delays_the_frames_not_their_stamps() -> None:
    """The simulated aircraft on the wall clock, the whole process blocked for 0.2 s over
    the nodes' NodeStatus (due 1 s after boot): the ESCs' frames keep their 10 ms spacing,
    every reading pairs with a set-point less than the detector's 0.05 s old, and the bus
    carries every frame in its stamps' order, as a real bus does (stamped as they were sent,
    the stall made a 0.2 s hole: telemetry_lost and command_lost on every motor; with a loop
    timer per event, the NodeStatus overtook the esc.Status frames due before it)."""

    async def main() -> tuple[dict[int, list[float]], list[float], float, list[float]]:
        clock = WallClock(poll_s=0.01)
        vehicle = MockVehicle(demo_mission(10.0), ["T"] * 4, seed=1, duration_s=5.0)
        bus = VehicleBus(vehicle, clock, seed=1, preserve_timestamps=True)
        end = bus.bus()
        try:
            await clock.sleep_until(bus.t0 + 0.9)
            time.sleep(0.2)  # the loop blocked: nothing is sent meanwhile
            # until the simulator has flown 1.4 s (a loaded machine takes longer: bounded)
            deadline = time.monotonic() + 8.0
            while bus.lags[-1][0] < 1.4 and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
        finally:
            clock.close()
            messages: list[can.Message] = []
            while (m := end.recv(0.0)) is not None:
                messages.append(m)
            bus.close()
        decoder = Decoder()
        readings: dict[int, list[float]] = {i: [] for i in range(4)}
        commands: list[float] = []
        for m in messages:
            tr = feed_message(decoder, m)
            if tr is None:
                continue
            if isinstance(tr.message, EscStatus):
                readings[tr.message.esc_index].append(tr.t)
            elif isinstance(tr.message, RawCommand):
                commands.append(tr.t)
        return readings, commands, bus.t0, [m.timestamp for m in messages]

    readings, commands, t0, stamps_in_order = asyncio.run(asyncio.wait_for(main(), 10.0))
    assert stamps_in_order == sorted(stamps_in_order)
    # every control period's command, stamped when it was due, whenever it was sent
    sent = [c - t0 for c in commands if c - t0 <= 1.3 + 1e-6]
    assert sent == pytest.approx([k * 0.01 for k in range(131)], abs=1e-6)
    for stamps in readings.values():
        assert len([t for t in stamps if t - t0 <= 1.3]) >= 120  # 130, but for lost frames
        gaps = [b - a for a, b in itertools.pairwise(stamps)]
        assert max(gaps) < 0.03  # 10 ms +- the nodes' jitter, a lost frame at most
        for t in stamps:
            before = [c for c in commands if c <= t]
            assert before
            assert t - before[-1] < 0.05


# -- the retry -------------------------------------------------------------------------------


def test_a_speed_not_held_is_flown_again_lower_and_the_timeline_says_so() -> None:
    """The decision injected (this machine's own speed is not asserted): the first probe
    says "not held, use 1.5x", the second holds. A short healthy flight."""
    asked: list[tuple[float, float, int]] = []
    told: list[SpeedDecision] = []

    def check(speed: float, p: LagProbe, attempt: int) -> SpeedDecision:
        asked.append((speed, p.speed, attempt))
        if attempt == 1:
            return SpeedDecision(False, 1.5, "measured too slow: 1.5x instead")
        return SpeedDecision(True, p.speed, "")

    async def main() -> dict[str, Any]:
        o = DemoOptions(fault="none", speed=2.0, duration_s=5.0, altitude_m=5.0)
        return await run_demo(o, check_speed=check, on_speed=told.append)

    summary = asyncio.run(asyncio.wait_for(main(), 60.0))
    assert asked == [(2.0, 2.0, 1), (2.0, 1.5, 2)]
    assert [d.message for d in told] == ["measured too slow: 1.5x instead"]
    s = summary["speed"]
    assert (s["asked"], s["used"], s["lowered"]) == (2.0, 1.5, True)
    assert [c["held"] for c in s["checks"]] == [False, True]
    assert summary["scenario"]["speed"] == 1.5
    assert summary["service"]["readings"] > 0


def test_a_refusal_ends_the_demo_with_the_measurement() -> None:
    def check(speed: float, p: LagProbe, attempt: int) -> SpeedDecision:
        return decide(speed, LagProbe(p.speed, 2.0, 40.0, 38.0, 38.0), attempt=3)

    async def main() -> dict[str, Any]:
        o = DemoOptions(fault="none", speed=2.0, duration_s=5.0, altitude_m=5.0)
        return await run_demo(o, check_speed=check)

    with pytest.raises(DemoError, match=r"--speed 2: at 2x .* Refused after 3"):
        asyncio.run(asyncio.wait_for(main(), 60.0))


def test_the_bus_end_of_a_demo_opens_with_the_senders_stamps() -> None:
    # open_bus keeps a stamp given to a frame on a preserve_timestamps end
    a = open_bus("virtual:stamp-check", preserve_timestamps=True)
    b = open_bus("virtual:stamp-check", preserve_timestamps=True)
    try:
        a.send(can.Message(timestamp=123.25, arbitration_id=1, is_extended_id=True, data=b"x"))
        m = b.recv(1.0)
        assert m is not None
        assert m.timestamp == 123.25
    finally:
        a.shutdown()
        b.shutdown()
