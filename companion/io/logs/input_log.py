"""The flight recorder's input log: every input of the Pipeline at full precision, one JSON
object per line, so that replay feeds a fresh Pipeline the very same values and reproduces
the run decision for decision (docs/recorder.md has the format's table).

A file looks like this (long lines cut)::

    {"format":"companion-input-log/1","versions":{...},"model_fingerprint":"9c1e...","meta...
    {"k":"sp","t":12.34,"st":NaN,"m":0,"u":0.41200000000000003}
    {"k":"esc","t":12.3405,"st":1734415200.1234,"i":0,"rpm":6012.25,"v":16.0012,"a":4.21,...
    {"k":"veh","t":12.35,"st":NaN,"armed":true,"air":true,"h":18.5,"vz":-0.1,"mode":"POSCTL",...
    {"k":"event","t":12.36,"motor":1,"kind":"warning","signal":"e_rpm","value":0.31}

- Line 1 is the header: ``format`` (:data:`FORMAT`), ``versions`` (companion, Python, NumPy),
  ``model_fingerprint`` and the recorder's ``metadata``.
- ``k`` is the record's kind: ``esc`` (:class:`~companion.telemetry.EscReading`), ``sp``
  (:class:`~companion.telemetry.Setpoint`), ``veh`` (:class:`~companion.telemetry.VehicleState`),
  anything else an :class:`OtherRecord` (events, actions, command attempts and acks, service
  start, the throttle source chosen) whose remaining keys are its fields.
- Floats are written with Python's ``repr`` (the shortest text that reads back as the same
  double), so a value read back is bit for bit the value written; NaN and the infinities use
  the JavaScript literals ``NaN``, ``Infinity``, ``-Infinity`` that Python's json reads and
  writes (a strict JSON parser needs them allowed).
- Crash safety as for the CSV: the writer writes and flushes whole lines; the reader drops a
  torn last line (no newline, or the NUL padding a power cut leaves) and counts it in
  :attr:`InputLogReader.skipped`; a malformed line anywhere else is an
  :class:`InputLogError` naming the file and the line.
"""

from __future__ import annotations

import json
import math
import os
import platform
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any, Final

from companion.errors import CompanionError
from companion.kinds import CONFLICTING_SOURCES, NODE_CHANGED
from companion.telemetry import EscReading, Setpoint, VehicleState

if TYPE_CHECKING:
    from companion.io.logs.flight_log import FlightLogReader

FORMAT: Final = "companion-input-log/1"
FLIGHT_LOG_FORMAT: Final = "companion-input-log/2"
"""The flight recorder's binary file (:mod:`companion.io.logs.flight_log`)."""
#: The kinds of the three typed records; :meth:`FlightRecorder.record` may not use them.
TYPED_KINDS: Final = ("esc", "sp", "veh")
#: Reserved keys of every record line.
RESERVED_KEYS: Final = ("k", "t")

Scalar = str | float | int | bool | None


class InputLogError(CompanionError, ValueError):
    """An input log that cannot be read: missing, empty, not an input log (no
    ``companion-input-log/1`` header), another format version, or a malformed line (named by
    its number)."""


@dataclass(frozen=True, slots=True)
class OtherRecord:
    """An input-log record that is not a reading, a set-point or a vehicle state.

    Attributes:
        kind: what it is (``event``, ``action``, ``command``, ``ack``, ``start``, ...).
        t: s, on the service's monotonic clock (the Pipeline's time).
        fields: the record's other keys and their values.
    """

    kind: str
    t: float
    fields: Mapping[str, Scalar] = field(default_factory=dict)


InputRecord = EscReading | Setpoint | VehicleState | OtherRecord


# -- writing (the line texts; the recorder owns the files) --------------------------------------


def _default(value: object) -> object:
    """NumPy scalars (np.float32, np.int64, np.bool_) to the Python value they hold."""
    item = getattr(value, "item", None)
    if callable(item):
        out = item()
        if isinstance(out, str | float | int | bool) or out is None:
            return out
    raise TypeError(f"a {type(value).__name__} cannot go into the input log")


_ENCODER: Final = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False, default=_default)


def encode_line(obj: Mapping[str, Any]) -> bytes:
    """One input-log line (JSON and its newline) from a record's keys.

    Raises:
        TypeError: a value that is not a str, float, int, bool, None (or a NumPy scalar).
    """
    return (_ENCODER.encode(obj) + "\n").encode()


def versions() -> dict[str, str]:
    """The versions a replay may need to know about: companion, Python, NumPy, the machine."""
    out = {"python": platform.python_version(), "machine": platform.machine()}
    for package in ("companion", "numpy"):
        try:
            out[package] = importlib_metadata.version(package)
        except importlib_metadata.PackageNotFoundError:  # a source tree without metadata
            out[package] = "unknown"
    return out


def header_line(metadata: Mapping[str, str | float], model_fingerprint: str = "") -> bytes:
    """The first line of an input log."""
    return encode_line(
        {
            "format": FORMAT,
            "versions": versions(),
            "model_fingerprint": model_fingerprint,
            "metadata": dict(metadata),
        }
    )


def _num(x: float) -> str:
    """A float as JSON text, exactly: repr (shortest round trip) or the NaN/Infinity literal."""
    text = repr(float(x))
    if text[-1].isdigit():
        return text
    return _NON_FINITE[text]


_NON_FINITE: Final = {"nan": "NaN", "inf": "Infinity", "-inf": "-Infinity"}
SOURCE_CHECKS: Final = ("", CONFLICTING_SOURCES, NODE_CHANGED)
"""The values of an ``esc`` line's optional ``src`` (``EscReading.source_check``)."""


# The two records that arrive at 100 Hz per motor are formatted by hand: the same text as
# encode_line gives (a test holds them together), at a fraction of the cost.
def reading_line(r: EscReading) -> bytes:
    """The line of an ESC reading: both stamps and every field the Pipeline reads.

    ``i`` is the motor (after the params' mapping), as it has been since the format's first
    version; the reading's provenance (``esc_index``, ``node``) is not logged, and comes back
    as -1. Its ``source_check``, which the Pipeline reads, is logged as ``src`` where it is not
    "" (issue 27: a line without it is what every earlier log holds).
    """
    src = f',"src":"{r.source_check}"' if r.source_check else ""
    return (
        f'{{"k":"esc","t":{_num(r.t)},"st":{_num(r.source_t)},"i":{int(r.motor)},'
        f'"rpm":{_num(r.rpm)},"v":{_num(r.voltage)},"a":{_num(r.current)},'
        f'"degc":{_num(r.temperature)},"err":{int(r.error_count)},'
        f'"pwr":{int(r.power_rating_pct)}{src}}}\n'
    ).encode()


def setpoint_line(sp: Setpoint) -> bytes:
    """The line of a set-point."""
    return (
        f'{{"k":"sp","t":{_num(sp.t)},"st":{_num(sp.source_t)},"m":{int(sp.motor)},'
        f'"u":{_num(sp.throttle)}}}\n'
    ).encode()


def vehicle_line(s: VehicleState) -> bytes:
    """The line of a vehicle state."""
    return encode_line(
        {
            "k": "veh",
            "t": float(s.t),
            "st": float(s.source_t),
            "armed": bool(s.armed),
            "air": bool(s.in_air),
            "h": float(s.height_m),
            "vz": float(s.vertical_speed_m_s),
            "mode": str(s.mode),
            "hsrc": str(s.height_source),
            # the flight controller's commanded vertical speed: the silent-ESC rule's evidence
            # (NaN, written as NaN, when it set none); optional when read: older logs lack it
            "vzc": float(s.commanded_vertical_speed_m_s),
        }
    )


def other_line(kind: str, t: float, fields: Mapping[str, Scalar]) -> bytes:
    """The line of any other record.

    Raises:
        InputLogError: ``kind`` is empty or one of :data:`TYPED_KINDS`, or a field is named
            ``k`` or ``t``.
        TypeError: a field value that is not a scalar.
    """
    if not kind or kind in TYPED_KINDS:
        raise InputLogError(f"record kind {kind!r}: empty or reserved ({', '.join(TYPED_KINDS)})")
    clash = [key for key in fields if key in RESERVED_KEYS]
    if clash:
        raise InputLogError(f"record {kind!r}: field name(s) {', '.join(clash)} are reserved")
    scalars = {key: _scalar(value) for key, value in fields.items()}
    return encode_line({"k": kind, "t": float(t), **scalars})


def _scalar(value: object) -> Scalar:
    if value is None or isinstance(value, str | float | int | bool):
        return value
    out = _default(value)  # a NumPy scalar, or TypeError
    assert out is None or isinstance(out, str | float | int | bool)
    return out


# -- reading ------------------------------------------------------------------------------------


def read_input_log(path: str | os.PathLike[str]) -> InputLogReader | FlightLogReader:
    """Open an input log for reading: iterate it for its records in file order.

    Args:
        path: the ``.inputs.jsonl`` file, or the recorder's ``.flight`` file
            (``companion-input-log/2``, :mod:`companion.io.logs.flight_log`), read alike.

    Returns:
        The reader; its header is read and checked here, before the first record.

    Raises:
        InputLogError: the file is missing, unreadable, empty or not an input log. Iterating
            raises it for a malformed line before the last.
    """
    p = Path(path)
    if _format_of(p) == FLIGHT_LOG_FORMAT:  # the recorder's binary file: the same records
        from companion.io.logs.flight_log import FlightLogReader  # noqa: PLC0415 (a cycle)

        return FlightLogReader(p)
    return InputLogReader(p)


def _format_of(path: Path) -> str | None:
    """The header's ``format`` if the file starts with one (None: the text reader decides)."""
    try:
        with open(path, "rb") as f:
            first = f.readline(1 << 20)
    except OSError:
        return None
    if not first.endswith(b"\n") and f'"format":"{FLIGHT_LOG_FORMAT}"'.encode() in first:
        return FLIGHT_LOG_FORMAT  # a flight log cut inside its header: its reader says so
    try:
        obj = json.loads(first)
    except (ValueError, UnicodeDecodeError):
        return None
    value = obj.get("format") if isinstance(obj, dict) else None
    return value if isinstance(value, str) else None


class InputLogReader:
    """The records of one input log in file order (an iterator; a context manager that closes
    the file).

    Attributes:
        path: the file.
        header: the header line's object (``format``, ``versions``, ``model_fingerprint``,
            ``metadata``).
        skipped: lines dropped as a torn tail (0 or 1), known once iteration has ended.
        lines: lines read so far (the header included).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.skipped = 0
        self.lines = 0
        try:
            self._file: IO[bytes] = open(self.path, "rb")  # noqa: SIM115 (closed by close())
        except FileNotFoundError:
            raise InputLogError(f"{self.path}: no such file") from None
        except IsADirectoryError:
            raise InputLogError(f"{self.path}: a directory, not an input log") from None
        except OSError as exc:
            raise InputLogError(f"{self.path}: cannot read: {exc.strerror or exc}") from exc
        try:
            self.header = self._read_header()
        except BaseException:
            self._file.close()
            raise

    def _read_header(self) -> dict[str, Any]:
        first = self._file.readline()
        self.lines = 1
        if not first.strip(b"\x00 \r\n\t"):
            raise InputLogError(f"{self.path}: empty file, not an input log")
        not_log = f"{self.path}: not an input log (line 1 is not a {FORMAT} header)"
        try:
            obj = json.loads(first)
        except (ValueError, UnicodeDecodeError):
            raise InputLogError(not_log) from None
        if not isinstance(obj, dict) or "format" not in obj:
            raise InputLogError(not_log)
        if obj["format"] != FORMAT:
            raise InputLogError(
                f"{self.path}: format {obj['format']!r}, this reader knows {FORMAT!r}"
            )
        if not first.endswith(b"\n"):
            raise InputLogError(f"{self.path}: the header line is torn")
        return obj

    def __iter__(self) -> Iterator[InputRecord]:
        return self

    def __next__(self) -> InputRecord:
        while True:
            line = self._file.readline()
            if not line:
                self.close()
                raise StopIteration
            self.lines += 1
            if not line.endswith(b"\n"):
                # only the last line lacks its newline: a crash while writing it, or the NUL
                # block a power cut leaves
                self.skipped = 1
                self.close()
                raise StopIteration
            if not line.strip():
                continue
            return self._decode(line)

    def _decode(self, line: bytes) -> InputRecord:
        return decode_line(line, f"{self.path}: line {self.lines}")

    def close(self) -> None:
        """Close the file (idempotent)."""
        self._file.close()

    def __enter__(self) -> InputLogReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def decode_line(line: bytes, where: str) -> InputRecord:
    """One input-log line's record (``where`` names the file and line in an error).

    Raises:
        InputLogError: a line that is not a record.
    """
    try:
        obj = json.loads(line)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputLogError(f"{where}: not a JSON record ({exc})") from None
    if not isinstance(obj, dict):
        raise InputLogError(f"{where}: not a JSON object")
    kind = obj.get("k")
    if not isinstance(kind, str) or not kind:
        raise InputLogError(f"{where}: no record kind 'k'")
    g = _Getter(obj, where)
    if kind == "esc":  # "i" is the motor
        src = obj.get("src", "")
        if src not in SOURCE_CHECKS:
            raise InputLogError(f"{where}: 'src' must be one of {SOURCE_CHECKS[1:]}")
        return EscReading(
            g.num("t"), g.integer("i"), g.num("rpm"), g.num("v"), g.num("a"),
            g.num("degc"), g.integer("err"), g.integer("pwr"), g.num("st"),
            source_check=src,
        )  # fmt: skip
    if kind == "sp":
        return Setpoint(g.num("t"), g.integer("m"), g.num("u"), g.num("st"))
    if kind == "veh":
        return VehicleState(
            g.num("t"), g.boolean("armed"), g.boolean("air"), g.num("h"), g.num("vz"),
            g.text("mode"), g.text("hsrc"), g.num("st"),
            commanded_vertical_speed_m_s=g.num("vzc") if "vzc" in obj else math.nan,
        )  # fmt: skip
    fields = {key: value for key, value in obj.items() if key not in RESERVED_KEYS}
    for key, value in fields.items():
        if not (isinstance(value, str | float | int | bool) or value is None):
            raise InputLogError(f"{where}: field {key!r} is not a scalar")
    return OtherRecord(kind, g.num("t"), fields)


class _Getter:
    """Typed access to a record's keys, failing with the file, line and key."""

    def __init__(self, obj: dict[str, Any], where: str) -> None:
        self.obj, self.where = obj, where

    def _get(self, key: str) -> Any:
        if key not in self.obj:
            raise InputLogError(f"{self.where}: {self.obj['k']!r} record without {key!r}")
        return self.obj[key]

    def num(self, key: str) -> float:
        value = self._get(key)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InputLogError(f"{self.where}: {key!r} is {value!r}, not a number")
        return float(value)

    def integer(self, key: str) -> int:
        value = self._get(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputLogError(f"{self.where}: {key!r} is {value!r}, not an integer")
        return value

    def boolean(self, key: str) -> bool:
        value = self._get(key)
        if not isinstance(value, bool):
            raise InputLogError(f"{self.where}: {key!r} is {value!r}, not true/false")
        return value

    def text(self, key: str) -> str:
        value = self._get(key)
        if not isinstance(value, str):
            raise InputLogError(f"{self.where}: {key!r} is {value!r}, not a string")
        return value
