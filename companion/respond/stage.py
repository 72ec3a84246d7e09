"""The response stage: what a confirmed motor fault makes the aircraft do (DESIGN.md).

A pure, synchronous, deterministic object beside the Pipeline: no I/O and no clock of its own
(time comes with every input), so the asyncio shell, the mock vehicle and replay ask the same
object and get the same answers. It is handed the Pipeline's assessments and events, the
flight controller's :class:`~companion.telemetry.VehicleState`, periodic ticks and the results
of the commands the shell sent; it returns :class:`Action` (a command to carry out) and
:class:`Judgement` (every decision about an alarm, acted on or not, for the log and the
recorder). docs/response.md has the rules; in short:

- Only a confirmed motor fault (event ``fault``) acts by itself, and only when every interlock
  passes: a policy other than ``advisory``, fresh vehicle state, armed, in air, at or above
  ``min_height_m``, past ``spool_up_grace_s`` since arming (and ``common_cause_hold_s`` after
  the confirmation). A fault blocked by an interlock stays pending while the motor is still in
  ``fault`` (the Pipeline latches it) and acts when the interlocks clear.
- ``common_cause`` acts only if the vehicle falls (descends faster than
  ``common_cause_fall_speed_m_s``) within ``fall_window_s`` of the event, under the same
  interlocks. A silent ESC (``telemetry_lost``, with ``silent_motor_fall``) acts only while it
  alone is silent (the others reported since), the vehicle descends faster than that speed
  *and* faster than commanded by ``silent_fall_margin_m_s`` (a commanded descent is not a
  fall; an unknown command blocks), the flight controller has reported that fall for
  ``silent_fall_confirm_s`` in states received during the silence, and the service's loop lag
  since the silence began is below the silence by the telemetry timeout (a stalled service is
  not a silent motor). Every other event (``command_lost``, ``sensor_invalid``,
  ``not_monitoring``, ``out_of_envelope``) is a Judgement ``not_a_fault``, never an action.
- The action latches once: retried every ``ack_timeout_s`` until acknowledged, up to
  ``max_attempts``; then, or at once when denied, the ``fallback`` (the one other action the
  latch allows), then nothing. A latch handed to the constructor (the service restarted) is
  never sent again: later faults get the Judgement ``latched``.
- ``dry_run``: the Action carries ``dry_run=True`` and the shell sends nothing; the stage
  latches it as decided and does not retry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, TypeAlias

from companion.config.airframe import AirframeSafety
from companion.config.response import ResponseSettings
from companion.detect.diagnosis import UNDIAGNOSED, Diagnosis
from companion.detect.rules import common_cause_quorum
from companion.errors import ConfigError, InputError
from companion.kinds import FALL_TRIGGERS, NOT_A_FAULT, NOT_MONITORING_EVENTS, RESULTS
from companion.respond.latch import AdvisoryFault, Latch
from companion.respond.policy import choose, from_detector
from companion.telemetry import VehicleState
from companion.util.looplag import LoopLag

if TYPE_CHECKING:  # the same floor: read by attribute only, so no import of the model here
    from companion.detect.assessment import Assessment, Event


Output: TypeAlias = list["Action | Judgement"]


@dataclass(frozen=True, slots=True)
class Action:
    """A command for the shell to carry out (one attempt of it).

    Attributes:
        t: s, when decided (the input's time). kind: ``land``, ``terminate`` or ``parachute``.
        reason: one line for logs and STATUSTEXT: which motor, which signal, which rule.
        motors: the motors the alarm was about. trigger: the event kind behind it.
        attempt: 1, 2, ... of this kind (a retry is a new Action with ``attempt + 1``).
        dry_run: decided only: the shell sends nothing.
        fallback: sent because the first action was denied or never acknowledged.
    """

    t: float
    kind: str
    reason: str
    motors: tuple[int, ...]
    trigger: str
    attempt: int = 1
    dry_run: bool = False
    fallback: bool = False

    def describe(self) -> str:
        """One line for a person."""
        head = f"{'fallback ' if self.fallback else ''}{self.kind.upper()}"
        dry = ", dry run: not sent" if self.dry_run else ""
        return f"{head} (attempt {self.attempt}{dry}): {self.reason}"


@dataclass(frozen=True, slots=True)
class Judgement:
    """A decision about an alarm, acted on or not.

    Attributes:
        t: s. trigger: the event kind (``fault``, ``common_cause``, ``telemetry_lost``,
            ``command_lost``, ...). motors: the motors concerned.
        action: what the stage did or would do (None: nothing, or not known yet).
        blocked_by: the interlocks that stopped it (empty: it acted): ``advisory``,
            ``disarmed``, ``landed``, ``below_min_height``, ``height_unknown``,
            ``spool_up_grace``, ``common_cause_hold``, ``vehicle_state_stale``,
            ``not_falling``, ``common_cause``, ``latched``, ``dry_run``, ``not_a_fault``,
            ``denied``, ``no_ack``, ``cleared``; for a silent ESC also ``others_silent``,
            ``command_unknown``, ``fall_unconfirmed``, ``service_lag``.
        note: the detail (the event, the grading, what happens next).
    """

    t: float
    trigger: str
    motors: tuple[int, ...]
    action: str | None
    blocked_by: tuple[str, ...] = ()
    note: str = ""

    def describe(self) -> str:
        """One line for a person."""
        who = ("motor " if len(self.motors) == 1 else "motors ") + ",".join(map(str, self.motors))
        head = f"{self.trigger} ({who})" if self.motors else self.trigger
        if not self.blocked_by:
            text = f"{head}: {self.action or 'no action'}"
        elif self.action is not None:
            text = f"{head}: would {self.action}, blocked by {', '.join(self.blocked_by)}"
        else:
            text = f"{head}: no action ({', '.join(self.blocked_by)})"
        return f"{text}; {self.note}" if self.note else text


@dataclass(slots=True)
class _Pending:
    """An alarm that may still act: a fault until the interlocks clear; a common cause or a
    silent ESC until ``until`` (the fall window)."""

    trigger: str
    motors: tuple[int, ...]
    t: float
    detail: str
    until: float
    diagnosis: Diagnosis = UNDIAGNOSED
    blocked: tuple[str, ...] | None = None  # last reported: a Judgement only on a change
    since: float = math.nan  # a silent ESC: its last reading
    limit: float = 0.0  # a silent ESC: the telemetry timeout it was judged on


@dataclass(slots=True)
class _Outstanding:
    """The attempt awaiting its result."""

    action: Action
    deadline: float
    counted: int  # attempts of this kind that reached (or may have reached) the vehicle
    sent: bool = True  # False: the shell had no link; re-issued at the deadline, not counted


class ResponseStage:
    """The policy, the interlocks and the latch (module docstring; docs/response.md).

    Args:
        settings: the ``[response]`` table.
        airframe: the ``[safety]`` table (the graded policy's heights).
        n_motors: motors 0..n-1.
        response_time_s: fault onset to command, for the parachute's minimum height (every
            caller passes :func:`companion.core.assemble.detector_response_time`).
        latch: the latch a previous run left: nothing is sent again. A dry-run latch is
            ignored by a stage that is not in dry run (nothing was sent).

    Raises:
        ConfigError: the parachute policy on an airframe without a canopy, a motor count
            outside 1..16, a response time that is not a finite number >= 0.
    """

    def __init__(
        self,
        settings: ResponseSettings,
        airframe: AirframeSafety,
        *,
        n_motors: int,
        response_time_s: float,
        latch: Latch | None = None,
    ) -> None:
        if not (isinstance(n_motors, int) and 1 <= n_motors <= 16):
            raise ConfigError(f"response stage: n_motors must be 1..16, got {n_motors!r}")
        if not (math.isfinite(response_time_s) and response_time_s >= 0.0):
            raise ConfigError(
                f"response stage: response_time_s must be a finite number >= 0, "
                f"got {response_time_s!r}"
            )
        if settings.policy == "parachute" and not airframe.has_parachute:
            raise ConfigError(
                "response stage: policy parachute, but the airframe has no canopy "
                "([safety] canopy_area_m2 = 0)"
            )
        self.settings = settings
        self.airframe = airframe
        self.n_motors = n_motors
        self.response_time_s = float(response_time_s)
        if latch is not None and latch.dry_run and not settings.dry_run:
            self.ignored_latch: Latch | None = latch
            latch = None
        else:
            self.ignored_latch = None
        self._latch = latch
        self.restored = latch is not None
        """A latch came from a previous run: nothing is ever sent by this one."""
        self._state: VehicleState | None = None
        self._armed_since: float | None = None
        self._motor_state = ["starting"] * n_motors
        self._motor_t = [-math.inf] * n_motors  # each motor's newest assessment
        self._fall_since = math.inf  # falling beyond the command in every state since
        self.lag: LoopLag | None = None
        """The service's loop lag (the session hands its own in): a silent ESC is judged
        against it. None: no measure (replay, the tests), taken as no lag."""
        self._common: set[int] = set()
        self._common_t = -math.inf  # the newest common-cause event
        self._pending: list[_Pending] = []
        self._out: _Outstanding | None = None
        self.rejected = 0
        """Inputs refused: a motor outside 0..n-1, a vehicle state older than the last."""
        self.ignored_outcomes = 0
        """Results for an attempt that is no longer outstanding (a late ack, a dry run)."""
        self.advisory_faults: tuple[AdvisoryFault, ...] = ()
        """The confirmed motor faults this run withheld because the policy is ``advisory``,
        in order; the shell persists them whenever this grows (compare by identity), so a
        restarted service still reports them. A report only: the stage never reads them
        back, so they make no later run act and block none (docs/response.md)."""

    # -- public ----------------------------------------------------------------------------

    @property
    def latch(self) -> Latch | None:
        """The latched action; the shell persists it whenever it changes (compare by value
        after every call)."""
        return self._latch

    @property
    def vehicle_state(self) -> VehicleState | None:
        return self._state

    def pending(self) -> list[tuple[str, tuple[int, ...]]]:
        """The alarms that may still act: (trigger, motors)."""
        return [(p.trigger, p.motors) for p in self._pending]

    def still_wanted(self, action: Action) -> bool:
        """Whether ``action`` is the attempt the stage awaits: the shell checks it before
        sending one that waited in its queue (an earlier attempt may have been acknowledged
        meanwhile)."""
        return self._out is not None and self._out.action == action

    def vehicle(self, state: VehicleState) -> Output:
        """The flight controller's newest state; pending alarms are judged again on it."""
        prev = self._state
        if not math.isfinite(state.t) or (prev is not None and state.t < prev.t):
            self.rejected += 1
            return []
        if not state.armed:
            self._armed_since = None
        elif self._armed_since is None:
            # the arming seen, or the first armed state after a restart: the grace counts
            # from here (conservative; the detector is warming up again then anyway)
            self._armed_since = state.t
        self._state = state
        if self._beyond_command(state):
            self._fall_since = min(self._fall_since, state.t)
        else:
            self._fall_since = math.inf
        return self._review(state.t)

    def _beyond_command(self, s: VehicleState) -> bool:
        """Falling: faster than the fixed speed and than commanded by the margin."""
        cfg = self.settings
        vz, cmd = s.vertical_speed_m_s, s.commanded_vertical_speed_m_s
        return vz < -cfg.common_cause_fall_speed_m_s and vz < cmd - cfg.silent_fall_margin_m_s

    def assess(self, a: Assessment) -> Output:
        """One of the Pipeline's assessments: the motor's state and the events of the push."""
        if not 0 <= a.motor < self.n_motors:
            self.rejected += 1
            return []
        self._motor_state[a.motor] = a.state
        self._motor_t[a.motor] = a.t
        return self.events(a.t, a.events)

    def events(self, t: float, events: Sequence[Event]) -> Output:
        """Events at time ``t`` (s): those of an assessment, or of ``Pipeline.tick`` /
        ``push_setpoint``."""
        out: Output = []
        for e in events:
            out += self._event(e)
        return out + self._review(t)

    def tick(self, t: float) -> Output:
        """Time passes (s): attempts without an answer are retried, windows close, the
        spool-up grace ends, the vehicle state goes stale. Call it a few times a second."""
        out: Output = []
        o = self._out
        if o is not None and t >= o.deadline:
            why = "timeout" if o.sent else "not_connected"
            out += self._next_attempt(t, why, "no answer", counts=o.sent)
        return out + self._review(t)

    def outcome(self, t: float, action: Action, result: str, detail: str = "") -> Output:
        """What became of ``action`` (:data:`companion.kinds.RESULTS`): ``accepted`` acknowledges
        the latch; ``timeout`` and ``failed`` retry at once (up to ``max_attempts``, then the
        fallback); ``denied`` goes to the fallback at once; ``not_connected`` re-issues the
        attempt after ``ack_timeout_s`` without counting it.

        Raises:
            InputError: ``result`` is not one of :data:`companion.kinds.RESULTS`.
        """
        if result not in RESULTS:
            raise InputError(f"command result must be one of {', '.join(RESULTS)}: {result!r}")
        latch, o = self._latch, self._out
        if action.dry_run or latch is None or o is None:
            self.ignored_outcomes += 1
            return []
        if result == "accepted" and action.kind == latch.active_kind:
            # any attempt's ack acknowledges the kind (a late ack of attempt 1 counts)
            self._latch = replace(latch, acknowledged=True, result=result)
            self._out = None
            return []
        if action != o.action:
            self.ignored_outcomes += 1
            return []
        if result == "not_connected":
            o.sent = False
            o.deadline = t + self.settings.ack_timeout_s
            self._latch = replace(latch, result=result)
            return []
        return self._next_attempt(t, result, detail, counts=True)

    # -- alarms ----------------------------------------------------------------------------

    def _motor_ok(self, m: int) -> bool:
        if 0 <= m < self.n_motors:
            return True
        self.rejected += 1
        return False

    def _event(self, e: Event) -> Output:  # noqa: PLR0911 (one branch per event kind)
        kind, m = e.kind, e.motor
        if kind == "fault":
            if not self._motor_ok(m):
                return []
            self._motor_state[m] = "fault"
            if self._latch is not None:
                return [self._latched(e.t, kind, (m,), e.describe())]
            if m in self._common or (
                e.t - self._common_t <= self.settings.fall_window_s
                and self._common_cause_suspected(m)
            ):
                # a member of the group, or one that confirms after the group was reported
                # while the others are still alarmed: the same failure, judged as the group
                self._common.add(m)
                return [Judgement(e.t, kind, (m,), None, ("common_cause",), e.describe())]
            if any(p.trigger == kind and p.motors == (m,) for p in self._pending):
                return []  # already pending (the Pipeline reports a fault once; be sure)
            found = from_detector(e.diagnosis, e.thrust_loss_pct, self.n_motors)
            self._pending.append(_Pending(kind, (m,), e.t, e.describe(), math.inf, found))
            return []  # judged by _review, in this same call
        if kind == "common_cause":
            group = tuple(x for x in e.motors if 0 <= x < self.n_motors)
            self._common.update(group)
            self._common_t = e.t
            out: Output = []
            for p in [p for p in self._pending if p.trigger == "fault" and p.motors[0] in group]:
                self._pending.remove(p)
                out.append(
                    Judgement(e.t, "fault", p.motors, None, ("common_cause",), "judged as one")
                )
            if self._latch is not None:
                return [*out, self._latched(e.t, kind, group, e.describe())]
            until = e.t + self.settings.fall_window_s
            self._pending.append(_Pending(kind, group, e.t, e.describe(), until))
            return out
        if kind == "telemetry_lost":
            if not self._motor_ok(m):
                return []
            self._motor_state[m] = kind
            if self._latch is not None:
                return [self._latched(e.t, kind, (m,), e.describe())]
            if not self.settings.silent_motor_fall:
                return [Judgement(e.t, kind, (m,), None, ("not_a_fault",), e.describe())]
            until = e.t + self.settings.fall_window_s
            since = e.t - e.value if math.isfinite(e.value) else e.t
            self._pending.append(
                _Pending(kind, (m,), e.t, e.describe(), until, since=since, limit=e.threshold)
            )
            return []
        if kind in NOT_A_FAULT:
            if not self._motor_ok(m):
                return []
            self._motor_state[m] = kind
            return [Judgement(e.t, kind, (m,), None, ("not_a_fault",), e.describe())]
        if kind in NOT_MONITORING_EVENTS:
            # every ESC silent, or the service stalled: a common reason, never a motor's
            return [Judgement(e.t, kind, (), None, ("not_a_fault",), e.describe())]
        if kind == "warning" and 0 <= m < self.n_motors:
            self._motor_state[m] = kind
        # warnings and health events (rate, envelope asymmetry, clock step) decide nothing:
        # the shell logs the events themselves
        return []

    def _latched(self, t: float, trigger: str, motors: tuple[int, ...], detail: str) -> Judgement:
        assert self._latch is not None
        when = "before the restart" if self.restored else "already"
        return Judgement(
            t, trigger, motors, None, ("latched",),
            f"{detail}; {when} latched: {self._latch.describe()}",
        )  # fmt: skip

    def _common_cause_suspected(self, m: int) -> bool:
        """Enough of the other motors are in ``warning`` or ``fault`` that this fault may be
        the first of a common cause (the Pipeline's quorum, ceil(n/2) + 1 motors with this
        one): a supply or telemetry failure moves every motor's errors at once, a failing
        motor moves its own."""
        others = sum(
            1 for i, st in enumerate(self._motor_state) if i != m and st in ("warning", "fault")
        )
        return self.n_motors >= 3 and others >= common_cause_quorum(self.n_motors) - 1

    def _still_alarming(self, p: _Pending) -> bool:
        if p.trigger == "fault":
            return self._motor_state[p.motors[0]] == "fault"
        if p.trigger == "telemetry_lost":
            return self._motor_state[p.motors[0]] == "telemetry_lost"
        return True

    def _review(self, t: float) -> Output:
        """Judge every pending alarm at ``t``: act on the first that passes, report changes."""
        out: Output = []
        for p in list(self._pending):
            if self._latch is not None:
                self._pending.remove(p)
                out.append(self._latched(t, p.trigger, p.motors, p.detail))
                continue
            if not self._still_alarming(p):
                self._pending.remove(p)
                note = f"{p.detail}; the motor left {p.trigger}: dropped"
                out.append(Judgement(t, p.trigger, p.motors, None, ("cleared",), note))
                continue
            if t > p.until:
                self._pending.remove(p)
                note = f"{p.detail}; no fall within {self.settings.fall_window_s:g} s: not acted"
                blocked = p.blocked or ("not_falling",)
                out.append(Judgement(t, p.trigger, p.motors, None, blocked, note))
                continue
            blocked, kind, reason = self._interlocks(t, p)
            if not blocked:
                self._pending.remove(p)
                assert kind is not None
                out += self._act(t, p, kind, reason)
                continue  # the rest are reported as latched on the next turns of the loop
            if blocked != p.blocked:
                p.blocked = blocked
                note = p.detail if not reason else f"{p.detail}; {reason}"
                out.append(Judgement(t, p.trigger, p.motors, kind, blocked, note))
            if "advisory" in blocked:
                self._pending.remove(p)  # it never acts: reported once
                if p.trigger == "fault":
                    note = p.detail if not reason else f"{p.detail}; {reason}"
                    self.advisory_faults += (AdvisoryFault(t, p.motors, note),)
        return out

    def _interlocks(self, t: float, p: _Pending) -> tuple[tuple[str, ...], str | None, str]:
        """(what blocks an action now, the action it would be, the policy's reason)."""
        s, cfg = self._state, self.settings
        blocked: list[str] = []
        if cfg.policy == "advisory":
            blocked.append("advisory")
        if s is None or t - s.t > cfg.stale_state_s:
            blocked.append("vehicle_state_stale")
            fixed = cfg.policy if cfg.policy not in ("advisory", "graded") else None
            age = "none received" if s is None else f"{t - s.t:.2f} s old"
            return tuple(blocked), fixed, f"vehicle state {age}"
        if not s.armed:
            blocked.append("disarmed")
        if not s.in_air:
            blocked.append("landed")
        if self._armed_since is not None and t - self._armed_since < cfg.spool_up_grace_s:
            blocked.append("spool_up_grace")
        if math.isnan(s.height_m):
            blocked.append("height_unknown")
        elif s.height_m < cfg.min_height_m:
            blocked.append("below_min_height")
        if (
            p.trigger == "fault"
            and t < p.t + cfg.common_cause_hold_s
            and self._common_cause_suspected(p.motors[0])
        ):
            blocked.append("common_cause_hold")
        falling = s.vertical_speed_m_s < -cfg.common_cause_fall_speed_m_s
        if p.trigger == "telemetry_lost":
            blocked += self._silent_blocks(t, p, s)
        elif p.trigger in FALL_TRIGGERS and not falling:
            blocked.append("not_falling")
        if math.isnan(s.height_m):
            return tuple(blocked), None, ""
        choice = choose(
            self.airframe, cfg, s.height_m, s.vertical_speed_m_s, self.response_time_s,
            p.diagnosis,
        )  # fmt: skip
        if choice is None:
            return tuple(blocked), None, ""
        fall = f"; falling at {-s.vertical_speed_m_s:.1f} m/s" if falling else ""
        if p.trigger == "telemetry_lost" and falling:
            cmd = s.commanded_vertical_speed_m_s
            fall += f" (commanded {-cmd:.1f})" if math.isfinite(cmd) else " (command unknown)"
        return tuple(blocked), choice.kind, choice.reason + fall

    def _silent_blocks(self, t: float, p: _Pending, s: VehicleState) -> list[str]:
        """What keeps a silent ESC from acting (module docstring): each a name of the
        evidence missing."""
        cfg = self.settings
        m, since, limit = p.motors[0], p.since, p.limit
        blocked: list[str] = []
        others = [i for i in range(self.n_motors) if i != m]
        if any(
            self._motor_state[i] == "telemetry_lost" or self._motor_t[i] <= since + limit
            for i in others
        ):
            blocked.append("others_silent")  # the bus, the supply or the service: common
        if math.isnan(s.commanded_vertical_speed_m_s):
            blocked.append("command_unknown")
        if not self._beyond_command(s):
            blocked.append("not_falling")
        elif self._fall_since < since or t - self._fall_since < cfg.silent_fall_confirm_s - 1e-9:
            # a fall seen since before the ESC went quiet is not this motor's (a level-off
            # the vehicle has not caught up with yet); one too brief is not confirmed
            blocked.append("fall_unconfirmed")
        silence = t - since
        lag = self.lag.worst_since(since) if self.lag is not None else 0.0
        if lag + limit >= silence:
            blocked.append("service_lag")
        return blocked

    # -- the command -----------------------------------------------------------------------

    def _act(self, t: float, p: _Pending, kind: str, reason: str) -> Output:
        dry = self.settings.dry_run
        text = f"{p.detail}; {reason}"
        action = Action(t, kind, text, p.motors, p.trigger, 1, dry)
        self._latch = Latch(t, kind, text, False, p.motors, p.trigger, 1, dry_run=dry)
        if not dry:
            self._out = _Outstanding(action, t + self.settings.ack_timeout_s, 0)
        blocked = ("dry_run",) if dry else ()
        return [Judgement(t, p.trigger, p.motors, kind, blocked, text), action]

    def _next_attempt(self, t: float, result: str, detail: str, *, counts: bool) -> Output:
        """After an attempt failed (``result``): the next attempt, the fallback, or giving up."""
        o, latch, cfg = self._out, self._latch, self.settings
        assert o is not None
        assert latch is not None
        counted = o.counted + (1 if counts else 0)
        if result != "denied" and counted < cfg.max_attempts:
            retry = replace(o.action, t=t, attempt=o.action.attempt + 1)
            self._out = _Outstanding(retry, t + cfg.ack_timeout_s, counted)
            self._latch = replace(latch, attempts=latch.attempts + 1, result=result)
            return [retry]
        why = (
            f"{latch.active_kind} denied"
            if result == "denied"
            else f"{latch.active_kind} unacknowledged after {counted} attempts"
        )
        if detail:
            why += f" ({detail})"
        blocked = ("denied",) if result == "denied" else ("no_ack",)
        fb = cfg.fallback
        if fb != "none" and not latch.fallback and fb != latch.kind:
            text = f"{why}: fallback {fb}; {latch.reason}"
            action = Action(t, fb, text, latch.motors, latch.trigger, 1, False, fallback=True)
            self._out = _Outstanding(action, t + cfg.ack_timeout_s, 0)
            self._latch = replace(latch, fallback=fb, attempts=1, result=result)
            judgement = Judgement(t, latch.trigger, latch.motors, fb, (), f"{why}: fallback")
            return [judgement, action]
        self._out = None
        self._latch = replace(latch, gave_up=True, result=result)
        note = f"{why}: nothing left to send (fallback {fb})"
        return [Judgement(t, latch.trigger, latch.motors, latch.active_kind, blocked, note)]
