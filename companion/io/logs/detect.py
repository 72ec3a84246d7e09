"""What a flight log is (by its content, not its name) and what every reader gives back.

Formats, told apart by their first bytes (:func:`detect_format`):

- ``ulog``: PX4's ULog, the magic ``ULog`` followed by ``01 12 35``;
- ``tlog``: a MAVLink telemetry log (QGroundControl, MAVProxy): records of an 8-byte
  big-endian microsecond timestamp followed by one MAVLink 1 (``0xFE``) or 2 (``0xFD``) frame;
- ``input_log``: the onboard service's full-precision input log, JSON lines whose first line
  holds ``"format":"companion-input-log/1"``;
- ``csv``: the project's CSV recording (``# key: value`` lines, then a header with ``t`` and
  ``motor``).

Each reader returns a :class:`FlightLog`: flat tables of ESC readings, throttle set-points and
already paired samples (the CSV), the vehicle states, and, in plain words, what it took from the
log (:attr:`FlightLog.provided`) and what a user should know about it (:attr:`FlightLog.warnings`:
idle, short, not a multicopter, no ESC telemetry, time going backwards, a cut file). Replay and
every command that reads a log print these, so no log is used silently.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Literal

import numpy as np
from numpy.typing import NDArray

from companion.errors import CompanionError
from companion.telemetry import VehicleState

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
I8 = NDArray[np.int8]
LogFormat = Literal["ulog", "tlog", "input_log", "csv"]
FORMATS: Final = ("ulog", "tlog", "input_log", "csv")
ULOG_MAGIC: Final = b"ULog\x01\x12\x35"
INPUT_LOG_TAG: Final = b'"format":"companion-input-log/'
_SNIFF_BYTES: Final = 4096
#: A log shorter than this (s of ESC telemetry or set-points) is warned about as "short".
SHORT_LOG_S: Final = 10.0

# kinds of the replay order (FlightLog.order)
SETPOINT: Final = 0
ESC: Final = 1
SAMPLE: Final = 2
VEHICLE: Final = 3
TICK: Final = 4


class LogError(CompanionError, ValueError):
    """A flight log that cannot be used: missing, of no known format, cut short with nothing
    usable, or lacking what was asked for. The message names the file and the problem."""


@dataclass(frozen=True, eq=False)
class EscTable:
    """ESC readings, one row per report of one ESC, in the log's order.

    Attributes:
        t: s from the log start. motor: the motor the ESC drives (0-based). rpm, voltage,
        current, temperature: rpm, V, A, degC (NaN where the log lacks the field).
        error_count: the ESC's counter (0 where the log has none). source_t: the source's
        own stamp (s; NaN where none).
    """

    t: F64
    motor: I64
    rpm: F64
    voltage: F64
    current: F64
    temperature: F64
    error_count: I64
    source_t: F64

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True, eq=False)
class SetpointTable:
    """Throttle set-points, one row per motor command: t (s), motor, throttle in [0, 1]."""

    t: F64
    motor: I64
    throttle: F64
    source_t: F64

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True, eq=False)
class SampleTable:
    """Already paired motor samples (the CSV recording's rows): the fields of
    :class:`companion.telemetry.MotorSample` plus the error counter."""

    t: F64
    motor: I64
    throttle: F64
    rpm: F64
    voltage: F64
    current: F64
    temperature: F64
    error_count: I64
    setpoint_age: F64

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class Px4Verdict:
    """PX4's own ``failure_detector_status`` in a log: the flags it raised and when.

    Attributes:
        samples: how many status samples the log holds.
        raised: (t, flag) for each flag's first raise (``fd_motor``, ``fd_roll``, ...), with the
            motor mask for ``fd_motor`` as ``fd_motor (motors 2)``.
    """

    samples: int
    raised: tuple[tuple[float, str], ...]

    def describe(self) -> str:
        if not self.raised:
            return f"PX4's failure detector: no flag raised in {self.samples} status samples"
        flags = ", ".join(f"{name} at {t:.2f} s" for t, name in self.raised)
        return f"PX4's failure detector: {flags}"


@dataclass(frozen=True, eq=False)
class FlightLog:
    """What a reader took from one log, ready for replay.

    Attributes:
        path: the file. format: one of :data:`FORMATS`.
        esc: ESC readings (None: none in the log). setpoints: throttle set-points (None: none).
        samples: paired samples (the CSV recording; None for the other formats).
        vehicle: the vehicle states (armed, in air, height), time-ordered.
        order: the replay order as (kind, row) arrays (kinds :data:`SETPOINT`, :data:`ESC`,
            :data:`SAMPLE`, :data:`VEHICLE`, :data:`TICK`): the file order of a tlog or an
            input log, the time order of a ULog's separate topics.
        ticks: times (s) of the service's periodic ticks (input logs that record them).
        duration_s: the span of the log's records.
        n_motors: motors seen (in set-points, readings or samples).
        provided: one line per thing taken from the log (topic, motors, span, rate).
        warnings: what a user should know before trusting a result on this log.
        px4: PX4's own failure detector's verdict, where the log carries it.
        multicopter: True, False, or None where the log does not say.
        truncated: the file was cut short (the data is what came before the cut).
    """

    path: Path
    format: LogFormat
    esc: EscTable | None
    setpoints: SetpointTable | None
    samples: SampleTable | None
    vehicle: tuple[VehicleState, ...]
    order: tuple[I8, I64]
    duration_s: float
    n_motors: int
    provided: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    px4: Px4Verdict | None = None
    multicopter: bool | None = None
    truncated: bool = False
    ticks: F64 = field(default_factory=lambda: np.zeros(0))


def detect_format(path: str | os.PathLike[str]) -> LogFormat:
    """The format of a log file, from its first bytes.

    Raises:
        LogError: the file is missing, unreadable, empty, or of no known format (the message
            shows its first bytes).
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(_SNIFF_BYTES)
    except FileNotFoundError:
        raise LogError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise LogError(f"{p}: a directory, not a log file") from None
    except OSError as exc:
        raise LogError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    found = sniff(head)
    if found is not None:
        return found
    if not head.strip(b"\x00 \t\r\n"):
        raise LogError(f"{p}: empty file ({len(head)} bytes of nothing)")
    raise LogError(
        f"{p}: not a flight log this program reads (a PX4 .ulg, a MAVLink .tlog, a companion "
        f"CSV recording or input log); it starts with {head[:16]!r}"
    )


def sniff(head: bytes) -> LogFormat | None:
    """The format of a file starting with ``head`` (a few kB), or None."""
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    first_line = head.split(b"\n", 1)[0]
    if first_line.lstrip().startswith(b"{") and INPUT_LOG_TAG in first_line.replace(b" ", b""):
        return "input_log"
    if _looks_like_tlog(head):
        return "tlog"
    if _looks_like_csv(head):
        return "csv"
    return None


def _looks_like_tlog(head: bytes) -> bool:
    """Two consecutive records (timestamp + frame) whose lengths agree, or one that fills the
    whole file (a tlog of one message)."""
    pos, frames = 0, 0
    while frames < 2:
        if len(head) < pos + 8 + 8:
            return frames >= 1 and pos == len(head)
        magic = head[pos + 8]
        if magic == 0xFE:
            size = 8 + 6 + head[pos + 9] + 2
        elif magic == 0xFD:
            signed = head[pos + 10] & 0x01
            size = 8 + 10 + head[pos + 9] + 2 + (13 if signed else 0)
        else:
            return False
        (stamp,) = struct.unpack_from(">Q", head, pos)
        if stamp == 0:
            return False
        pos += size
        frames += 1
        if pos > len(head):
            return frames == 1 and len(head) < _SNIFF_BYTES
    return True


def _looks_like_csv(head: bytes) -> bool:
    try:
        text = head.decode("utf-8", errors="strict")
    except UnicodeDecodeError:
        # the sniffed block may end inside a multi-byte character
        try:
            text = head[:-4].decode("utf-8")
        except UnicodeDecodeError:
            return False
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            if "companion-recording/" in stripped:
                return True
            continue
        names = {name.strip() for name in stripped.split(",")}
        return {"t", "motor"} <= names
    return False


def time_order(parts: list[tuple[int, F64]]) -> tuple[I8, I64]:
    """The replay order of separately logged streams: by time; at equal times by the order of
    ``parts`` (set-points first, so a reading is paired with the command logged with it).

    Args:
        parts: (kind, times) per stream.
    """
    kinds = [np.full(len(t), kind, np.int8) for kind, t in parts]
    rows = [np.arange(len(t), dtype=np.int64) for _, t in parts]
    times = [np.asarray(t, np.float64) for _, t in parts]
    if not parts:
        return np.zeros(0, np.int8), np.zeros(0, np.int64)
    k, r, t = np.concatenate(kinds), np.concatenate(rows), np.concatenate(times)
    rank = np.concatenate([np.full(len(p[1]), i) for i, p in enumerate(parts)])
    idx = np.lexsort((r, rank, t))
    return k[idx], r[idx]


def rate_hz(t: F64) -> float:
    """The median rate (Hz) of a time series (NaN below two distinct times)."""
    d = np.diff(np.sort(np.asarray(t, np.float64)))
    d = d[d > 0]
    return float(1.0 / np.median(d)) if d.size else float("nan")


def describe_span(t: F64) -> str:
    """``12.0-43.5 s`` (or ``none``)."""
    if len(t) == 0:
        return "none"
    return f"{float(np.min(t)):.1f}-{float(np.max(t)):.1f} s"


def usage_warnings(
    setpoints: SetpointTable | None,
    esc: EscTable | None,
    samples: SampleTable | None,
    idle_throttle: float = 0.1,
) -> list[str]:
    """The warnings every reader gives: no ESC telemetry, idle (throttle never above idle),
    short, time going backwards, duplicated stamps."""
    out: list[str] = []
    throttle = (
        samples.throttle if samples is not None else setpoints.throttle if setpoints else None
    )
    esc_t = samples.t if samples is not None else esc.t if esc is not None else None
    if esc_t is None or len(esc_t) == 0:
        out.append("no ESC telemetry: nothing here can be judged by the model")
    if throttle is None or len(throttle) == 0:
        out.append("no throttle set-points: readings cannot be paired with commands")
    elif not np.any(np.asarray(throttle) >= idle_throttle):
        out.append(
            f"idle: the throttle never reaches {idle_throttle:g} (disarmed or on the ground "
            f"throughout): nothing to judge"
        )
    times = [x for x in (esc_t, setpoints.t if setpoints else None) if x is not None and len(x)]
    if times:
        span = max(float(np.max(x)) for x in times) - min(float(np.min(x)) for x in times)
        if span < SHORT_LOG_S:
            out.append(f"short: {span:.1f} s of data")
    for name, t, motor in (
        (
            "ESC readings",
            esc_t,
            samples.motor if samples is not None else esc.motor if esc else None,
        ),
    ):
        if t is None or motor is None or len(t) < 2:
            continue
        back = dup = 0
        for m in np.unique(motor):
            tm = np.asarray(t)[motor == m]
            d = np.diff(tm)
            back += int(np.sum(d < 0))
            dup += int(np.sum(d == 0))
        if back:
            out.append(f"time goes backwards {back} times in the {name}")
        if dup:
            out.append(f"{dup} duplicated timestamps in the {name} of one motor")
    return out
