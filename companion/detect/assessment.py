"""What the streaming detector concludes, as records: an :class:`Assessment` per ESC reading and
an :class:`Event` per alarm state entered, health event or vehicle event
(:mod:`companion.kinds` has their vocabularies).

Apart from :class:`companion.detect.stream.Pipeline`, which makes them, because everything
downstream (the response stage, the service's logs, recorder and payloads, replay's report, the
fleet) reads the records and nothing else of the detector.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.detect.config import STALL

NAN = float("nan")
Quad = tuple[float, float, float, float]
"""rpm, V, A, degC (a reading, or a prediction of one)."""


@dataclass(frozen=True, slots=True)
class Event:
    """A motor entering an alarm state, or a health or vehicle event (DESIGN.md replay report
    ``events``).

    Attributes:
        t: s (the input's own time). motor: index, -1 for a vehicle event
            (:data:`companion.kinds.VEHICLE_EVENTS`). kind: the state entered, or the event's name.
        signal: the channel that crossed its threshold (warning, fault); for the
            ``vehicle_source_*`` events the MAVLink source, "NEW (was OLD)"; else "".
        value, threshold: the statistic and its limit (NaN where there is none); for
            telemetry_lost the silence and the timeout, for rate events the measured reading
            period and the limit it broke, for time_step the step (s) and ``clock_step_s``.
        reason: for ``not_monitoring``, why (:data:`companion.kinds.REASONS`).
        motors, signals: for ``common_cause``, the motors that confirmed and their channels.
        diagnosis, thrust_loss_pct: for ``fault``, which fault and the estimated loss of thrust in
            per cent (NaN where not estimated): :mod:`companion.detect.diagnosis`.
    """

    t: float
    motor: int
    kind: str
    signal: str = ""
    value: float = NAN
    threshold: float = NAN
    reason: str = ""
    motors: tuple[int, ...] = ()
    signals: tuple[str, ...] = ()
    diagnosis: str = ""
    thrust_loss_pct: float = NAN

    def describe(self) -> str:  # noqa: PLR0911 (one sentence per kind)
        """One line for a person (log, STATUSTEXT, the terminal)."""
        who = "vehicle" if self.motor < 0 else f"motor {self.motor}"
        if self.kind == "common_cause":
            return (
                f"common cause: motors {', '.join(map(str, self.motors))} confirmed within "
                f"the window ({', '.join(self.signals)}): a supply, bus or telemetry failure"
            )
        if self.kind == "time_step":
            return f"clock step of {self.value:+.3f} s: time base re-anchored"
        if self.kind == "vehicle_source_changed":
            return f"MAVLink: vehicle heard from {self.signal}: state stale until confirmed"
        if self.kind == "vehicle_source_confirmed":
            return f"MAVLink: vehicle confirmed at {self.signal}"
        what = ""
        if self.diagnosis:
            what = f": {self.diagnosis.replace('_', ' ')}"
            if self.thrust_loss_pct == self.thrust_loss_pct:
                what += f", about {self.thrust_loss_pct:.0f} % thrust lost"
        if self.kind in ("warning", "fault") and self.signal == STALL:
            return (
                f"{who}: {self.kind}: stopped ({self.value:.0f} rpm, below {self.threshold:.0f} "
                f"rpm while commanded to turn){what}"
            )
        if self.kind in ("warning", "fault"):
            return (
                f"{who}: {self.kind} on {self.signal} ({self.value:.3g} > "
                f"{self.threshold:.3g}){what}"
            )
        if self.kind == "not_monitoring":
            return f"{who}: not monitoring ({self.reason.replace('_', ' ')})"
        if self.kind == "telemetry_lost":
            return f"{who}: telemetry lost (silent {self.value:.2f} s)"
        if self.kind == "rate_too_low":
            return (
                f"{who}: readings every {self.value * 1e3:.1f} ms, beyond the model's gap "
                f"limit of {self.threshold * 1e3:.1f} ms: this motor cannot be monitored"
            )
        if self.kind == "rate_mismatch":
            return (
                f"{who}: readings every {self.value * 1e3:.1f} ms, the model was trained at "
                f"{self.threshold * 1e3:.1f} ms"
            )
        if self.kind == "node_changed":
            return (
                f"{who}: its ESC now reports from node {self.value:.0f}, the old node silent "
                "(an ESC rebooted onto a new node id): accepted"
            )
        if self.reason == "conflicting_sources":
            return (
                f"{who}: {self.kind.replace('_', ' ')}: conflicting sources (more than one "
                "DroneCAN node reports its ESC index): not monitored until one remains"
            )
        if self.kind == "bus_silent":
            return (
                f"every ESC silent for {self.value:.2f} s (the bus, the reader or their "
                "supply): not monitoring, not a motor fault"
            )
        if self.kind == "service_stall":
            return (
                f"the service stalled {self.value:.2f} s (nothing read meanwhile): "
                "not monitoring, not a motor fault"
            )
        if self.kind == "overloaded":
            return (
                f"the service is {self.value:.2f} s behind the bus (limit {self.threshold:.2f} s): "
                "stale frames dropped, not monitoring until they are fresh, not a motor fault"
            )
        if self.kind == "envelope_asymmetry":
            return f"{who}: out of the model's envelope while the other motors are inside"
        return f"{who}: {self.kind.replace('_', ' ')}"


@dataclass(frozen=True, slots=True)
class Assessment:
    """What the core concluded from one ESC reading.

    Attributes:
        t: s (the reading's own time). motor: index. state: one of
            :data:`companion.kinds.STATES`.
        throttle: the set-point paired with the reading (NaN if none yet).
        measured: rpm, V, A, degC as read. predicted: the one-step prediction (NaN while
            there is too little history). free_run: the free-running prediction.
        errors: E_rpm, E_P, E_T of the one-step prediction (DESIGN.md; NaN below idle).
        stats: per channel, the statistic compared with its threshold (NaN while undefined).
        events: alarm states entered at this push (this motor's, any other motor whose
            telemetry timed out by this sample's time, and vehicle events).
        reason: why the motor is ``not_monitoring`` ("" in every other state).
        setpoint_age: s, how old the paired set-point was (inf without one).
    """

    t: float
    motor: int
    state: str
    throttle: float
    measured: Quad
    predicted: Quad
    free_run: Quad
    errors: tuple[float, float, float]
    stats: tuple[float, ...]
    events: tuple[Event, ...] = ()
    reason: str = ""
    setpoint_age: float = 0.0
