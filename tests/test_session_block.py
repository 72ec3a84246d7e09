"""``Session.block`` (a stretch of inputs decided by the engine at once, the session's
bookkeeping on arrays) against the one-input-at-a-time calls it replaces: replay now drives
the session by blocks, and everything it reports must be what the old loop, one
``Session.reading`` / ``sample`` / ``setpoint`` / ``tick`` / ``vehicle`` at a time, reported.

The one-at-a-time driver below is the loop replay had before the engine (the oracle of the block
path, kept here only)."""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.bench.speed.replay_speed import flight_log
from companion.core.session import Session
from companion.detect.stream import Pipeline
from companion.io.logs.detect import ESC, SAMPLE, SETPOINT, TICK, VEHICLE, FlightLog
from companion.io.logs.input_log import header_line, reading_line, setpoint_line, vehicle_line
from companion.io.logs.sources import load
from companion.replay.engine import (
    STAGE_TICK_S,
    ReplayResult,
    _Accumulator,
    log_source,
    replay,
)
from companion.replay.what_if import build_stage
from companion.respond.stage import ResponseStage
from companion.telemetry import EscReading, MotorSample, Setpoint, VehicleState

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "sim_flight.tlog"


def one_at_a_time(
    log: FlightLog, pipeline: Pipeline, stage: ResponseStage | None
) -> tuple[_Accumulator, Session]:
    """The replay loop before blocks: every record through its own Session call."""
    kinds, rows = log.order
    acc = _Accumulator(pipeline.n_motors, True)
    source = log_source(log)
    session = Session(pipeline, stage, source=source, logger=None, observer=acc)
    esc, sp, smp = log.esc, log.setpoints, log.samples
    next_tick = -math.inf if stage is not None and not len(log.ticks) else math.inf
    for kind, row in zip(kinds.tolist(), rows.tolist(), strict=True):
        rejected = session.stats.rejected
        if kind == ESC:
            assert esc is not None
            t = float(esc.t[row])
            session.reading(
                EscReading(t, int(esc.motor[row]), float(esc.rpm[row]), float(esc.voltage[row]),
                           float(esc.current[row]), float(esc.temperature[row]),
                           int(esc.error_count[row]), 0, float(esc.source_t[row]))
            )  # fmt: skip
        elif kind == SETPOINT:
            assert sp is not None
            t = float(sp.t[row])
            session.setpoint(
                Setpoint(t, int(sp.motor[row]), float(sp.throttle[row]), float(sp.source_t[row])),
                source,
            )
        elif kind == SAMPLE:
            assert smp is not None
            t = float(smp.t[row])
            session.sample(
                MotorSample(t, int(smp.motor[row]), float(smp.throttle[row]), float(smp.rpm[row]),
                            float(smp.voltage[row]), float(smp.current[row]),
                            float(smp.temperature[row]), float(smp.setpoint_age[row])),
                int(smp.error_count[row]),
            )  # fmt: skip
        elif kind == VEHICLE:
            t = log.vehicle[row].t
            session.vehicle(log.vehicle[row])
        elif kind == TICK:
            t = float(log.ticks[row])
            session.tick(t)
        else:
            continue
        if t >= next_tick and session.stats.rejected == rejected:
            session.tick(t)
            next_tick = (t // STAGE_TICK_S + 1) * STAGE_TICK_S
    return acc, session


def same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, np.ndarray):
        return bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if hasattr(a, "__dataclass_fields__"):
        return all(same(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    return bool(a == b)


def check(log: FlightLog, what_if: dict[str, str] | None = None) -> ReplayResult:
    pipe_a, pipe_b = Pipeline.from_files(), Pipeline.from_files()
    stage_a = build_stage(dict(what_if), pipe_a) if what_if is not None else None
    stage_b = build_stage(dict(what_if), pipe_b) if what_if is not None else None
    acc, session = one_at_a_time(log, pipe_a, stage_a)
    got = replay(log, pipe_b, stage=stage_b, keep_series=True)
    assert got.motor_samples == acc.total
    assert got.ignored == session.stats.rejected
    assert same(list(got.events), acc.events)
    assert same(got.stage, acc.stage)
    want = [acc.result(m, pipe_a.max_gap_s, pipe_a.config, math.nan) for m in range(4)]
    for w, g in zip(want, got.motors, strict=True):  # the rate is the log's, not the session's
        assert (w.samples, w.verdict == "no_telemetry") == (g.samples, g.verdict == "no_telemetry")
        assert w.states == g.states
        assert same(w.errors, g.errors)
        assert w.first_fault_t == g.first_fault_t
    series = acc.series()
    assert got.series is not None
    assert series.keys() == got.series.keys()
    for m in series:
        assert same(series[m], got.series[m]), m
    assert pipe_a.states() == pipe_b.states()
    assert pipe_a.reasons() == pipe_b.reasons()
    return got


def test_a_simulated_ulog_shaped_flight_decides_alike_by_blocks() -> None:
    log, _ = flight_log(20.0)
    got = check(log)
    assert got.motor_samples > 7000


def test_the_tlog_fixture_decides_alike_by_blocks_with_and_without_a_stage() -> None:
    log = load(FIXTURE)
    check(log)
    check(log, {"policy": "land"})  # the periodic ticks synthesised between blocks


def test_an_input_log_with_ticks_vehicle_states_and_a_fault_decides_alike(
    tmp_path: Path,
) -> None:
    from companion.analysis.scenarios import Scenario, simulate_batch  # noqa: PLC0415

    runs = simulate_batch([Scenario("flight", "motor_stop", 5, 10.0, onset_s=5.0)])
    rng = np.random.default_rng(1)
    lines = [header_line({"source": "test"})]
    for i in range(min(len(r.arrays.t) for r in runs)):
        if i % 10 == 0:
            s = VehicleState(float(runs[0].arrays.t[i]), True, True, 20.0, 0.0, "POSCTL", "home")
            lines.append(vehicle_line(s))
        for m, r in enumerate(runs):
            t = float(r.arrays.t[i]) + float(rng.uniform(0.0, 0.002))
            if m == 3 and 300 <= i < 340:  # a silent ESC: telemetry_lost at a tick
                continue
            lines.append(setpoint_line(Setpoint(t - 0.001, m, float(r.arrays.throttle[i]))))
            x = r.arrays.measured[i]
            reading = EscReading(t, m, float(x[0]), float(x[1]), float(x[2]), float(x[3]), 0, 0)
            lines.append(reading_line(reading))
    path = tmp_path / "run.inputs.jsonl"
    path.write_bytes(b"".join(lines))
    log = load(path)
    got = check(log)
    assert any(e.kind == "fault" for e in got.events)
    check(log, {"policy": "parachute"})


@pytest.mark.parametrize("motor", [7, -1])
def test_a_record_of_a_motor_beyond_the_model_is_refused_alike(motor: int) -> None:
    log, _ = flight_log(5.0)
    assert log.esc is not None
    log.esc.motor[100:110] = motor  # the set-points share the array: 10 of each refused
    got = check(log)
    assert got.ignored == 20


def test_interval_peaks_of_a_block_are_those_of_its_assessments_one_by_one() -> None:
    """IntervalPeaks.add_block (the quiet block's path) against add() of each assessment in
    turn: the same statistics' maxima and the same signed largest errors, NaN as missing."""
    from companion.core.payloads import IntervalPeaks  # noqa: PLC0415
    from companion.detect.assessment import Assessment  # noqa: PLC0415
    from companion.detect.engine import ASSESSMENT_DTYPE  # noqa: PLC0415

    rng = np.random.default_rng(5)
    n, c = 400, 5
    recs = np.zeros(n, ASSESSMENT_DTYPE)
    recs["motor"] = rng.integers(0, 4, n)
    errors = rng.normal(0, 1, (n, 3))
    errors[rng.random((n, 3)) < 0.2] = np.nan
    errors[:7, 1] = np.nan  # a column NaN at first
    recs["errors"] = errors
    stats = rng.normal(0, 1, (n, c))
    stats[rng.random((n, c)) < 0.3] = np.nan
    one, block = IntervalPeaks(4), IntervalPeaks(4)
    for k in range(n):
        a = Assessment(0.0, int(recs["motor"][k]), "ok", 0.5, (0.0,) * 4, (0.0,) * 4,
                       (0.0,) * 4, tuple(errors[k]), tuple(stats[k]))  # fmt: skip
        one.add(a)
    block.add_block(recs[:150], stats[:150])
    block.add_block(recs[150:], stats[150:])
    for m in range(4):
        p, q = one.take(m), block.take(m)
        assert p is not None
        assert q is not None
        assert p.samples == q.samples
        np.testing.assert_array_equal(p.stats, q.stats)
        np.testing.assert_array_equal(p.errors, q.errors)
