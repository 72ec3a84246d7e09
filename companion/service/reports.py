"""What :class:`companion.service.app.Service` reports about itself: the MQTT status and action
payloads, the run's summary, the recorder's metadata and the start's log fields. A mixin, so the
shell (app.py) keeps to its tasks; it reads the service's parts by the names declared below."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.core import payloads
from companion.core.payloads import service_version
from companion.respond.stage import Action, Judgement
from companion.service.health import Latencies, rss_mb

if TYPE_CHECKING:
    from companion.config.params import Settings
    from companion.config.response import ResponseSettings
    from companion.core.session import Session
    from companion.detect.stream import Pipeline
    from companion.io.mavlink.link import VehicleLink
    from companion.io.mqtt.publisher import MqttPublisher
    from companion.io.sources import TelemetrySource
    from companion.respond.latch import Latch
    from companion.respond.stage import ResponseStage
    from companion.service.advisory import AdvisoryKeeper
    from companion.service.intake import LiveIntake
    from companion.service.recorder import FlightRecorder
    from companion.telemetry import SourceStats


class ServiceReports:
    """The reporting half of the service (see the module docstring)."""

    settings: Settings
    core: Session
    pipeline: Pipeline
    stage: ResponseStage
    response_settings: ResponseSettings
    previous_latch: Latch | None
    advisory: AdvisoryKeeper
    vehicle_id: str
    model_path: Path
    calibration_path: Path
    recorder: FlightRecorder | None
    publisher: MqttPublisher | None
    link: VehicleLink | None
    reader: TelemetrySource | LiveIntake | None
    _reader_totals: list[SourceStats]
    intake_status: dict[str, Any]
    drains: int
    drain_cpu_s: float
    decision_latency: Latencies
    source_latency: Latencies
    command_latency: Latencies
    loop_lag: Latencies

    def _item_payload(self, item: Action | Judgement, result: str, detail: str) -> dict[str, Any]:
        return payloads.item(item, result, detail, vehicle=self.vehicle_id)

    def reader_stats(self) -> SourceStats | None:
        """The current reader's counts (the last one's after a bus failure)."""
        if self.reader is not None:
            return self.reader.stats()
        return self._reader_totals[-1] if self._reader_totals else None

    def status_payload(self, now: float, cpu_percent: float = math.nan) -> dict[str, Any]:
        state = self.core.vehicle_state
        latch = self.stage.latch
        stats = self.reader_stats()
        lag = self.loop_lag.samples[-1] if self.loop_lag.samples else math.nan
        stale = state is None or now - state.t > self.response_settings.stale_state_s
        return payloads.status(
            vehicle=self.vehicle_id,
            t=now,
            states=self.pipeline.states(),
            reasons=self.pipeline.reasons(),
            policy=self.response_settings.policy,
            dry_run=self.response_settings.dry_run,
            throttle_source=self.core.source or "choosing",
            vehicle_state=state,
            vehicle_state_stale=stale,
            latched_action=None if latch is None else latch.kind,
            latched_acknowledged=False if latch is None else latch.acknowledged,
            loop_lag_ms=None if math.isnan(lag) else lag * 1e3,
            loop_lag_max_ms=self.loop_lag.max * 1e3,
            reader=stats,
            internal_errors=self.core.stats.internal_errors,
            cpu_percent=None if math.isnan(cpu_percent) else cpu_percent,
            rss_mb=rss_mb(),
            monitored_fraction=self.core.stats.monitored_fraction(),
            mqtt=self.publisher.stats if self.publisher is not None else None,
            mavlink=(
                {**self.link.stats, "vehicle_source": self.link.vehicle_source}
                if self.link is not None
                else None
            ),
            recorder=self.recorder.health if self.recorder is not None else None,
            previous_faults=self.advisory.status(),
            not_monitoring=self.core.not_monitoring,
            version=service_version(),
        )

    def summary(self) -> dict[str, float | int | str | None]:
        """Counts and latencies of this run (logged and recorded at the stop; benchmarks)."""
        out: dict[str, float | int | str | None] = {
            "readings": self.core.stats.readings,
            "setpoints": self.core.stats.setpoints,
            "actions": self.core.stats.actions,
            "internal_errors": self.core.stats.internal_errors,
            "rss_mb": round(rss_mb(), 1),
            "cpu_s": round(time.process_time(), 3),
            "monitored_fraction": self.core.stats.monitored_fraction(),
            "reader": self.settings.can.reader,
        }
        if self.drains:
            out["drains"] = self.drains
            out["drain_cpu_s"] = round(self.drain_cpu_s, 3)
        st = self.intake_status  # the C intake's, at its last drain ({} for the Python reader)
        for key in ("overloads", "stale_dropped", "hold_dropped", "ring_dropped", "decided"):
            if key in st:
                out[f"intake_{key}"] = int(st[key])
        if "max_lag_s" in st:
            out["intake_max_lag_ms"] = round(float(st["max_lag_s"]) * 1e3, 3)
        for name, lat in (
            ("decision", self.decision_latency),
            ("source", self.source_latency),
            ("command", self.command_latency),
            ("loop_lag", self.loop_lag),
        ):
            for key, value in lat.summary_ms().items():
                out[f"{name}_{key}"] = value
        return out

    def _metadata(self) -> dict[str, str | float]:
        s = self.settings
        return {
            "source": "companion run",
            "vehicle": s.vehicle.name,
            "model": str(self.model_path),
            "calibration": str(self.calibration_path),
            "params": str(s.path),
            "version": service_version(),
        }

    def _start_fields(self) -> dict[str, str | float | int | bool | None]:
        s = self.settings
        return {
            "version": service_version(),
            "params": str(s.path),
            "policy": self.response_settings.policy,
            "dry_run": self.response_settings.dry_run,
            "throttle_source": s.throttle.source,
            "model_sha256": self.pipeline.calibration.model_sha256,
            "latched": None if self.previous_latch is None else self.previous_latch.kind,
        }
