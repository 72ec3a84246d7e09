"""A small PX4 ULog (``.ulg``) reader: throttle set-points and ESC telemetry, via pyulog.

Only this module touches pyulog, and the parsed object stays private to :class:`UlogData`, so
replay can extend the reader without its callers learning pyulog. Every way a file can fail
(missing, not a ULog, cut short, lacking a topic) becomes a :class:`LogError` that names the
file; pyulog's own exceptions never escape unwrapped.

Units (shared/DESIGN.md, "Units and records"): ``t`` in seconds from the log's start, float64;
throttle in [0, 1]; rpm; volts; amperes; degrees Celsius as PX4 logs them.

Throttle mapping (shared/DESIGN.md, "Sources"; the channel choice and the PWM mapping live in
:mod:`companion.io.logs.px4_outputs`, shared with the tlog reader):

- ``actuator_motors.control[i]`` as is, clipped to [0, 1] (non-reversible motors use [0, 1];
  a reversible motor's reverse thrust clips to 0). NaN means stopped: throttle 0, ``stopped``.
  Motor channels: the first ``n_motors``, or, by default, channels 0 up to the last channel
  with any finite sample (PX4 fills the slots of motors the airframe lacks with NaN).
- ``actuator_outputs.output[i]`` (raw, e.g. PWM in microseconds) as
  ``(x - pwm_min) / (pwm_max - pwm_min)`` clipped to [0, 1]; a value below ``pwm_min`` (PX4's
  disarmed pulse, 900 by default, or 0 for no pulse) or NaN is ``stopped``. Only the first
  ``noutputs`` channels count. Motor channels, unless ``n_motors`` is given: the channels that
  move and rise above ``pwm_min`` while staying PWM-like (in [0, pwm_max + span / 2]); if none
  moves (a log of a vehicle that never armed), the channels parked at a disarmed value in
  [pwm_min - span / 2, pwm_min]. A servo that moves in the PWM range would count as a motor:
  prefer ``actuator_motors`` or pass ``n_motors`` for such airframes.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

# one error for every log reader, re-exported here where it was first defined
from companion.io.logs.detect import LogError, Px4Verdict
from companion.io.logs.px4_outputs import (
    control_channels,
    declared_outputs,
    output_channels,
    pwm_throttle,
)
from companion.telemetry import VehicleState

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Bool = NDArray[np.bool_]
ThrottleSource = Literal["auto", "actuator_motors", "actuator_outputs"]

__all__ = [
    "ESC_TOPIC", "MOTORS_TOPIC", "OUTPUTS_TOPIC", "EscSeries", "LogError", "ThrottleSeries",
    "ThrottleSource", "TopicInfo", "UlogData", "read_ulog",
]  # fmt: skip

ESC_TOPIC = "esc_status"
MOTORS_TOPIC = "actuator_motors"
OUTPUTS_TOPIC = "actuator_outputs"
_US = 1e-6
_HEADER_SIZE = 16


@dataclass(frozen=True)
class TopicInfo:
    """One logged topic instance: ``rate_hz`` is the mean rate over its span (NaN below two
    samples)."""

    name: str
    instance: int
    n_samples: int
    rate_hz: float


@dataclass(frozen=True, eq=False)
class ThrottleSeries:
    """Throttle set-points as logged, one row per log sample.

    Attributes:
        t: (N,) seconds from the log start, nondecreasing.
        throttle: (N, n_motors) in [0, 1].
        stopped: (N, n_motors) True where the motor was commanded to stop (NaN, or an output
            below ``pwm_min``); throttle is 0 there.
        source: the topic, ``"actuator_motors"`` or ``"actuator_outputs"``.
        instance: the topic's multi-instance id.
        channels: the topic's channel index of each throttle column.
        path: the log file.
    """

    t: F64
    throttle: F64
    stopped: Bool
    source: str
    instance: int
    channels: tuple[int, ...]
    path: Path

    @property
    def n_motors(self) -> int:
        return int(self.throttle.shape[1])


@dataclass(frozen=True, eq=False)
class EscSeries:
    """ESC telemetry of ``esc_status``, one row per log sample, one column per ESC slot.

    Attributes:
        t: (N,) seconds from the log start.
        rpm, voltage, current, temperature: (N, esc_count) float64 in rpm, V, A, deg C (as PX4
            logs it); NaN where a sample reports fewer ESCs than ``esc_count``.
        error_count: (N, esc_count) as logged.
        online: (N, esc_count) the ``esc_online_flags`` bit (all True if the field is absent),
            False where the sample does not report that ESC.
        esc_count: the largest ``esc_count`` in the log.
        actuator_function: per ESC, PX4's output function in the last sample (101 = motor 1),
            or None where the PX4 version does not log it.
        instance: the topic's multi-instance id.
        path: the log file.
    """

    t: F64
    rpm: F64
    voltage: F64
    current: F64
    temperature: F64
    error_count: I64
    online: Bool
    esc_count: int
    actuator_function: tuple[int, ...] | None
    instance: int
    path: Path


@dataclass(frozen=True, eq=False)
class UlogData:
    """A parsed ULog file. Build it with :func:`read_ulog`.

    Attributes:
        path: the file.
        start_us: the log's start, microseconds since the flight controller booted.
        duration_s: from the start to the last logged timestamp, seconds.
        topics: every topic instance that holds samples, sorted by name and instance.
        parameters: the initial parameter values (``CA_ROTOR_COUNT``, ``PWM_MAIN_MIN1``, ...).
        has_appended_data: the file has appended sections (e.g. a hardfault dump); they are read.
        truncated: a read ended inside a message: the file was cut short (or is corrupt there);
            the data is what came before the cut.
        corrupt: pyulog found corrupt messages and skipped them.
        diagnostics: what pyulog reported while reading, one line each.
    """

    path: Path
    start_us: int
    duration_s: float
    topics: tuple[TopicInfo, ...]
    parameters: Mapping[str, int | float]
    has_appended_data: bool
    truncated: bool
    corrupt: bool
    diagnostics: tuple[str, ...]
    _ulog: Any = field(repr=False)

    def topic_names(self) -> tuple[str, ...]:
        """Names of the topics with samples, sorted, each once."""
        return tuple(sorted({info.name for info in self.topics}))

    def instances(self, name: str) -> tuple[int, ...]:
        """Instance ids of topic ``name`` that hold samples (empty if none)."""
        return tuple(info.instance for info in self.topics if info.name == name)

    def has_topic(self, name: str, instance: int = 0) -> bool:
        return instance in self.instances(name)

    def motor_throttle(
        self,
        source: ThrottleSource = "auto",
        instance: int = 0,
        pwm_min: float = 1000.0,
        pwm_max: float = 2000.0,
        n_motors: int | None = None,
    ) -> ThrottleSeries:
        """The throttle set-points, mapped to [0, 1] as the module docstring says.

        Args:
            source: ``"auto"`` takes ``actuator_motors`` when the log has it, else
                ``actuator_outputs``.
            instance: the topic's multi-instance id.
            pwm_min, pwm_max: raw output values of throttle 0 and 1 (``actuator_outputs`` only).
            n_motors: take the first ``n_motors`` channels instead of detecting motor channels.

        Raises:
            ValueError: an unknown ``source``, ``pwm_max <= pwm_min`` or ``n_motors < 1``.
            LogError: the topic is absent, lacks its fields, has fewer than ``n_motors``
                channels, or no motor channel can be found in it.
        """
        if source not in ("auto", MOTORS_TOPIC, OUTPUTS_TOPIC):
            raise ValueError(f"source must be auto, {MOTORS_TOPIC} or {OUTPUTS_TOPIC}: {source!r}")
        if not (np.isfinite(pwm_min) and np.isfinite(pwm_max) and pwm_max > pwm_min):
            raise ValueError(f"need finite pwm_min < pwm_max, got {pwm_min}, {pwm_max}")
        if n_motors is not None and n_motors < 1:
            raise ValueError(f"n_motors must be at least 1, got {n_motors}")
        topic: str = source
        if source == "auto":
            present = [s for s in (MOTORS_TOPIC, OUTPUTS_TOPIC) if self.has_topic(s, instance)]
            if not present:
                raise self._missing(f"{MOTORS_TOPIC} or {OUTPUTS_TOPIC}", instance)
            topic = present[0]
        data, t = self._dataset(topic, instance)
        if topic == MOTORS_TOPIC:
            raw = _channels(data, "control", topic, self.path)
            channels = control_channels(
                raw, n_motors, path=self.path, topic=topic, instance=instance
            )
            x = raw[:, channels]
            stopped = ~np.isfinite(x)
            throttle = np.clip(np.where(stopped, 0.0, x), 0.0, 1.0)
        else:
            raw = _channels(data, "output", topic, self.path)
            declared = declared_outputs(data, raw.shape[1])
            channels = output_channels(
                raw, declared, n_motors, pwm_min, pwm_max,
                path=self.path, topic=topic, instance=instance,
            )  # fmt: skip
            throttle, stopped = pwm_throttle(raw[:, channels], pwm_min, pwm_max)
        return ThrottleSeries(
            t=t,
            throttle=np.ascontiguousarray(throttle, dtype=np.float64),
            stopped=np.ascontiguousarray(stopped),
            source=topic,
            instance=instance,
            channels=tuple(channels),
            path=self.path,
        )

    def esc_status(self, instance: int = 0) -> EscSeries | None:
        """ESC telemetry from ``esc_status``, or None when the log has none.

        None, not an error, both when the topic is absent and when it never reports an ESC
        (``esc_count`` 0 throughout, as with an ESC bus that found no ESC): a log without ESC
        telemetry is an ordinary log, which replay reports as ``no_telemetry``. Tell the two
        apart with ``has_topic("esc_status")``.

        Raises:
            LogError: the topic lacks the fields of any known PX4 version.
        """
        if not self.has_topic(ESC_TOPIC, instance):
            return None
        data, t = self._dataset(ESC_TOPIC, instance)
        counts = _field(data, "esc_count", ESC_TOPIC, self.path).astype(np.int64)
        slots = len(_indexed_keys(data, "esc", ".esc_rpm"))
        esc_count = min(int(counts.max(initial=0)), slots)
        if esc_count == 0:
            return None
        reported = np.arange(esc_count)[None, :] < counts[:, None]

        def column(name: str) -> F64:
            cols = [
                _field(data, f"esc[{i}].{name}", ESC_TOPIC, self.path) for i in range(esc_count)
            ]
            return np.where(reported, np.stack(cols, axis=1), np.nan)

        if "esc_online_flags" in data:
            flags = _field(data, "esc_online_flags", ESC_TOPIC, self.path).astype(np.int64)
            online = ((flags[:, None] >> np.arange(esc_count)[None, :]) & 1).astype(bool)
        else:
            online = np.ones_like(reported)
        errors = [
            _field(data, f"esc[{i}].esc_errorcount", ESC_TOPIC, self.path).astype(np.int64)
            for i in range(esc_count)
        ]
        functions: tuple[int, ...] | None = None
        if "esc[0].actuator_function" in data:
            functions = tuple(
                int(_field(data, f"esc[{i}].actuator_function", ESC_TOPIC, self.path)[-1])
                for i in range(esc_count)
            )
        return EscSeries(
            t=t,
            rpm=column("esc_rpm"),
            voltage=column("esc_voltage"),
            current=column("esc_current"),
            temperature=column("esc_temperature"),
            error_count=np.stack(errors, axis=1),
            online=online & reported,
            esc_count=esc_count,
            actuator_function=functions,
            instance=instance,
            path=self.path,
        )

    def vehicle_states(self, max_rate_hz: float = 10.0) -> list[VehicleState]:
        """The vehicle's state over the log, for the response stage's interlocks.

        One state at every sample of ``vehicle_status`` (armed: ``arming_state`` 2) and
        ``vehicle_land_detected`` (in air: not ``landed``), and at ``vehicle_local_position``
        samples at most ``max_rate_hz`` (height: ``-z``, vertical speed ``-vz``, m and m/s,
        positive up), each with the newest value of the others (unknown before the first:
        not armed, not in air, NaN). Empty when the log has none of the three.
        """
        streams: list[tuple[F64, str, F64]] = []
        for topic, key in (
            ("vehicle_status", "arming_state"),
            ("vehicle_land_detected", "landed"),
            ("vehicle_local_position", "z"),
            ("vehicle_local_position", "vz"),
        ):
            if not self.has_topic(topic):
                continue
            data, t = self._dataset(topic, 0)
            if key in data:
                streams.append((t, key, np.asarray(data[key], np.float64)))
        if not streams:
            return []
        times = np.unique(
            np.concatenate(
                [t for t, k, _ in streams if k not in ("z", "vz")]
                + [_thin(t, max_rate_hz) for t, k, _ in streams if k == "z"]
            )
        )
        latest: dict[str, F64] = {}
        for t, key, v in streams:
            k = np.searchsorted(t, times, side="right") - 1
            latest[key] = np.where(k >= 0, v[np.maximum(k, 0)], np.nan)
        nan = np.full(len(times), np.nan)
        armed = latest.get("arming_state", nan) == 2
        with np.errstate(invalid="ignore"):
            in_air = latest.get("landed", nan) == 0
        height = -latest.get("z", nan)
        climb = -latest.get("vz", nan)
        return [
            VehicleState(
                float(t), bool(a), bool(f), float(h), float(v), "", "" if math.isnan(h) else "home"
            )
            for t, a, f, h, v in zip(times, armed, in_air, height, climb, strict=True)
        ]

    def px4_verdict(self) -> Px4Verdict | None:
        """PX4's own failure detector (``failure_detector_status``): each ``fd_*`` flag's first
        raise; None when the log does not carry the topic."""
        if not self.has_topic("failure_detector_status"):
            return None
        data, t = self._dataset("failure_detector_status", 0)
        raised: list[tuple[float, str]] = []
        for key in sorted(k for k in data if k.startswith("fd_")):
            on = np.flatnonzero(np.asarray(data[key]).astype(bool))
            if on.size:
                name = key
                if key == "fd_motor" and "motor_failure_mask" in data:
                    mask = int(np.asarray(data["motor_failure_mask"])[on[0]])
                    motors = [str(i) for i in range(32) if mask >> i & 1]
                    name = f"fd_motor (motors {', '.join(motors)})" if motors else key
                raised.append((float(t[on[0]]), name))
        return Px4Verdict(len(t), tuple(sorted(raised)))

    def multicopter(self) -> bool | None:
        """Whether the vehicle is a multicopter: ``vehicle_status.vehicle_type`` (1 rotary wing,
        and not a VTOL), else the ``MAV_TYPE`` parameter; None when the log says neither."""
        if self.has_topic("vehicle_status"):
            data, _ = self._dataset("vehicle_status", 0)
            if "vehicle_type" in data:
                vtol = "is_vtol" in data and bool(np.asarray(data["is_vtol"]).any())
                return bool(int(np.asarray(data["vehicle_type"])[-1]) == 1 and not vtol)
            if "is_rotary_wing" in data:
                vtol = "is_vtol" in data and bool(np.asarray(data["is_vtol"]).any())
                return bool(np.asarray(data["is_rotary_wing"])[-1]) and not vtol
        mav_type = self.parameters.get("MAV_TYPE")
        if mav_type is None:
            return None
        return int(mav_type) in _MULTICOPTER_MAV_TYPES

    # -- internals ---------------------------------------------------------------------------

    def _missing(self, what: str, instance: int) -> LogError:
        cut = " (the file is truncated: the topic may lie beyond the cut)" if self.truncated else ""
        return LogError(
            f"{self.path}: no samples of {what} (instance {instance}){cut}; "
            f"topics with samples: {_describe_topics(self.topics)}"
        )

    def _dataset(self, name: str, instance: int) -> tuple[dict[str, NDArray[Any]], F64]:
        """The topic's fields with rows cleaned, and its time axis, seconds from log start.

        PX4 leaves timestamp 0 on a sample that was never stamped; such rows are dropped (they
        would sit ~start_us before the log, a resampling grid of hours). Rows are then put in
        time order (pyulog keeps file order, which a corrupt section can scramble).
        """
        for d in self._ulog.data_list:
            if d.name == name and d.multi_id == instance:
                raw: Mapping[str, Any] = d.data
                break
        else:
            raise self._missing(name, instance)
        if "timestamp" not in raw:
            raise LogError(f"{self.path}: topic {name} has no timestamp field")
        stamps = np.asarray(raw["timestamp"]).astype(np.int64)
        rows = np.flatnonzero(stamps != 0)
        if rows.size == 0:
            raise LogError(f"{self.path}: topic {name} (instance {instance}) has no stamped sample")
        rows = rows[np.argsort(stamps[rows], kind="stable")]
        t = (stamps[rows] - self.start_us).astype(np.float64) * _US
        return {key: np.asarray(value)[rows] for key, value in raw.items()}, t


# MAV_TYPE of multicopters: quad, coaxial, hexa, octo, tri, dodeca, decarotor
_MULTICOPTER_MAV_TYPES = frozenset({2, 3, 13, 14, 15, 29, 35})


def _thin(t: F64, max_rate_hz: float) -> F64:
    """The samples of ``t`` at least 1/max_rate_hz apart (the first of each interval)."""
    if not len(t):
        return t
    bins = np.floor((t - t[0]) * max_rate_hz)
    return t[np.r_[True, np.diff(bins) > 0]]


def _indexed_keys(data: Mapping[str, Any], prefix: str, suffix: str = "") -> list[str]:
    """``prefix[0]suffix``, ``prefix[1]suffix``, ... as pyulog flattens arrays, in index order."""
    pattern = re.compile(rf"{re.escape(prefix)}\[(\d+)\]{re.escape(suffix)}")
    found = {int(m.group(1)): key for key in data if (m := pattern.fullmatch(key))}
    return [found[i] for i in range(len(found)) if i in found]


def _channels(data: Mapping[str, Any], prefix: str, topic: str, path: Path) -> F64:
    keys = _indexed_keys(data, prefix)
    if not keys:
        raise LogError(f"{path}: topic {topic} has no {prefix}[i] fields")
    return np.stack([np.asarray(data[k], dtype=np.float64) for k in keys], axis=1)


def _field(data: Mapping[str, Any], key: str, topic: str, path: Path) -> F64:
    if key not in data:
        raise LogError(f"{path}: topic {topic} has no field {key!r} (an unknown PX4 version?)")
    return np.asarray(data[key], dtype=np.float64)


def _describe_topics(topics: tuple[TopicInfo, ...]) -> str:
    by_name: dict[str, list[int]] = {}
    for info in topics:
        by_name.setdefault(info.name, []).append(info.instance)
    if not by_name:
        return "none"
    return ", ".join(
        name if ids == [0] else f"{name} (instances {', '.join(map(str, ids))})"
        for name, ids in sorted(by_name.items())
    )


class _ReadWatch:
    """The file handed to pyulog, noting whether a read came back shorter than asked.

    pyulog stops quietly where a cut file ends, so this is how a cut is told from a clean end:
    at a clean end the only short read is the 3-byte message header that finds nothing.
    """

    def __init__(self, handle: io.BufferedReader) -> None:
        self._handle = handle
        self.cut = False

    def read(self, n: int = -1) -> bytes:
        data = self._handle.read(n)
        if n > 0 and len(data) < n and not (n == 3 and not data):
            self.cut = True
        return data

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._handle.seek(offset, whence)

    def tell(self) -> int:
        return self._handle.tell()

    def close(self) -> None:
        self._handle.close()


def read_ulog(path: str | os.PathLike[str]) -> UlogData:
    """Parse a ULog file into memory (about 50 ms for 1.5 MB).

    A file cut short gives what came before the cut, with ``truncated`` set; only a file with
    no logged sample at all is an error.

    Raises:
        LogError: naming the file: it is missing or unreadable, is not a ULog (too short for
            the header, wrong magic bytes), cannot be parsed, or holds no logged sample.
    """
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such file")
    if not p.is_file():
        raise LogError(f"{p}: not a regular file")
    # Imported here, not at the top, so that modules needing only the types of this one (the
    # simulator's profiles) run without pyulog. pyulog ships no type hints, hence the ignore.
    try:
        from pyulog import ULog  # type: ignore[import-untyped]  # noqa: PLC0415
    except ImportError as exc:
        raise LogError(f"{p}: reading ULog files needs pyulog (pip install pyulog)") from exc

    printed = io.StringIO()
    try:
        with open(p, "rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            watch = _ReadWatch(handle)
            # pyulog reports corruption with print(); keep it as diagnostics, off stdout.
            with contextlib.redirect_stdout(printed):
                ulog = ULog(watch)
    except OSError as exc:
        raise LogError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    except Exception as exc:
        # pyulog parses untrusted bytes and can fail in many ways (its ULogException,
        # struct.error, IndexError, ...): every one is this file's problem, reported as such.
        raise LogError(_parse_failure(p, size, exc)) from exc
    diagnostics = tuple(line for line in printed.getvalue().splitlines() if line.strip())
    if watch.cut:
        diagnostics += (f"the file ends inside a message after {size} bytes: it was cut short",)
    # a topic without a timestamp field (a corrupt format definition) cannot be placed in time
    stamped = [d for d in ulog.data_list if "timestamp" in d.data]
    diagnostics += tuple(
        f"topic {d.name} has no timestamp field (a corrupt definition?): ignored"
        for d in ulog.data_list
        if "timestamp" not in d.data
    )
    topics = tuple(sorted((_topic_info(d) for d in stamped), key=_topic_key))
    if not topics:
        state = "it is cut short" if watch.cut else "header and definitions only"
        raise LogError(f"{p}: no logged samples in {size} bytes ({state})")
    start_us = int(ulog.start_timestamp)
    return UlogData(
        path=p,
        start_us=start_us,
        duration_s=(int(ulog.last_timestamp) - start_us) * _US,
        topics=topics,
        parameters=dict(ulog.initial_parameters),
        has_appended_data=bool(ulog.has_data_appended),
        truncated=watch.cut,
        corrupt=bool(ulog.file_corruption),
        diagnostics=diagnostics,
        _ulog=ulog,
    )


def _parse_failure(path: Path, size: int, exc: Exception) -> str:
    if size < _HEADER_SIZE:
        return f"{path}: not a ULog file: {size} bytes, shorter than the {_HEADER_SIZE}-byte header"
    if "Failed to parse header" in str(exc):
        return f"{path}: not a ULog file (it does not start with the ULog magic bytes)"
    return f"{path}: cannot parse as ULog ({type(exc).__name__}: {exc})"


def _topic_info(d: Any) -> TopicInfo:
    stamps = np.asarray(d.data["timestamp"]).astype(np.int64)
    stamps = stamps[stamps != 0]
    span = (int(stamps.max()) - int(stamps.min())) * _US if stamps.size > 1 else 0.0
    rate = (stamps.size - 1) / span if span > 0 else float("nan")
    return TopicInfo(str(d.name), int(d.multi_id), n_samples=len(stamps), rate_hz=rate)


def _topic_key(info: TopicInfo) -> tuple[str, int]:
    return info.name, info.instance
