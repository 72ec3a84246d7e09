"""Typed, versioned MQTT payloads (docs/mqtt.md; one JSON Schema each in docs/schemas/).

Every payload is a plain dict that :class:`companion.io.mqtt.publisher.MqttPublisher` sends as
JSON, with
the same envelope: ``schema`` (``companion.<kind>/<version>``: a consumer checks it before
reading anything else), ``vehicle``, ``t`` (s, the service's monotonic clock, the one the
readings and the events are stamped on) and ``time`` (UTC ISO 8601 wall clock, for people and
for lining up with other logs). Values that are unknown are ``null`` (never NaN: MQTT consumers
are JSON parsers), so the builders turn NaN and infinities into None.

A change that removes or retypes a field bumps the kind's version; adding an optional field
does not (the schemas allow additional properties for that reason).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import cache
from importlib import metadata
from typing import TYPE_CHECKING, Any, Final

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # types only: building a payload needs none of these modules loaded
    from companion.detect.assessment import Assessment, Event
    from companion.detect.calibration import Calibration
    from companion.respond.stage import Action, Judgement
    from companion.telemetry import SourceStats, VehicleState


VERSIONS: Final[Mapping[str, int]] = {
    "status": 1,
    "motor": 1,
    "event": 1,
    "action": 1,
    "judgement": 1,
}
"""The current version of each payload kind (``schema`` is ``companion.<kind>/<version>``)."""

SEVERITY: Final[Mapping[str, str]] = {
    "fault": "critical",
    "common_cause": "critical",
    "warning": "warning",
    "telemetry_lost": "warning",
    "sensor_invalid": "warning",
    "command_lost": "warning",
    "not_monitoring": "warning",
    "rate_too_low": "warning",
    "out_of_envelope": "info",
    "envelope_asymmetry": "info",
    "node_changed": "warning",
    "rate_mismatch": "info",
    "time_step": "info",
    "vehicle_source_changed": "warning",
    "vehicle_source_confirmed": "warning",
    "bus_silent": "warning",
    "service_stall": "warning",
    "overloaded": "warning",
}
"""How loud a ground station should be about an event kind (``info`` for any other)."""

QUANTITIES: Final = ("rpm", "voltage_v", "current_a", "temperature_c")
"""Field names of measured/predicted quadruples: rpm, V, A, degC (the Assessment's order)."""
ERRORS: Final = ("E_rpm", "E_P", "E_T")


def num(x: float | None) -> float | None:
    """A float for JSON: None for None, NaN or an infinity."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


@cache
def service_version() -> str:
    """The installed companion package's version ("unknown" when run from a bare tree)."""
    try:
        return metadata.version("companion")
    except metadata.PackageNotFoundError:
        return "unknown"


def wall_time(now: datetime | None = None) -> str:
    """UTC ISO 8601 with milliseconds and a ``Z``: ``2026-12-01T10:00:00.123Z``."""
    when = now if now is not None else datetime.now(UTC)
    return when.astimezone(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def envelope(kind: str, vehicle: str, t: float, now: datetime | None = None) -> dict[str, Any]:
    """The fields every payload starts with."""
    return {
        "schema": f"companion.{kind}/{VERSIONS[kind]}",
        "vehicle": vehicle,
        "t": num(t),
        "time": wall_time(now),
    }


# -- status --------------------------------------------------------------------------------


def status(
    *,
    vehicle: str,
    t: float,
    states: Sequence[str],
    reasons: Sequence[str] | None = None,
    policy: str,
    dry_run: bool,
    throttle_source: str,
    vehicle_state: VehicleState | None = None,
    vehicle_state_stale: bool = False,
    latched_action: str | None = None,
    latched_acknowledged: bool = False,
    loop_lag_ms: float | None = None,
    loop_lag_max_ms: float | None = None,
    reader: SourceStats | None = None,
    internal_errors: int = 0,
    cpu_percent: float | None = None,
    rss_mb: float | None = None,
    monitored_fraction: float | None = None,
    mqtt: Mapping[str, Any] | None = None,
    mavlink: Mapping[str, Any] | None = None,
    recorder: Mapping[str, Any] | None = None,
    previous_faults: Sequence[Mapping[str, Any]] = (),
    not_monitoring: str = "",
    version: str | None = None,
    now: datetime | None = None,
) -> dict[str, Any]:
    """``companion/<vehicle>/status`` (retained, 1-2 Hz).

    Args:
        vehicle: the vehicle id. t: s, monotonic (the service's clock).
        states, reasons: per motor, :data:`companion.kinds.STATES` and the
            ``not_monitoring`` reason (Pipeline.states(), Pipeline.reasons()).
        policy: the response policy's name. dry_run: commands are decided, never sent.
        throttle_source: ``raw_command``, ``actuator_outputs``, ... (the one chosen).
        vehicle_state: the latest from the flight controller (None: none yet); its age is
            ``t - vehicle_state.t``. vehicle_state_stale: the response stage treats it as
            stale (the MAVLink link is down or silent).
        latched_action: the action latched (``land``, ``terminate``, ``parachute``) or None;
            latched_acknowledged: the vehicle acknowledged it.
        loop_lag_ms, loop_lag_max_ms: the event loop's lag, the latest and the worst (ms).
        reader: the CAN reader's counters (queue drops, decoder rejections, internal errors).
        internal_errors: the service's own swallowed exceptions (added to the reader's).
        cpu_percent: of one core, the service process. rss_mb: its resident memory (MiB).
        monitored_fraction: 0..1, of the spinning motor-time spent in a deciding state.
        mqtt, mavlink: link statistics (MqttPublisher.stats, the MAVLink adapter's).
        recorder: the flight recorder's health (``FlightRecorder.health``: ``state`` ok,
            failing or closed, ``reason``, ``file``, ``bytes``, ``dropped``, ...); None when
            the recorder is disabled.
        previous_faults: confirmed faults previous runs withheld under the ``advisory``
            policy and kept on disk (``motors``, ``reason``, ``time``): what a restart must
            not forget (docs/response.md "The advisory record"); [] for none.
        not_monitoring: the whole vehicle's blind spell now, a common cause
            (:data:`companion.kinds.NOT_MONITORING_EVENTS`: ``bus_silent``, ``service_stall``,
            ``overloaded``),
            "" for none: sent as null.
        version: the service's version (default: the installed package's).
        now: the wall clock (default: now).
    """
    reasons = list(reasons) if reasons is not None else [""] * len(states)
    vs = vehicle_state
    vehicle_part: dict[str, Any] = {
        "known": vs is not None,
        "stale": bool(vehicle_state_stale or vs is None),
        "age_s": num(t - vs.t) if vs is not None else None,
        "armed": vs.armed if vs is not None else None,
        "in_air": vs.in_air if vs is not None else None,
        "mode": (vs.mode or None) if vs is not None else None,
        "height_m": num(vs.height_m) if vs is not None else None,
        "height_source": (vs.height_source or None) if vs is not None else None,
        "vertical_speed_m_s": num(vs.vertical_speed_m_s) if vs is not None else None,
    }
    can = _can(reader)
    return {
        **envelope("status", vehicle, t, now),
        "version": version or service_version(),
        "policy": policy,
        "dry_run": bool(dry_run),
        "throttle_source": throttle_source,
        "vehicle_state": vehicle_part,
        "motors": [
            {"motor": i, "state": s, "reason": r or None}
            for i, (s, r) in enumerate(zip(states, reasons, strict=True))
        ],
        "latched_action": (
            {"kind": latched_action, "acknowledged": bool(latched_acknowledged)}
            if latched_action
            else None
        ),
        "previous_faults": [_previous(f) for f in previous_faults],
        "not_monitoring": not_monitoring or None,
        "health": {
            "loop_lag_ms": num(loop_lag_ms),
            "loop_lag_max_ms": num(loop_lag_max_ms),
            "queue_drops": can["dropped_readings"] + can["dropped_setpoints"],
            "decoder_rejections": sum(can["rejections"].values()),
            "internal_errors": int(internal_errors) + can["internal_errors"],
            "cpu_percent": num(cpu_percent),
            "rss_mb": num(rss_mb),
            "monitored_fraction": num(monitored_fraction),
            "can": can,
            "mqtt": _link(mqtt),
            "mavlink": _link(mavlink),
            "recorder": _link(recorder),
        },
    }


def _can(reader: SourceStats | None) -> dict[str, Any]:
    """The CAN reader's counters as the status carries them (zeros before any reader)."""
    if reader is None:
        return {
            "frames": 0,
            "readings": 0,
            "setpoints": 0,
            "dropped_readings": 0,
            "dropped_setpoints": 0,
            "rejections": {},
            "internal_errors": 0,
        }
    can: dict[str, Any] = {
        "frames": reader.frames,
        "readings": reader.readings,
        "setpoints": reader.setpoints,
        "dropped_readings": reader.dropped_readings,
        "dropped_setpoints": reader.dropped_setpoints,
        "rejections": {str(k): int(v) for k, v in reader.rejections.items()},
        "internal_errors": reader.internal_errors,
    }
    # the DroneCAN reader's ESC-source checks (another source may have none)
    for key in ("conflicting_readings", "node_changes", "last_conflict"):
        if hasattr(reader, key):
            can[key] = getattr(reader, key)
    return can


def _previous(fault: Mapping[str, Any]) -> dict[str, Any]:
    """One of the status' ``previous_faults``."""
    motors = [int(m) for m in fault["motors"]]
    return {"motors": motors, "reason": str(fault["reason"]), "time": fault.get("time") or None}


def _link(stats: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """A link's counters as JSON (numbers finite or null, everything else as given)."""
    if stats is None:
        return None
    return {
        str(k): num(v) if isinstance(v, float) else v
        for k, v in stats.items()
        if v is None or isinstance(v, bool | int | float | str)
    }


# -- motor ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Watched:
    """One watched statistic as a ground station shows it: the channel's name
    (``source.signal.n_filt``) and its threshold."""

    channel: str
    threshold: float


def watched(calibration: Calibration) -> tuple[Watched, ...]:
    """The calibration's channels and thresholds, in the order of ``Assessment.stats``
    (computed once; :func:`motor` takes the result)."""
    return tuple(Watched(c.name, float(c.threshold)) for c in calibration.channels)


def _quad(q: Sequence[float]) -> dict[str, float | None]:
    return {k: num(v) for k, v in zip(QUANTITIES, q, strict=True)}


@dataclass(frozen=True, slots=True)
class Peaks:
    """One motor's extremes over the assessments since its last motor payload: each
    statistic's largest value and each error's largest magnitude (kept with its sign); NaN
    where every assessment had none."""

    stats: tuple[float, ...]
    errors: tuple[float, float, float]
    samples: int


class IntervalPeaks:
    """Every interval's extreme, so that a 10 Hz motor payload cannot hide a 50 Hz excursion.

    The motor topic carries the newest assessment at most every 0.1 s; a statistic that
    crosses its threshold for a few readings between two payloads (a fault confirmed at 1.03x
    its threshold) would never reach the line on a ground station's plot. The publisher
    :meth:`add` s every assessment and :meth:`take` s a motor's peaks when it builds that
    motor's payload (which starts the next interval).
    """

    def __init__(self, n_motors: int) -> None:
        self._stats: list[list[float] | None] = [None] * n_motors
        self._errors: list[list[float]] = [[math.nan] * len(ERRORS) for _ in range(n_motors)]
        self._samples = [0] * n_motors

    def add(self, a: Assessment) -> None:
        """One assessment into its motor's interval (NaN never replaces a number)."""
        m = a.motor
        if not 0 <= m < len(self._samples):
            return
        peak = self._stats[m]
        if peak is None or len(peak) != len(a.stats):
            peak = self._stats[m] = [math.nan] * len(a.stats)
        for k, v in enumerate(a.stats):
            peak[k] = _nan_max(peak[k], v)
        err = self._errors[m]
        for k, v in enumerate(a.errors):
            if abs(v) > abs(err[k]) or math.isnan(err[k]):
                err[k] = v
        self._samples[m] += 1

    def add_block(self, assessments: NDArray[np.void], stats: NDArray[np.float64]) -> None:
        """Many assessments at once (``ASSESSMENT_DTYPE`` records and their statistics, a
        block's): the same interval peaks as :meth:`add` of each in turn."""
        motor = assessments["motor"]
        for m in np.unique(motor).tolist():
            if not 0 <= m < len(self._samples):
                continue
            rows = motor == m
            s, e = stats[rows], assessments["errors"][rows]
            peak = self._stats[m]
            if peak is None or len(peak) != s.shape[1]:
                peak = [math.nan] * s.shape[1]
            if s.shape[1]:
                self._stats[m] = np.fmax(np.asarray(peak), np.fmax.reduce(s, axis=0)).tolist()
            else:
                self._stats[m] = peak
            err = self._errors[m]
            size = np.abs(e)
            for k in range(e.shape[1]):
                col = size[:, k]
                if np.isnan(col).all():  # add() ends on the last value: NaN
                    if math.isnan(err[k]):
                        err[k] = float(e[-1, k])
                    continue
                top = float(e[int(np.nanargmax(col)), k])  # the first of the largest
                if abs(top) > abs(err[k]) or math.isnan(err[k]):
                    err[k] = top
            self._samples[m] += int(np.count_nonzero(rows))

    def take(self, motor: int) -> Peaks | None:
        """Motor ``motor``'s peaks since the last take, and a new interval (None: nothing)."""
        if not 0 <= motor < len(self._samples) or not self._samples[motor]:
            return None
        peak = self._stats[motor] or []
        err = self._errors[motor]
        out = Peaks(tuple(peak), (err[0], err[1], err[2]), self._samples[motor])
        self._stats[motor] = None
        self._errors[motor] = [math.nan] * len(ERRORS)
        self._samples[motor] = 0
        return out


def _nan_max(a: float, b: float) -> float:
    """The larger of two floats, a NaN counting as missing (NaN only if both are)."""
    if a != a:  # noqa: PLR0124 (NaN test without a call: once per statistic per payload)
        return b
    return a if b != b or a >= b else b  # noqa: PLR0124


def motor(
    a: Assessment,
    channels: Sequence[Watched],
    *,
    vehicle: str,
    now: datetime | None = None,
    peaks: Peaks | None = None,
) -> dict[str, Any]:
    """``companion/<vehicle>/motor/<i>`` (<= 10 Hz): one Assessment.

    Args:
        a: the Pipeline's assessment of one reading (``a.t`` is the payload's ``t``).
        channels: :func:`watched` of the pipeline's calibration (one per ``a.stats``).
        vehicle: the vehicle id. now: the wall clock (default: now).
        peaks: the motor's :meth:`IntervalPeaks.take` since its last payload (it includes
            ``a``): each statistic then carries ``max`` and ``max_over``, and the payload
            ``errors_peak`` (docs/mqtt.md); None: the fields are left out (as before).

    Raises:
        ValueError: ``channels`` does not match ``a.stats`` (a different calibration).
    """
    if len(channels) != len(a.stats):
        raise ValueError(
            f"motor payload: {len(a.stats)} statistics but {len(channels)} watched channels"
        )
    if peaks is not None and len(peaks.stats) != len(a.stats):
        peaks = None  # another calibration's interval: the fields are optional, leave them out
    stats = []
    for k, (w, s) in enumerate(zip(channels, a.stats, strict=True)):
        value = num(s)
        stat: dict[str, Any] = {
            "channel": w.channel,
            "value": value,
            "threshold": num(w.threshold),
            "over": None if value is None else value > w.threshold,
        }
        if peaks is not None:
            # the interval's largest, never below the value shown (``a`` is in the interval)
            top = num(_nan_max(peaks.stats[k], s))
            stat["max"] = top
            stat["max_over"] = None if top is None else top > w.threshold
        stats.append(stat)
    extra: dict[str, Any] = {}
    if peaks is not None:
        extra["errors_peak"] = {k: num(v) for k, v in zip(ERRORS, peaks.errors, strict=True)}
    return {
        **envelope("motor", vehicle, a.t, now),
        "motor": a.motor,
        "state": a.state,
        "reason": a.reason or None,
        "throttle": num(a.throttle),
        "setpoint_age_s": num(a.setpoint_age),
        "measured": _quad(a.measured),
        "predicted": _quad(a.predicted),
        "free_run": _quad(a.free_run),
        "errors": {k: num(v) for k, v in zip(ERRORS, a.errors, strict=True)},
        "stats": stats,
        **extra,
    }


# -- events --------------------------------------------------------------------------------


def event(e: Event, *, vehicle: str, now: datetime | None = None) -> dict[str, Any]:
    """``companion/<vehicle>/event`` (QoS 1): a Pipeline event; ``motor`` is null for a
    vehicle event (``Event.motor`` -1)."""
    return {
        **envelope("event", vehicle, e.t, now),
        "kind": e.kind,
        "severity": SEVERITY.get(e.kind, "info"),
        "motor": e.motor if e.motor >= 0 else None,
        "signal": e.signal or None,
        "value": num(e.value),
        "threshold": num(e.threshold),
        "reason": e.reason or None,
        "motors": list(e.motors),
        "signals": list(e.signals),
        "diagnosis": e.diagnosis or None,
        "thrust_loss_pct": num(e.thrust_loss_pct) if e.diagnosis else None,
        "message": e.describe(),
    }


def action(
    *,
    vehicle: str,
    t: float,
    kind: str,
    reason: str,
    motors: Sequence[int],
    attempt: int,
    result: str,
    trigger: str = "",
    dry_run: bool = False,
    detail: str = "",
    now: datetime | None = None,
) -> dict[str, Any]:
    """An action of the response stage on ``companion/<vehicle>/event`` (QoS 1): decided,
    sent, acknowledged or refused.

    Args:
        t: s, monotonic. kind: ``land``, ``terminate`` or ``parachute``. reason: one line
            (which motor, which signal, which rule). motors: the motors concerned.
        attempt: 1, 2, ... result: ``decided`` (about to be sent, or not at all in a dry
            run), ``accepted``, ``denied``, ``timeout``, ``failed`` or ``not_connected``.
        trigger: the event kind that led to it. dry_run: decided only, never sent.
        detail: more about the result (the vehicle's answer), "" for none.
    """
    return {
        **envelope("action", vehicle, t, now),
        "kind": kind,
        "severity": "critical",
        "reason": reason,
        "motors": [int(m) for m in motors],
        "attempt": int(attempt),
        "result": result,
        "trigger": trigger or None,
        "dry_run": bool(dry_run),
        "detail": detail or None,
        "message": (
            f"{'dry run: would ' if dry_run else ''}{kind} (attempt {attempt}): {result}"
            f"{' - ' + detail if detail else ''}; {reason}"
        ),
    }


def judgement(
    *,
    vehicle: str,
    t: float,
    trigger: str,
    motors: Sequence[int],
    action: str | None,
    blocked_by: Sequence[str],
    reason: str = "",
    now: datetime | None = None,
) -> dict[str, Any]:
    """A decision of the response stage about an alarm, acted on or not, on
    ``companion/<vehicle>/event`` (QoS 1).

    Args:
        trigger: the event kind judged. motors: the motors concerned. action: what it would
            do or did (None: nothing). blocked_by: the interlocks that stopped it (empty:
            none). reason: one line for a person ("" for a generated one).
    """
    blocked = [str(b) for b in blocked_by]
    what = action or "no action"
    message = reason or (
        f"{trigger} on motors {', '.join(map(str, motors)) or '-'}: {what}"
        f"{' blocked by ' + ', '.join(blocked) if blocked else ''}"
    )
    return {
        **envelope("judgement", vehicle, t, now),
        "trigger": trigger,
        "severity": "warning" if action and blocked else "info",
        "motors": [int(m) for m in motors],
        "action": action,
        "blocked_by": blocked,
        "message": message,
    }


def item(item: Action | Judgement, result: str, detail: str, *, vehicle: str) -> dict[str, Any]:
    """The ``event`` payload of a response item: an action attempt (:func:`action`) or a
    judgement (:func:`judgement`); the session's ``action_payload`` in the service and the
    fault-injection campaign."""
    from companion.respond.stage import Action  # noqa: PLC0415  (kept off the import path)

    if isinstance(item, Action):
        return action(
            vehicle=vehicle,
            t=item.t,
            kind=item.kind,
            reason=item.reason,
            motors=item.motors,
            attempt=item.attempt,
            result=result,
            trigger=item.trigger,
            dry_run=item.dry_run,
            detail=detail,
        )
    return judgement(
        vehicle=vehicle,
        t=item.t,
        trigger=item.trigger,
        motors=item.motors,
        action=item.action,
        blocked_by=item.blocked_by,
        reason=item.describe(),
    )
