"""The response stage (companion.respond.stage): interlocks, the graded policy, retries and the
fallback, the latch, common cause, a silent ESC, stale vehicle state, properties over random
inputs, and the shipped Pipeline on a simulated stopped motor. Scenario tests are named after
what they prove; the Assessments and Events are the real dataclasses of companion.detect.stream."""

# ruff: noqa: N802 (scenario tests are named after what they prove: NoActionWhenDisarmed)
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from companion.config.airframe import X500_V1
from companion.config.response import (
    RESPONSE_FIELDS,
    ResponseSettings,
    response_settings_from_mapping,
)
from companion.core.latch_store import (
    LatchStoreError,
    advisory_path,
    load_advisory,
    save_advisory,
)
from companion.detect.assessment import Assessment, Event
from companion.detect.diagnosis import Diagnosis
from companion.errors import ConfigError, InputError
from companion.kinds import HEALTH_EVENTS, NOT_A_FAULT
from companion.respond.latch import ADVISORY_KEEP, AdvisoryFault, Latch
from companion.respond.policy import choose, fall_age, grading_heights
from companion.respond.safety import (
    free_fall_velocity,
    max_termination_height,
    parachute_min_height,
)
from companion.respond.stage import Action, Judgement, ResponseStage
from companion.telemetry import VehicleState

NAN = float("nan")
RESPONSE_S = 0.1  # the thesis' fault-to-command time (eq. 26)
NO_CANOPY = replace(X500_V1, canopy_area_m2=0.0)
Out = list[Action | Judgement]


def make(policy: str = "terminate", airframe: Any = X500_V1, **kw: Any) -> ResponseStage:
    return ResponseStage(
        ResponseSettings(policy=policy, **kw), airframe, n_motors=4, response_time_s=RESPONSE_S
    )


def state(
    t: float,
    h: float = 20.0,
    vz: float = 0.0,
    *,
    armed: bool = True,
    in_air: bool = True,
    cmd: float = NAN,
) -> VehicleState:
    """``cmd``: the commanded vertical speed (m/s, up; NaN: not reported)."""
    return VehicleState(t, armed, in_air, h, vz, "POSCTL", "home", commanded_vertical_speed_m_s=cmd)


def fault(t: float, motor: int = 2) -> Event:
    return Event(t, motor, "fault", "free_run.rpm.50", 0.99, 0.092)


def assessment(t: float, motor: int, st_: str, events: Sequence[Event] = ()) -> Assessment:
    q = (NAN, NAN, NAN, NAN)
    return Assessment(t, motor, st_, 0.5, q, q, q, (NAN, NAN, NAN), (NAN,) * 4, tuple(events))


def airborne(s: ResponseStage, t: float = 10.0, **kw: Any) -> Out:
    """Armed at 0 s, flying at ``t``."""
    out = s.vehicle(state(0.0, 0.0, armed=True, in_air=False))
    return out + s.vehicle(state(t, **kw))


def actions(out: Out) -> list[Action]:
    return [x for x in out if isinstance(x, Action)]


def judgements(out: Out) -> list[Judgement]:
    return [x for x in out if isinstance(x, Judgement)]


def blocked(out: Out) -> set[str]:
    return {b for j in judgements(out) for b in j.blocked_by}


# -- the interlocks --------------------------------------------------------------------------


def _disarmed(s: ResponseStage) -> None:
    s.vehicle(state(10.0, armed=False))


def _landed(s: ResponseStage) -> None:
    airborne(s, in_air=False, h=0.0)


def _low(s: ResponseStage) -> None:
    airborne(s, h=1.5)


def _no_height(s: ResponseStage) -> None:
    airborne(s, h=NAN)


def _grace(s: ResponseStage) -> None:
    s.vehicle(state(7.0, 0.0, in_air=False))  # armed at 7 s: 3 s of a 5 s grace at 10 s
    s.vehicle(state(10.0))


def _stale(s: ResponseStage) -> None:
    airborne(s, t=8.9)  # 1.1 s old at 10 s


def _never(s: ResponseStage) -> None:
    pass


def _flying(s: ResponseStage) -> None:
    airborne(s)


def _others_warning(s: ResponseStage) -> None:
    """Flying, with two of the other three motors in warning: a common cause may be forming."""
    airborne(s)
    s.assess(assessment(9.9, 0, "warning"))
    s.assess(assessment(9.9, 1, "warning"))


BLOCKED_CASES: list[tuple[str, str, Callable[[ResponseStage], None], dict[str, Any]]] = [
    ("advisory", "advisory", _flying, {}),
    ("disarmed", "terminate", _disarmed, {}),
    ("landed", "terminate", _landed, {}),
    ("below_min_height", "terminate", _low, {}),
    ("height_unknown", "graded", _no_height, {}),
    ("spool_up_grace", "terminate", _grace, {}),
    ("vehicle_state_stale", "terminate", _stale, {}),
    ("vehicle_state_stale", "land", _never, {}),
    ("common_cause_hold", "terminate", _others_warning, {}),
]


@pytest.mark.parametrize(
    ("interlock", "policy", "setup", "kw"), BLOCKED_CASES, ids=[c[0] for c in BLOCKED_CASES]
)
def test_NoActionWhileAnInterlockBlocks(
    interlock: str, policy: str, setup: Callable[[ResponseStage], None], kw: dict[str, Any]
) -> None:
    s = make(policy, **kw)
    setup(s)
    out = s.events(10.0, [fault(10.0)])
    assert actions(out) == []
    (j,) = judgements(out)
    assert interlock in j.blocked_by
    assert j.trigger == "fault"
    assert j.motors == (2,)
    assert "motor 2" in j.describe()
    assert s.latch is None


@pytest.mark.parametrize("kind", [*NOT_A_FAULT, "warning", *HEALTH_EVENTS, "time_step"])
def test_NoActionOnAnythingButAFault(kind: str) -> None:
    """Every alarm that is not a fault, on a flying aircraft with every interlock open: a
    Judgement ``not_a_fault`` at most (warnings and health events: nothing)."""
    s = make("terminate")
    airborne(s, vz=-10.0)  # even while falling
    out = s.events(10.0, [Event(10.0, 1, kind, reason="no_setpoints")])
    out += s.tick(15.0)
    assert actions(out) == []
    if kind in NOT_A_FAULT:
        (j,) = judgements(out)
        assert j.blocked_by == ("not_a_fault",)
        assert j.action is None
    else:
        assert out == []


@pytest.mark.parametrize(
    ("policy", "h", "kind"),
    [("terminate", 20.0, "terminate"), ("land", 2.0, "land"), ("parachute", 30.0, "parachute")],
)
def test_FaultActsWhenEveryInterlockPasses(policy: str, h: float, kind: str) -> None:
    """``h`` = 2 m is exactly ``min_height_m``: at it, the stage acts."""
    s = make(policy)
    airborne(s, h=h)
    out = s.events(10.0, [fault(10.0)])
    (a,) = actions(out)
    assert (a.kind, a.motors, a.trigger, a.attempt, a.dry_run) == (kind, (2,), "fault", 1, False)
    assert "motor 2" in a.reason
    assert "free_run.rpm.50" in a.reason
    assert kind.upper() in a.describe()
    assert judgements(out)[0].blocked_by == ()
    assert s.latch is not None
    assert (s.latch.kind, s.latch.acknowledged) == (kind, False)


def test_FaultFromAnAssessmentActs() -> None:
    s = make("terminate")
    airborne(s)
    out = s.assess(assessment(10.0, 2, "fault", [fault(10.0)]))
    assert [a.kind for a in actions(out)] == ["terminate"]


def test_GraceEndsAtItsLength() -> None:
    s = make("terminate", spool_up_grace_s=5.0)
    airborne(s, t=4.99)
    assert blocked(s.events(4.99, [fault(4.99)])) == {"spool_up_grace"}
    assert [a.kind for a in actions(s.tick(5.0))] == ["terminate"]


def test_ParachutePolicyNeedsACanopy() -> None:
    with pytest.raises(ConfigError, match="no canopy"):
        make("parachute", airframe=NO_CANOPY)
    with pytest.raises(ConfigError, match="response_time_s"):
        ResponseStage(ResponseSettings(), X500_V1, n_motors=4, response_time_s=NAN)
    with pytest.raises(ConfigError, match="n_motors"):
        ResponseStage(ResponseSettings(), X500_V1, n_motors=0, response_time_s=0.1)


# -- pending faults and stale state ----------------------------------------------------------


def test_PendingFaultActsWhenTheAircraftClimbsAboveTheMinimum() -> None:
    s = make("terminate")
    airborne(s, h=1.5)
    assert blocked(s.events(10.0, [fault(10.0)])) == {"below_min_height"}
    assert s.pending() == [("fault", (2,))]
    # the same blockers again: no new Judgement (one line per change, never per sample)
    assert s.vehicle(state(10.1, h=1.8)) == []
    out = s.vehicle(state(10.2, h=2.5))
    (a,) = actions(out)
    assert a.t == 10.2
    assert s.pending() == []


def test_PendingFaultActsAfterTheGraceAndLanding() -> None:
    s = make("terminate")
    s.vehicle(state(0.0, 0.0, in_air=False))
    assert blocked(s.events(1.0, [fault(1.0)])) == {"landed", "spool_up_grace", "below_min_height"}
    assert s.vehicle(state(4.0, 0.0, in_air=False)) == []  # nothing changed
    assert blocked(s.vehicle(state(4.5, 3.0))) == {"spool_up_grace"}
    assert [a.kind for a in actions(s.tick(5.0))] == ["terminate"]


def test_StaleStateBlocksAndFreshStateActs() -> None:
    """The link drops at 10 s: the fault at 10.5 s is judged on the 10 s state (fresh then),
    the state ages past 1 s: Judgement ``vehicle_state_stale``; when a fresh state returns
    and still justifies it, the stage acts."""
    s = make("terminate")
    airborne(s, h=1.0)
    s.events(10.5, [fault(10.5)])
    out = s.tick(11.2)
    assert blocked(out) == {"vehicle_state_stale"}
    (j,) = judgements(out)
    assert j.action == "terminate"
    assert "old" in j.note
    out = s.vehicle(state(13.0, h=25.0))
    assert [a.kind for a in actions(out)] == ["terminate"]


def test_StaleStateThenLandedDoesNotAct() -> None:
    s = make("terminate")
    airborne(s)
    s.vehicle(state(10.0, 0.0, armed=True, in_air=True))
    assert blocked(s.events(12.0, [fault(12.0)])) == {"vehicle_state_stale"}
    out = s.vehicle(state(20.0, 0.0, armed=False, in_air=False))
    assert actions(out) == []
    assert {"disarmed", "landed"} <= blocked(out)


def test_AFaultThatClearsIsDropped() -> None:
    """The Pipeline latches faults; should a motor ever leave ``fault``, its pending fault is
    dropped and never acts later."""
    s = make("terminate")
    airborne(s, h=1.0)
    s.events(10.0, [fault(10.0)])
    assert blocked(s.assess(assessment(10.1, 2, "ok"))) == {"cleared"}
    assert actions(s.vehicle(state(10.2, h=30.0))) == []


def test_OutOfOrderAndUnknownInputsAreCounted() -> None:
    s = make("terminate")
    airborne(s, t=10.0)
    assert s.vehicle(state(9.0)) == []
    assert s.assess(assessment(10.0, 7, "fault", [fault(10.0, 7)])) == []
    assert s.events(10.0, [fault(10.0, -1)]) == []
    assert s.rejected == 3


# -- the graded policy -----------------------------------------------------------------------


def graded_kind(h: float, vz: float = 0.0, airframe: Any = X500_V1, **kw: Any) -> str:
    cfg = ResponseSettings(policy="graded", **kw)
    c = choose(airframe, cfg, h, vz, RESPONSE_S)
    assert c is not None
    return c.kind


def test_GradingThresholdsAreTheThesisNumbers() -> None:
    """docs/response.md's numbers: termination harmless up to about 1.1 m, the parachute safe
    from about 13.5 m with the thesis' 0.1 s (+ the 2 m margin)."""
    low, high = grading_heights(X500_V1, RESPONSE_S, 2.0)
    assert low == pytest.approx(1.1, abs=0.05)
    assert high - 2.0 == pytest.approx(13.5, abs=0.05)


def test_GradedAroundTheThresholds() -> None:
    low = max_termination_height(X500_V1)
    high = parachute_min_height(X500_V1, RESPONSE_S) + 2.0
    assert graded_kind(low - 0.01) == "terminate"  # harmless free fall
    assert graded_kind(low + 0.01) == "land"  # too high to cut, too low for the canopy
    assert graded_kind(high - 0.01) == "land"
    assert graded_kind(high + 0.01) == "parachute"
    assert graded_kind(500.0) == "parachute"
    # falling (not controllable) in the middle band: terminate
    assert graded_kind(high - 0.01, vz=-5.0) == "terminate"
    assert graded_kind(8.0, vz=-2.9) == "land"  # slower than the 3 m/s fall speed
    # the diagnosis hook overrides the vehicle state's verdict
    c = choose(
        X500_V1,
        ResponseSettings(policy="graded"),
        8.0,
        -5.0,
        RESPONSE_S,
        Diagnosis("x", 20.0, controllable=True),
    )
    assert c is not None
    assert c.kind == "land"
    # the margin moves the parachute's threshold
    assert graded_kind(high + 0.01, parachute_margin_m=5.0) == "land"
    # without a canopy: land when controllable, terminate when falling, even at 500 m
    assert graded_kind(500.0, airframe=NO_CANOPY) == "land"
    assert graded_kind(500.0, vz=-8.0, airframe=NO_CANOPY) == "terminate"
    assert graded_kind(0.5, airframe=NO_CANOPY) == "terminate"


def test_AFallUnderWayRaisesTheParachuteHeight() -> None:
    """Falling at v, the fall is at least the free-fall time to v old: the canopy opens that
    much later, so a height that suffices from a hover may not while falling."""
    v = free_fall_velocity(X500_V1, 0.5)
    assert fall_age(X500_V1, -v) == pytest.approx(0.5, abs=1e-9)
    assert fall_age(X500_V1, 1.0) == 0.0
    assert fall_age(X500_V1, NAN) == 0.0
    assert math.isfinite(fall_age(X500_V1, -1000.0))
    h = parachute_min_height(X500_V1, RESPONSE_S) + 2.5
    assert graded_kind(h) == "parachute"
    assert graded_kind(h, vz=-v) == "terminate"  # needs the 0.6 s fall's height
    assert graded_kind(parachute_min_height(X500_V1, RESPONSE_S + 0.5) + 2.01, vz=-v) == "parachute"


def test_GradedStageActsWithTheHeightAtTheTime() -> None:
    s = make("graded")
    airborne(s, h=40.0)
    (a,) = actions(s.events(10.0, [fault(10.0)]))
    assert a.kind == "parachute"
    assert "graded at 40.0 m" in a.reason
    s = make("graded")
    airborne(s, h=6.0)
    (a,) = actions(s.events(10.0, [fault(10.0)]))
    assert a.kind == "land"


def test_FixedParachuteBelowItsHeightSaysSo() -> None:
    s = make("parachute")
    airborne(s, h=5.0)
    (a,) = actions(s.events(10.0, [fault(10.0)]))
    assert a.kind == "parachute"
    assert "below its safe" in a.reason


# -- retries, timeouts, denial and the fallback ----------------------------------------------


def acted(policy: str = "terminate", **kw: Any) -> tuple[ResponseStage, Action]:
    s = make(policy, **kw)
    airborne(s)
    (a,) = actions(s.events(10.0, [fault(10.0)]))
    return s, a


def test_RetriedEveryAckTimeoutThenTheFallback() -> None:
    s, a1 = acted(max_attempts=3, fallback="land", ack_timeout_s=0.5)
    assert s.tick(10.49) == []
    (a2,) = actions(s.tick(10.5))
    assert (a2.kind, a2.attempt, a2.t) == ("terminate", 2, 10.5)
    assert not s.still_wanted(a1)
    assert s.still_wanted(a2)
    (a3,) = actions(s.outcome(10.6, a2, "timeout"))  # the shell's own timeout: at once
    assert a3.attempt == 3
    out = s.outcome(10.7, a3, "failed", "send error")
    (fb,) = actions(out)
    assert (fb.kind, fb.attempt, fb.fallback) == ("land", 1, True)
    assert "unacknowledged after 3 attempts" in fb.reason
    assert "fallback" in fb.describe()
    assert s.latch is not None
    assert (s.latch.kind, s.latch.fallback, s.latch.active_kind) == ("terminate", "land", "land")
    assert s.outcome(10.8, fb, "accepted") == []
    assert s.latch.acknowledged
    assert s.tick(20.0) == []
    out = s.events(21.0, [fault(21.0, 1)])
    assert actions(out) == []
    assert blocked(out) == {"latched"}


def test_DeniedGoesToTheFallbackAtOnce() -> None:
    s, a = acted(fallback="land")
    (fb,) = actions(s.outcome(10.1, a, "denied", "CBRK_FLIGHTTERM set"))
    assert fb.kind == "land"
    assert "terminate denied (CBRK_FLIGHTTERM set)" in fb.reason
    # the fallback denied too: nothing left, one Judgement, never a third kind
    out = s.outcome(10.2, fb, "denied")
    assert actions(out) == []
    assert blocked(out) == {"denied"}
    assert s.latch is not None
    assert s.latch.gave_up
    assert s.tick(30.0) == []


def test_DeniedWithoutAFallbackGivesUp() -> None:
    s, a = acted()
    out = s.outcome(10.1, a, "denied")
    assert actions(out) == []
    assert blocked(out) == {"denied"}
    assert s.tick(20.0) == []


def test_FallbackOfTheSameKindIsNotSentTwice() -> None:
    s, _ = acted("land", fallback="land", max_attempts=1)
    out = s.tick(10.5)
    assert actions(out) == []
    assert blocked(out) == {"no_ack"}


def test_NotConnectedIsRetriedWithoutCounting() -> None:
    s, a = acted(max_attempts=1, ack_timeout_s=0.5)
    assert s.outcome(10.1, a, "not_connected") == []
    assert s.tick(10.5) == []  # the deadline moved to 10.6
    (a2,) = actions(s.tick(10.6))
    assert a2.attempt == 2  # the one counted attempt is still to come
    out = s.outcome(10.7, a2, "timeout")
    assert actions(out) == []
    assert blocked(out) == {"no_ack"}


def test_LateAckOfAnEarlierAttemptAcknowledges() -> None:
    s, a1 = acted()
    (a2,) = actions(s.tick(10.5))
    assert s.outcome(10.55, a1, "denied") == []  # about an attempt no longer awaited
    assert s.ignored_outcomes == 1
    assert s.outcome(10.6, a1, "accepted") == []
    assert s.latch is not None
    assert s.latch.acknowledged
    assert not s.still_wanted(a2)
    assert s.tick(11.5) == []  # never the same again once acknowledged


def test_UnknownResultIsRefused() -> None:
    s, a = acted()
    with pytest.raises(InputError, match="accepted, denied"):
        s.outcome(10.1, a, "maybe")


def test_DryRunDecidesButNeverRetries() -> None:
    s, a = acted(dry_run=True)
    assert a.dry_run
    assert "dry run: not sent" in a.describe()
    assert s.latch is not None
    assert s.latch.dry_run
    assert s.tick(12.0) == []
    assert s.outcome(12.0, a, "timeout") == []
    out = s.events(13.0, [fault(13.0, 0)])
    assert blocked(out) == {"latched"}


def test_DryRunJudgementSaysDryRun() -> None:
    s = make("terminate", dry_run=True)
    airborne(s)
    out = s.events(10.0, [fault(10.0)])
    (j,) = judgements(out)
    assert j.blocked_by == ("dry_run",)
    assert j.action == "terminate"


# -- the latch -------------------------------------------------------------------------------


def test_LatchRoundTrip() -> None:
    s, a = acted(fallback="land")
    s.outcome(10.1, a, "denied")
    latch = s.latch
    assert latch is not None
    back = Latch.from_json(latch.to_json())
    assert back == latch
    assert back.motors == (2,)
    assert back.fallback == "land"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "not JSON"),
        ('{"t": 1', "not JSON"),
        ("[1, 2]", "not a JSON object"),
        ('{"t": 1.0, "kind": "terminate", "reason": "r"}', "version"),
        ('{"version": 1, "t": 1.0, "kind": "explode", "reason": "r"}', "kind must be"),
        ('{"version": 1, "t": 1.0, "kind": "land", "reason": "r", "x": 1}', "unknown keys x"),
        ('{"version": 1, "kind": "land", "reason": "r"}', "missing keys t"),
        ('{"version": 1, "t": 1.0, "kind": "land", "reason": "r", "attempts": "2"}', "attempts"),
        ('{"version": 1, "t": 1.0, "kind": "land", "reason": "r", "motors": 2}', "motors"),
        ('{"version": 1, "t": "x", "kind": "land", "reason": "r"}', "t must be"),
        ('{"version": 1, "t": 1, "kind": "land", "reason": "r", "acknowledged": 1}', "true or"),
    ],
)
def test_CorruptLatchIsRefused(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        Latch.from_json(text)


def test_RestartedServiceNeverSendsALatchedActionAgain() -> None:
    """The latch a crashed run left (unacknowledged, mid-retry): never resumed, never sent,
    every later fault a Judgement ``latched``."""
    s, _ = acted()
    left = s.latch
    assert left is not None
    restarted = ResponseStage(
        ResponseSettings(policy="terminate"), X500_V1, n_motors=4, response_time_s=0.1,
        latch=Latch.from_json(left.to_json()),
    )  # fmt: skip
    assert restarted.restored
    airborne(restarted, t=30.0)
    out = restarted.events(30.0, [fault(30.0, 0)])
    out += restarted.events(30.5, [Event(30.5, -1, "common_cause", motors=(0, 1, 2))])
    out += restarted.tick(40.0)
    assert actions(out) == []
    assert {j.blocked_by for j in judgements(out)} == {("latched",)}
    assert "before the restart" in judgements(out)[0].note
    assert restarted.latch == left


def test_ADryRunLatchDoesNotBlockALiveStage() -> None:
    dry = Latch(5.0, "terminate", "dry", dry_run=True)
    s = ResponseStage(
        ResponseSettings(policy="terminate"), X500_V1, n_motors=4, response_time_s=0.1, latch=dry
    )
    assert s.ignored_latch == dry
    airborne(s)
    assert [a.kind for a in actions(s.events(10.0, [fault(10.0)]))] == ["terminate"]


# -- the advisory record (issue 27, finding 6) -------------------------------------------------


def test_AdvisoryKeepsEveryConfirmedFaultItWithholds() -> None:
    """Issue 27, finding 6: an advisory stage withheld a confirmed fault and kept nothing a
    restarted service could report (the latch is made only when a policy acts). Now each
    confirmed fault it withholds is in ``advisory_faults`` (the shell writes it to disk);
    a common cause or a silent ESC is not a confirmed motor fault and is not kept."""
    s = make("advisory")
    airborne(s)
    out = s.events(10.0, [fault(10.0, 2)])
    out += s.events(10.5, [Event(10.5, -1, "common_cause", motors=(0, 1, 3))])
    out += s.events(10.6, [Event(10.6, 1, "telemetry_lost")])
    out += s.tick(12.0)
    assert actions(out) == []
    assert s.latch is None
    (kept,) = s.advisory_faults
    assert kept.motors == (2,)
    assert kept.t == 10.0
    assert "free_run.rpm.50" in kept.reason
    acting = make("terminate")
    airborne(acting)
    assert actions(acting.events(10.0, [fault(10.0)]))
    assert acting.advisory_faults == ()  # it acted: the latch is its record


def test_AdvisoryRecordRoundTripBoundedAndCorrupt(tmp_path: Path) -> None:
    path = advisory_path(tmp_path)
    assert load_advisory(path) == ()
    faults = tuple(AdvisoryFault(float(k), (k % 4,), f"r{k}", "2026-12-25T07:00:00.000Z")
                   for k in range(20))  # fmt: skip
    save_advisory(path, faults)
    back = load_advisory(path)
    assert back == faults[-ADVISORY_KEEP:]
    for text in ("", "[]", '{"version": 2, "faults": []}', '{"version": 1, "faults": [{"t": 1}]}'):
        path.write_text(text)
        with pytest.raises(LatchStoreError, match="advisory record is corrupt"):
            load_advisory(path)


def _settings(tmp_path: Path, policy: str) -> Any:
    from companion.config.params import load_settings  # noqa: PLC0415

    p = tmp_path / f"{policy}.toml"
    p.write_text(f"[response]\npolicy = '{policy}'\n")
    return load_settings(p, environ={"STATE_DIRECTORY": str(tmp_path / "state")})


@pytest.mark.parametrize("policy", ["advisory", "terminate"])
def test_AnAdvisoryRecordNeitherActsNorBlocksAfterARestart(tmp_path: Path, policy: str) -> None:
    """Issue 27, finding 6, the semantics (docs/response.md "The advisory record"): a
    restart finds the previous advisory run's fault (reported), its stage holds no latch and
    is not ``restored``; in advisory nothing is sent, and a later non-advisory run acts on a
    fault it confirms itself, and on nothing else."""
    from companion.core.assemble import assemble  # noqa: PLC0415

    left = (AdvisoryFault(12.0, (2,), "motor 2: fault on free_run.rpm.50", "2026-12-25T07Z"),)
    save_advisory(advisory_path(tmp_path / "state"), left)
    parts = assemble(_settings(tmp_path, policy))
    assert parts.previous_advisory == left
    assert parts.advisory_error == ""
    s = parts.stage
    assert s.latch is None
    assert not s.restored
    out = airborne(s, t=30.0) + s.tick(31.0)  # the restart alone: nothing
    assert actions(out) == []
    out = s.vehicle(state(32.0)) + s.events(32.0, [fault(32.0, 2)]) + s.tick(32.1)
    assert [a.kind for a in actions(out)] == ([] if policy == "advisory" else ["terminate"]), out
    # a corrupt record is reported and the service starts all the same
    advisory_path(tmp_path / "state").write_text("{")
    parts = assemble(_settings(tmp_path, policy))
    assert "advisory record is corrupt" in parts.advisory_error
    assert parts.previous_advisory == ()


# -- settings --------------------------------------------------------------------------------


def test_SettingsAreCheckedWhereverMade() -> None:
    with pytest.raises(ConfigError, match=r"max_attempts = 0 is outside 1\.\.20"):
        ResponseSettings(max_attempts=0)
    with pytest.raises(ConfigError, match=r"^f: response\.fall_window_s must be a number in"):
        response_settings_from_mapping({"fall_window_s": "2"}, "f")
    with pytest.raises(ConfigError, match="silent_motor_fall must be true or false"):
        response_settings_from_mapping({"silent_motor_fall": 1}, "f")
    with pytest.raises(ConfigError, match=r"^f: unknown key response\.polcy \(known: policy,"):
        response_settings_from_mapping({"polcy": "land"}, "f")
    got = response_settings_from_mapping({"min_height_m": 3, "policy": "graded"}, "f")
    assert got == ResponseSettings(policy="graded", min_height_m=3.0)
    assert isinstance(got.min_height_m, float)
    assert set(RESPONSE_FIELDS) == set(ResponseSettings.__dataclass_fields__)


@pytest.mark.parametrize(
    ("diagnosis", "vz", "kind"),
    [
        # a stopped motor on a quadrotor: not controllable, although not yet seen falling
        ("stopped_motor", 0.0, "terminate"),
        # a rotor that still turns lands, even while the vehicle sinks fast
        ("bearing_wear", -5.0, "land"),
        ("blade_damage", -5.0, "land"),
        # a lost blade, or no diagnosis: the vehicle state decides
        ("lost_blade", 0.0, "land"),
        ("lost_blade", -5.0, "terminate"),
        ("", 0.0, "land"),
    ],
)
def test_GradedUsesTheDetectorsDiagnosis(diagnosis: str, vz: float, kind: str) -> None:
    s = make("graded")
    airborne(s, h=8.0, vz=vz)  # between the harmless free fall and the parachute's height
    e = Event(10.0, 2, "fault", "stall", 0.0, 1000.0, diagnosis=diagnosis, thrust_loss_pct=100.0)
    (a,) = actions(s.events(10.0, [e]))
    assert a.kind == kind, a.reason
    if diagnosis:
        assert diagnosis.replace("_", " ") in a.reason
