"""The live service's C path (``cext/cmp_intake.h``, :mod:`companion.detect.intake`): CAN
frames decoded and decided in C as they arrive, the session told in blocks.

Held to the Python path (the TelemetryDecoder and the session one input at a time) on whole
simulated flights, healthy and faulty, decision for decision; and the live failure modes of
issue 27 (a gap, a stall, every ESC silent, a silent ESC death) and issue 29 (the service
behind the bus, a burst of 50,000 frames) on the C path, each a named scenario: no false action,
no silent blindness, overload reported and monitoring back.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np
import pytest
import silence_scenarios as sc

from companion.config.airframe import X500_V1
from companion.config.response import ResponseSettings
from companion.core.assemble import build_stage
from companion.core.session import Session
from companion.detect.assessment import Assessment, Event
from companion.detect.intake import Intake, IntakeConfig
from companion.detect.stream import Pipeline
from companion.io.dronecan import EscStatus, RawCommand, encode_esc_status, encode_raw_command
from companion.io.dronecan.frame_array import FRAME_DTYPE
from companion.io.logs.flight_export import export
from companion.io.logs.input_log import read_input_log
from companion.respond.stage import Action, Judgement
from companion.service.recorder import FlightRecorder
from companion.sitl.virtual_aircraft import SimAircraft
from companion.telemetry import EscReading, Setpoint

FAULT_AT = 8.0


@pytest.fixture(scope="module")
def pipeline_factory() -> Callable[[], Pipeline]:
    Pipeline.from_files()  # fail here, once, if the shipped model is missing
    return Pipeline.from_files


class _Seen:
    """An observer keeping every event and decision."""

    def __init__(self) -> None:
        self.events: list[Event] = []
        self.decisions: list[Action | Judgement] = []

    def assessment(self, a: Assessment) -> None:
        pass

    def event(self, e: Event) -> None:
        self.events.append(e)

    def decision(self, item: Action | Judgement) -> None:
        self.decisions.append(item)


def _fly(
    pipeline_factory: Callable[[], Pipeline],
    reader: str,
    conditions: Mapping[int, tuple[str, float | None]] | None,
    t_end: float,
    seed: int = 7,
    setup: Callable[[SimAircraft], None] | None = None,
) -> tuple[SimAircraft, _Seen, Session]:
    pipeline = pipeline_factory()
    stage = build_stage(ResponseSettings(policy="terminate"), X500_V1, pipeline.n_motors)
    seen = _Seen()
    core = Session(pipeline, stage, source="raw_command", observer=seen, logger=None)
    sim = SimAircraft(core, conditions=conditions, seed=seed, reader=reader)
    if setup is not None:
        setup(sim)
    try:
        sim.run(t_end)
    finally:
        sim.close()
    return sim, seen, core


@pytest.mark.parametrize(
    "conditions",
    [None, {2: ("motor_stop", FAULT_AT)}, {1: ("D2", FAULT_AT)}, {0: ("prop_loss", FAULT_AT)}],
    ids=["healthy", "motor_stop", "D2", "prop_loss"],
)
def test_the_c_path_decides_every_flight_as_the_python_path(
    pipeline_factory: Callable[[], Pipeline],
    conditions: Mapping[int, tuple[str, float | None]] | None,
) -> None:
    """The same frames through the C intake and through the Python decoder and session: the
    same states at the same readings, the same events, the same actions (the C path tells the
    stage at its drain, at most 10 ms later)."""
    py, py_seen, py_core = _fly(pipeline_factory, "python", conditions, FAULT_AT + 3.0)
    c, c_seen, c_core = _fly(pipeline_factory, "c", conditions, FAULT_AT + 3.0)
    assert c.result.states == py.result.states
    assert [(e.t, e.motor, e.kind, e.signal) for e in c_seen.events] == [
        (e.t, e.motor, e.kind, e.signal) for e in py_seen.events
    ]
    assert [(a.kind, a.trigger, a.motors) for a in c.result.actions] == [
        (a.kind, a.trigger, a.motors) for a in py.result.actions
    ]
    for tc, tp in zip(c.result.action_times, py.result.action_times, strict=True):
        assert 0.0 <= tc - tp <= 0.0101, (tc, tp)
    assert c_core.stats.readings == py_core.stats.readings
    assert c_core.stats.setpoints == py_core.stats.setpoints
    assert c_core.stats.spinning_samples == py_core.stats.spinning_samples
    assert c_core.stats.deciding_samples == py_core.stats.deciding_samples
    if conditions is None:
        assert c.result.actions == []
    else:
        assert c.result.actions, "the fault was not acted on"


# -- the live failure modes on the C path ----------------------------------------------------


def test_c_path_a_150_ms_gap_in_a_commanded_descent_does_not_act(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    out = sc.run(pipeline_factory, "gap", descent=4.0, reader="c")
    assert out.actions == [], out.actions
    assert out.events["telemetry_lost"] == 1
    assert not out.faults


@pytest.mark.parametrize("stall_s", [0.2, 0.5])
def test_c_path_a_stall_while_descending_is_reported_never_acted_on(
    pipeline_factory: Callable[[], Pipeline], stall_s: float
) -> None:
    """SIGSTOP of the whole service (the C reader too): the late tick is a ``service_stall``;
    the frames queued meanwhile are stale when read, dropped and never decided
    (``overloaded``); no motor's silence, no fault, no action."""
    out = sc.run(pipeline_factory, "stall", descent=6.0, stall_s=stall_s, reader="c")
    assert out.actions == []
    assert out.events["telemetry_lost"] == 0, out.events
    assert out.events["service_stall"] == 1
    assert out.events["overloaded"] == 1, out.events
    assert not out.faults


def test_c_path_every_esc_silent_is_one_common_cause(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    out = sc.run(pipeline_factory, "all_silent", descent=6.0, reader="c")
    assert out.actions == []
    assert out.events["bus_silent"] == 1
    assert not out.faults


def test_c_path_a_real_silent_esc_death_in_a_real_fall_still_deploys(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    out = sc.run(pipeline_factory, "silent_death", descent=4.0, reader="c")
    assert [(a[0], a[1], a[2]) for a in out.actions] == [("parachute", "telemetry_lost", (2,))]
    assert 0.3 < out.actions[0][3] < 1.0, out.actions


def test_c_path_a_burst_of_50000_frames_costs_no_decision(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    """50,000 random frames reach the companion at once in the middle of a healthy flight
    (a babbling node): every one is counted, no reading is lost to them, no event is a
    motor's, nothing is acted on."""

    def burst(sim: SimAircraft) -> None:
        sim.burst(FAULT_AT, 50_000, seed=3)

    sim, seen, core = _fly(pipeline_factory, "c", None, FAULT_AT + 2.0, setup=burst)
    clean, _, clean_core = _fly(pipeline_factory, "c", None, FAULT_AT + 2.0)
    assert sim.result.actions == []
    assert core.stats.readings == clean_core.stats.readings
    assert not [e for e in seen.events if e.motor >= 0]
    assert sim.intake is not None
    counts = sim.intake.counts()
    assert counts["frames"] >= 50_000 + clean.intake.counts()["frames"]  # type: ignore[union-attr]


# -- the intake itself ------------------------------------------------------------------------


def _frames(t0: float, n_ticks: int, *, n_motors: int = 4, period: float = 0.01) -> np.ndarray:
    """4 ESCs (nodes 20+) and the flight controller's RawCommand (node 1) at 100 Hz, stamped
    from ``t0``: ``FRAME_DTYPE`` records in bus order."""
    out = []
    for k in range(n_ticks):
        t = t0 + k * period
        for f in encode_raw_command(RawCommand((4000,) * n_motors), node_id=1, transfer_id=k):
            out.append((t, f))
        for m in range(n_motors):
            status = EscStatus(0, 16.0, 5.0, 313.15, 5000, 40, m)
            for f in encode_esc_status(status, node_id=20 + m, transfer_id=k):
                out.append((t + 0.001 * (m + 1), f))
    rec = np.zeros(len(out), FRAME_DTYPE)
    for i, (t, f) in enumerate(out):
        rec[i]["t"] = t
        rec[i]["can_id"] = f.can_id
        rec[i]["flags"] = 1
        rec[i]["dlc"] = rec[i]["n"] = len(f.data)
        rec[i]["data"][: len(f.data)] = np.frombuffer(f.data, np.uint8)
    return rec


@pytest.fixture
def intake() -> Iterator[tuple[Intake, int]]:
    fd = os.eventfd(0, os.EFD_NONBLOCK)
    config = IntakeConfig(
        esc_to_motor={i: i for i in range(4)},
        esc_nodes={},
        command_node=1,
        node_change_s=3.0,
        lag_limit_s=0.1,
        source="auto",
        resume_s=0.2,
    )
    yield Intake(Pipeline.from_files(), config, fd), fd
    os.close(fd)


def test_fresh_frames_are_decided_as_they_arrive(intake: tuple[Intake, int]) -> None:
    x, _ = intake
    frames = _frames(100.0, 50)
    for k in range(0, len(frames), 16):  # in bursts, each read 2 ms after its last frame
        x.feed(frames[k : k + 16], float(frames[min(k + 15, len(frames) - 1)]["t"]) + 0.002)
    d = x.drain()
    s = d.status
    assert not s["overloaded"]
    assert s["overloads"] == 0
    assert s["source"] == 1  # auto took the first RawCommand
    kinds = d.inputs["kind"].tolist()
    assert s["source_chosen_t"] == d.inputs["t"][kinds.index(2)]  # the first set-point's time
    assert kinds.count(0) == 200
    assert len(kinds) == 400
    assert len(d.result.assessments) == 200
    assert np.all(d.decided_mono >= d.inputs["t"])


def test_stale_frames_are_never_decided_and_overload_is_a_state(
    intake: tuple[Intake, int],
) -> None:
    """Frames read 0.5 s after they arrived (the reader was starved): none is decided; one
    overload episode, told through the wake fd; after HOLD_S of fresh frames, deciding again
    on fresh data only, the set-points judging no timeout for resume_s."""
    x, fd = intake
    x.feed(_frames(100.0, 20), 100.0 + 0.2)  # fresh: read as they come (offset anchored)
    x.drain()
    stale = _frames(100.2, 50)
    x.feed(stale, 100.2 + 0.5 + 0.5)  # 0.5 s of frames read 0.5 s after the last arrived
    d = x.drain()
    assert len(d.inputs) == 0
    s = d.status
    assert s["overloaded"]
    assert s["overloads"] == 1
    assert s["stale_dropped"] > 0
    assert s["lag_s"] > 0.1
    assert os.read(fd, 8)  # the wake
    t = 101.3
    for k in range(30):  # fresh again: 0.3 s of frames, each read 1 ms after it arrived
        tick = _frames(t + 0.01 * k, 1)
        x.feed(tick, float(tick["t"].max()) + 0.001)
    d = x.drain()
    s = d.status
    assert not s["overloaded"]
    assert s["hold_dropped"] > 0
    assert 0.09 < s["overload_ended"] - 101.3 < 0.13
    assert len(d.inputs)
    assert float(d.inputs["t"].min()) >= s["overload_ended"] - 0.011
    # the first set-points after the overload judge no timeout
    sp = d.inputs[d.inputs["kind"] != 0]
    assert set(sp["kind"].tolist()) <= {2, 3}
    assert 3 in sp["kind"].tolist()


def test_a_full_ring_drops_the_oldest_and_counts(pipeline_factory: Callable[[], Pipeline]) -> None:
    config = IntakeConfig({0: 0, 1: 1, 2: 2, 3: 3}, {}, 1, 3.0, 0.1, "raw_command", 0.2)
    x = Intake(pipeline_factory(), config)
    frames = _frames(10.0, 2500)  # 20,000 decided inputs into 8,192 slots, never drained
    for k in range(0, len(frames), 64):
        x.feed(frames[k : k + 64], float(frames[min(k + 63, len(frames) - 1)]["t"]))
    d = x.drain()
    assert d.status["ring_dropped"] == 20_000 - len(d.inputs) > 0
    assert float(d.inputs["t"].max()) > 34.9  # the newest kept


def test_set_points_of_a_source_not_chosen_are_counted_and_dropped(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    config = IntakeConfig({0: 0, 1: 1, 2: 2, 3: 3}, {}, 1, 3.0, 0.1, "mavlink", 0.2)
    x = Intake(pipeline_factory(), config)
    x.feed(_frames(5.0, 10), 5.2)
    d = x.drain()
    assert set(d.inputs["kind"].tolist()) == {0}
    assert d.ignored_setpoints == 40


@pytest.mark.parametrize("stall_s", [0.3, 1.0])
def test_overload_is_reported_within_half_a_second_and_monitoring_is_back_within_one(
    pipeline_factory: Callable[[], Pipeline], stall_s: float
) -> None:
    """The whole service stopped (SIGSTOP, a CPU quota that starves it) for ``stall_s``: the
    frames it reads afterwards are stale. ``overloaded`` is told at most 0.5 s after the
    frames went stale (here: at once, when the service runs again), the blind spell is over at
    most 1 s after relief, and every motor decides again once its restarted windows are full
    (the detector's own restart after a gap, about 2 s), no action, no motor event."""
    at = 10.0
    spells: list[tuple[float, str]] = []

    def watch(sim: SimAircraft) -> None:
        sim.stall(at, stall_s)

        def look() -> None:
            now = sim.clock.now()
            state = sim.core.not_monitoring
            if not spells or spells[-1][1] != state:
                spells.append((now, state))
            if now < at + stall_s + 2.0:
                sim.clock.call_at(now + 0.01, look)

        sim.clock.call_at(at - 1.0, look)

    sim, seen, _ = _fly(pipeline_factory, "c", None, at + stall_s + 3.0, setup=watch)
    relief = at + stall_s
    overloaded = [e for e in seen.events if e.kind == "overloaded"]
    assert len(overloaded) == 1
    assert overloaded[0].t - relief <= 0.5  # stamped on the intake's clock: the spell's start
    assert spells[0][1] == ""
    back = [t for t, s in spells if t > relief and s == ""]
    assert back, spells
    assert back[0] - relief <= 1.0, spells
    assert spells[-1][1] == ""
    for m, changes in sim.result.states.items():
        after = [(t, st) for t, st in changes if t > relief]
        assert [st for _, st in after] == ["starting", "ok"], (m, after)
        assert after[0][0] - relief <= 0.2  # decided again at once: the windows restart
        assert after[1][0] - relief <= 2.5  # and full again (the restart after a gap)
    assert sim.result.actions == []
    assert not [e for e in seen.events if e.kind in ("telemetry_lost", "fault", "command_lost")]


def test_the_c_path_records_each_input_and_assessment_once(
    pipeline_factory: Callable[[], Pipeline], tmp_path: Path
) -> None:
    """With the flight recorder on, the intake's blocks are recorded whole (one chunk each):
    every reading, set-point and assessment once, and the file replays to the same states."""
    pipeline = pipeline_factory()
    stage = build_stage(ResponseSettings(policy="terminate"), X500_V1, pipeline.n_motors)
    with FlightRecorder(tmp_path / "rec", metadata={"source": "test"}) as rec:
        core = Session(pipeline, stage, source="raw_command", recorder=rec, logger=None)
        sim = SimAircraft(core, conditions={2: ("motor_stop", FAULT_AT)}, reader="c")
        try:
            sim.run(FAULT_AT + 2.0)
        finally:
            sim.close()
        files = list(rec.files)
    readings = setpoints = 0
    for path in files:
        with read_input_log(path) as records:
            for r in records:
                readings += isinstance(r, EscReading)
                setpoints += isinstance(r, Setpoint)
    assert readings == core.stats.readings
    assert setpoints == core.stats.setpoints
    rows = 0
    for path in files:
        csv_path, _, _ = export(path, tmp_path / "csv")
        rows += sum(1 for line in csv_path.read_text().splitlines() if line[:1].isdigit())
    assert rows == core.stats.readings


def test_the_intake_stamps_as_the_python_stamper_a_frame_out_of_order_too(
    intake: tuple[Intake, int],
) -> None:
    """The C stamper is MonotonicStamper's rule: the first frame anchors the offset, the
    spacing is kept, a frame a little out of order takes the previous time and leaves the
    offset alone (the readings after it keep their own spacing)."""
    x, _ = intake
    frames = _frames(50.0, 3)  # each tick: RawCommand at 50.0k0, motor m's at 50.0k(m+1)
    m1 = np.isclose(frames["t"], 50.012)  # motor 1's reading of the second tick..
    frames["t"][m1] = 50.0105  # ..stamped before motor 0's (50.011), delivered after it
    x.feed(frames[:1], 100.0)  # the first frame anchors: offset 50.0
    x.feed(frames[1:], 100.05)
    d = x.drain()
    read = d.inputs[d.inputs["kind"] == 0]
    assert np.all(np.diff(read["t"]) >= 0)  # never back
    assert float(read["t"][5]) == pytest.approx(100.011)  # motor 1's: the previous time
    # the spacing kept after it (before: every later stamp 0.5 ms late, for good)
    assert float(read["t"][6]) == pytest.approx(100.013)
    assert float(read["t"].max()) == pytest.approx(100.024)
