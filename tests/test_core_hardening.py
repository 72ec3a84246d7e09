"""Live data's failure modes (issue: harden the core): each scenario is named after what it
proves, runs the shipped model and calibration on a simulated healthy X500 flight as a live
stream would arrive (a set-point and an ESC reading per motor and sample), and holds the batch
detector to the same decisions as the Pipeline wherever the batch can see the stream."""

# ruff: noqa: N802 (scenario tests are named after what they prove: NoFaultWhenSetpointsStop)
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import pytest

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.detect.arrays import MotorArrays
from companion.detect.assessment import Assessment, Event
from companion.detect.batch import (
    REASON_CODE,
    STATE_CODE,
    common_cause,
    decide,
    motor_stats,
    predictions,
    remove_common_mode,
)
from companion.detect.rules import common_cause_quorum
from companion.detect.stream import Pipeline
from companion.kinds import REASONS, STATES
from companion.telemetry import EscReading, Setpoint

DURATION_S = 50.0


@pytest.fixture(scope="module")
def pipeline_factory() -> Callable[[], Pipeline]:
    base = Pipeline.from_files()
    return lambda: Pipeline(base.predictor, base.calibration)


@pytest.fixture(scope="module")
def flight() -> list[MotorArrays]:
    """A healthy FC-like flight, four motors (batteries full)."""
    runs = simulate_batch([Scenario("flight", "healthy", 901, DURATION_S)], seed=901)
    return [r.arrays for r in runs]


@dataclass
class Fed:
    """What one pipeline run produced: per motor its assessments, and every event."""

    assessments: list[list[Assessment]]
    events: list[Event]

    def states(self, motor: int) -> list[str]:
        return [a.state for a in self.assessments[motor]]

    def kinds(self) -> set[str]:
        return {e.kind for e in self.events}

    def arrays(self, motor: int) -> MotorArrays:
        """The motor's stream as the batch detector takes it: times, the throttle each
        reading was paired with and its age, the readings."""
        a = self.assessments[motor]
        return MotorArrays(
            t=np.array([x.t for x in a]),
            throttle=np.array([x.throttle for x in a]),
            measured=np.array([x.measured for x in a]),
            error_count=None,
            setpoint_age=np.array([x.setpoint_age for x in a]),
        )


def feed(
    pipeline: Pipeline,
    arrays: Sequence[MotorArrays],
    *,
    setpoint: Callable[[float], bool] = lambda t: True,
    stamp: Callable[[float], float] = lambda t: t,
    reading: Callable[[int, float], bool] = lambda m, t: True,
    measured: Callable[[int, float, np.ndarray], np.ndarray] = lambda m, t, x: x,
    throttle: Callable[[int, float, float], float] = lambda m, t, u: u,
) -> Fed:
    """Push every motor's samples in time order as the live app would: the set-point of a
    sample (if ``setpoint(t)``), then its reading (if ``reading(motor, t)``), both stamped
    ``stamp(t)``; ``measured`` and ``throttle`` may change what is sent."""
    order = sorted((float(a.t[i]), m, i) for m, a in enumerate(arrays) for i in range(len(a)))
    out: list[list[Assessment]] = [[] for _ in arrays]
    events: list[Event] = []
    for t, m, i in order:
        a = arrays[m]
        ts = stamp(t)
        if setpoint(t):
            u = throttle(m, t, float(a.throttle[i]))
            events += pipeline.push_setpoint(Setpoint(ts, m, u))
        if reading(m, t):
            x = measured(m, t, a.measured[i])
            rpm, v, c, temp = map(float, x)
            r = pipeline.push(EscReading(ts, m, rpm, v, c, temp, 0, 50))
            out[m].append(r)
            events += r.events
    return Fed(out, events)


def batch_decisions(pipeline: Pipeline, fed: Fed) -> list[tuple[list[str], list[str]]]:
    """The batch detector's states and reasons for the same streams."""
    cal, cfg = pipeline.calibration, pipeline.config
    arrays = [fed.arrays(m) for m in range(len(fed.assessments))]
    preds = predictions(pipeline.predictor, arrays, cfg)
    env = pipeline.predictor.model.envelope
    per = [motor_stats(a, p1, pf, env, cfg) for a, (p1, pf) in zip(arrays, preds, strict=True)]
    per = remove_common_mode([a.t for a in arrays], per, cfg.channels, cfg.telemetry_timeout_s)
    out = []
    for s in per:
        d = decide(
            s,
            cfg.channels,
            cal.bias,
            cal.thresholds,
            cfg.confirm_samples,
            not_monitoring_s=cfg.not_monitoring_s,
        )
        out.append(([STATES[k] for k in d.state], [REASONS[k] for k in d.reason]))
    return out


def assert_batch_agrees(pipeline: Pipeline, fed: Fed) -> None:
    for m, (states, reasons) in enumerate(batch_decisions(pipeline, fed)):
        got = fed.states(m)
        bad = next((i for i, (x, y) in enumerate(zip(got, states, strict=True)) if x != y), None)
        assert bad is None, f"motor {m} sample {bad}: pipeline {got[bad]}, batch {states[bad]}"
        assert [a.reason for a in fed.assessments[m]] == reasons


def t_of(fed: Fed, motor: int, state: str) -> float | None:
    return next((a.t for a in fed.assessments[motor] if a.state == state), None)


def test_healthy_stream_decides_and_agrees_with_batch(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    p = pipeline_factory()
    fed = feed(p, flight)
    assert "fault" not in fed.kinds()
    assert not fed.kinds() & {"command_lost", "not_monitoring", "rate_too_low", "time_step"}
    for m in range(4):
        states = fed.states(m)
        assert states.count("ok") + states.count("warning") > 0.7 * len(states)
    assert_batch_agrees(p, fed)


def test_NoFaultWhenSetpointsStop(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    """The set-point stream stops at 20 s while readings go on: no motor may fault (before
    the change all four did, paired with the last set-point however old); each is
    ``command_lost`` within the timeout and ``not_monitoring`` (no set-points) after the bound,
    and monitoring resumes after the warm-up when the set-points return at 30 s."""
    p = pipeline_factory()
    cfg = p.config
    fed = feed(p, flight, setpoint=lambda t: not 20.0 < t < 30.0)
    assert "fault" not in fed.kinds()
    for m in range(4):
        lost = t_of(fed, m, "command_lost")
        assert lost is not None
        assert 20.0 + cfg.setpoint_timeout_s - 0.011 <= lost <= 20.0 + cfg.setpoint_timeout_s + 0.02
        off = [a for a in fed.assessments[m] if a.state == "not_monitoring" and a.t < 30.0]
        assert off
        assert {a.reason for a in off} == {"no_setpoints"}
        assert off[0].t == pytest.approx(lost + cfg.not_monitoring_s, abs=0.02)
        back = [a for a in fed.assessments[m] if a.t > 30.0 and a.state in ("ok", "warning")]
        assert back
        assert back[0].t < 30.0 + 2.5  # history, grace and the longest window
    kinds = [(e.kind, e.reason) for e in fed.events if e.motor == 0 and e.t < 30.0]
    assert kinds.count(("command_lost", "")) == 1
    assert kinds.count(("not_monitoring", "no_setpoints")) == 1  # once, not per reading
    assert_batch_agrees(p, fed)


def test_AlarmWhenEscRateTooLow(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    """ESC telemetry at 25 Hz (every fourth reading): the model's history restarts at every
    reading. Before the change: 6,000 silent ``starting`` assessments. Now the rate check
    names the rate after the first readings, and every spinning motor is ``not_monitoring``
    (rate too low) after the bound: never silently off, never a fault."""
    p = pipeline_factory()
    slow = [decimated(a, 4) for a in flight]
    fed = feed(p, slow)
    assert "fault" not in fed.kinds()
    rate = [e for e in fed.events if e.kind == "rate_too_low"]
    assert sorted(e.motor for e in rate) == [0, 1, 2, 3]
    assert all(e.value == pytest.approx(0.04, rel=0.1) for e in rate)
    assert all(e.t < 3.0 for e in rate)
    assert "beyond the model's gap limit" in rate[0].describe()
    for m in range(4):
        states = fed.states(m)
        assert "ok" not in states
        assert "not_monitoring" in states
        reasons = {a.reason for a in fed.assessments[m] if a.state == "not_monitoring"}
        assert "rate_too_low" in reasons
    assert_batch_agrees(p, fed)


def test_FiftyHertzStillMonitors(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    """Half the model's rate is within the gap limit: monitored, with a rate_mismatch note."""
    p = pipeline_factory()
    fed = feed(p, [decimated(a, 2) for a in flight])
    assert "fault" not in fed.kinds()
    assert "rate_too_low" not in fed.kinds()
    assert sorted(e.motor for e in fed.events if e.kind == "rate_mismatch") == [0, 1, 2, 3]
    for m in range(4):
        states = fed.states(m)
        assert states.count("ok") + states.count("warning") > 0.5 * len(states)


def decimated(a: MotorArrays, k: int) -> MotorArrays:
    return MotorArrays(a.t[::k], a.throttle[::k], a.measured[::k], None)


@pytest.mark.parametrize("step_s", [-100.0, -1.0])
def test_NoBlindnessAfterClockStep(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays], step_s: float
) -> None:
    """The clock steps back at 25 s (NTP on a Pi without RTC, replayed logs): before the
    change every later set-point was rejected as older than the last (blind detector).
    Now the pipeline re-anchors once, says so, and goes on deciding without a restart."""
    p = pipeline_factory()
    fed = feed(p, flight, stamp=lambda t: t + step_s if t >= 25.0 else t)
    ref = feed(pipeline_factory(), flight)
    steps = [e for e in fed.events if e.kind == "time_step"]
    assert len(steps) == 1
    assert steps[0].value == pytest.approx(step_s, abs=0.02)
    assert p.counters["time_steps"] == 1
    assert "fault" not in fed.kinds()
    assert not fed.kinds() & {"command_lost", "not_monitoring", "telemetry_lost"}
    for m in range(4):
        after = [a.state for a in fed.assessments[m]][-2000:]  # the last 20 s, after the step
        want = ref.states(m)[-2000:]
        deciding = sum(x in ("ok", "warning") for x in after)
        assert deciding >= sum(x in ("ok", "warning") for x in want) - 10
        assert deciding > 1000


def test_ForwardClockStepIsALossThenMonitoringResumes(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    """A forward step cannot be told from silence: it is reported as the telemetry loss it
    looks like, never a fault, and every motor decides again within the warm-up."""
    p = pipeline_factory()
    fed = feed(p, flight, stamp=lambda t: t + 100.0 if t >= 25.0 else t)
    assert "fault" not in fed.kinds()
    assert sorted(e.motor for e in fed.events if e.kind == "telemetry_lost") == [0, 1, 2, 3]
    for m in range(4):
        back = [a for a in fed.assessments[m] if a.t >= 125.0 and a.state in ("ok", "warning")]
        assert back
        assert back[0].t < 125.0 + 2.5


def test_DeadMotorDoesNotVote(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    """Motor 3 reads 30 % high for its last second and then falls silent at 30 s. Once its
    telemetry has timed out its last smoothed value must not vote in the other motors'
    common mode: their statistics are then exactly those of a vehicle without motor 3."""
    p = pipeline_factory()
    cfg = p.config

    def loud(m: int, t: float, x: np.ndarray) -> np.ndarray:
        return x * np.array([1.3, 1.0, 1.3, 1.0]) if m == 3 and t >= 29.0 else x

    fed = feed(p, flight, reading=lambda m, t: m != 3 or t < 30.0, measured=loud)
    ref = feed(pipeline_factory(), flight, reading=lambda m, t: m != 3)
    common = [c for c, ch in enumerate(cfg.channels) if ch.common_mode]
    for m in range(3):
        after = [k for k, a in enumerate(fed.assessments[m]) if a.t > 30.0 + 0.12]
        got = np.array([fed.assessments[m][k].stats for k in after])[:, common]
        want = np.array([ref.assessments[m][k].stats for k in after])[:, common]
        assert np.isfinite(got).mean() > 0.5
        np.testing.assert_array_equal(got, want)
    assert_batch_agrees(p, fed)


def test_TooFewFreshMotorsAbstainAndSayWhy(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    """One motor's stream alone on a four-motor detector: its common-mode channels have no
    one to compare with. They abstain (counted) and the motor is not_monitoring, too few
    motors, instead of sitting in ``starting`` without a word."""
    p = pipeline_factory()
    fed = feed(p, flight, reading=lambda m, t: m == 0)
    assert p.counters["common_mode_abstained"] > 1000
    reasons = [a.reason for a in fed.assessments[0] if a.state == "not_monitoring"]
    assert reasons.count("too_few_motors") > 0.5 * len(fed.assessments[0])
    assert "ok" not in fed.states(0)


def test_SaturationDoesNotResetConfirmation(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    """Motor 1 loses 40 % of its current at 20 s (a failing motor). Its command is driven out
    of the envelope (saturation) for 0.2 s just as the fault confirms. Before the change the
    excursion cleared its windows and counts, and the fault came a full window and grace
    later; now they are held, the fault confirms within the grace after the return, and the
    excursion is an ``envelope_asymmetry`` event."""
    # the hold is the point here, not the shipped thresholds: those before the closed-loop
    # recalibration (free-run power 0.771), at which the 40 % loss confirms; the load
    # channels muted: they see the loss in 0.15 s and, by design, restart after a hold
    # (batch.motor_stats says why), so the excursion would land before the model channels
    # confirm
    shipped = pipeline_factory()
    cal = shipped.calibration
    before = {"free_run.power.50": 0.771, "free_run.rpm.50": 0.092}
    before |= {"one_step.power.50": 0.183, "one_step.power.150": 0.131}
    before |= {c.name: 1e6 for c in cal.config.channels if c.source == "load"}
    tuned = tuple(replace(c, threshold=before.get(c.name, c.threshold)) for c in cal.channels)
    tight = replace(cal, channels=tuned)
    pipeline_factory = lambda: Pipeline(shipped.predictor, tight)  # noqa: E731
    weak = lambda m, t, x: x * np.array([1, 1, 0.6, 1]) if m == 1 and t >= 20.0 else x  # noqa: E731
    base = feed(pipeline_factory(), flight, measured=weak)
    t_fault = t_of(base, 1, "fault")
    assert t_fault is not None
    hi = pipeline_factory().envelope["throttle"][1]
    a, b = t_fault - 0.05, t_fault + 0.15
    saturate = lambda m, t, u: min(1.0, hi + 0.1) if m == 1 and a <= t < b else u  # noqa: E731
    p = pipeline_factory()
    fed = feed(p, flight, measured=weak, throttle=saturate)
    held = [x for x in fed.assessments[1] if a <= x.t < b]
    assert held
    assert all(x.state in ("out_of_envelope", "fault") for x in held)
    t2 = t_of(fed, 1, "fault")
    assert t2 is not None
    # the free run restarts (n_hist + 1 readings), the grace passes, the counts go on; a
    # cleared motor would need a full window (0.5 s) more
    assert b <= t2 <= b + p.config.spool_up_s + 0.2
    asym = [e for e in fed.events if e.kind == "envelope_asymmetry"]
    assert [e.motor for e in asym] == [1]
    assert a <= asym[0].t < a + 0.02
    assert_batch_agrees(p, fed)


def test_LoadWindowsRestartAfterAHoldAndStillFindTheFault(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    """The same failing motor with the shipped thresholds: the load channels find it first.
    Saturated for 0.2 s starting 0.05 s after the onset, before anything confirms: its load
    windows restart after the excursion (a window held over it must not be compared with the
    other motors' windows that moved on) and the fault still confirms within the grace and a
    0.25 s window after the return."""
    weak = lambda m, t, x: x * np.array([1, 1, 0.6, 1]) if m == 1 and t >= 20.0 else x  # noqa: E731
    base = feed(pipeline_factory(), flight, measured=weak)
    t_fault = t_of(base, 1, "fault")
    assert t_fault is not None
    assert t_fault < 20.3
    p = pipeline_factory()
    hi = p.envelope["throttle"][1]
    a, b = 20.05, 20.25
    saturate = lambda m, t, u: min(1.0, hi + 0.1) if m == 1 and a <= t < b else u  # noqa: E731
    fed = feed(p, flight, measured=weak, throttle=saturate)
    t2 = t_of(fed, 1, "fault")
    assert t2 is not None
    assert b <= t2 <= b + p.config.spool_up_s + 0.25 + 0.2
    assert p.diagnoses()[1] is not None
    assert_batch_agrees(p, fed)


def test_AllMotorsAtOnceIsCommonCause(
    pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    """Every motor's rpm and current collapse at 20 s (a supply or bus failure): the pipeline
    reports the motor faults and one ``common_cause`` event naming them, and the batch rule
    finds the same group at the same time."""
    collapse = lambda m, t, x: x * np.array([0.2, 1, 0.05, 1]) if t >= 20.0 else x  # noqa: E731
    p = pipeline_factory()
    fed = feed(p, flight, measured=collapse)
    cc = [e for e in fed.events if e.kind == "common_cause"]
    assert len(cc) == 1
    assert len(cc[0].motors) >= common_cause_quorum(4) == 3
    assert cc[0].motor == -1
    assert len(cc[0].signals) == len(cc[0].motors)
    assert "common cause" in cc[0].describe()
    fault_t = [t_of(fed, m, "fault") for m in range(4)]
    found = common_cause(fault_t, p.config.common_cause_window_s)
    assert found is not None
    assert found[1] == cc[0].motors
    assert found[0] == pytest.approx(cc[0].t)
    assert_batch_agrees(p, fed)


def test_OneMotorFaultIsNotCommonCause() -> None:
    assert common_cause([None, 12.0, None, None], 1.0) is None
    assert common_cause([10.0, 12.0, 14.0, None], 1.0) is None  # three, but not together
    assert common_cause([10.0, 10.5, 10.9, None], 1.0) == (10.9, (0, 1, 2))
    assert common_cause_quorum(1) == 2  # a single motor is never a common cause
    assert common_cause_quorum(6) == 4


def test_reason_and_state_names_are_consistent() -> None:
    assert set(REASON_CODE) == set(REASONS)
    assert {"command_lost", "not_monitoring"} <= set(STATE_CODE)
    assert math.isnan(Event(0.0, 0, "x").value)


def test_SimulatedRunsNeedNoSetpointAges(flight: list[MotorArrays]) -> None:
    """The simulator pairs command and reading at the same instant: arrays without ages are
    fresh, and a stale age is command_lost in the batch detector too."""
    pipe = Pipeline.from_files()
    cfg = pipe.config
    a = flight[0]
    ((p1, pf),) = predictions(pipe.predictor, [a], cfg)
    s = motor_stats(a, p1, pf, pipe.predictor.model.envelope, cfg)
    assert not s.command_lost.any()
    aged = MotorArrays(a.t, a.throttle, a.measured, None, np.full(len(a), 0.2))
    ((p1, pf),) = predictions(pipe.predictor, [aged], cfg)
    s = motor_stats(aged, p1, pf, pipe.predictor.model.envelope, cfg)
    assert s.command_lost.all()
    d = decide(s, cfg.channels, pipe.calibration.bias, pipe.calibration.thresholds, 10)
    assert not d.fault


def test_ReadingOvertakenBySetpointsIsPairedWithTheOneBeforeIt() -> None:
    """Set-points from another source (PX4's outputs over MAVLink) are stamped on their own
    arrival, and a busy loop may hand a CAN reading over after the next two of them: the
    reading is still paired with the newest set-point at or before its own time."""
    p = Pipeline.from_files()
    for k in range(5):
        p.push_setpoint(Setpoint(k * 0.01, 0, 0.3 + 0.01 * k))
    # the reading was stamped at 0.025 s; the set-points of 0.03 and 0.04 s came first
    a = p.push(EscReading(0.025, 0, 4000.0, 16.0, 2.0, 25.0, 0, 0))
    assert a.throttle == pytest.approx(0.32)
    assert a.setpoint_age == pytest.approx(0.005)
    assert a.state != "command_lost"
