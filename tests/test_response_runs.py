"""The response stage over whole runs: common cause and a silent ESC with and without a fall;
Hypothesis properties over random sequences of vehicle states, assessments, events, ticks and
command results (no fault: no action; any input: one action kind at most, plus its fallback);
and the shipped Pipeline on a simulated flight whose motor stops. The helpers are
tests/test_response.py's."""

# ruff: noqa: N802 (scenario tests are named after what they prove)
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_response import (
    NAN,
    Out,
    actions,
    airborne,
    assessment,
    blocked,
    fault,
    judgements,
    make,
    state,
)

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.detect.assessment import Event
from companion.detect.stream import Pipeline
from companion.kinds import HEALTH_EVENTS, NOT_A_FAULT, RESULTS, STATES, TRIGGERS
from companion.respond.stage import Action, ResponseStage
from companion.telemetry import EscReading, Setpoint, VehicleState

# -- common cause and the silent ESC --------------------------------------------------------


def common_cause_run(fall_at: float | None, **kw: Any) -> Out:
    """Three motors confirm within 0.3 s (a supply or bus failure) on an aircraft at 20 m;
    it starts to fall at ``fall_at`` (None: it flies on)."""
    s = make("terminate", common_cause_hold_s=0.5, **kw)
    out = airborne(s)
    for m in (1, 2):  # the others' errors rise with it: a supply or bus failure
        out += s.assess(assessment(9.95, m, "warning"))
    out += s.events(10.0, [fault(10.0, 0)])
    out += s.tick(10.1)
    out += s.events(10.2, [fault(10.2, 1)])
    cc = Event(10.3, -1, "common_cause", motors=(0, 1, 2), signals=("a", "b", "c"))
    out += s.events(10.3, [cc, fault(10.3, 2)])
    t = 10.3
    while t < 13.0:
        t = round(t + 0.1, 6)
        falling = fall_at is not None and t >= fall_at
        out += s.vehicle(state(t, 20.0 - (t - 10.0), -6.0 if falling else -0.5))
        out += s.tick(t)
    return out


def test_CommonCauseWhileFlyingNormallyDoesNotAct() -> None:
    out = common_cause_run(None)
    assert actions(out) == []
    cc = [j for j in judgements(out) if j.trigger == "common_cause"]
    assert [j.blocked_by for j in cc] == [("not_falling",), ("not_falling",)]
    assert "no fall within 2 s" in cc[-1].note
    # the motors' own faults are judged as one with it, never acted on by themselves
    faults = [j for j in judgements(out) if j.trigger == "fault"]
    assert {j.motors for j in faults if "common_cause" in j.blocked_by} == {(0,), (1,), (2,)}


def test_CommonCauseWithAFallActs() -> None:
    out = common_cause_run(10.8)
    a, *retries = actions(out)  # no shell answers here: the retries follow every 0.5 s
    assert [(r.kind, r.attempt) for r in retries] == [("terminate", k) for k in range(2, 6)]
    assert (a.kind, a.trigger, a.motors) == ("terminate", "common_cause", (0, 1, 2))
    assert a.t == pytest.approx(10.8)
    assert "falling at 6.0 m/s" in a.reason


def test_CommonCauseFallAfterTheWindowDoesNotAct() -> None:
    assert actions(common_cause_run(12.4)) == []


def test_WithoutHoldTheFirstFaultOfAGroupActsAtOnce() -> None:
    """The documented limitation: with ``common_cause_hold_s`` = 0 the first motor of what
    becomes a common cause acts before the group is known (speed first)."""
    s = make("terminate", common_cause_hold_s=0.0)
    airborne(s)
    (a,) = actions(s.events(10.0, [fault(10.0, 0)]))
    assert a.trigger == "fault"
    out = s.events(10.3, [Event(10.3, -1, "common_cause", motors=(0, 1, 2))])
    assert actions(out) == []
    assert blocked(out) == {"latched"}


def silent_run(vz_after: float, **kw: Any) -> tuple[ResponseStage, Out]:
    """Motor 1 silent from 9.89 s while the others report; hovering as commanded (0 m/s),
    then from 10.4 s descending at ``vz_after``."""
    s = make("terminate", **kw)
    out = airborne(s)
    lost = Event(10.0, 1, "telemetry_lost", value=0.11, threshold=0.1)
    out += s.events(10.0, [lost])
    for i in range(1, 30):
        t = 10.0 + i * 0.1
        for m in (0, 2, 3):
            out += s.assess(assessment(t, m, "ok"))
        out += s.vehicle(state(t, 20.0, vz_after if i >= 4 else 0.0, cmd=0.0))
        out += s.tick(t)
    return s, out


def test_SilentEscWhileFlyingNormallyDoesNotAct() -> None:
    """A dead ESC telemetry line with the motor still spinning: the vehicle flies on."""
    _, out = silent_run(-0.5)
    assert actions(out) == []
    assert "not_falling" in blocked(out)


def test_SilentEscWithAFallActs() -> None:
    """A stopped motor (or a dead ESC): the telemetry stops and the quadrotor falls."""
    _, out = silent_run(-6.0)
    a, *retries = actions(out)
    assert all(r.kind == a.kind for r in retries)
    assert (a.trigger, a.motors) == ("telemetry_lost", (1,))
    # the fall first reported at 10.4 s, confirmed silent_fall_confirm_s (0.3 s) later
    assert a.t == pytest.approx(10.7)


def test_SilentEscInACommandedDescentDoesNotAct() -> None:
    """Issue 27, finding 1: a silent ESC while descending at 4 m/s as commanded is no fall
    (the old rule, faster than 3 m/s, acted on it)."""
    s = make("parachute")
    out = airborne(s, cmd=-4.0, vz=-4.0)
    out += s.events(10.0, [Event(10.0, 1, "telemetry_lost", value=0.11, threshold=0.1)])
    for i in range(1, 25):
        t = 10.0 + i * 0.1
        for m in (0, 2, 3):
            out += s.assess(assessment(t, m, "ok"))
        out += s.vehicle(state(t, 30.0, -4.0, cmd=-4.0))
        out += s.tick(t)
    assert actions(out) == []
    assert "not_falling" in blocked(out)


def test_SilentEscWithoutACommandDoesNotAct() -> None:
    s = make("terminate")
    out = airborne(s)
    out += s.events(10.0, [Event(10.0, 1, "telemetry_lost", value=0.11, threshold=0.1)])
    for i in range(1, 25):
        t = 10.0 + i * 0.1
        for m in (0, 2, 3):
            out += s.assess(assessment(t, m, "ok"))
        out += s.vehicle(state(t, 20.0, -9.0))
        out += s.tick(t)
    assert actions(out) == []
    assert "command_unknown" in blocked(out)


def test_SilentEscRuleCanBeSwitchedOff() -> None:
    _, out = silent_run(-6.0, silent_motor_fall=False)
    assert actions(out) == []
    assert blocked(out) == {"not_a_fault"}


def test_SilentEscThatReportsAgainIsDropped() -> None:
    s = make("terminate")
    airborne(s)
    s.events(10.0, [Event(10.0, 1, "telemetry_lost")])
    assert blocked(s.assess(assessment(10.05, 1, "ok"))) == {"cleared"}
    assert actions(s.vehicle(state(10.2, 20.0, -8.0))) == []


# -- properties over random inputs -----------------------------------------------------------

POLICIES = ("land", "terminate", "parachute", "graded")
QUIET_KINDS = (*NOT_A_FAULT, "warning", *HEALTH_EVENTS, "time_step")


def steps(kinds: Sequence[str]) -> st.SearchStrategy[list[tuple[Any, ...]]]:
    mostly = st.sampled_from((True, True, True, False))  # mostly flying: the stage may act
    vehicle = st.tuples(
        st.just("vehicle"),
        mostly,
        mostly,
        st.one_of(st.floats(-5, 100), st.just(NAN)),
        st.one_of(st.floats(-20, 10), st.just(NAN)),
    )
    event = st.tuples(
        st.just("event"),
        st.integers(-1, 4),
        # the kinds that can act half the time (if allowed), else any
        st.sampled_from(kinds) | st.sampled_from([k for k in kinds if k in TRIGGERS] or kinds),
        st.lists(st.integers(0, 3), max_size=4).map(tuple),
    )
    states = tuple(x for x in STATES if x != "fault" or "fault" in kinds)
    assess = st.tuples(st.just("assess"), st.integers(0, 3), st.sampled_from(states))
    tick = st.tuples(st.just("tick"))
    result = st.tuples(st.just("result"), st.sampled_from(RESULTS))
    dt = st.sampled_from((0.0, 0.01, 0.1, 0.3, 0.6, 1.5))
    # vehicle states and events twice as often: most interesting sequences need both
    step = st.tuples(dt, st.one_of(vehicle, vehicle, event, event, assess, tick, result))
    # half the runs start airborne (armed on the ground, then at 20 m): every interlock open
    prelude = st.sampled_from(
        (
            [],
            [(0.0, ("vehicle", True, False, 0.0, 0.0)), (0.3, ("vehicle", True, True, 20.0, 0.0))],
        )
    )
    return st.tuples(prelude, st.lists(step, min_size=10, max_size=120)).map(lambda p: p[0] + p[1])


def run_steps(s: ResponseStage, seq: list[tuple[Any, ...]]) -> Out:
    """Feed a random sequence; a ``result`` step answers the newest Action sent. A motor
    that had a fault stays in ``fault`` in its assessments, as the Pipeline latches it."""
    t, out = 0.0, []
    sent: list[Action] = []
    faulted: set[int] = set()
    for dt, step in seq:
        t += dt
        kind = step[0]
        if kind == "vehicle":
            got = s.vehicle(VehicleState(t, step[1], step[2], step[3], step[4]))
        elif kind == "event":
            e = Event(t, step[1], step[2], motors=step[3])
            if e.kind == "fault":
                faulted.add(e.motor)
            got = s.events(t, [e])
        elif kind == "assess":
            m, now = step[1], "fault" if step[1] in faulted else step[2]
            evs = [fault(t, m)] if now == "fault" and m not in faulted else []
            faulted.update([m] if now == "fault" else [])
            got = s.assess(assessment(t, m, now, evs))
        elif kind == "tick":
            got = s.tick(t)
        else:
            got = s.outcome(t, sent[-1], step[1]) if sent else []
        sent += [x for x in got if isinstance(x, Action) and not x.dry_run]
        out += got
    return out


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    policy=st.sampled_from(POLICIES),
    fallback=st.sampled_from(("none", "land", "terminate")),
    seq=steps(QUIET_KINDS),
)
def test_property_NoFaultNeverActs(policy: str, fallback: str, seq: list[tuple[Any, ...]]) -> None:
    """No ``fault`` (nor ``common_cause``; silent ESCs switched off): no Action, ever."""
    s = make(policy, fallback=fallback, silent_motor_fall=False, spool_up_grace_s=0.5)
    assert actions(run_steps(s, seq)) == []
    assert s.latch is None


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    policy=st.sampled_from(POLICIES),
    fallback=st.sampled_from(("none", "land", "terminate")),
    seq=steps((*QUIET_KINDS, "fault", "common_cause", "telemetry_lost")),
)
def test_property_AtMostOneActionEver(
    policy: str, fallback: str, seq: list[tuple[Any, ...]]
) -> None:
    """Whatever happens: one kind of action (plus at most the fallback, after it), attempts
    counting up by one, nothing of a kind after its acknowledgement, and the same answers
    from the same inputs."""
    s = make(policy, fallback=fallback, spool_up_grace_s=0.2, max_attempts=3)
    out = run_steps(s, seq)
    acts = actions(out)
    primary = {a.kind for a in acts if not a.fallback}
    assert len(primary) <= 1
    fallbacks = {a.kind for a in acts if a.fallback}
    assert len(fallbacks) <= 1
    assert not (fallbacks & primary)
    if fallbacks:
        assert fallback in fallbacks
        first_fb = next(i for i, a in enumerate(acts) if a.fallback)
        assert all(a.fallback for a in acts[first_fb:])
    for group in (
        [a for a in acts if not a.fallback],
        [a for a in acts if a.fallback],
    ):
        assert [a.attempt for a in group] == list(range(1, len(group) + 1))
    # determinism: the same inputs give the same outputs
    again = make(policy, fallback=fallback, spool_up_grace_s=0.2, max_attempts=3)
    assert run_steps(again, seq) == out


# -- the shipped Pipeline on a simulated stopped motor ---------------------------------------


def test_ShippedPipelineStoppedMotorTerminatesOnceAirborne() -> None:
    """A simulated X500 flight whose motor 0 stops at 12 s, fed to the shipped Pipeline as a
    live stream, with the vehicle state of an aircraft at 30 m: the stage terminates once,
    on motor 0, after the onset and within a second of it, and nothing before."""
    onset = 12.0
    runs = simulate_batch([Scenario("flight", "motor_stop", 3, 16.0, onset_s=onset)], seed=3)
    arrays = [r.arrays for r in runs]
    pipe = Pipeline.from_files()
    s = make("terminate")
    order = sorted((float(a.t[i]), m, i) for m, a in enumerate(arrays) for i in range(len(a)))
    out: Out = []
    next_state = 0.0
    for t, m, i in order:
        if t >= next_state:  # the flight controller's state at 10 Hz: armed at 0, in air at 1 s
            out += s.vehicle(state(t, 30.0 if t >= 1.0 else 0.0, in_air=t >= 1.0))
            out += s.tick(t)
            next_state = t + 0.1
        a = arrays[m]
        out += s.events(t, pipe.push_setpoint(Setpoint(t, m, float(a.throttle[i]))))
        rpm, v, c, temp = map(float, a.measured[i])
        out += s.assess(pipe.push(EscReading(t, m, rpm, v, c, temp, 0, 50)))
    acts = actions(out)
    assert [(a.kind, a.motors, a.trigger) for a in acts[:1]] == [("terminate", (0,), "fault")]
    assert onset < acts[0].t < onset + 1.0
    # then only the retries of that one action (no shell answers here)
    assert {(a.kind, a.motors) for a in acts} == {("terminate", (0,))}
    assert np.all(np.diff([a.attempt for a in acts]) == 1)


def test_AFaultAloneIsNotHeldForACommonCause() -> None:
    """The hold applies only while most other motors warn: a single failing motor acts at
    once, at the default hold."""
    s = make("terminate")
    airborne(s)
    s.assess(assessment(9.9, 0, "warning"))  # one other motor warning is not a group
    (a,) = actions(s.events(10.0, [fault(10.0, 2)]))
    assert a.t == 10.0


def test_AFaultWhileMostOthersWarnWaitsForTheGroup() -> None:
    s = make("terminate")
    airborne(s)
    for m in (0, 1):
        s.assess(assessment(9.9, m, "warning"))
    out = s.events(10.0, [fault(10.0, 2)])
    assert actions(out) == []
    assert "common_cause_hold" in blocked(out)
    # the others calm down: the fault is a motor's own, and acts then (not a second later)
    out = []
    for m in (0, 1):
        out += s.assess(assessment(10.2, m, "ok"))
    (a,) = actions(out + s.tick(10.2))
    assert a.motors == (2,)
    assert a.t == 10.2
