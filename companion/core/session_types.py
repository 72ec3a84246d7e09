"""The types the session is told through and counts in: what it asks of the flight recorder, of
an observer and of the ground-station link, and its counts (:class:`CoreStats`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.detect.assessment import Assessment, Event
from companion.respond.stage import Action, Judgement
from companion.telemetry import EscReading, Setpoint, VehicleState


class Recorder(Protocol):
    """What the core asks of the flight recorder
    (:class:`companion.service.recorder.FlightRecorder`)."""

    def reading(self, r: EscReading) -> None: ...
    def setpoint(self, sp: Setpoint) -> None: ...
    def vehicle(self, s: VehicleState) -> None: ...
    def assessment(self, a: Assessment, *, label: str = "") -> None: ...
    def record(self, kind: str, t: float, /, **fields: str | float | int | bool | None) -> None: ...
    def block(
        self,
        inputs: NDArray[np.void],
        source_t: NDArray[np.float64],
        power_pct: NDArray[np.int32],
        assessments: NDArray[np.void],
    ) -> None:
        """The live intake's block: its inputs, their stamps and power ratings, the readings'
        assessments (one chunk; docs/recorder.md)."""
        ...


class Observer(Protocol):
    """What a driver that keeps the whole record of a run is told (replay's report): every
    assessment, every event and every decision of the response stage, in order, as they
    happen. The live service has none (the recorder keeps what it needs)."""

    def assessment(self, a: Assessment) -> None: ...
    def event(self, e: Event) -> None: ...
    def decision(self, item: Action | Judgement) -> None: ...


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
    service_stalls: int = 0
    bus_silences: int = 0
    actions: int = 0
    judgements: int = 0
    spinning_samples: list[int] = field(default_factory=list)
    deciding_samples: list[int] = field(default_factory=list)

    def monitored_fraction(self) -> float | None:
        """Share of the spinning motor-samples in a deciding state (None before any spin)."""
        spinning = sum(self.spinning_samples)
        return None if spinning == 0 else sum(self.deciding_samples) / spinning


__all__ = ["CoreStats", "Observer", "Publisher", "Recorder"]
