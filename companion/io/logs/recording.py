"""The project's CSV recording: one row per motor sample (shared/DESIGN.md, "CSV recording").

A file looks like this::

    # format: companion-recording/1
    # source: sim
    # fault_onset_s: 12.5
    t,motor,throttle,rpm,voltage,current,temperature,error_count,label
    0.010000,0,0.412000,6012.3,16.0012,4.2100,31.25,0,T
    0.010000,1,0.415000,nan,16.0009,4.2500,31.40,0,T

- Metadata: ``# key: value`` lines before the header. A value that reads as a number (``12.5``,
  ``nan``) comes back as a float, anything else as a stripped string. A ``#`` line without a
  ``key:`` is a comment.
- Columns: the nine of :data:`BASE_COLUMNS`, required; ``setpoint_age`` (s, how old the
  set-point paired with the reading was: the detector's ``command_lost`` rule needs it to
  decide on a replay what it decided live), written always and optional to read (0 where a
  file lacks it: the simulator's command and reading are simultaneous); and optionally the
  eight of :data:`PREDICTION_COLUMNS`. The writer puts them in this order; the reader takes
  them in any order but rejects unknown, duplicate or missing ones.
- Values: fixed-point decimals (:data:`DECIMALS`: t and throttle to 1e-6, rpm to 0.1, volts and
  amperes to 1e-4, degrees to 0.01, relative errors to 1e-6); NaN as ``nan``, infinities as
  ``inf``/``-inf``; ``motor`` and ``error_count`` as integers; ``label`` and ``state`` as plain
  text without commas, quotes or line breaks (no CSV quoting). ``label`` is the propeller/fault
  condition in force at that row (``T``, ``S1``, ``prop_loss``, ...; empty = unknown).
- Crash safety: the writer flushes after every row (and after every block of the bulk path),
  so a crash loses at most the line being written. The reader drops a torn last line (one
  without its newline, or NUL padding a power cut left) and counts it in
  :attr:`Recording.skipped`; a malformed line anywhere else is a :class:`RecordingError` naming
  the line, because silently dropping data from the middle of a flight would hide a real fault.
  Blank lines are ignored.

Both the bulk writer and the reader are vectorized NumPy (no Python loop per row); the row
writer formats with ``%`` and may differ from the bulk path in the last digit at a rounding tie.

This module is the format and its reader; :mod:`companion.io.logs.recording_writer` writes it.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.errors import CompanionError
from companion.telemetry import MEASURED_FIELDS

FORMAT: Final = "companion-recording/1"
BASE_COLUMNS: Final = ("t", "motor", "throttle", "rpm", "voltage", "current", "temperature",
                       "error_count", "label")  # fmt: skip
STREAM_COLUMNS: Final = ("setpoint_age",)
PREDICTION_COLUMNS: Final = ("rpm_hat", "voltage_hat", "current_hat", "temperature_hat", "e_rpm",
                             "e_power", "e_temp", "state")  # fmt: skip
#: Decimal places written for each float column.
DECIMALS: Final[Mapping[str, int]] = {
    "t": 6, "throttle": 6, "setpoint_age": 6, "rpm": 1, "voltage": 4, "current": 4,
    "temperature": 2,
    "rpm_hat": 1, "voltage_hat": 4, "current_hat": 4, "temperature_hat": 2,
    "e_rpm": 6, "e_power": 6, "e_temp": 6,
}  # fmt: skip
INT_COLUMNS: Final = ("motor", "error_count")
TEXT_COLUMNS: Final = ("label", "state")
ALL_COLUMNS: Final = BASE_COLUMNS + STREAM_COLUMNS + PREDICTION_COLUMNS

# The reader refuses longer fields: nothing the writer writes comes close, and a bound keeps
# the vectorized field gather (rows x widest field bytes) from exploding on garbage.
MAX_FIELD_BYTES: Final = 256
_CHUNK_BYTES: Final = 4 << 20
METADATA_KEY: Final = re.compile(r"[A-Za-z_][A-Za-z0-9_.\-]*\Z")
"""What a ``# key: value`` line's key may be (the writer refuses any other)."""
_NUMBER = re.compile(r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf)\Z", re.IGNORECASE)
_COMMA, _NEWLINE, _DOT, _MINUS, _ZERO = 44, 10, 46, 45, 48

Metadata = dict[str, str | float]


class RecordingError(CompanionError, ValueError):
    """A recording that cannot be read or written: missing, empty, no header, unknown or missing
    columns, a malformed line (named by its number), or values the format cannot hold."""


# -- reading --------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Recording:
    """A CSV recording in memory, one array per column, rows in file order.

    Attributes:
        source: the file it came from (or what the caller called the bytes).
        metadata: the ``# key: value`` lines; numbers as floats, the rest as strings.
        columns: column name to array: ``t`` and the other float columns float64 (units of
            shared/DESIGN.md), ``motor`` and ``error_count`` int64, ``label`` and ``state`` str.
        skipped: lines dropped as a torn tail (0 or 1).
    """

    source: str
    metadata: Metadata
    columns: dict[str, NDArray[Any]]
    skipped: int = 0
    _motors: tuple[int, ...] = field(init=False, repr=False, default=())

    def __post_init__(self) -> None:
        motors = tuple(int(m) for m in np.unique(self.columns["motor"]))
        object.__setattr__(self, "_motors", motors)

    def __len__(self) -> int:
        return len(self.columns["t"])

    def __getitem__(self, name: str) -> NDArray[Any]:
        return self.columns[name]

    def __contains__(self, name: object) -> bool:
        return name in self.columns

    def __iter__(self) -> Iterator[str]:
        return iter(self.columns)

    @property
    def motors(self) -> tuple[int, ...]:
        """The motor indices present, ascending."""
        return self._motors

    @property
    def has_predictions(self) -> bool:
        """Whether the file has the prediction columns."""
        return any(name in self.columns for name in PREDICTION_COLUMNS)

    @property
    def measured(self) -> NDArray[np.float64]:
        """(N, 4) float64: rpm, voltage, current, temperature (the model's targets' order)."""
        return np.column_stack([self.columns[name] for name in MEASURED_FIELDS])

    def motor(self, motor: int) -> Recording:
        """The rows of one motor, in file order, as a recording with the same metadata.

        Raises:
            KeyError: no row of that motor.
        """
        if motor not in self._motors:
            raise KeyError(f"{self.source}: no rows of motor {motor} (motors {self._motors})")
        rows = self.columns["motor"] == motor
        return Recording(
            self.source, self.metadata, {k: v[rows] for k, v in self.columns.items()}, 0
        )


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """Read a CSV recording.

    Args:
        path: the ``.csv`` file.

    Returns:
        The recording; a torn last line is dropped and counted in ``skipped``.

    Raises:
        RecordingError: the file is missing or unreadable, empty, has no header, unknown,
            duplicate or missing columns, or a malformed line before the last (the message
            names the file and the line number).
    """
    return parse_recording(read_bytes(path), os.fspath(path))


def read_bytes(path: str | os.PathLike[str]) -> bytes:
    """The bytes of a file, failing as :func:`read_recording` does (for callers that also hash
    them).

    Raises:
        RecordingError: the file is missing or unreadable.
    """
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise RecordingError(f"{os.fspath(path)}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{os.fspath(path)}: a directory, not a recording") from None
    except OSError as exc:
        raise RecordingError(f"{os.fspath(path)}: cannot read: {exc.strerror or exc}") from exc


def parse_recording(data: bytes, source: str = "<bytes>") -> Recording:
    """Parse the bytes of a CSV recording (what :func:`read_recording` does after reading).

    Args:
        data: the whole file.
        source: the name used in error messages and kept as ``Recording.source``.

    Raises:
        RecordingError: as :func:`read_recording`.
    """
    skipped = 0
    end = len(data)
    if data.endswith(b"\x00"):  # a power cut can leave the file's last block as zeros
        end = len(data.rstrip(b"\x00"))
        skipped = 1
    metadata, names, header_line, offset = _split_header(data, end, source)
    last_newline = data.rfind(b"\n", offset, end)
    if last_newline + 1 < end and end > offset:
        end = max(offset, last_newline + 1)  # torn last line: what a crash while writing leaves
        skipped = 1
    if data.find(b"\r", offset, end) >= 0:
        data, offset = data[offset:end].replace(b"\r\n", b"\n"), 0
        end = len(data)
    columns = _parse_body(data, offset, end, names, header_line + 1, source)
    return Recording(source, metadata, columns, skipped)


def _split_header(data: bytes, end: int, source: str) -> tuple[Metadata, list[str], int, int]:
    """Metadata, column names, the header's line number and the offset of the line after it."""
    metadata: Metadata = {}
    pos, lineno, anything = 0, 0, False
    while pos < end:
        stop = data.find(b"\n", pos, end)
        stop = end if stop < 0 else stop
        raw, pos = data[pos:stop].rstrip(b"\r"), stop + 1
        lineno += 1
        text = _decode(raw, source, lineno)
        if not text.strip():
            continue
        anything = True
        if text.startswith("#"):
            key, colon, value = text[1:].partition(":")
            if colon and METADATA_KEY.match(key.strip()):
                metadata[key.strip()] = _metadata_value(value.strip())
            continue
        names = _check_header(text, source, lineno)
        if metadata.get("format", FORMAT) != FORMAT:
            raise RecordingError(
                f"{source}: format {metadata['format']!r}, this reader knows {FORMAT!r}"
            )
        return metadata, names, lineno, min(pos, end)
    if not anything:
        raise RecordingError(f"{source}: empty file")
    raise RecordingError(f"{source}: no header line (expected {','.join(BASE_COLUMNS)})")


def _check_header(text: str, source: str, lineno: int) -> list[str]:
    names = [name.strip() for name in text.split(",")]
    where = f"{source}: line {lineno}"
    if not set(names) & set(BASE_COLUMNS):
        raise RecordingError(
            f"{where}: no header line before the data (expected {','.join(BASE_COLUMNS)})"
        )
    unknown = [n for n in names if n not in ALL_COLUMNS]
    if unknown:
        raise RecordingError(f"{where}: unknown column(s) {', '.join(map(repr, unknown))}")
    duplicate = sorted({n for n in names if names.count(n) > 1})
    if duplicate:
        raise RecordingError(f"{where}: duplicate column(s) {', '.join(duplicate)}")
    missing = [n for n in BASE_COLUMNS if n not in names]
    if missing:
        raise RecordingError(f"{where}: missing column(s) {', '.join(missing)}")
    return names


def _decode(raw: bytes, source: str, lineno: int) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise RecordingError(f"{source}: line {lineno}: not UTF-8 text") from None


def _metadata_value(text: str) -> str | float:
    return float(text) if _NUMBER.match(text) else text


@dataclass(frozen=True)
class _Fields:
    """Where one column's fields lie in the padded body, and whose lines they are."""

    padded: NDArray[np.uint8]
    starts: NDArray[np.int64]  # first byte of each field in ``padded``
    ends: NDArray[np.int64]  # one past the last byte
    linenos: NDArray[np.int64]
    name: str
    source: str

    def error(self, i: int, problem: str) -> RecordingError:
        return RecordingError(f"{self.source}: line {self.linenos[i]}: {self.name}: {problem}")

    def chars(self, rows: slice | NDArray[np.intp], right: bool) -> NDArray[np.uint8]:
        """The fields as a (rows, widest) byte matrix, NUL-padded, aligned left or right.

        Column-major: gathered one character position at a time, and so that the per-row
        checks of :func:`_fixed_point` reduce across contiguous columns (much faster in NumPy).
        """
        starts, ends = self.starts[rows], self.ends[rows]
        widths = ends - starts
        width = max(1, int(widths.max(initial=0)))
        if width > MAX_FIELD_BYTES:
            i = int(np.argmax(widths))
            raise self.error(i, f"a field longer than {MAX_FIELD_BYTES} bytes")
        first = ends - width if right else starts
        chars = np.empty((width, len(starts)), np.uint8)
        index = first.copy()
        for j in range(width):
            np.take(self.padded, index, out=chars[j], mode="clip")  # in range by construction
            index += 1
        cols = np.arange(width)[:, None]
        chars *= cols >= (width - widths) if right else cols < widths
        return chars.T


def _parse_body(
    data: bytes, start: int, end: int, names: list[str], first_line: int, source: str
) -> dict[str, NDArray[Any]]:
    """The complete lines ``data[start:end]`` to column arrays, a few MB at a time.

    The chunks keep every scratch array small enough for the allocator to reuse its memory:
    touching fresh pages for file-sized temporaries costs more than the parsing itself.
    """
    parts: dict[str, list[NDArray[Any]]] = {name: [] for name in names}
    pos, line = start, first_line
    while pos < end:
        stop = data.find(b"\n", min(pos + _CHUNK_BYTES, end) - 1, end) + 1
        chunk = np.frombuffer(data, np.uint8, count=stop - pos, offset=pos)
        columns, n_lines = _parse_chunk(chunk, names, line, source)
        for name, values in columns.items():
            parts[name].append(values)
        pos, line = stop, line + n_lines
    return {
        name: np.concatenate(parts[name]) if parts[name] else _empty(name)
        for name in ALL_COLUMNS
        if name in parts
    }


def _parse_chunk(
    chunk: NDArray[np.uint8], names: list[str], first_line: int, source: str
) -> tuple[dict[str, NDArray[Any]], int]:
    """Complete lines to columns, and the number of lines. Fields are located by the positions
    of commas and newlines, gathered into fixed-width byte matrices, converted by column."""
    ncols = len(names)
    seps = np.flatnonzero((chunk == _COMMA) | (chunk == _NEWLINE))
    at_newline = np.flatnonzero(chunk[seps] == _NEWLINE)
    newlines = seps[at_newline]
    starts = np.concatenate([[0], newlines[:-1] + 1])
    blank = newlines == starts
    fields = np.diff(np.concatenate([[-1], at_newline]))
    bad = np.flatnonzero(~blank & (fields != ncols))
    if len(bad):
        i = int(bad[0])
        raise RecordingError(
            f"{source}: line {first_line + i}: {int(fields[i])} fields, the header has {ncols}"
        )
    if blank.any():
        keep = np.ones(len(seps), bool)
        keep[at_newline[blank]] = False
        seps = seps[keep]
    # the chunk with NULs on both sides, so that every gather window stays inside it
    padded = np.zeros(len(chunk) + 2 * MAX_FIELD_BYTES, np.uint8)
    padded[MAX_FIELD_BYTES : MAX_FIELD_BYTES + len(chunk)] = chunk
    ends = seps.reshape(-1, ncols).T + MAX_FIELD_BYTES  # (columns, rows)
    field_starts = np.empty_like(ends)
    field_starts[0] = starts[~blank] + MAX_FIELD_BYTES
    field_starts[1:] = ends[:-1] + 1
    linenos = first_line + np.flatnonzero(~blank)
    columns = {
        name: _parse_column(_Fields(padded, field_starts[k], ends[k], linenos, name, source))
        for k, name in enumerate(names)
    }
    return columns, len(newlines)


def _empty(name: str) -> NDArray[Any]:
    if name in TEXT_COLUMNS:
        return np.zeros(0, np.str_)
    return np.zeros(0, np.int64 if name in INT_COLUMNS else np.float64)


def _parse_column(fields: _Fields) -> NDArray[Any]:
    if fields.name in TEXT_COLUMNS:
        text = _strings(fields.chars(slice(None), right=False))
        try:
            return text.astype(np.str_)
        except UnicodeDecodeError:  # non-ASCII text: the slower, general decoder
            try:
                return np.char.decode(text, "utf-8")
            except UnicodeDecodeError:
                i = next(i for i, v in enumerate(text) if not _is_utf8(v))
                raise fields.error(i, f"{_show(text[i])} is not UTF-8 text") from None
    numbers, ok = _fixed_point(fields.chars(slice(None), right=True))
    if not ok.all():  # nan, inf, exponents, ...: NumPy's general parser for these rows
        rows = np.flatnonzero(~ok)
        text = _strings(fields.chars(rows, right=False))
        try:
            numbers[rows] = text.astype(np.float64)
        except ValueError:
            i = _first_bad(text)
            raise fields.error(int(rows[i]), f"{_show(text[i])} is not a number") from None
    if fields.name in INT_COLUMNS:
        integral = np.isfinite(numbers) & (numbers == np.rint(numbers))
        bad = np.flatnonzero(~integral | (np.abs(numbers) >= 2.0**53))
        if len(bad):
            i = int(bad[0])
            text = _strings(fields.chars(bad[:1], right=False))[0]
            raise fields.error(i, f"{_show(text)} is not an integer (below 2**53)")
        return numbers.astype(np.int64)
    return numbers


def _fixed_point(chars: NDArray[np.uint8]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Values of right-aligned fields ``-?digits[.digits]`` with the decimals of the first field
    that has a point (the writer gives a column one), and which rows were such fields.

    About five times faster than NumPy's string-to-float cast, and the same value: the digits
    are summed exactly as an integer below 2**53, then divided once by a power of ten.
    """
    n, width = chars.shape
    digit = (chars >= _ZERO) & (chars <= _ZERO + 9)
    with_dot = np.flatnonzero((chars == _DOT).any(axis=1))
    decimals = 0
    if len(with_dot):
        decimals = width - 1 - int(np.flatnonzero(chars[with_dot[0]] == _DOT)[0])
    int_width = width - decimals - (1 if decimals else 0)
    if int_width < 1 or int_width + decimals > 18:  # int64 would overflow: leave it to NumPy
        return np.zeros(n), np.zeros(n, bool)
    ok = digit[:, int_width - 1].copy()
    if decimals:
        ok &= chars[:, int_width] == _DOT
        ok &= digit[:, int_width + 1 :].all(axis=1)
    head, head_digit = chars[:, :int_width], digit[:, :int_width]
    minus = head == _MINUS
    # the integer part is NUL padding, at most one minus, then digits: classes never decrease
    ok &= (head_digit | minus | (head == 0)).all(axis=1)
    classes = np.where(head_digit, 2, minus).astype(np.int8)
    ok &= (np.diff(classes, axis=1) >= 0).all(axis=1) & (minus.sum(axis=1) <= 1)
    digits = (chars - _ZERO) * digit
    mantissa = np.zeros(n, np.int64)
    for j in range(width):
        if not (decimals and j == int_width):
            mantissa *= 10
            mantissa += digits[:, j]
    ok &= mantissa < 2**53
    values = mantissa.astype(np.float64) / 10.0**decimals
    values[minus.any(axis=1)] *= -1.0
    return values, ok


def _strings(chars: NDArray[np.uint8]) -> NDArray[np.bytes_]:
    return np.ascontiguousarray(chars).view(f"S{chars.shape[1]}").reshape(-1)


def _is_utf8(value: bytes) -> bool:
    try:
        value.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def _show(value: bytes) -> str:
    return repr(value.decode("utf-8", errors="replace"))


def _first_bad(values: NDArray[np.bytes_]) -> int:
    # only on the error path: find which field NumPy's cast refused
    for i, value in enumerate(values):
        try:
            np.array([value]).astype(np.float64)
        except ValueError:
            return i
    return 0
