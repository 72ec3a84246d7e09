"""Issue 27, finding 1: silence is judged on the bus's clock, and the service's own stall is
never a motor. Each scenario is deterministic (virtual time, seeded: tests/silence_scenarios.py,
reused by the fault-injection campaign), with the shipped model and calibration, the real
TelemetryDecoder, Session and response stage, policy ``parachute``.

Finding 1 as reproduced: policy parachute, a healthy aircraft descending at 4 m/s, the service
paused 0.2 s -> ``PARACHUTE ... motor 0: telemetry lost (silent 0.21 s); policy parachute;
falling at 4.0 m/s``; in virtual time a 150 ms gap on one ESC at -4 m/s did it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable

import numpy as np
import pytest
import silence_scenarios as sc

from companion.config.airframe import X500_V1
from companion.config.response import ResponseSettings
from companion.core import payloads
from companion.core.assemble import build_stage
from companion.core.session import Session
from companion.detect.assessment import Event
from companion.detect.engine import HAS_ERROR_COUNT, INPUT_DTYPE, READING, SETPOINT
from companion.detect.stream import Pipeline
from companion.monitor.validate import Rejection, check
from companion.respond.stage import Action
from companion.sitl.virtual_aircraft import SimAircraft
from companion.telemetry import EscReading, Setpoint, VehicleState
from companion.util.looplag import LoopLag


@pytest.fixture(scope="module")
def pipeline_factory() -> Callable[[], Pipeline]:
    Pipeline.from_files()  # fail here, once, if the shipped model is missing
    return Pipeline.from_files


def test_a_150_ms_gap_on_one_esc_in_a_commanded_4_m_s_descent_does_not_act(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    """Finding 1 (virtual time): one ESC unheard for 150 ms while the aircraft descends at
    4 m/s as commanded. The old rule (silent ESC + descending faster than 3 m/s) deployed the
    parachute; a commanded descent is not a fall."""
    out = sc.run(pipeline_factory, "gap", descent=4.0)
    assert out.actions == [], out.actions
    assert out.events["telemetry_lost"] == 1  # the gap is reported, as what it is
    assert not out.faults
    assert any("not_falling" in j and "cleared" not in j for j in out.judgements)


def test_a_0_2_s_service_stall_while_descending_is_a_stall_not_a_silence(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    """Finding 1 (SIGSTOP 0.2 s): the late tick runs before the queued frames are read. On the
    old code that tick judged every ESC silent on the loop's clock; now it is a
    ``service_stall`` (reported, not monitoring), no motor's silence, no fault, no action."""
    out = sc.run(pipeline_factory, "stall", descent=4.0, stall_s=0.2)
    assert out.actions == []
    assert out.events["telemetry_lost"] == 0, out.events
    assert out.events["service_stall"] == 1
    assert out.stalls == 1
    assert not out.faults
    assert any(j.startswith("service_stall: no action (not_a_fault)") for j in out.judgements)


def test_every_esc_silent_together_is_one_common_cause_not_monitoring_event(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    """Every ESC stops at once (the bus, their supply): one ``bus_silent`` event (not
    monitoring, judged ``not_a_fault``), each motor ``telemetry_lost`` judged
    ``others_silent``; no fault, no action, even while descending fast."""
    out = sc.run(pipeline_factory, "all_silent", descent=6.0)
    assert out.actions == []
    assert out.events["bus_silent"] == 1
    assert out.bus_silences == 1
    assert not out.faults
    assert any(j.startswith("bus_silent: no action (not_a_fault)") for j in out.judgements)
    lost = [j for j in out.judgements if j.startswith("telemetry_lost")]
    assert lost
    assert all("others_silent" in j for j in lost), lost


def test_a_real_silent_esc_death_in_a_real_fall_still_deploys(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    """The emergency the rule exists for: motor 2's ESC dies silently during a commanded
    4 m/s descent, the others report, the aircraft falls beyond its command (reported by the
    flight controller for longer than ``silent_fall_confirm_s``): the parachute, once, on
    motor 2, within a second of the death."""
    out = sc.run(pipeline_factory, "silent_death", descent=4.0)
    assert [(a[0], a[1], a[2]) for a in out.actions] == [("parachute", "telemetry_lost", (2,))]
    assert 0.3 < out.actions[0][3] < 1.0, out.actions


def test_a_silent_esc_death_with_no_commanded_speed_is_not_acted_on(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    """Without the flight controller's commanded vertical speed the stage cannot tell a fall
    from a commanded descent: ``command_unknown`` blocks (the safe side of finding 1)."""
    out = sc.run(pipeline_factory, "silent_death", descent=4.0, command_known=False)
    assert out.actions == []
    assert any("command_unknown" in j for j in out.judgements)


def test_silent_motor_fall_off_never_acts_on_a_silent_esc(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    out = sc.run(pipeline_factory, "silent_death", descent=0.0, silent_motor_fall=False)
    assert out.actions == []
    assert any("not_a_fault" in j for j in out.judgements)


# -- the rules, without a bus ----------------------------------------------------------------


def _core(**response: object) -> Session:
    pipeline = Pipeline.from_files()
    settings = ResponseSettings(**{"policy": "parachute", **response})  # type: ignore[arg-type]
    stage = build_stage(settings, X500_V1, pipeline.n_motors)
    return Session(pipeline, stage, source="mavlink", auto_wait_s=0.0, logger=None)


def _reading(t: float, motor: int) -> EscReading:
    return EscReading(t, motor, 5000.0, 16.0, 5.0, 40.0, 0, 50, t, motor, 20 + motor)


def test_a_tick_after_a_stall_before_the_frames_are_read_declares_no_silence() -> None:
    """Finding 1's mechanism at the Session: readings stamped up to 10.0 s, then the loop
    wakes at 10.3 s (0.3 s late) before it reads the queued frames: no ``telemetry_lost``.
    The old Session judged the timeouts at max(tick, newest input) = 10.3 s."""
    core = _core()
    for k in range(100):
        t = 9.0 + 0.01 * k
        for m in range(4):
            core.reading(_reading(t, m))
    core.tick(9.99, 0.0)
    core.tick(10.3, 0.3)
    assert "telemetry_lost" not in core.pipeline.states()
    assert core.not_monitoring == "service_stall"
    assert core.stats.service_stalls == 1
    # the queued frames, read after the tick: no silence either (they are late, not missing)
    for k in range(30):
        t = 10.0 + 0.01 * k
        for m in range(4):
            core.reading(_reading(t, m))
    core.tick(10.35, 0.0)
    assert "telemetry_lost" not in core.pipeline.states()
    assert core.not_monitoring == ""


def test_a_bus_silent_on_a_loop_that_kept_time_is_bus_silent() -> None:
    core = _core()
    for k in range(50):
        for m in range(4):
            core.reading(_reading(9.0 + 0.01 * k, m))
    for k in range(1, 8):
        core.tick(9.49 + 0.05 * k, 0.001)
    assert core.not_monitoring == "bus_silent"
    assert core.stats.bus_silences == 1
    assert core.pipeline.states() == ["telemetry_lost"] * 4


@pytest.mark.parametrize("spell", ["service_stall", "bus_silent", ""])
def test_the_status_says_the_whole_vehicles_blind_spell(spell: str) -> None:
    # the retained status carries it (schema-valid), so the ground sees the stall or the dead
    # bus for as long as it lasts, not only the one event
    body = payloads.status(
        vehicle="x500", t=10.0, states=["not_monitoring"] * 4, policy="parachute",
        dry_run=False, throttle_source="raw_command", vehicle_state=None,
        vehicle_state_stale=True, latched_action=None, not_monitoring=spell,
    )  # fmt: skip
    assert body["not_monitoring"] == (spell or None)
    checked = check("companion/x500/status", json.dumps(body).encode())
    assert not isinstance(checked, Rejection), checked


def test_the_stage_never_acts_on_a_silence_no_longer_than_the_loops_lag() -> None:
    """The stage's own guard: even with the fall corroborated, a silence within the loop's
    lag (plus the timeout) is ``service_lag``."""
    core = _core()
    stage = core.stage
    assert stage is not None
    lag = LoopLag()
    stage.lag = lag
    fall = {"commanded_vertical_speed_m_s": 0.0}
    for k in range(60):
        t = 10.0 + 0.1 * k
        stage.vehicle(VehicleState(t, True, True, 40.0, 0.0, "POSCTL", "home", **fall))
    lag.add(16.4, 0.5)  # the loop was blind 15.9..16.4

    for m in range(4):
        stage._motor_t[m] = 16.5
    out = stage.events(16.5, [Event(16.5, 1, "telemetry_lost", "", 0.15, 0.1)])
    for k in range(1, 5):  # to 16.9 s: a silence of 0.55 s, within the lag + the timeout
        t = 16.5 + 0.1 * k
        s = VehicleState(t, True, True, 40.0, -9.0, "POSCTL", "home", **fall)
        out += stage.vehicle(s)
        for m in (0, 2, 3):
            stage._motor_t[m] = t
    blocked = [j.blocked_by for j in out if hasattr(j, "blocked_by")]
    assert not any(getattr(a, "kind", None) == "parachute" for a in out)
    assert any("service_lag" in b for b in blocked), blocked
    assert math.isfinite(stage._fall_since)


# -- the records' own clock steps back (replay of a log; issue 27's finding, issue 29's fix) ----


def _inputs(records: list[EscReading | Setpoint]) -> np.ndarray:
    """Readings and set-points as the engine's input records (what a replay hands a block)."""
    out = np.zeros(len(records), INPUT_DTYPE)
    for k, r in enumerate(records):
        x = out[k]
        x["t"], x["motor"] = r.t, r.motor
        if isinstance(r, EscReading):
            x["kind"], x["throttle"], x["age"] = READING, math.nan, math.nan
            x["rpm"], x["voltage"], x["current"] = r.rpm, r.voltage, r.current
            x["temperature"], x["error_count"] = r.temperature, r.error_count
            x["flags"], x["node"] = HAS_ERROR_COUNT, r.node
        else:
            x["kind"], x["throttle"], x["node"] = SETPOINT, r.throttle, -1
    return out


class _Capture(Session):
    """A session that also keeps every reading and set-point it is given, in order."""

    def __init__(self, *args: object, **kw: object) -> None:
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        self.records: list[EscReading | Setpoint] = []

    def reading(self, r: EscReading) -> list[Action]:
        self.records.append(r)
        return super().reading(r)

    def setpoint(self, sp: Setpoint, source: str) -> list[Action]:
        self.records.append(sp)
        return super().setpoint(sp, source)


@pytest.mark.parametrize("blocks", [False, True], ids=["one_by_one", "blocks"])
def test_NoBlindnessAfterRecordsClockStep_in_replay(  # noqa: N802
    pipeline_factory: Callable[[], Pipeline], blocks: bool
) -> None:
    """A log whose stamps jump back 1 s at 12 s (the recorder's wall clock stepped by NTP, say)
    replayed with a stage, ticked on the log's clock: the engine re-anchors its time and the
    session's bus clocks follow, so the step is one ``time_step``, never a silence: no
    ``bus_silent``, no ``telemetry_lost``, monitoring all along, no action."""
    pipeline = pipeline_factory()
    stage = build_stage(ResponseSettings(policy="parachute"), X500_V1, pipeline.n_motors)
    live = _Capture(pipeline, stage, source="raw_command", logger=None)
    sim = SimAircraft(live, vehicle=sc.vehicle("gap", 0.0, command_known=True), seed=3)
    try:
        sim.run(16.0)
    finally:
        sim.close()
    stepped = [dataclasses.replace(r, t=r.t - 1.0) if r.t >= 12.0 else r for r in live.records]
    fresh = pipeline_factory()
    events: list[Event] = []

    class Seen:
        def assessment(self, a: object) -> None:
            pass

        def event(self, e: Event) -> None:
            events.append(e)

        def decision(self, item: object) -> None:
            pass

    core = Session(
        fresh,
        build_stage(ResponseSettings(policy="parachute"), X500_V1, fresh.n_motors),
        source="raw_command",
        logger=None,
        observer=Seen(),
    )
    core.vehicle(sc.vehicle("gap", 0.0, command_known=True)(10.0))
    blind = 0
    next_tick = 0.05
    pending: list[EscReading | Setpoint] = []

    def flush() -> None:
        if blocks and pending:
            core.block(_inputs(pending), "raw_command")
        pending.clear()

    actions = []
    for r in stepped:
        if isinstance(r, EscReading):
            if blocks:
                pending.append(r)
            else:
                actions += core.reading(r)
        elif blocks:
            pending.append(r)
        else:
            actions += core.setpoint(r, "raw_command")
        if r.t >= next_tick or r.t < next_tick - 0.5:  # the log's clock, as replay ticks it
            flush()
            actions += core.tick(r.t)
            next_tick = r.t + 0.05
            blind += core.not_monitoring != ""
    flush()
    kinds = [e.kind for e in events]
    assert "time_step" in kinds
    assert "bus_silent" not in kinds
    assert "telemetry_lost" not in kinds, [e for e in events if e.kind == "telemetry_lost"]
    assert blind == 0
    assert actions == []
