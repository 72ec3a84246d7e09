"""A minimal PX4 ULog writer, for the replay benchmark's test data only (``replay_speed --e2e``).

The project reads ULog (:mod:`companion.io.logs.ulog`, through pyulog) and never writes it in
production; the benchmark needs a long ``.ulg`` that no public log is (a 20-minute flight with
100 Hz ESC telemetry), so this writes one. It follows PX4's ULog format
(docs.px4.io, "ULog File Format"): the 16-byte header, the flag bits message, then the
definitions (info ``I``, format ``F``, parameter ``P``) and the data section (subscription
``A``, data ``D``), little-endian and packed. A data message leaves out the ``_padding`` fields
at the end of its top-level format, as PX4's logger does.

Topics are given as NumPy record arrays of :meth:`UlogWriter.dtype` (built from the format
text, nested types as nested fields), so writing a 20-minute flight is a few array copies;
:func:`px4_flight` writes the topics the reader takes, in the field layout of PX4 v1.14
(``esc_status`` with 8 ``esc_report`` slots, ``actuator_motors``, ``actuator_outputs``) and
reduced layouts of ``vehicle_status``, ``vehicle_land_detected`` and ``vehicle_local_position``
(only the fields the reader uses: a valid ULog, smaller than PX4's own).
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

MAGIC: Final = b"ULog\x01\x12\x35"
VERSION: Final = 1
_PRIMITIVES: Final = {
    "int8_t": "i1", "uint8_t": "u1", "int16_t": "<i2", "uint16_t": "<u2",
    "int32_t": "<i4", "uint32_t": "<u4", "int64_t": "<i8", "uint64_t": "<u8",
    "float": "<f4", "double": "<f8", "bool": "u1", "char": "S1",
}  # fmt: skip

ESC_REPORT: Final = (
    "uint64_t timestamp;uint32_t esc_errorcount;int32_t esc_rpm;float esc_voltage;"
    "float esc_current;float esc_temperature;uint16_t failures;uint8_t esc_address;"
    "uint8_t esc_cmdcount;uint8_t esc_state;uint8_t actuator_function;int8_t esc_power;"
    "uint8_t[5] _padding0;"
)
ESC_STATUS: Final = (
    "uint64_t timestamp;uint16_t counter;uint8_t esc_count;uint8_t esc_connectiontype;"
    "uint8_t esc_online_flags;uint8_t esc_armed_flags;uint8_t[2] _padding0;esc_report[8] esc;"
)
ACTUATOR_MOTORS: Final = (
    "uint64_t timestamp;uint64_t timestamp_sample;float[12] control;uint16_t reversible_flags;"
    "uint8_t[6] _padding0;"
)
ACTUATOR_OUTPUTS: Final = "uint64_t timestamp;uint32_t noutputs;float[16] output;"
VEHICLE_STATUS: Final = (
    "uint64_t timestamp;uint8_t arming_state;uint8_t nav_state;uint8_t vehicle_type;bool is_vtol;"
)
LAND_DETECTED: Final = "uint64_t timestamp;bool landed;bool maybe_landed;bool ground_contact;"
LOCAL_POSITION: Final = "uint64_t timestamp;float x;float y;float z;float vx;float vy;float vz;"
PX4_FORMATS: Final = {
    "esc_report": ESC_REPORT,
    "esc_status": ESC_STATUS,
    "actuator_motors": ACTUATOR_MOTORS,
    "actuator_outputs": ACTUATOR_OUTPUTS,
    "vehicle_status": VEHICLE_STATUS,
    "vehicle_land_detected": LAND_DETECTED,
    "vehicle_local_position": LOCAL_POSITION,
}
ARMED: Final = 2  # vehicle_status.arming_state
ROTARY_WING: Final = 1  # vehicle_status.vehicle_type
MOTOR_1: Final = 101  # esc_report.actuator_function of motor 1


def _message(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


def _fields(text: str) -> list[tuple[str, int, str]]:
    """``"float[12] control;uint8_t x;"`` -> ``[("float", 12, "control"), ("uint8_t", 0, "x")]``."""
    out = []
    for item in filter(None, (s.strip() for s in text.split(";"))):
        kind, name = item.split()
        size = 0
        if kind.endswith("]"):
            kind, n = kind[:-1].split("[")
            size = int(n)
        out.append((kind, size, name))
    return out


@dataclass
class _Topic:
    name: str
    multi_id: int
    records: NDArray[np.void]


class UlogWriter:
    """Collect a ULog's definitions and topics, then :meth:`write` the file in one go.

    Args:
        start_us: the log's start (microseconds since boot), the header's timestamp.
    """

    def __init__(self, start_us: int = 1_000_000) -> None:
        self.start_us = int(start_us)
        self._formats: dict[str, str] = {}
        self._info: list[bytes] = []
        self._params: list[bytes] = []
        self._topics: list[_Topic] = []

    def format(self, name: str, fields: str) -> None:
        """A message format (``F``): ``fields`` as PX4 writes them, ``type[n] name;`` each."""
        self._formats[name] = fields

    def info(self, key: str, value: str) -> None:
        """A string information message (``I``), e.g. ``sys_name``."""
        data = value.encode()
        self._info.append(self._key_value(f"char[{len(data)}] {key}", data))

    def parameter(self, name: str, value: int | float) -> None:
        """An initial parameter (``P``): int32 for an int, float for a float."""
        if isinstance(value, int):
            self._params.append(self._key_value(f"int32_t {name}", struct.pack("<i", value)))
        else:
            self._params.append(self._key_value(f"float {name}", struct.pack("<f", value)))

    def dtype(self, name: str, *, strip: bool = True) -> np.dtype[np.void]:
        """The packed record of format ``name``: nested formats as nested fields, arrays as
        subarrays; ``strip`` drops the trailing ``_padding`` fields a data message leaves out."""
        fields = _fields(self._formats[name])
        while strip and fields and fields[-1][2].startswith("_padding"):
            fields.pop()
        parts: list[tuple[Any, ...]] = []
        for kind, size, field in fields:
            base: Any = _PRIMITIVES.get(kind) or self.dtype(kind, strip=False)
            parts.append((field, base, size) if size else (field, base))
        return np.dtype(parts)

    def records(self, name: str, n: int) -> NDArray[np.void]:
        """``n`` zeroed records of topic ``name`` to fill in."""
        return np.zeros(n, self.dtype(name))

    def add(self, name: str, records: NDArray[np.void], multi_id: int = 0) -> None:
        """A topic instance's samples (records of :meth:`dtype`, any order: data messages are
        written in timestamp order over all topics)."""
        if records.dtype != self.dtype(name):
            raise ValueError(f"{name}: records are {records.dtype}, not {self.dtype(name)}")
        self._topics.append(_Topic(name, multi_id, records))

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write the file: header, flag bits, definitions, subscriptions, data."""
        out = bytearray(MAGIC + bytes([VERSION]) + struct.pack("<Q", self.start_us))
        out += _message(b"B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
        out += b"".join(self._info)
        for name, fields in self._formats.items():
            out += _message(b"F", f"{name}:{fields}".encode())
        out += b"".join(self._params)
        for msg_id, topic in enumerate(self._topics):
            out += _message(b"A", struct.pack("<BH", topic.multi_id, msg_id) + topic.name.encode())
        out += self._data()
        p = Path(path)
        p.write_bytes(bytes(out))
        return p

    def _data(self) -> bytes:
        """Every topic's data messages, interleaved by timestamp (a topic's own order kept)."""
        blobs: list[bytes] = []
        sizes: list[int] = []
        stamps, which, rows = [], [], []
        for msg_id, topic in enumerate(self._topics):
            rec = topic.records
            size = rec.dtype.itemsize + 2
            msg = np.zeros(len(rec), [("len", "<u2"), ("type", "u1"), ("id", "<u2"),
                                      ("body", f"V{rec.dtype.itemsize}")])  # fmt: skip
            msg["len"], msg["type"], msg["id"] = size, ord("D"), msg_id
            msg["body"] = rec.view(f"V{rec.dtype.itemsize}")
            blobs.append(msg.tobytes())
            sizes.append(msg.dtype.itemsize)
            stamps.append(rec["timestamp"].astype(np.uint64))
            which.append(np.full(len(rec), msg_id))
            rows.append(np.arange(len(rec)))
        if not blobs:
            return b""
        t, k, r = np.concatenate(stamps), np.concatenate(which), np.concatenate(rows)
        order = np.lexsort((r, k, t))
        return b"".join(
            blobs[i][j * sizes[i] : (j + 1) * sizes[i]]
            for i, j in zip(k[order].tolist(), r[order].tolist(), strict=True)
        )

    @staticmethod
    def _key_value(key: str, value: bytes) -> bytes:
        data = key.encode()
        kind = b"I" if key.startswith("char[") else b"P"
        return _message(kind, bytes([len(data)]) + data + value)


def px4_flight(
    path: str | os.PathLike[str],
    t: NDArray[np.float64],
    throttle: NDArray[np.float64],
    esc: dict[str, NDArray[np.float64]],
    *,
    start_us: int = 1_000_000,
    setpoint_lead_s: float = 0.002,
) -> Path:
    """A PX4-like log of one flight: ``esc_status`` of all motors at each time of ``t``, the
    set-points ``setpoint_lead_s`` before them in ``actuator_motors`` (and as PWM 1000-2000 us
    in ``actuator_outputs``), and the vehicle's state: armed throughout, in air while the mean
    throttle is above 0.3 (at 10 m), ``vehicle_status`` at 2 Hz, ``vehicle_land_detected`` at
    1 Hz, ``vehicle_local_position`` at 10 Hz.

    Args:
        t: (N,) s from the log start, increasing.
        throttle: (N, motors) the set-point of each motor paired with the reading at ``t``.
        esc: (N, motors) arrays ``rpm``, ``voltage``, ``current``, ``temperature`` and
            ``error_count``.
    """
    n, motors = throttle.shape
    w = UlogWriter(start_us)
    for name, fields in PX4_FORMATS.items():
        w.format(name, fields)
    w.info("sys_name", "PX4")
    w.info("ver_hw", "COMPANION_BENCH")
    w.parameter("MAV_TYPE", 2)
    w.parameter("CA_ROTOR_COUNT", motors)

    def stamps(seconds: NDArray[np.float64]) -> NDArray[np.uint64]:
        return (start_us + np.round(seconds * 1e6)).astype(np.uint64)

    st = w.records("esc_status", n)
    st["timestamp"] = stamps(t)
    st["counter"] = np.arange(n) % 65536
    st["esc_count"] = motors
    st["esc_connectiontype"] = 1  # DShot
    st["esc_online_flags"] = st["esc_armed_flags"] = (1 << motors) - 1
    slot = st["esc"][:, :motors]
    slot["timestamp"] = st["timestamp"][:, None]
    slot["esc_rpm"] = np.round(esc["rpm"])
    for name in ("voltage", "current", "temperature"):
        slot[f"esc_{name}"] = esc[name]
    slot["esc_errorcount"] = esc["error_count"]
    slot["actuator_function"] = MOTOR_1 + np.arange(motors)
    w.add("esc_status", st)
    t_sp = np.maximum(t - setpoint_lead_s, 0.0)
    am = w.records("actuator_motors", n)
    am["timestamp"] = am["timestamp_sample"] = stamps(t_sp)
    am["control"] = np.nan
    am["control"][:, :motors] = throttle
    w.add("actuator_motors", am)
    ao = w.records("actuator_outputs", n)
    ao["timestamp"] = stamps(t_sp)
    ao["noutputs"] = motors
    ao["output"][:, :motors] = 1000.0 + 1000.0 * throttle
    w.add("actuator_outputs", ao)
    in_air = throttle.mean(axis=1) > 0.3
    for name, rate in (("vehicle_status", 2.0), ("vehicle_land_detected", 1.0),
                       ("vehicle_local_position", 10.0)):  # fmt: skip
        at = np.arange(0.0, float(t[-1]), 1.0 / rate)
        k = np.clip(np.searchsorted(t, at), 0, n - 1)
        rec = w.records(name, len(at))
        rec["timestamp"] = stamps(at)
        if name == "vehicle_status":
            rec["arming_state"], rec["vehicle_type"] = ARMED, ROTARY_WING
        elif name == "vehicle_land_detected":
            rec["landed"] = rec["maybe_landed"] = rec["ground_contact"] = ~in_air[k]
        else:
            rec["z"] = np.where(in_air[k], -10.0, 0.0)
        w.add(name, rec)
    return w.write(path)
