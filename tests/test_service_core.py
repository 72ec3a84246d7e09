"""The service's core on a simulated aircraft's CAN bus, in virtual time: the interlocks and
the live failure modes, each a named scenario that proves no false action and no silent
blindness (the real-time end-to-end tests with MAVSDK and mosquitto: tests/test_service.py).

Every scenario runs the shipped model and calibration on DroneCAN frames from the simulated
ESC nodes (sitl/virtual_aircraft.py), through the real TelemetryDecoder, the Pipeline and the
response stage, exactly as `companion run` wires them.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import random
import re
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import pytest

from companion.config.airframe import X500_V1
from companion.config.response import ResponseSettings
from companion.core.assemble import build_stage
from companion.core.session import Session
from companion.core.statustext import StatustextLimiter
from companion.detect.assessment import Assessment, Event
from companion.detect.stream import Pipeline
from companion.service.pilot_texts import PilotTexts
from companion.sitl.virtual_aircraft import SimAircraft, flying
from companion.telemetry import VehicleState

FAULT_AT = 8.0
"""The injected fault's onset (s): after take-off, the spool-up grace and the warm-up (in the
air at 1 s, the 5 s grace from arming at 0 s, every motor ``ok`` from about 3.1 s)."""


@pytest.fixture(scope="module")
def pipeline_factory() -> Callable[[], Pipeline]:
    Pipeline.from_files()  # fail here, once, if the shipped model is missing
    return Pipeline.from_files


def make_core(
    pipeline_factory: Callable[[], Pipeline], source: str = "raw_command", **response: object
) -> Session:
    pipeline = pipeline_factory()
    settings = ResponseSettings(**{"policy": "terminate", **response})  # type: ignore[arg-type]
    stage = build_stage(settings, X500_V1, pipeline.n_motors)
    return Session(pipeline, stage, source=source, auto_wait_s=1.0)


@pytest.fixture
def aircraft(pipeline_factory: Callable[[], Pipeline]) -> Iterator[Callable[..., SimAircraft]]:
    made: list[SimAircraft] = []

    def make(
        *,
        vehicle: Callable[[float], VehicleState | None] | None = None,
        conditions: Mapping[int, tuple[str, float | None]] | None = None,
        source: str = "raw_command",
        **response: object,
    ) -> SimAircraft:
        core = make_core(pipeline_factory, source, **response)
        sim = SimAircraft(core, vehicle=vehicle, conditions=conditions)
        made.append(sim)
        return sim

    yield make
    for sim in made:
        sim.close()


MOTOR_STOP = {2: ("motor_stop", FAULT_AT)}


def test_a_stopped_motor_in_flight_commands_termination_once(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft(conditions=MOTOR_STOP)
    r = sim.run(FAULT_AT + 5.0)
    assert [a.kind for a in r.actions] == ["terminate"], [a.describe() for a in r.actions]
    a = r.actions[0]
    assert a.motors == (2,)
    assert a.trigger == "fault"
    assert FAULT_AT < a.t < FAULT_AT + 1.0, a.t
    assert sim.state_at(2, FAULT_AT + 4.0) == "fault"
    for m in (0, 1, 3):
        assert sim.state_at(m, FAULT_AT + 4.0) == "ok", r.states[m]


def test_a_healthy_flight_commands_nothing_and_is_monitored(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft()
    r = sim.run(30.0)
    assert r.actions == []
    fraction = sim.core.stats.monitored_fraction()
    assert fraction is not None
    assert fraction > 0.9, fraction
    assert all(s == "ok" for s in sim.core.pipeline.states())


@pytest.mark.parametrize(
    ("name", "vehicle", "response"),
    [
        ("disarmed", lambda t: VehicleState(t, False, False, 0.0, 0.0, "MANUAL", "home"), {}),
        ("landed", lambda t: VehicleState(t, True, False, 0.0, 0.0, "POSCTL", "home"), {}),
        ("below_min_height", flying(1.0), {"min_height_m": 2.0}),
        ("advisory", flying(), {"policy": "advisory"}),
        ("dry_run_sends_nothing_real", flying(), {"dry_run": True}),
        ("no_vehicle_state", lambda t: None, {}),
        ("stale_vehicle_state", lambda t: flying()(min(t, 5.0)) if t < 5.0 else None, {}),
    ],
)
def test_interlocks_block_the_action(
    aircraft: Callable[..., SimAircraft],
    name: str,
    vehicle: Callable[[float], VehicleState | None],
    response: dict[str, object],
) -> None:
    sim = aircraft(vehicle=vehicle, conditions=MOTOR_STOP, **response)
    r = sim.run(FAULT_AT + 4.0)
    # the fault is still found and reported: an interlock blocks the action, not the monitor
    assert sim.state_at(2, FAULT_AT + 3.0) == "fault", (name, r.states.get(2))
    real = [a for a in r.actions if not a.dry_run]
    assert real == [], (name, [a.describe() for a in real])
    if name == "dry_run_sends_nothing_real":
        assert [a.kind for a in r.actions] == ["terminate"]
    assert sim.core.stats.judgements >= 1, name


def test_spool_up_grace_blocks_a_fault_right_after_arming(
    aircraft: Callable[..., SimAircraft],
) -> None:
    # armed at FAULT_AT - 1 s with a 5 s grace: the fault is confirmed inside the grace
    sim = aircraft(
        vehicle=flying(armed_at=FAULT_AT - 1.5), conditions=MOTOR_STOP, spool_up_grace_s=5.0
    )
    r = sim.run(FAULT_AT + 2.0)
    assert sim.state_at(2, FAULT_AT + 1.5) == "fault"
    assert r.actions == []


def test_set_points_lost_in_flight_never_act(aircraft: Callable[..., SimAircraft]) -> None:
    sim = aircraft()
    sim.run(FAULT_AT)
    sim.commands_enabled = False  # the flight controller stops commanding (the ESCs stop too)
    r = sim.run(FAULT_AT + 10.0)
    assert r.actions == []
    states = sim.core.pipeline.states()
    assert "fault" not in states
    # not silent: every motor says why it is not watched
    assert all(s in ("command_lost", "not_monitoring") for s in states), states


def test_esc_telemetry_stops_is_reported_not_acted_on(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft()
    sim.run(FAULT_AT)
    sim.nodes[1].stop()  # one ESC goes silent while the others report
    r = sim.run(FAULT_AT + 5.0)
    assert r.actions == []
    assert sim.core.pipeline.states()[1] == "telemetry_lost"
    assert [s for i, s in enumerate(sim.core.pipeline.states()) if i != 1] == ["ok"] * 3


def test_every_esc_silent_is_telemetry_loss_not_a_fault(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft()
    sim.run(FAULT_AT)
    for node in sim.nodes:
        node.stop()
    r = sim.run(FAULT_AT + 5.0)
    assert r.actions == []
    assert sim.core.pipeline.states() == ["telemetry_lost"] * 4


def test_common_cause_while_flying_normally_is_not_acted_on(
    aircraft: Callable[..., SimAircraft],
) -> None:
    every_motor = dict.fromkeys(range(4), ("motor_stop", FAULT_AT))
    sim = aircraft(conditions=every_motor, vehicle=flying(vz=0.0))
    r = sim.run(FAULT_AT + 4.0)
    assert r.actions == [], [a.describe() for a in r.actions]


def test_common_cause_while_falling_is_an_emergency(aircraft: Callable[..., SimAircraft]) -> None:
    every_motor = dict.fromkeys(range(4), ("motor_stop", FAULT_AT))

    def falling(t: float) -> VehicleState:
        vz = -8.0 if t > FAULT_AT + 0.3 else 0.0
        return VehicleState(t, t >= 0, t >= 1.0, 40.0, vz, "POSCTL", "home")

    sim = aircraft(conditions=every_motor, vehicle=falling)
    r = sim.run(FAULT_AT + 4.0)
    assert len(r.actions) == 1, [a.describe() for a in r.actions]
    assert r.actions[0].trigger == "common_cause"


def test_mavlink_outputs_as_the_throttle_source(pipeline_factory: Callable[[], Pipeline]) -> None:
    # the set-points come as PX4's actuator outputs (already mapped by the MAVLink adapter);
    # the bus's RawCommand frames are then ignored (counted), never mixed in
    core = make_core(pipeline_factory, source="mavlink")
    sim = SimAircraft(core, conditions=MOTOR_STOP)
    try:

        def outputs() -> None:
            now = sim.clock.now()
            u = sim.throttle(now)
            sim._actions(core.outputs(now, (u, u, u, u)))
            sim.clock.call_at(now + 0.01, outputs)

        sim.clock.call_at(0.0, outputs)
        r = sim.run(FAULT_AT + 3.0)
    finally:
        sim.close()
    assert core.stats.ignored_setpoints > 0
    assert [a.kind for a in r.actions] == ["terminate"]
    assert r.actions[0].motors == (2,)


def test_auto_source_chooses_raw_command_when_present(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    core = make_core(pipeline_factory, source="auto")
    sim = SimAircraft(core)
    try:
        sim.run(3.0)
    finally:
        sim.close()
    assert core.source == "raw_command"


def test_auto_source_falls_back_to_mavlink_without_raw_command(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    core = make_core(pipeline_factory, source="auto")
    sim = SimAircraft(core)
    sim.commands_enabled = False
    try:
        sim.run(3.0)
    finally:
        sim.close()
    assert core.source == "mavlink"


def test_nan_readings_in_flight_are_sensor_invalid_never_an_action(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft()
    sim.run(FAULT_AT)
    sim.nan_motors = {1}  # motor 1's current sensor fails: every reading NaN
    r = sim.run(FAULT_AT + 6.0)
    assert r.actions == []
    states = sim.core.pipeline.states()
    assert states[1] in ("sensor_invalid", "not_monitoring"), states
    assert sim.core.pipeline.reasons()[1] in ("", "invalid_readings")
    assert "fault" not in states


class _Seen:
    """An observer that counts the session's events by kind (what STATUSTEXT could carry)."""

    def __init__(self) -> None:
        self.events: list[Event] = []

    def assessment(self, a: Assessment) -> None:
        pass

    def event(self, e: Event) -> None:
        self.events.append(e)

    def decision(self, item: object) -> None:
        pass


def _statustext_kind(text: str) -> str:
    words_kind = (
        ("not monitoring", "not_monitoring"),
        ("telemetry lost", "telemetry_lost"),
        ("readings every", "rate_too_low"),
        ("clock step", "time_step"),
    )
    for words, kind in words_kind:
        if words in text:
            return kind
    return "urgent"  # a fault, a judgement of it, an action


def test_flapping_25hz_states_are_one_statustext_a_second_and_a_fault_goes_at_once(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    """Issue 27, finding 4: ESC telemetry at about 25 Hz (each reading kept with probability
    0.3 of the nodes' 100 Hz, seeded) makes every motor flap between ``not monitoring (rate too
    low)`` and ``not monitoring (starting)``: on the old code every flip was a STATUSTEXT (tens
    a second, as the issue measured). Now: at most one STATUSTEXT a second per kind, the
    summaries carry the count of what they stand for (nothing is lost: the counts add up to
    every event), and a fault injected in the middle goes out at the very instant it is
    reported, with the response's judgement or action, never held behind a state message."""
    seen = _Seen()
    texts: list[tuple[float, str, str]] = []
    pipeline = pipeline_factory()
    stage = build_stage(ResponseSettings(policy="terminate"), X500_V1, pipeline.n_motors)
    clock: list[Callable[[], float]] = []
    core = Session(pipeline, stage, source="raw_command", observer=seen, logger=None,
                   statustext=lambda text, sev: texts.append((clock[0](), sev, text)))  # fmt: skip
    rng = random.Random(25)
    fault_at = 8.0
    injected: list[Event] = []
    push = pipeline.push

    def push_with_fault(r: Any, **kw: Any) -> Assessment:
        a = push(r, **kw)
        if not injected and a.t >= fault_at and a.motor == 1:
            injected.append(Event(a.t, 1, "fault", "free_run.power.50", 0.9, 0.3))
            a = dataclasses.replace(a, events=(*a.events, injected[0]))
        return a

    pipeline.push = push_with_fault  # type: ignore[method-assign,assignment]
    reading = core.reading
    core.reading = lambda r: reading(r) if rng.random() < 0.3 else []  # type: ignore[method-assign]
    sim = SimAircraft(core, vehicle=flying())
    clock.append(sim.clock.now)
    try:
        sim.run(12.0)
    finally:
        sim.close()
    by_kind: dict[str, list[tuple[float, str]]] = {}
    for t, _, text in texts:
        by_kind.setdefault(_statustext_kind(text), []).append((t, text))
    flips = sum(e.kind == "not_monitoring" for e in seen.events)
    assert flips > 100, "the scenario must flap"
    for kind, sent in by_kind.items():
        if kind == "urgent":
            continue
        gaps = [b[0] - a[0] for a, b in itertools.pairwise(sent)]
        assert all(g >= 0.999 for g in gaps), (kind, gaps)
        counts = [re.search(r"\(x(\d+) in (\d+) s", text) for _, text in sent]
        assert all(int(m.group(2)) >= 1 for m in counts if m), sent  # a summary spans >= 1 s
        counted = sum(int(m.group(1)) if m else 1 for m in counts)
        events = sum(e.kind == kind for e in seen.events)
        # every event is in a line, but those held when the run ended (at most one window's)
        assert events - 60 <= counted <= events, (kind, counted, events)
    assert len(texts) < 40  # 12 s: a handful of lines, not hundreds
    assert injected, "the fault was injected"
    fault_t = injected[0].t
    urgent = by_kind["urgent"]
    assert urgent[0][0] == pytest.approx(fault_t, abs=0.011)  # the very reading's instant
    assert "fault" in urgent[0][1]
    assert all(t == pytest.approx(fault_t, abs=0.02) for t, _ in urgent)


def test_pilot_texts_put_faults_first_and_drop_state_messages_first() -> None:
    """Issue 27, finding 4: the old STATUSTEXT queue (32, FIFO) sent a fault behind every state
    message queued before it, and dropped the fault itself when full. Now an urgent line
    (a fault, its judgement, an action) goes first and a full queue drops state messages."""

    async def main() -> None:
        q = PilotTexts(size=4)
        for k in range(6):
            q.put(f"state {k}", "warning")
        q.put("motor 1: fault", "critical")
        q.put("TERMINATE (attempt 1)", "emergency")
        assert q.dropped == 4
        got = [await q.get() for _ in range(len(q))]
        assert got == [
            ("motor 1: fault", "critical"),
            ("TERMINATE (attempt 1)", "emergency"),
            ("state 4", "warning"),
            ("state 5", "warning"),
        ]
        waiter = asyncio.create_task(q.get())
        await asyncio.sleep(0)
        q.put("late", "warning")
        assert await asyncio.wait_for(waiter, 1.0) == ("late", "warning")

    asyncio.run(main())


def test_statustext_limiter_summaries_in_virtual_time() -> None:
    """The limiter alone on a scripted flap (deterministic): one line a second per kind at
    first, windows doubling while the flap lasts (at most 10 s), counts that add up, a fault
    never held, and a quiet spell resets the window."""
    sent: list[tuple[float, str]] = []
    now = [0.0]
    lim = StatustextLimiter(lambda text, sev: sent.append((now[0], text)))
    n_events = 0
    for k in range(0, 3000):  # 30 s of a flap at 100 Hz on two motors
        now[0] = k * 0.01
        lim.event("not_monitoring", now[0], f"motor {k % 2}: not monitoring", k % 2, "warning")
        n_events += 1
        if k == 1234:
            lim.event("fault", now[0], "motor 3: fault", 3, "critical")
        if k % 5 == 0:
            lim.tick(now[0])
    times = [t for t, text in sent if "not monitoring" in text]
    assert times[0] == 0.0
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert gaps[:4] == pytest.approx([1.0, 2.0, 4.0, 8.0], abs=0.011)
    assert max(gaps) <= 10.0 + 0.011
    counts = [int(m.group(1)) for _, text in sent if (m := re.search(r"\(x(\d+) in", text))]
    assert "on motors 0, 1" in sent[1][1]
    assert [text for t, text in sent if abs(t - 12.34) < 1e-9] == ["motor 3: fault"]
    assert 1 + sum(counts) + lim.burst_held("not_monitoring") == n_events
    now[0] = 45.0  # quiet for longer than the window: the next one goes at once, at 1 s
    lim.tick(now[0])
    for t in (46.0, 46.5):
        now[0] = t
        lim.event("not_monitoring", t, "motor 0: not monitoring", 0, "warning")
    now[0] = 47.01
    lim.tick(47.01)
    assert sent[-1][1] == "motor 0: not monitoring (x1 in 1 s)"
    assert [t for t, _ in sent[-2:]] == [46.0, 47.01]
