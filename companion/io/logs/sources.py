"""Any log a user can replay, as a :class:`~companion.io.logs.detect.FlightLog`, by content.

:func:`load` detects the format by its first bytes and dispatches: PX4 ULog
(:mod:`companion.io.logs.ulog`), MAVLink tlog (:mod:`companion.io.logs.tlog`), the project's CSV
recording (:mod:`companion.io.logs.recording`) and the service's input log
(:mod:`companion.io.logs.input_log`, replayed record for record in file order so that a replay
reproduces the live run). Every reader's own error is wrapped into a
:class:`~companion.io.logs.detect.LogError` naming the file.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import CompanionError
from companion.io.logs.detect import (
    ESC,
    F64,
    SAMPLE,
    SETPOINT,
    TICK,
    VEHICLE,
    EscTable,
    FlightLog,
    LogError,
    SampleTable,
    SetpointTable,
    describe_span,
    detect_format,
    rate_hz,
    time_order,
    usage_warnings,
)
from companion.telemetry import EscReading, Setpoint, VehicleState

PX4_MOTOR_FUNCTION = 101
"""PX4's output function of motor 1 (``esc[i].actuator_function``; motor k is 101 + k)."""


def load(
    path: str | os.PathLike[str],
    *,
    pwm_min: float = 1000.0,
    pwm_max: float = 2000.0,
    n_motors: int | None = None,
) -> FlightLog:
    """Read any supported log.

    Args:
        pwm_min, pwm_max: raw outputs of throttle 0 and 1 (ULog ``actuator_outputs``, tlog).
        n_motors: take the first ``n_motors`` output channels as the motors.

    Raises:
        LogError: naming the file: missing, of no known format, or unusable.
    """
    p = Path(path)
    fmt = detect_format(p)
    try:
        if fmt == "ulog":
            return _from_ulog(p, pwm_min, pwm_max, n_motors)
        if fmt == "tlog":
            from companion.io.logs.tlog import read_tlog  # noqa: PLC0415 (pymavlink loads slowly)

            return read_tlog(p, pwm_min=pwm_min, pwm_max=pwm_max, n_motors=n_motors)
        if fmt == "csv":
            return _from_csv(p)
        return _from_input_log(p)
    except LogError:
        raise
    except CompanionError as exc:  # RecordingError, InputLogError: already name the file
        raise LogError(str(exc)) from exc


# -- ULog -----------------------------------------------------------------------------------


def _from_ulog(p: Path, pwm_min: float, pwm_max: float, n_motors: int | None) -> FlightLog:
    from companion.io.logs.ulog import ESC_TOPIC, read_ulog  # noqa: PLC0415

    log = read_ulog(p)
    provided: list[str] = []
    warnings: list[str] = []
    # set-points
    setpoints: SetpointTable | None = None
    try:
        th = log.motor_throttle("auto", pwm_min=pwm_min, pwm_max=pwm_max, n_motors=n_motors)
    except LogError as exc:
        warnings.append(f"no throttle set-points: {exc}")
    else:
        k = th.n_motors
        setpoints = SetpointTable(
            np.repeat(th.t, k),
            np.tile(np.arange(k, dtype=np.int64), len(th.t)),
            th.throttle.reshape(-1),
            np.repeat(th.t, k),
        )
        provided.append(
            f"{th.source} (instance {th.instance}): channels {_list(th.channels)} as motors "
            f"0-{k - 1}, {len(th.t)} samples, {rate_hz(th.t):.1f} Hz, {describe_span(th.t)}"
        )
    # ESC telemetry: the instance that reports the most ESCs
    esc: EscTable | None = None
    series = [s for s in (log.esc_status(i) for i in log.instances(ESC_TOPIC)) if s is not None]
    if log.has_topic(ESC_TOPIC) and not series:
        warnings.append(
            f"{ESC_TOPIC} is logged but reports no ESC (esc_count 0 throughout): no telemetry"
        )
    if series:
        s = max(series, key=lambda x: (x.esc_count, len(x.t)))
        if len(series) > 1:
            provided.append(
                f"{ESC_TOPIC}: {len(series)} instances; instance {s.instance} used (most ESCs)"
            )
        slots, motors = _esc_motors(s.actuator_function, s.esc_count)
        cols = []
        for slot, motor in zip(slots, motors, strict=True):
            seen = ~np.isnan(s.rpm[:, slot])
            if not seen.any():
                warnings.append(f"ESC slot {slot} (motor {motor}) never reports")
                continue
            n = int(seen.sum())
            cols.append(
                (
                    s.t[seen], np.full(n, motor, np.int64), s.rpm[seen, slot],
                    s.voltage[seen, slot], s.current[seen, slot], s.temperature[seen, slot],
                    s.error_count[seen, slot], s.t[seen],
                )
            )  # fmt: skip
        if cols:
            # one dtype per column, as EscTable's fields (the tuple's mixed types meet here)
            joined: list[np.ndarray[Any, Any]] = [
                np.concatenate([c[i] for c in cols]) for i in range(8)
            ]
            idx = np.argsort(joined[0], kind="stable")
            esc = EscTable(*(x[idx] for x in joined))
            mapping = "by actuator_function" if s.actuator_function else "ESC i = motor i"
            provided.append(
                f"{ESC_TOPIC} (instance {s.instance}): motors {_list(sorted(set(motors)))} "
                f"({mapping}), {len(s.t)} samples, {rate_hz(s.t):.1f} Hz, {describe_span(s.t)}"
            )
    vehicle = log.vehicle_states()
    if vehicle:
        armed = [v.t for v in vehicle if v.armed]
        air = [v.t for v in vehicle if v.in_air]
        provided.append(
            f"vehicle_status/vehicle_land_detected/vehicle_local_position: {len(vehicle)} "
            f"states, armed {describe_span(np.array(armed)) if armed else 'never'}, in air "
            f"{describe_span(np.array(air)) if air else 'never'}"
        )
        if not armed:
            warnings.append("the vehicle is never armed in this log")
    multicopter = log.multicopter()
    if multicopter is False:
        warnings.append("not a multicopter: the model is for multicopter motors")
    warnings += usage_warnings(setpoints, esc, None)
    if log.truncated:
        warnings.append("truncated: the file is cut short; the data is what came before the cut")
    if log.corrupt:
        warnings.append("corrupt: pyulog skipped corrupt messages")
    if log.has_appended_data:
        provided.append("appended data sections: read")
    parts: list[tuple[int, F64]] = []
    if setpoints is not None:
        parts.append((SETPOINT, setpoints.t))
    if esc is not None:
        parts.append((ESC, esc.t))
    parts.append((VEHICLE, np.array([v.t for v in vehicle], np.float64)))
    return FlightLog(
        path=p, format="ulog", esc=esc, setpoints=setpoints, samples=None,
        vehicle=tuple(vehicle), order=time_order(parts), duration_s=log.duration_s,
        n_motors=_n_motors(esc, setpoints, None), provided=tuple(provided),
        warnings=tuple(warnings), px4=log.px4_verdict(), multicopter=multicopter,
        truncated=log.truncated,
    )  # fmt: skip


def _esc_motors(functions: tuple[int, ...] | None, count: int) -> tuple[list[int], list[int]]:
    """ESC slots that drive motors, and their motors: PX4's ``actuator_function`` where logged
    (101 = motor 0; other functions are servos or unused), else slot i = motor i."""
    if not functions or not any(f >= PX4_MOTOR_FUNCTION for f in functions):
        return list(range(count)), list(range(count))
    pairs = [
        (slot, f - PX4_MOTOR_FUNCTION)
        for slot, f in enumerate(functions)
        if PX4_MOTOR_FUNCTION <= f < PX4_MOTOR_FUNCTION + 12
    ]
    return [s for s, _ in pairs], [m for _, m in pairs]


# -- CSV ------------------------------------------------------------------------------------


def _from_csv(p: Path) -> FlightLog:
    from companion.io.logs.recording import read_recording  # noqa: PLC0415

    rec = read_recording(p)
    n = len(rec)
    age = rec["setpoint_age"] if "setpoint_age" in rec else np.zeros(n)
    samples = SampleTable(
        rec["t"].astype(np.float64), rec["motor"].astype(np.int64), rec["throttle"],
        rec["rpm"], rec["voltage"], rec["current"], rec["temperature"],
        rec["error_count"].astype(np.int64), np.asarray(age, np.float64),
    )  # fmt: skip
    provided = []
    if n:
        rates = [
            r for m in rec.motors if math.isfinite(r := rate_hz(samples.t[samples.motor == m]))
        ]
        rate = f"{float(np.median(rates)):.1f} Hz" if rates else "no rate (one sample)"
        provided.append(
            f"CSV recording: motors {_list(list(rec.motors))}, {n} samples, "
            f"{rate} per motor, {describe_span(samples.t)}"
        )
    source = rec.metadata.get("source")
    if source is not None:
        provided.append(f"source: {source}")
    warnings = usage_warnings(None, None, samples)
    if rec.skipped:
        warnings.append("a torn last line was dropped (the recorder stopped while writing)")
    order = (np.full(n, SAMPLE, np.int8), np.arange(n, dtype=np.int64))
    span = float(np.ptp(samples.t)) if n else 0.0
    return FlightLog(
        path=p, format="csv", esc=None, setpoints=None, samples=samples, vehicle=(),
        order=order, duration_s=span, n_motors=_n_motors(None, None, samples),
        provided=tuple(provided), warnings=tuple(warnings), truncated=rec.skipped > 0,
    )  # fmt: skip


# -- the service's input log ---------------------------------------------------------------


def _from_input_log(p: Path) -> FlightLog:
    from companion.io.logs.input_log import read_input_log  # noqa: PLC0415

    readings: list[EscReading] = []
    sps: list[Setpoint] = []
    vehicle: list[VehicleState] = []
    ticks: list[float] = []
    kinds: list[int] = []
    rows: list[int] = []
    other = 0
    with read_input_log(p) as reader:
        for rec in reader:
            if isinstance(rec, EscReading):
                kinds.append(ESC)
                rows.append(len(readings))
                readings.append(rec)
            elif isinstance(rec, Setpoint):
                kinds.append(SETPOINT)
                rows.append(len(sps))
                sps.append(rec)
            elif isinstance(rec, VehicleState):
                kinds.append(VEHICLE)
                rows.append(len(vehicle))
                vehicle.append(rec)
            elif rec.kind == "tick":
                kinds.append(TICK)
                rows.append(len(ticks))
                ticks.append(rec.t)
            else:
                other += 1
        skipped = reader.skipped
    esc = (
        EscTable(
            np.array([r.t for r in readings]), np.array([r.motor for r in readings], np.int64),
            np.array([r.rpm for r in readings]), np.array([r.voltage for r in readings]),
            np.array([r.current for r in readings]), np.array([r.temperature for r in readings]),
            np.array([r.error_count for r in readings], np.int64),
            np.array([r.source_t for r in readings]),
        )
        if readings
        else None
    )  # fmt: skip
    setpoints = (
        SetpointTable(
            np.array([s.t for s in sps]), np.array([s.motor for s in sps], np.int64),
            np.array([s.throttle for s in sps]), np.array([s.source_t for s in sps]),
        )
        if sps
        else None
    )  # fmt: skip
    provided = [
        f"input log: {len(readings)} ESC readings, {len(sps)} set-points, {len(vehicle)} vehicle "
        f"states, {len(ticks)} ticks, {other} other records, replayed in file order"
    ]
    warnings = usage_warnings(setpoints, esc, None)
    if skipped:
        warnings.append("a torn last line or chunk was dropped (the service stopped while writing)")
    times = [x.t for x in (esc, setpoints) if x is not None]
    duration = (
        max(float(t.max()) for t in times) - min(float(t.min()) for t in times) if times else 0.0
    )
    return FlightLog(
        path=p, format="input_log", esc=esc, setpoints=setpoints, samples=None,
        vehicle=tuple(vehicle), order=(np.array(kinds, np.int8), np.array(rows, np.int64)),
        duration_s=duration if math.isfinite(duration) else 0.0,
        n_motors=_n_motors(esc, setpoints, None), provided=tuple(provided),
        warnings=tuple(warnings), truncated=skipped > 0, ticks=np.array(ticks, np.float64),
    )  # fmt: skip


def _n_motors(esc: EscTable | None, sp: SetpointTable | None, s: SampleTable | None) -> int:
    tops = [int(x.motor.max()) + 1 for x in (esc, sp, s) if x is not None and len(x)]
    return max(tops, default=0)


def _list(values: list[int] | tuple[int, ...]) -> str:
    v = list(values)
    if len(v) > 2 and v == list(range(v[0], v[-1] + 1)):
        return f"{v[0]}-{v[-1]}"
    return ", ".join(map(str, v))
