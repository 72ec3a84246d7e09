"""The service's synchronous middle: records in, the Pipeline and the response stage, and what
the asyncio shell must carry out (commands) or tell (recorder, ground station, STATUSTEXT).

No I/O and no clock of its own: every time comes with the records (the CAN reader and the
MAVLink adapter stamp them on the service's one monotonic clock). The shell
(:mod:`companion.service.app`) calls it from the event loop, one record at a time, and the
sinks it is given are non-blocking (the recorder writes a line, the publisher appends to a
bounded outbox). The live service, the virtual-time demo (:mod:`companion.demo.virtual`),
replay (:func:`companion.replay.engine.replay`) and the tests all drive this one loop, with the
parts :mod:`companion.core.assemble` builds, so they get the decisions the live service makes:
on every input in the same order (a reading is assessed, its events judged, then the response
stage asked), and on every tick the Pipeline's timeouts, then the stage's judgement of their
events, then the stage's own tick (retries, closing windows).

Throttle sources (params ``[throttle] source``):

- ``raw_command``: the ``esc.RawCommand`` frames on the CAN bus, on the telemetry's own clock;
- ``mavlink``: PX4's ACTUATOR_OUTPUT_STATUS, mapped to [0, 1] by the MAVLink adapter;
- ``auto``: ``raw_command`` as soon as one arrives within ``auto_wait_s`` of the start, else
  ``mavlink``; the choice is logged, recorded and published, and never changes afterwards
  (a source that comes and goes must show as ``command_lost``, not as a silent switch).

Set-points of the source not chosen are counted (``ignored_setpoints``) and dropped.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.core.payloads import IntervalPeaks, Watched
from companion.core.payloads import motor as motor_payload
from companion.core.session_block import take_block, take_decided
from companion.core.session_types import CoreStats, Observer, Recorder
from companion.core.statustext import StatustextLimiter
from companion.detect.assessment import Assessment, Event
from companion.detect.rules import command_lost, spinning
from companion.detect.stream import Pipeline, RunResult
from companion.errors import InputError
from companion.kinds import DECIDING_STATES, STATUSTEXT_EVENTS, STATUSTEXT_REASONS
from companion.respond.stage import Action, Judgement, ResponseStage
from companion.telemetry import EscReading, MotorSample, Setpoint, VehicleState
from companion.util.looplag import LoopLag

SOURCES: Final = ("auto", "raw_command", "mavlink")

log = logging.getLogger("companion.service")


class Session:
    """Pipeline + response stage + the sinks, for one power-on (or one replayed log).

    Args:
        pipeline: the detector (the shipped model and calibration, or the params').
        stage: the response stage, or None: the detector alone (a replay not asked
            ``--what-if``).
        source: the throttle source (:data:`SOURCES`).
        auto_wait_s: ``auto``'s listening time for RawCommand (s).
        recorder: the flight recorder, or None.
        publish_event: a non-blocking callable taking an MQTT event payload, or None.
        statustext: a non-blocking callable (text, severity) for the pilot's screen, or None:
            faults and actions at once, state messages at most one a second per kind
            (:class:`~companion.core.statustext.StatustextLimiter`, on the records' clock).
        event_payload: an Event's MQTT payload (:func:`companion.core.payloads.event`).
        action_payload: (action or judgement, result, detail) -> its MQTT payload.
        logger: where events, decisions and the source's choice are logged; None: nowhere
            (replay, whose report says it all, and must not fill a terminal with warnings).
        observer: told of every assessment, event and decision (:class:`Observer`), or None.
        lag_limit_s: the loop's lag beyond which the service is ``overloaded`` (params
            ``can.lag_limit_s``; inf: never, as in replay, which has no loop to fall behind).
    """

    def __init__(
        self,
        pipeline: Pipeline,
        stage: ResponseStage | None,
        *,
        source: str = "auto",
        auto_wait_s: float = 2.0,
        recorder: Recorder | None = None,
        publish_event: Callable[[dict[str, Any]], None] | None = None,
        statustext: Callable[[str, str], None] | None = None,
        event_payload: Callable[[Event], dict[str, Any]] | None = None,
        action_payload: Callable[[Action | Judgement, str, str], dict[str, Any]] | None = None,
        logger: logging.Logger | None = log,
        observer: Observer | None = None,
        lag_limit_s: float = math.inf,
    ) -> None:
        if source not in SOURCES:
            raise InputError(f"throttle source must be one of {', '.join(SOURCES)}: {source!r}")
        self.pipeline = pipeline
        self.stage = stage
        self.n_motors = pipeline.n_motors
        self.requested_source = source
        self.source: str | None = None if source == "auto" else source
        self.auto_wait_s = float(auto_wait_s)
        self.recorder = recorder
        self._publish_event = publish_event
        self._statustext = None if statustext is None else StatustextLimiter(statustext)
        self._event_payload = event_payload
        self._action_payload = action_payload
        self._log = logger
        self.observer = observer
        self.stats = CoreStats(
            spinning_samples=[0] * self.n_motors, deciding_samples=[0] * self.n_motors
        )
        self.t_start: float | None = None
        self.t_newest = -math.inf
        self.t_bus = -math.inf
        """The newest stamp on the ESCs' own bus (readings, RawCommand): silence is judged on
        it, never on the loop's clock (a stalled loop is not a silent bus)."""
        self.t_esc = -math.inf
        """The newest ESC reading's stamp (any motor)."""
        self.lag = LoopLag()
        """The loop's lag, as the shell measured it at each tick (:meth:`tick`)."""
        self.not_monitoring = ""
        """``bus_silent`` or ``service_stall`` while one lasts, else "" (the events of each
        are published; this is the state for a status payload to carry)."""
        self._silent_since = -math.inf  # the newest bus stamp when bus_silent was reported
        self.lag_limit_s = float(lag_limit_s)
        self._intake_overloaded = False  # the live intake's own overload (:meth:`overload`)
        self.intake_overloads = 0
        """The live intake's overload episodes told so far (:mod:`companion.core.live`)."""
        self._loop_overloaded = False  # the loop's lag beyond lag_limit_s at the last tick
        self._resume_until = -math.inf  # no telemetry timeouts before this bus time
        if stage is not None:
            stage.lag = self.lag
        self.latest: list[Assessment | None] = [None] * self.n_motors
        """The newest assessment of each motor (the motor/<i> topic publishes these)."""
        self.peaks: dict[str, IntervalPeaks] = {}
        """Per reader of :meth:`motor_payloads` (the MQTT publisher, the demo's live view),
        each motor's extremes since that reader's last payload: the payload then shows every
        interval's largest statistic, not a sample of it."""
        self.vehicle_state: VehicleState | None = None
        cfg = pipeline.config
        self.idle = float(cfg.idle_throttle)
        self._rpm_floor = float(cfg.rpm_floor)
        self._setpoint_timeout = float(cfg.setpoint_timeout_s)
        self._clock_step = float(cfg.clock_step_s)

    # -- inputs ----------------------------------------------------------------------------

    def reading(self, r: EscReading) -> list[Action]:
        """One ESC reading: assessed, recorded, judged. Returns the commands to carry out."""
        self._seen(r.t)
        self._bus(r.t)
        self._esc(r.t)
        self.stats.readings += 1
        if self.recorder is not None:
            self.recorder.reading(r)
        try:
            a = self.pipeline.push(r)
        except InputError as exc:  # an ESC the mapping lets through but the model has no motor for
            self._rejected("reading", exc)
            return []
        return self._assessed(a)

    def sample(self, s: MotorSample, error_count: int | None = None) -> list[Action]:
        """One reading already paired with its set-point (a CSV recording's row, in replay):
        as :meth:`reading`, but not recorded (the input log holds what a live run receives)."""
        self._seen(s.t)
        self._bus(s.t)
        self._esc(s.t)
        self.stats.readings += 1
        try:
            a = self.pipeline.push(s, error_count=error_count)
        except InputError as exc:
            self._rejected("reading", exc)
            return []
        return self._assessed(a)

    def setpoint(self, sp: Setpoint, source: str) -> list[Action]:
        """One throttle command from ``source`` (``raw_command`` or ``mavlink``)."""
        self._seen(sp.t)
        if source == "raw_command":
            self._bus(sp.t)
        if self.source is None and source == "raw_command":
            self._choose("raw_command", sp.t, "an esc.RawCommand arrived")
        if source != self.source:
            self.stats.ignored_setpoints += 1
            return []
        self.stats.setpoints += 1
        if self.recorder is not None:
            self.recorder.setpoint(sp)
        try:
            events = self.pipeline.push_setpoint(sp, timeouts=source == "raw_command")
        except InputError as exc:
            self._rejected("set-point", exc)
            return []
        if not events:
            return []
        for e in events:
            self._event(e)
        return [] if self.stage is None else self._handle(self.stage.events(sp.t, events))

    def block(self, inputs: NDArray[np.void], source: str = "raw_command") -> list[Action]:
        """A stretch of readings, paired samples and set-points of ``source`` (``INPUT_DTYPE``
        records, no tick or vehicle state among them) decided at once: exactly what
        :meth:`reading`, :meth:`sample` and :meth:`setpoint` one at a time would do
        (:mod:`companion.core.session_block`). Returns the commands to carry out."""
        return take_block(self, inputs, source)

    def decided(
        self,
        inputs: NDArray[np.void],
        result: RunResult,
        *,
        ignored_setpoints: int = 0,
        source_t: NDArray[np.float64] | None = None,
        power_pct: NDArray[np.int32] | None = None,
    ) -> list[Action]:
        """A stretch the live intake has already decided as each input arrived
        (:func:`companion.core.session_block.take_decided`). Returns the commands to carry
        out."""
        return take_decided(
            self,
            inputs,
            result,
            ignored_setpoints=ignored_setpoints,
            source_t=source_t,
            power_pct=power_pct,
        )

    def source_chosen(self, source: str, t: float, why: str) -> None:
        """The throttle source another part chose (the live intake takes the first
        esc.RawCommand under ``auto``): logged and recorded once, as the session's own."""
        if self.source is None:
            self._choose(source, t, why)

    def overload(self, t: float, active: bool, lag: float, limit: float, resume_s: float) -> None:
        """The live intake's overload state changed at ``t`` (bus time): while ``active`` it
        drops stale frames and decides nothing (an ``overloaded`` event, not monitoring);
        when it ends the windows start again on fresh data, and for ``resume_s`` no motor's
        silence is judged (its first fresh reading may be a few ms behind the others)."""
        if active and not self._intake_overloaded:
            self._intake_overloaded = True
            self._event(Event(t, -1, "overloaded", "", float(lag), float(limit)))
        elif not active and self._intake_overloaded:
            self._intake_overloaded = False
            self._resume_until = max(self._resume_until, t + resume_s)
        self._overload_state()

    def _overload_state(self) -> None:
        if self._intake_overloaded or self._loop_overloaded:
            self.not_monitoring = "overloaded"
        elif self.not_monitoring == "overloaded":
            self.not_monitoring = ""

    def outputs(self, t: float, throttles: Sequence[float]) -> list[Action]:
        """PX4's actuator outputs, already mapped to [0, 1] per motor (NaN: no channel)."""
        actions: list[Action] = []
        for motor, u in enumerate(throttles[: self.n_motors]):
            if math.isfinite(u):
                actions += self.setpoint(Setpoint(t, motor, float(u), t), "mavlink")
        return actions

    def vehicle(self, s: VehicleState) -> list[Action]:
        """The flight controller's state (armed, in air, height)."""
        self.vehicle_state = s
        if self.recorder is not None:
            self.recorder.vehicle(s)
        return [] if self.stage is None else self._handle(self.stage.vehicle(s))

    def link_event(self, e: Event) -> None:
        """An event from the MAVLink link (its source changed or was confirmed): logged,
        recorded, published and, as its kind says, on the pilot's screen like the detector's.
        Not a trigger: the vehicle state it makes stale blocks every action by itself."""
        self._event(e)

    def tick(self, t: float, loop_lag: float = 0.0) -> list[Action]:
        """Periodic, a few times a second: the throttle source's choice, the telemetry
        timeouts of silent ESCs and the response stage's retries.

        ``loop_lag``: how late this tick ran (s; the shell measures it: the tick due at
        ``t - loop_lag``), kept in :attr:`lag`. One ESC's silence is judged on the bus's
        clock (:attr:`t_bus`, the newest reading or RawCommand stamp), so a tick after a stall,
        before the queued frames are read, finds no silence. Silence of the whole bus on the
        loop's clock is a common cause (``bus_silent``), and only when the loop kept time
        meanwhile; a late loop is ``service_stall``. Neither is a motor's silence."""
        if self.t_start is None:
            self.t_start = t
        if self.source is None and t - self.t_start >= self.auto_wait_s:
            self._choose("mavlink", t, f"no esc.RawCommand within {self.auto_wait_s:g} s")
        self.lag.add(t, loop_lag)
        now = max(t, self.t_newest)
        events = self._loop_overload(t, loop_lag)
        if self._intake_overloaded or self.t_bus < self._resume_until:
            # the intake decides nothing while overloaded: no silence is a motor's or the bus'
            return self._tick_actions(now, self._finish_tick(now, events))
        events += self._silence(t, loop_lag)
        self._overload_state()
        judge = self.t_bus if self.t_bus > -math.inf else now
        limit = float(self.pipeline.config.telemetry_timeout_s)
        if self.not_monitoring == "bus_silent" and self.t_bus <= self.t_esc + limit:
            judge = now  # nothing at all on the bus: every motor's silence is real (and common)
        events += self.pipeline.tick(judge)
        return self._tick_actions(now, self._finish_tick(now, events))

    def _finish_tick(self, now: float, events: list[Event]) -> list[Event]:
        for e in events:
            self._event(e)
        if self._statustext is not None:
            self._statustext.tick(now)
        return events

    def _tick_actions(self, now: float, events: list[Event]) -> list[Action]:
        if self.stage is None:
            return []
        actions = self._handle(self.stage.events(now, events)) if events else []
        return actions + self._handle(self.stage.tick(now))

    def _loop_overload(self, t: float, loop_lag: float) -> list[Event]:
        """The loop's own lag beyond ``lag_limit_s`` (and within the telemetry timeout, past
        which it is a ``service_stall``): the service is behind, ``overloaded``, once per
        spell."""
        limit = float(self.pipeline.config.telemetry_timeout_s)
        late = self.lag_limit_s < loop_lag <= limit
        out = []
        if late and not self._loop_overloaded:
            out.append(Event(t, -1, "overloaded", "", float(loop_lag), self.lag_limit_s))
        self._loop_overloaded = late
        self._overload_state()
        return out

    def _silence(self, t: float, loop_lag: float) -> list[Event]:
        """The common-cause blind spells at the tick ``t`` (the loop's clock): the service's
        own stall, or every ESC silent on a loop that kept time (module docstring of
        :mod:`companion.util.looplag`)."""
        limit = float(self.pipeline.config.telemetry_timeout_s)
        out: list[Event] = []
        if loop_lag > limit:
            self.stats.service_stalls += 1
            self.not_monitoring = "service_stall"
            out.append(Event(t, -1, "service_stall", "", float(loop_lag), limit))
        start = self.t_start if self.t_start is not None else t
        esc = self.t_esc if self.t_esc > -math.inf else start
        # on the bus's clock while RawCommand still flows (every ESC silent on a live bus),
        # else on the loop's (nothing at all on the bus)
        silence = max(self.t_bus, t if self.t_bus <= esc + limit else -math.inf) - esc
        if silence <= limit:
            if self.not_monitoring and loop_lag <= limit:
                self.not_monitoring = ""
            return out
        if self.lag.worst_since(esc) + limit >= silence:
            # the loop itself was blind for about as long: the frames are queued, not missing
            if not self.not_monitoring:
                self.not_monitoring = "service_stall"
            return out
        if self._silent_since != esc:
            self._silent_since = esc
            self.stats.bus_silences += 1
            out.append(Event(t, -1, "bus_silent", "", silence, limit))
        self.not_monitoring = "bus_silent"
        return out

    def _esc(self, t: float) -> None:
        if t > self.t_esc:
            self.t_esc = t
        elif t < self.t_esc - self._clock_step:
            self._stepped_back(t)

    def _bus(self, t: float) -> None:
        if t > self.t_bus:
            self.t_bus = t
        elif t < self.t_bus - self._clock_step:
            self._stepped_back(t)

    def _stepped_back(self, t: float) -> None:
        """The records' own clock stepped back (a log's stamps, in replay; the live readers
        restamp on a monotonic clock): the bus's clocks follow, as the engine re-anchors its
        time, so the step is no silence of the bus or of any ESC."""
        self.t_bus = self.t_esc = self.t_newest = t
        self._silent_since = -math.inf

    @property
    def statustext_peak(self) -> dict[str, int]:
        """Kind -> the most state STATUSTEXTs of that kind sent within any second (faults and
        actions are not limited and not counted here)."""
        return {} if self._statustext is None else dict(self._statustext.peak)

    def outcome(self, t: float, action: Action, result: str, detail: str = "") -> list[Action]:
        """What became of a command the shell sent (or did not: ``not_connected``)."""
        if self.recorder is not None:
            self.recorder.record(
                "command_result",
                t,
                kind=action.kind,
                attempt=action.attempt,
                result=result,
                detail=detail,
            )
        if self._log is not None:
            self._log.log(
                logging.INFO if result == "accepted" else logging.WARNING,
                "command %s attempt %d: %s",
                action.kind,
                action.attempt,
                result,
                extra={
                    "fields": {
                        "kind": action.kind,
                        "attempt": action.attempt,
                        "result": result,
                        "detail": detail,
                    }
                },
            )
        if self._publish_event is not None and self._action_payload is not None:
            self._publish_event(self._action_payload(action, result, detail))
        if self.stage is None:
            return []
        return self._handle(self.stage.outcome(t, action, result, detail))

    def internal_error(self, where: str, exc: BaseException) -> None:
        """A bug in a stage: counted, logged once per kind, published in the status; the
        service goes on (a crash would leave the aircraft with no monitor at all)."""
        self.stats.internal_errors += 1
        text = f"{where}: {type(exc).__name__}: {exc}"
        if text != self.stats.last_internal_error and self._log is not None:
            self._log.error("internal error in %s", where, exc_info=exc)
        self.stats.last_internal_error = text

    def motor_payloads(
        self, watched: Sequence[Watched], *, vehicle: str, reader: str = "mqtt"
    ) -> list[tuple[int, dict[str, Any]]]:
        """Each assessed motor's ``motor/<i>`` payload: its newest assessment with the
        extremes of every assessment since ``reader``'s previous call (which starts its next
        interval), so that no excursion between two payloads is lost (docs/mqtt.md). The
        first call of a reader starts its intervals: its payloads carry no extremes yet."""
        interval = self.peaks.get(reader)
        if interval is None:
            interval = self.peaks[reader] = IntervalPeaks(self.n_motors)
        out = []
        for a in self.latest:
            if a is not None:
                peaks = interval.take(a.motor)
                out.append((a.motor, motor_payload(a, watched, vehicle=vehicle, peaks=peaks)))
        return out

    # -- helpers ---------------------------------------------------------------------------

    def _seen(self, t: float) -> None:
        if self.t_start is None:
            self.t_start = t
        if t > self.t_newest:
            self.t_newest = t
        elif t < self.t_newest - self._clock_step:
            self._stepped_back(t)

    def _rejected(self, what: str, exc: InputError) -> None:
        self.stats.rejected += 1
        if self._log is not None:
            self._log.debug("%s rejected: %s", what, exc)

    def _assessed(self, a: Assessment, *, recorded: bool = False) -> list[Action]:
        """An assessment counted (the status' monitored fraction, by the detector's own rule
        of a motor to be watched: its throttle at or above idle or, without a set-point
        within the calibration's timeout, its rpm at least the calibration's floor), kept,
        recorded (unless its block was: ``recorded``) and told; its events; then the stage."""
        u, m = a.throttle, a.motor
        lost = command_lost(u, a.setpoint_age, self._setpoint_timeout)
        if spinning(u, a.measured[0], lost, self.idle, self._rpm_floor):
            self.stats.spinning_samples[m] += 1
            if a.state in DECIDING_STATES:
                self.stats.deciding_samples[m] += 1
        self.latest[m] = a
        for peaks in self.peaks.values():  # usually one
            peaks.add(a)
        if self.recorder is not None and not recorded:
            self.recorder.assessment(a)
        if self.observer is not None:
            self.observer.assessment(a)
        for e in a.events:
            self._event(e)
        return [] if self.stage is None else self._handle(self.stage.assess(a))

    def _choose(self, source: str, t: float, why: str) -> None:
        self.source = source
        if self._log is not None:
            self._log.info(
                "throttle source: %s (%s)",
                source,
                why,
                extra={"fields": {"source": source, "why": why}},
            )
        if self.recorder is not None:
            self.recorder.record("throttle_source", t, source=source, why=why)

    def _event(self, e: Event) -> None:
        self.stats.events += 1
        if self.observer is not None:
            self.observer.event(e)
        lg = self._log
        if lg is not None:
            lg.warning(
                e.describe(),
                extra={
                    "fields": {
                        "event": e.kind,
                        "motor": e.motor,
                        "signal": e.signal,
                        "reason": e.reason,
                        "t": e.t,
                    }
                },
            )
        if self.recorder is not None:
            self.recorder.record(
                "event",
                e.t,
                kind=e.kind,
                motor=e.motor,
                signal=e.signal,
                value=e.value,
                threshold=e.threshold,
                reason=e.reason,
                motors=",".join(map(str, e.motors)),
                signals=",".join(e.signals),
            )
        if self._publish_event is not None and self._event_payload is not None:
            self._publish_event(self._event_payload(e))
        if self._statustext is not None and (
            e.kind in STATUSTEXT_EVENTS or e.reason in STATUSTEXT_REASONS
        ):
            severity = "critical" if e.kind == "fault" else "warning"
            self._statustext.event(e.kind, e.t, e.describe(), e.motor, severity)

    def _handle(self, out: Sequence[Action | Judgement]) -> list[Action]:
        actions: list[Action] = []
        lg = self._log
        for item in out:
            if self.observer is not None:
                self.observer.decision(item)
            text = item.describe()
            if isinstance(item, Action):
                self.stats.actions += 1
                actions.append(item)
                kind = "action"
                first = item.attempt == 1
                # a retry is a line in the log, not another line on the pilot's screen
                if lg is not None:
                    lg.log(
                        logging.CRITICAL if first else logging.WARNING,
                        text,
                        extra={
                            "fields": {"action": item.kind, "attempt": item.attempt, "t": item.t}
                        },
                    )
                if self._statustext is not None and first:
                    self._statustext.urgent(text, "emergency")
            else:
                self.stats.judgements += 1
                kind = "judgement"
                if lg is not None:
                    lg.warning(text, extra={"fields": {"judgement": item.trigger, "t": item.t}})
                if self._statustext is not None and item.trigger == "fault":
                    self._statustext.urgent(text, "critical")
            if self.recorder is not None:
                self.recorder.record(kind, item.t, text=text)
            if self._publish_event is not None and self._action_payload is not None:
                self._publish_event(self._action_payload(item, "decided", ""))
        return actions
