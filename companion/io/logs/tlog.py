"""A MAVLink telemetry log (``.tlog``, as QGroundControl and MAVProxy write it) as a
:class:`~companion.io.logs.detect.FlightLog`.

A tlog is a sequence of records: an 8-byte big-endian timestamp (microseconds of the recording
computer's wall clock) and one MAVLink 1 or 2 frame, as received. Real logs mix both versions,
hold the ground station's own traffic (system 255) beside the vehicle's, and end wherever the
recorder stopped. This reader frames the bytes itself (so that a corrupt or cut record costs
that record, not the file), checks every frame's CRC with its message's ``crc_extra`` and
decodes the payloads it needs with ``struct``; the lengths and ``crc_extra`` of the standard
messages come from pymavlink's ``common`` dialect, those of ESC_INFO (290) and ESC_STATUS (291),
which pymavlink's wheels lack (shared/NOTES.md), from the upstream definitions below.

What it takes, from the vehicle (the system of the first autopilot HEARTBEAT, component 1):

- ESC_STATUS: rpm, voltage, current of 4 ESCs per message from ``index``; ESC ``i`` drives motor
  ``i`` (MAVLink has no output-function map). Only the first ``count`` ESCs of ESC_INFO count
  (or, without ESC_INFO, the ESCs that ever report a nonzero value);
- ESC_INFO: temperature (cdegC) and error count, carried forward to the ESC_STATUS readings
  after it (PX4 sends it less often; before the first, temperature is NaN and the reading
  invalid);
- ACTUATOR_OUTPUT_STATUS, else SERVO_OUTPUT_RAW: the raw outputs, mapped to throttle as
  ``(x - pwm_min) / (pwm_max - pwm_min)`` clipped to [0, 1] (below ``pwm_min``: stopped, 0);
- HEARTBEAT (armed: ``MAV_MODE_FLAG_SAFETY_ARMED``; the vehicle type), EXTENDED_SYS_STATE (in
  air: landed state in air, taking off or landing), GLOBAL_POSITION_INT (height above home,
  vertical speed).

Time: ``t`` is the record's timestamp minus the first record's, in seconds; the message's own
``time_usec`` (the vehicle's boot clock) is kept as ``source_t`` where it has one.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from companion.io.logs.detect import (
    ESC,
    SETPOINT,
    VEHICLE,
    EscTable,
    FlightLog,
    LogError,
    SetpointTable,
    describe_span,
    rate_hz,
    usage_warnings,
)
from companion.io.logs.px4_outputs import pwm_motor_channels, pwm_throttle
from companion.io.mavlink.state import landed_in_air
from companion.telemetry import VehicleState

HEARTBEAT: Final = 0
GLOBAL_POSITION_INT: Final = 33
SERVO_OUTPUT_RAW: Final = 36
EXTENDED_SYS_STATE: Final = 245
ESC_INFO: Final = 290
ESC_STATUS: Final = 291
ACTUATOR_OUTPUT_STATUS: Final = 375
#: (payload length, crc_extra) of the messages pymavlink 2.4.50's dialects lack (upstream
#: common.xml; ESC_STATUS's 57 and 10 are in shared/NOTES.md).
EXTRA_MESSAGES: Final = {ESC_INFO: (46, 251), ESC_STATUS: (57, 10)}
_ARMED_FLAG: Final = 128
_MAV_TYPE_GCS: Final = 6
_MAV_AUTOPILOT_INVALID: Final = 8
_MULTICOPTER_TYPES: Final = frozenset({2, 3, 13, 14, 15, 29, 35})
_US: Final = 1e-6
_SIGNATURE_LEN: Final = 13
# order codes of the two output messages while collecting (one becomes the set-points)
_AOS: Final = 100
_SERVO: Final = 101


def message_table() -> dict[int, tuple[int, int]]:
    """msgid -> (payload length, crc_extra) for every message this reader can CRC-check:
    pymavlink's ``common`` dialect plus :data:`EXTRA_MESSAGES`."""
    os.environ.setdefault("MAVLINK20", "1")  # pymavlink picks its wire version at import
    from pymavlink.dialects.v20 import common  # noqa: PLC0415

    table = {
        int(mid): (int(cls.unpacker.size), int(cls.crc_extra))
        for mid, cls in common.mavlink_map.items()
    }
    table.update(EXTRA_MESSAGES)
    return table


@dataclass
class FrameStats:
    """What the framer met: frames decoded, bytes skipped to resynchronise, frames whose CRC
    failed, frames of unknown messages, frames of other systems, a cut last record."""

    frames: int = 0
    skipped_bytes: int = 0
    bad_crc: int = 0
    unknown: int = 0
    other_system: int = 0
    backwards: int = 0
    truncated: bool = False
    by_id: dict[int, int] = field(default_factory=dict)


def iter_frames(
    data: bytes, table: dict[int, tuple[int, int]], stats: FrameStats
) -> list[tuple[int, int, int, int, bytes]]:
    """The CRC-checked frames of a tlog's bytes as (stamp_us, msgid, sysid, compid, payload),
    the payload zero-padded to its full length (MAVLink 2 trims trailing zeros).

    A record that does not frame (no magic byte after its timestamp, a failed CRC) is skipped
    byte by byte up to the next plausible record; a frame of a message without a known
    ``crc_extra`` is framed by its length but not decoded (counted ``unknown``).
    """
    from pymavlink.generator.mavcrc import x25crc  # noqa: PLC0415 (pymavlink loads slowly)

    out: list[tuple[int, int, int, int, bytes]] = []
    n = len(data)
    pos = 0
    unpack_stamp = struct.Struct(">Q").unpack_from
    while pos + 9 <= n:
        magic = data[pos + 8]
        if magic == 0xFE:
            hdr = 6
        elif magic == 0xFD:
            hdr = 10
        else:
            pos = _resync(data, pos + 1, stats)
            continue
        if pos + 8 + hdr > n:
            stats.truncated = True
            break
        length = data[pos + 9]
        if hdr == 6:
            sysid, compid, msgid = data[pos + 11], data[pos + 12], data[pos + 13]
            sig = 0
        else:
            if data[pos + 10] & ~0x01:  # an unknown incompatibility flag: not a frame we read
                pos = _resync(data, pos + 1, stats)
                continue
            sig = _SIGNATURE_LEN if data[pos + 10] & 0x01 else 0
            sysid, compid = data[pos + 13], data[pos + 14]
            msgid = data[pos + 15] | data[pos + 16] << 8 | data[pos + 17] << 16
        end = pos + 8 + hdr + length + 2 + sig
        if end > n:
            stats.truncated = True
            break
        known = table.get(msgid)
        if known is None:
            stats.unknown += 1
            pos = end
            continue
        full, extra = known
        body = data[pos + 9 : pos + 8 + hdr + length]
        crc = data[end - sig - 2] | data[end - sig - 1] << 8
        if length > full or x25crc(body + bytes((extra,))).crc != crc:
            stats.bad_crc += 1
            pos = _resync(data, pos + 1, stats)
            continue
        payload = data[pos + 8 + hdr : pos + 8 + hdr + length]
        if length < full:
            payload += bytes(full - length)
        (stamp,) = unpack_stamp(data, pos)
        out.append((stamp, msgid, sysid, compid, payload))
        stats.frames += 1
        stats.by_id[msgid] = stats.by_id.get(msgid, 0) + 1
        pos = end
    if 0 < n - pos < 9 and not stats.truncated:
        stats.truncated = True
    return out


def _resync(data: bytes, start: int, stats: FrameStats) -> int:
    """The next position (>= start) whose byte 8 is a MAVLink magic byte."""
    candidates = [
        i for i in (data.find(b"\xfe", start + 8), data.find(b"\xfd", start + 8)) if i >= 0
    ]
    nxt = min(candidates) - 8 if candidates else len(data)
    stats.skipped_bytes += nxt - start + 1
    return nxt


@dataclass
class _Collect:
    esc: list[tuple[float, int, float, float, float, float]] = field(default_factory=list)
    info: dict[int, list[tuple[float, float, int]]] = field(default_factory=dict)
    esc_count: int = 0
    outputs: list[tuple[float, float, tuple[float, ...]]] = field(default_factory=list)
    servo: list[tuple[float, float, tuple[float, ...]]] = field(default_factory=list)
    vehicle: list[VehicleState] = field(default_factory=list)
    order: list[tuple[int, int]] = field(default_factory=list)
    vehicle_type: int | None = None


def read_tlog(
    path: str | os.PathLike[str],
    *,
    pwm_min: float = 1000.0,
    pwm_max: float = 2000.0,
    n_motors: int | None = None,
) -> FlightLog:
    """Read a tlog into a :class:`FlightLog` (the module docstring says what it takes).

    Args:
        pwm_min, pwm_max: raw output of throttle 0 and 1.
        n_motors: the motor outputs are the first ``n_motors`` channels; by default the
            channels that move in the PWM range (as for a ULog's ``actuator_outputs``).

    Raises:
        LogError: the file is missing or unreadable, or holds no MAVLink frame at all.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise LogError(f"{p}: no such file") from None
    except OSError as exc:
        raise LogError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    stats = FrameStats()
    frames = iter_frames(data, message_table(), stats)
    if not frames:
        why = "it is cut short" if stats.truncated else "no record frames"
        raise LogError(f"{p}: no MAVLink frame in {len(data)} bytes ({why}): not a usable tlog")
    vehicle_sys = _vehicle_system(frames)
    c = _Collect()
    t0 = frames[0][0]
    prev = t0
    armed, in_air, height, climb = False, False, float("nan"), float("nan")
    for stamp, msgid, sysid, compid, payload in frames:
        if stamp < prev:
            stats.backwards += 1
        prev = stamp
        if vehicle_sys is not None and sysid != vehicle_sys:
            stats.other_system += 1
            continue
        t = (stamp - t0) * _US
        if msgid == ESC_STATUS:
            time_usec, *rest = struct.unpack_from("<Q4i4f4fB", payload)
            index = rest[12]
            for k in range(4):
                c.order.append((ESC, len(c.esc)))
                c.esc.append(
                    (t, index + k, float(rest[k]), rest[4 + k], rest[8 + k], time_usec * _US)
                )
        elif msgid == ESC_INFO:
            _, *errs_counter = struct.unpack_from("<Q4IH4H4h4B", payload)
            errors, temps = errs_counter[0:4], errs_counter[9:13]
            index, count = errs_counter[13], errs_counter[14]
            c.esc_count = max(c.esc_count, index + count if count else 0)
            for k in range(4):
                c.info.setdefault(index + k, []).append((t, temps[k] / 100.0, int(errors[k])))
        elif msgid == ACTUATOR_OUTPUT_STATUS:
            time_usec, active, *values = struct.unpack_from("<QI32f", payload)
            used = _active_outputs(active)
            c.order.append((_AOS, len(c.outputs)))
            c.outputs.append((t, time_usec * _US, tuple(values[:used])))
        elif msgid == SERVO_OUTPUT_RAW:
            time_usec, *servo = struct.unpack_from("<I8HB8H", payload)
            if servo[8] == 0:  # port 0: the main outputs
                c.order.append((_SERVO, len(c.servo)))
                c.servo.append((t, time_usec * _US, tuple(float(x) for x in servo[:8] + servo[9:])))
        elif msgid in (HEARTBEAT, EXTENDED_SYS_STATE, GLOBAL_POSITION_INT):
            if msgid == HEARTBEAT:
                _, mav_type, autopilot, base_mode = struct.unpack_from("<IBBB", payload)
                if autopilot == _MAV_AUTOPILOT_INVALID or compid != 1:
                    continue
                armed = bool(base_mode & _ARMED_FLAG)
                c.vehicle_type = mav_type
            elif msgid == EXTENDED_SYS_STATE:
                in_air = landed_in_air(payload[1])
            else:
                rel_mm, vz = (
                    struct.unpack_from("<i", payload, 16)[0],
                    struct.unpack_from("<h", payload, 24)[0],
                )
                height, climb = rel_mm / 1000.0, -vz / 100.0
            c.order.append((VEHICLE, len(c.vehicle)))
            c.vehicle.append(VehicleState(t, armed, in_air, height, climb, "", "home", t))
    return _assemble(p, c, stats, pwm_min, pwm_max, n_motors)


def _active_outputs(active: int) -> int:
    """How many outputs ACTUATOR_OUTPUT_STATUS's ``active`` declares: MAVLink calls it a
    bitmask, PX4 sends the count of outputs; a contiguous low mask (0b1111) is read as a mask,
    anything else as a count, 0 as all 32."""
    if active <= 0:
        return 32
    if active & (active + 1) == 0:
        return min(32, active.bit_length())
    return min(32, active)


def _vehicle_system(frames: list[tuple[int, int, int, int, bytes]]) -> int | None:
    for _, msgid, sysid, _, payload in frames:
        if msgid == HEARTBEAT:
            mav_type, autopilot = payload[4], payload[5]
            if mav_type != _MAV_TYPE_GCS and autopilot != _MAV_AUTOPILOT_INVALID:
                return sysid
    return None


def _assemble(
    p: Path,
    c: _Collect,
    stats: FrameStats,
    pwm_min: float,
    pwm_max: float,
    n_motors: int | None,
) -> FlightLog:
    """The collected messages as a :class:`FlightLog`, with what it provides and its warnings."""
    provided: list[str] = []
    warnings: list[str] = []
    esc, table_row = _esc_table(c, provided, warnings)
    setpoints, sp_of_output = _setpoint_table(c, pwm_min, pwm_max, n_motors, provided, warnings)
    kinds, rows_idx = _replay_order(c, table_row, sp_of_output)
    if c.vehicle:
        armed_t = [s.t for s in c.vehicle if s.armed]
        provided.append(
            f"HEARTBEAT/EXTENDED_SYS_STATE/GLOBAL_POSITION_INT: {len(c.vehicle)} vehicle "
            f"states, armed {describe_span(np.array(armed_t)) if armed_t else 'never'}"
        )
    multicopter = None if c.vehicle_type is None else c.vehicle_type in _MULTICOPTER_TYPES
    if multicopter is False:
        warnings.append(
            f"not a multicopter (MAV_TYPE {c.vehicle_type}): the model is for multicopter motors"
        )
    warnings += usage_warnings(setpoints, esc, None)
    warnings += _frame_warnings(stats)
    if stats.other_system:
        provided.append(f"ignored {stats.other_system} frames of other systems (ground station)")
    times = [x.t for x in (esc, setpoints) if x is not None and len(x)]
    duration = (
        max(float(np.max(t)) for t in times) - min(float(np.min(t)) for t in times)
        if times
        else 0.0
    )
    n_seen = max(
        int(esc.motor.max()) + 1 if esc is not None else 0,
        int(setpoints.motor.max()) + 1 if setpoints is not None else 0,
    )
    return FlightLog(
        path=p, format="tlog", esc=esc, setpoints=setpoints, samples=None,
        vehicle=tuple(c.vehicle), order=(np.array(kinds, np.int8), np.array(rows_idx, np.int64)),
        duration_s=duration, n_motors=n_seen, provided=tuple(provided), warnings=tuple(warnings),
        multicopter=multicopter, truncated=stats.truncated,
    )  # fmt: skip


def _esc_table(
    c: _Collect, provided: list[str], warnings: list[str]
) -> tuple[EscTable | None, NDArray[np.int64]]:
    """The ESC readings of ESC_STATUS, slots that never exist dropped, with ESC_INFO's
    temperature and error count; and each collected reading's row in the table (-1: dropped)."""
    esc_rows = np.array(c.esc, np.float64).reshape(-1, 6)
    slot = esc_rows[:, 1].astype(np.int64)
    if c.esc_count:
        keep = slot < c.esc_count
    else:
        live = {int(s) for s in np.unique(slot[np.any(esc_rows[:, 2:5] != 0, axis=1)])}
        keep = np.isin(slot, sorted(live))
    table_row = np.full(len(esc_rows), -1, np.int64)
    table_row[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
    if not keep.any():
        return None, table_row
    rows = esc_rows[keep]
    temp = np.full(len(rows), np.nan)
    errors = np.zeros(len(rows), np.int64)
    for s, info in c.info.items():
        arr = np.array(info, np.float64)
        mine = np.flatnonzero(rows[:, 1] == s)
        k = np.searchsorted(arr[:, 0], rows[mine, 0], side="right") - 1
        temp[mine] = np.where(k >= 0, arr[np.maximum(k, 0), 1], np.nan)
        errors[mine] = np.where(k >= 0, arr[np.maximum(k, 0), 2], 0).astype(np.int64)
    esc = EscTable(
        rows[:, 0].copy(), rows[:, 1].astype(np.int64), rows[:, 2].copy(), rows[:, 3].copy(),
        rows[:, 4].copy(), temp, errors, rows[:, 5].copy(),
    )  # fmt: skip
    motors = sorted({int(m) for m in esc.motor})
    provided.append(
        f"ESC_STATUS: ESCs {_list(motors)} (ESC i = motor i), {len(esc)} readings, "
        f"{rate_hz(esc.t[esc.motor == motors[0]]):.1f} Hz per ESC, {describe_span(esc.t)}"
    )
    if c.info:
        provided.append(f"ESC_INFO: temperature and error counts of {len(c.info)} ESC slots")
    else:
        warnings.append("no ESC_INFO: no ESC temperature, so every reading is invalid")
    return esc, table_row


def _setpoint_table(
    c: _Collect,
    pwm_min: float,
    pwm_max: float,
    n_motors: int | None,
    provided: list[str],
    warnings: list[str],
) -> tuple[SetpointTable | None, list[int]]:
    """The set-points of ACTUATOR_OUTPUT_STATUS, else SERVO_OUTPUT_RAW; and how many each
    output message gave (empty when none)."""
    source, outputs = (
        ("ACTUATOR_OUTPUT_STATUS", c.outputs) if c.outputs else ("SERVO_OUTPUT_RAW", c.servo)
    )
    if not outputs:
        return None, []
    width = max(len(v) for _, _, v in outputs)
    raw = np.full((len(outputs), width), np.nan)
    for i, (_, _, v) in enumerate(outputs):
        raw[i, : len(v)] = v
    if n_motors is not None:
        channels = list(range(min(n_motors, width)))
    else:
        channels = pwm_motor_channels(raw, pwm_min, pwm_max)
    if not channels:
        warnings.append(f"{source}: no channel moves in the PWM range: no set-points")
        return None, []
    u, _ = pwm_throttle(raw[:, channels], pwm_min, pwm_max)
    t_out = np.array([o[0] for o in outputs])
    st_out = np.array([o[1] for o in outputs])
    k = len(channels)
    setpoints = SetpointTable(
        np.repeat(t_out, k), np.tile(np.arange(k, dtype=np.int64), len(outputs)),
        u.reshape(-1), np.repeat(st_out, k),
    )  # fmt: skip
    provided.append(
        f"{source}: channels {_list(channels)} as motors 0-{k - 1}, "
        f"{len(outputs)} messages, {rate_hz(t_out):.1f} Hz, {describe_span(t_out)} "
        f"(PWM {pwm_min:g}-{pwm_max:g})"
    )
    return setpoints, [k] * len(outputs)


def _replay_order(
    c: _Collect, table_row: NDArray[np.int64], sp_of_output: list[int]
) -> tuple[list[int], list[int]]:
    """The replay order, (kinds, rows): the file's, with each output message of the chosen
    source expanded to its motors, the other source's dropped, and dropped ESC slots left out."""
    chosen = _AOS if c.outputs else _SERVO
    kinds: list[int] = []
    rows_idx: list[int] = []
    sp_row = 0
    for kind, row in c.order:
        if kind == ESC:
            r = int(table_row[row])
            if r >= 0:
                kinds.append(ESC)
                rows_idx.append(r)
        elif kind in (_AOS, _SERVO):
            if kind == chosen and sp_of_output:
                for _ in range(sp_of_output[row]):
                    kinds.append(SETPOINT)
                    rows_idx.append(sp_row)
                    sp_row += 1
        else:
            kinds.append(kind)
            rows_idx.append(row)
    return kinds, rows_idx


def _frame_warnings(stats: FrameStats) -> list[str]:
    """What the framer met that the reader of the replay should know."""
    warnings = []
    if stats.bad_crc or stats.skipped_bytes:
        warnings.append(
            f"corrupt: {stats.bad_crc} frames failed their CRC, {stats.skipped_bytes} bytes "
            f"skipped to resynchronise"
        )
    if stats.truncated:
        warnings.append("truncated: the last record is cut short")
    if stats.backwards:
        warnings.append(f"the recorder's clock goes backwards {stats.backwards} times")
    return warnings


def _list(values: list[int]) -> str:
    if values and values == list(range(values[0], values[-1] + 1)) and len(values) > 2:
        return f"{values[0]}-{values[-1]}"
    return ", ".join(map(str, values))


# -- writing (fixtures, tests) ------------------------------------------------------------


def pack_frame(
    msgid: int, payload: bytes, *, seq: int = 0, sysid: int = 1, compid: int = 1, v2: bool = True
) -> bytes:
    """One MAVLink frame (version 2, or 1 for ``msgid`` < 256) of a message of
    :func:`message_table`, its payload trimmed of trailing zeros in version 2 as senders do.

    Raises:
        ValueError: an unknown message, a payload of the wrong length, MAVLink 1 for a
            message id above 255.
    """
    from pymavlink.generator.mavcrc import x25crc  # noqa: PLC0415

    known = message_table().get(msgid)
    if known is None or len(payload) != known[0]:
        raise ValueError(f"message {msgid}: unknown, or a payload that is not {known} bytes")
    if v2:
        body = payload.rstrip(b"\x00") or payload[:1]
        header = bytes((0xFD, len(body), 0, 0, seq & 0xFF, sysid, compid)) + msgid.to_bytes(
            3, "little"
        )
    else:
        if msgid > 255:
            raise ValueError(f"message {msgid} needs MAVLink 2")
        body = payload
        header = bytes((0xFE, len(body), seq & 0xFF, sysid, compid, msgid))
    crc = x25crc(header[1:] + body + bytes((known[1],))).crc
    return header + body + struct.pack("<H", crc)


def tlog_record(stamp_us: int, frame: bytes) -> bytes:
    """A tlog record: the 8-byte big-endian timestamp, then the frame."""
    return struct.pack(">Q", stamp_us) + frame


def esc_status_payload(
    time_usec: int, index: int, rpm: tuple[int, ...], voltage: tuple[float, ...],
    current: tuple[float, ...],
) -> bytes:  # fmt: skip
    """ESC_STATUS (291) payload of 4 ESCs starting at ``index``."""
    return struct.pack("<Q4i4f4fB", time_usec, *rpm, *voltage, *current, index)


def esc_info_payload(
    time_usec: int, index: int, count: int, temperature_cdeg: tuple[int, ...],
    error_count: tuple[int, ...] = (0, 0, 0, 0), counter: int = 0,
) -> bytes:  # fmt: skip
    """ESC_INFO (290) payload of 4 ESCs starting at ``index``, ``count`` ESCs in all."""
    return struct.pack(
        "<Q4IH4H4h4B", time_usec, *error_count, counter, 0, 0, 0, 0, *temperature_cdeg,
        index, count, 0, 0,
    )  # fmt: skip
