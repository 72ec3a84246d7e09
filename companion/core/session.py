"""The service's synchronous middle: records in, the Pipeline and the response stage, and what
the asyncio shell must carry out (commands) or tell (recorder, ground station, STATUSTEXT).

No I/O and no clock of its own: every time comes with the records (the CAN reader and the
MAVLink adapter stamp them on the service's one monotonic clock). The shell
(:mod:`companion.service.app`) calls it from the event loop, one record at a time, and the
sinks it is given are non-blocking (the recorder writes a line, the publisher appends to a
bounded outbox). So a test, the demo and replay can drive it in virtual time and get the
decisions the live service would have made.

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
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

from companion.detect.config import DECIDING_STATES
from companion.detect.stream import Assessment, Event, Pipeline
from companion.errors import InputError
from companion.respond.stage import Action, Judgement, ResponseStage
from companion.telemetry import EscReading, Setpoint, VehicleState

SOURCES: Final = ("auto", "raw_command", "mavlink")
SPINNING_RPM: Final = 1000.0
"""A motor without a usable set-point counts as spinning above this (the Pipeline's rule)."""
STATUSTEXT_EVENTS: Final = frozenset(
    {"fault", "telemetry_lost", "not_monitoring", "common_cause", "time_step", "rate_too_low"}
)
"""Events worth a line on the pilot's screen (QGroundControl shows STATUSTEXT); warnings and
the rest go to the log, the recorder and MQTT only."""

log = logging.getLogger("companion.service")


class Recorder(Protocol):
    """What the core asks of the flight recorder
    (:class:`companion.service.recorder.FlightRecorder`)."""

    def reading(self, r: EscReading) -> None: ...
    def setpoint(self, sp: Setpoint) -> None: ...
    def vehicle(self, s: VehicleState) -> None: ...
    def assessment(self, a: Assessment, *, label: str = "") -> None: ...
    def record(self, kind: str, t: float, /, **fields: str | float | int | bool | None) -> None: ...


class Publisher(Protocol):
    """What the core asks of the ground-station link
    (:class:`companion.io.mqtt.publisher.MqttPublisher`)."""

    def publish_event(self, payload: dict[str, Any]) -> None: ...


@dataclass
class CoreStats:
    """Counts since the start (the status payload's health)."""

    readings: int = 0
    setpoints: int = 0
    ignored_setpoints: int = 0
    rejected: int = 0
    internal_errors: int = 0
    last_internal_error: str = ""
    events: int = 0
    actions: int = 0
    judgements: int = 0
    spinning_samples: list[int] = field(default_factory=list)
    deciding_samples: list[int] = field(default_factory=list)

    def monitored_fraction(self) -> float | None:
        """Share of the spinning motor-samples in a deciding state (None before any spin)."""
        spinning = sum(self.spinning_samples)
        return None if spinning == 0 else sum(self.deciding_samples) / spinning


class ServiceCore:
    """Pipeline + response stage + the sinks, for one power-on.

    Args:
        pipeline: the detector (the shipped model and calibration, or the params').
        stage: the response stage.
        source: the throttle source (:data:`SOURCES`).
        auto_wait_s: ``auto``'s listening time for RawCommand (s).
        recorder: the flight recorder, or None.
        publish_event: a non-blocking callable taking an MQTT event payload, or None.
        statustext: a non-blocking callable (text, severity) for the pilot's screen, or None.
        event_payload: an Event's MQTT payload (:func:`companion.core.payloads.event`).
        action_payload: (action or judgement, result, detail) -> its MQTT payload.
    """

    def __init__(
        self,
        pipeline: Pipeline,
        stage: ResponseStage,
        *,
        source: str = "auto",
        auto_wait_s: float = 2.0,
        recorder: Recorder | None = None,
        publish_event: Callable[[dict[str, Any]], None] | None = None,
        statustext: Callable[[str, str], None] | None = None,
        event_payload: Callable[[Event], dict[str, Any]] | None = None,
        action_payload: Callable[[Action | Judgement, str, str], dict[str, Any]] | None = None,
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
        self._statustext = statustext
        self._event_payload = event_payload
        self._action_payload = action_payload
        self.stats = CoreStats(
            spinning_samples=[0] * self.n_motors, deciding_samples=[0] * self.n_motors
        )
        self.t_start: float | None = None
        self.t_newest = -math.inf
        self.latest: list[Assessment | None] = [None] * self.n_motors
        """The newest assessment of each motor (the motor/<i> topic publishes these)."""
        self.vehicle_state: VehicleState | None = None
        self.idle = float(pipeline.config.idle_throttle)

    # -- inputs ----------------------------------------------------------------------------

    def reading(self, r: EscReading) -> list[Action]:
        """One ESC reading: assessed, recorded, judged. Returns the commands to carry out."""
        self._seen(r.t)
        self.stats.readings += 1
        if self.recorder is not None:
            self.recorder.reading(r)
        try:
            a = self.pipeline.push(r)
        except InputError as exc:  # an ESC the mapping lets through but the model has no motor for
            self.stats.rejected += 1
            log.debug("reading rejected: %s", exc)
            return []
        self._count(a)
        self.latest[a.motor] = a
        if self.recorder is not None:
            self.recorder.assessment(a)
        for e in a.events:
            self._event(e)
        return self._handle(self.stage.assess(a))

    def setpoint(self, sp: Setpoint, source: str) -> list[Action]:
        """One throttle command from ``source`` (``raw_command`` or ``mavlink``)."""
        self._seen(sp.t)
        if self.source is None and source == "raw_command":
            self._choose("raw_command", sp.t, "an esc.RawCommand arrived")
        if source != self.source:
            self.stats.ignored_setpoints += 1
            return []
        self.stats.setpoints += 1
        if self.recorder is not None:
            self.recorder.setpoint(sp)
        try:
            events = self.pipeline.push_setpoint(sp)
        except InputError as exc:
            self.stats.rejected += 1
            log.debug("set-point rejected: %s", exc)
            return []
        for e in events:
            self._event(e)
        return self._handle(self.stage.events(sp.t, events)) if events else []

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
        return self._handle(self.stage.vehicle(s))

    def tick(self, t: float) -> list[Action]:
        """Periodic, a few times a second: the throttle source's choice, the telemetry
        timeouts of silent ESCs (at the newest time seen from any source, or ``t`` if later)
        and the response stage's retries."""
        if self.t_start is None:
            self.t_start = t
        if self.source is None and t - self.t_start >= self.auto_wait_s:
            self._choose("mavlink", t, f"no esc.RawCommand within {self.auto_wait_s:g} s")
        now = max(t, self.t_newest)
        events = self.pipeline.tick(now)
        for e in events:
            self._event(e)
        actions = self._handle(self.stage.events(now, events)) if events else []
        return actions + self._handle(self.stage.tick(now))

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
        level = logging.INFO if result == "accepted" else logging.WARNING
        log.log(
            level,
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
        return self._handle(self.stage.outcome(t, action, result, detail))

    def internal_error(self, where: str, exc: BaseException) -> None:
        """A bug in a stage: counted, logged once per kind, published in the status; the
        service goes on (a crash would leave the aircraft with no monitor at all)."""
        self.stats.internal_errors += 1
        text = f"{where}: {type(exc).__name__}: {exc}"
        if text != self.stats.last_internal_error:
            log.error("internal error in %s", where, exc_info=exc)
        self.stats.last_internal_error = text

    # -- helpers ---------------------------------------------------------------------------

    def _seen(self, t: float) -> None:
        if self.t_start is None:
            self.t_start = t
        self.t_newest = max(self.t_newest, t)

    def _choose(self, source: str, t: float, why: str) -> None:
        self.source = source
        log.info(
            "throttle source: %s (%s)",
            source,
            why,
            extra={"fields": {"source": source, "why": why}},
        )
        if self.recorder is not None:
            self.recorder.record("throttle_source", t, source=source, why=why)

    def _count(self, a: Assessment) -> None:
        spinning = (math.isfinite(a.throttle) and a.throttle >= self.idle) or (
            not (math.isfinite(a.throttle) and a.setpoint_age < math.inf)
            and a.measured[0] >= SPINNING_RPM
        )
        if spinning:
            self.stats.spinning_samples[a.motor] += 1
            if a.state in DECIDING_STATES:
                self.stats.deciding_samples[a.motor] += 1

    def _event(self, e: Event) -> None:
        self.stats.events += 1
        text = e.describe()
        log.warning(
            text,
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
        if self._statustext is not None and e.kind in STATUSTEXT_EVENTS:
            self._statustext(text, "critical" if e.kind == "fault" else "warning")

    def _handle(self, out: Sequence[Action | Judgement]) -> list[Action]:
        actions: list[Action] = []
        for item in out:
            text = item.describe()
            if isinstance(item, Action):
                self.stats.actions += 1
                actions.append(item)
                kind = "action"
                first = item.attempt == 1
                # a retry is a line in the log, not another line on the pilot's screen
                log.log(
                    logging.CRITICAL if first else logging.WARNING,
                    text,
                    extra={"fields": {"action": item.kind, "attempt": item.attempt, "t": item.t}},
                )
                if self._statustext is not None and first:
                    self._statustext(text, "emergency")
            else:
                self.stats.judgements += 1
                kind = "judgement"
                log.warning(text, extra={"fields": {"judgement": item.trigger, "t": item.t}})
                if self._statustext is not None and item.trigger == "fault":
                    self._statustext(text, "critical")
            if self.recorder is not None:
                self.recorder.record(kind, item.t, text=text)
            if self._publish_event is not None and self._action_payload is not None:
                self._publish_event(self._action_payload(item, "decided", ""))
        return actions
