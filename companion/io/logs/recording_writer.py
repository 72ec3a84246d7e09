"""Writing the project's CSV recording (the format: :mod:`companion.io.logs.recording`).

:class:`RecordingWriter` writes row by row (the live recorder, the rig) or whole columns at a
time (the simulator, >1M rows/s through :func:`format_rows`, NumPy without a Python loop per
row), flushed after every row or block so that a crash loses at most the line being written.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.io.logs.recording import (
    BASE_COLUMNS,
    DECIMALS,
    FORMAT,
    INT_COLUMNS,
    METADATA_KEY,
    PREDICTION_COLUMNS,
    STREAM_COLUMNS,
    TEXT_COLUMNS,
    RecordingError,
)
from companion.telemetry import MotorSample

# columns the caller may leave out: integer 0, text "" (unknown), predictions NaN
_DEFAULTS: Final[Mapping[str, float | int | str]] = {
    "error_count": 0,
    "label": "",
    "setpoint_age": 0.0,
    **{name: ("" if name == "state" else float("nan")) for name in PREDICTION_COLUMNS},
}
_REQUIRED_VALUES: Final = tuple(c for c in BASE_COLUMNS if c not in _DEFAULTS)

# The bulk writer formats this many rows at a time: a ~10 MB scratch matrix, and the block that
# a crash can tear stays small.
BLOCK_ROWS: Final = 65_536
# a field value the writer can produce no larger than this stays exact in int64 fixed point
_FIXED_LIMIT: Final = 1e17
_FORBIDDEN_TEXT = re.compile(r"[,\"\r\n\x00]")
_COMMA, _NEWLINE, _DOT, _MINUS, _ZERO = 44, 10, 46, 45, 48  # ASCII, as the reader's


class RecordingWriter:
    """Write a CSV recording as it happens, flushed after every row or block.

    Use as a context manager::

        with RecordingWriter(path, {"source": "sim", "propeller": "T"}) as rec:
            rec.write_sample(sample, label="T")            # one row (live recorder)
            rec.write_arrays(t=t, motor=0, throttle=u, rpm=rpm, voltage=v, current=c,
                             temperature=temp, label="T")  # many rows at once (simulator)

    Args:
        path: the file to create.
        metadata: ``# key: value`` lines written before the header (source, vehicle, model,
            propeller, fault_onset_s, ...). Keys are identifiers (letters, digits, ``_.-``);
            values str, int or float (floats are written with every digit and ``nan`` as
            ``nan``). ``format`` is written first by the writer itself.
        predictions: add the prediction columns (:data:`PREDICTION_COLUMNS`).
        overwrite: replace an existing file instead of refusing to.

    Raises:
        RecordingError: the file exists (without ``overwrite``) or cannot be created, or the
            metadata cannot be written as ``# key: value`` lines.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: Mapping[str, str | float] | None = None,
        *,
        predictions: bool = False,
        overwrite: bool = False,
    ) -> None:
        self.path = Path(path)
        self.columns: tuple[str, ...] = (
            BASE_COLUMNS + STREAM_COLUMNS + (PREDICTION_COLUMNS if predictions else ())
        )
        self.rows_written = 0
        lines = [f"# format: {FORMAT}"] + [
            f"# {key}: {_metadata_text(key, value)}" for key, value in (metadata or {}).items()
        ]
        self._row_format = ",".join(_percent_format(name) for name in self.columns) + "\n"
        self._checked_text: set[str] = {""}
        # beyond these the fixed-point text would not fit the reader's field bound
        self._limits = {
            n: _FIXED_LIMIT / 10.0 ** DECIMALS[n] for n in self.columns if n in DECIMALS
        }
        try:
            self._file: IO[bytes] = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115
        except FileExistsError:
            raise RecordingError(f"{self.path}: exists (pass overwrite=True to replace)") from None
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create: {exc.strerror or exc}") from exc
        self._write(("\n".join([*lines, ",".join(self.columns)]) + "\n").encode())

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def close(self) -> None:
        """Close the file (idempotent); every row written so far is already on disk."""
        self._file.close()

    def write_row(self, **values: float | str) -> None:
        """Write one row and flush it.

        Args:
            **values: one value per column name. Required: t, motor, throttle, rpm, voltage,
                current, temperature; ``error_count`` defaults to 0, ``label`` and ``state`` to
                "" and the prediction floats to NaN.

        Raises:
            RecordingError: an unknown or missing column, a prediction column in a file without
                them, a non-integer ``motor``/``error_count``, a float of 1e17 / 10**decimals
                or more, a text value with a comma, quote or line break, or a closed writer.
        """
        row = self._complete(values)
        for name in TEXT_COLUMNS:
            if name in row:
                self._check_text(str(row[name]))
        for name in INT_COLUMNS:
            value = row[name]
            if not isinstance(value, int | np.integer) and not (
                isinstance(value, float) and value.is_integer()
            ):
                raise RecordingError(f"{self.path}: column {name!r}: {value!r} is not an integer")
        for name, limit in self._limits.items():
            if isinstance(row[name], float | int) and limit <= abs(row[name]) < math.inf:
                raise RecordingError(f"{self.path}: column {name!r}: {row[name]!r} is too large")
        try:
            line = self._row_format % tuple(row[name] for name in self.columns)
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{self.path}: a value of the wrong type: {exc}") from None
        self._write(line.encode())
        self.rows_written += 1

    def write_sample(
        self, sample: MotorSample, *, label: str = "", error_count: int = 0, **extra: float | str
    ) -> None:
        """Write one :class:`~companion.telemetry.MotorSample` as a row (see :meth:`write_row`).

        Args:
            sample: the sample (SI units).
            label: the propeller/fault condition in force ("" = unknown).
            error_count: the ESC's error counter.
            **extra: prediction columns (``rpm_hat=...``, ``state="fault"``), if the file has
                them.
        """
        self.write_row(
            t=sample.t,
            motor=sample.motor,
            throttle=sample.throttle,
            rpm=sample.rpm,
            voltage=sample.voltage,
            current=sample.current,
            temperature=sample.temperature,
            error_count=error_count,
            label=label,
            setpoint_age=sample.setpoint_age,
            **extra,
        )

    def write_arrays(self, **arrays: ArrayLike) -> int:
        """Write many rows from whole columns, formatted by NumPy (>1M rows/s), flushed per block.

        Args:
            **arrays: one array (or a scalar, broadcast to every row) per column, as in
                :meth:`write_row`; all arrays have the same length.

        Returns:
            The number of rows written.

        Raises:
            RecordingError: as :meth:`write_row`, or arrays of different lengths, a non-integer
                ``motor``/``error_count``, or a float of 1e17 / 10**decimals or more (nothing
                is written then).
        """
        full = self._complete(arrays)
        cols: dict[str, NDArray[Any]] = {}
        for name in self.columns:
            cols[name] = self._column(name, full[name])
        lengths = {len(a) for a in cols.values() if a.ndim == 1}
        if len(lengths) > 1:
            raise RecordingError(f"{self.path}: columns of different lengths {sorted(lengths)}")
        n = lengths.pop() if lengths else 1
        blocks = {name: np.broadcast_to(a, (n,)) for name, a in cols.items()}
        for a in range(0, n, BLOCK_ROWS):
            part = [(name, blocks[name][a : a + BLOCK_ROWS]) for name in self.columns]
            self._write(format_rows(part))
        self.rows_written += n
        return n

    def _complete(self, values: Mapping[str, Any]) -> dict[str, Any]:
        unknown = [k for k in values if k not in self.columns]
        if unknown:
            extra = [k for k in unknown if k in PREDICTION_COLUMNS]
            why = " (the writer was made without predictions=True)" if extra else ""
            raise RecordingError(f"{self.path}: unknown column(s) {', '.join(unknown)}{why}")
        missing = [k for k in _REQUIRED_VALUES if k not in values]
        if missing:
            raise RecordingError(f"{self.path}: no value for column(s) {', '.join(missing)}")
        return {name: values.get(name, _DEFAULTS.get(name)) for name in self.columns}

    def _column(self, name: str, value: ArrayLike) -> NDArray[Any]:
        array = np.asarray(value, dtype=np.str_ if name in TEXT_COLUMNS else None)
        if array.ndim > 1:
            raise RecordingError(f"{self.path}: column {name!r} is {array.ndim}-D, not 1-D")
        if name in TEXT_COLUMNS:
            same = array.ndim == 0 or len(array) == 0 or bool(np.all(array == array[0]))
            for item in array.reshape(-1)[:1] if same else np.unique(array):
                self._check_text(str(item))
            return array
        if name in INT_COLUMNS and array.dtype.kind in "iub":
            return np.asarray(array, np.int64)
        try:
            as_float = np.asarray(array, np.float64)
        except (TypeError, ValueError):
            raise RecordingError(f"{self.path}: column {name!r} is not numeric") from None
        if name in INT_COLUMNS:
            if not np.all(np.isfinite(as_float) & (as_float == np.rint(as_float))):
                raise RecordingError(f"{self.path}: column {name!r} holds non-integers")
            return as_float.astype(np.int64)
        finite = as_float[np.isfinite(as_float)]
        if len(finite) and np.max(np.abs(finite)) >= self._limits[name]:
            big = float(np.max(np.abs(finite)))
            raise RecordingError(f"{self.path}: column {name!r}: {big:g} is too large to write")
        return as_float

    def _check_text(self, text: str) -> None:
        if text in self._checked_text:
            return
        if _FORBIDDEN_TEXT.search(text):
            raise RecordingError(
                f"{self.path}: text {text!r} has a comma, quote, line break or NUL, which the "
                "format cannot hold"
            )
        try:
            text.encode("utf-8")
        except UnicodeEncodeError:  # a lone surrogate, say
            raise RecordingError(f"{self.path}: text {text!r} is not valid Unicode") from None
        self._checked_text.add(text)

    def _write(self, data: bytes) -> None:
        if self._file.closed:
            raise RecordingError(f"{self.path}: the writer is closed")
        self._file.write(data)
        self._file.flush()  # to the OS: a crash of this process then loses nothing written


def _metadata_text(key: str, value: str | float) -> str:
    if not METADATA_KEY.match(key):
        raise RecordingError(f"metadata key {key!r}: use letters, digits and _ . - only")
    if key == "format":
        raise RecordingError("metadata key 'format' is the writer's own")
    if isinstance(value, bool) or not isinstance(value, str | int | float):
        raise RecordingError(f"metadata {key!r}: a str, int or float, not {type(value).__name__}")
    text = repr(value) if isinstance(value, float) else str(value)
    if "\n" in text or "\r" in text:
        raise RecordingError(f"metadata {key!r}: the value has a line break")
    return text


def _percent_format(name: str) -> str:
    if name in DECIMALS:
        return f"%.{DECIMALS[name]}f"
    return "%d" if name in INT_COLUMNS else "%s"


# -- the vectorized formatter -----------------------------------------------------------------


def format_rows(columns: list[tuple[str, NDArray[Any]]]) -> bytes:
    """Rows of CSV text from whole columns, without a Python loop per row.

    Each column becomes a byte matrix, one row per character position (numbers right-aligned,
    text left-aligned, NUL-padded), so that the digit loops write contiguous memory. The
    matrices are laid side by side in a (rows, line width) matrix with a separator after each,
    and the NULs squeezed out in one pass, which leaves each line's fields joined by commas.

    Args:
        columns: (name, 1-D array) pairs in file order; float columns (those in
            :data:`DECIMALS`) float64, ``motor``/``error_count`` int64, text columns str.

    Raises:
        RecordingError: a float too large for its decimals.
    """
    n = len(columns[0][1]) if columns else 0
    blocks: list[NDArray[np.uint8]] = []
    for name, values in columns:
        if name in TEXT_COLUMNS:
            blocks.append(_text_chars(values))
        elif name in INT_COLUMNS:
            blocks.append(_fixed_chars(values.astype(np.int64), 0))
        else:
            blocks.append(_float_chars(name, values.astype(np.float64)))
    lines = np.zeros((n, sum(len(b) + 1 for b in blocks)), np.uint8)
    col = 0
    for block in blocks:
        lines[:, col : col + len(block)] = block.T  # a transpose per column: cheap, cache-sized
        col += len(block)
        lines[:, col] = _COMMA
        col += 1
    lines[:, -1] = _NEWLINE
    return lines.tobytes().translate(None, b"\x00")  # faster than a NumPy boolean compress


def _float_chars(name: str, x: NDArray[np.float64]) -> NDArray[np.uint8]:
    decimals = DECIMALS[name]
    finite = np.isfinite(x)
    scaled = np.rint(np.where(finite, x, 0.0) * 10.0**decimals)
    if np.any(np.abs(scaled) >= _FIXED_LIMIT):
        big = float(np.max(np.abs(x[finite])))
        raise RecordingError(f"column {name!r}: {big:g} is too large to write")
    chars = _fixed_chars(scaled.astype(np.int64), decimals)
    if not finite.all():
        width = chars.shape[0]
        chars[:, ~finite] = 0
        for text, rows in ((b"nan", np.isnan(x)), (b"inf", x == np.inf), (b"-inf", x == -np.inf)):
            if rows.any():
                chars[width - len(text) :, rows] = np.frombuffer(text, np.uint8)[:, None]
    return chars


def _fixed_chars(scaled: NDArray[np.int64], decimals: int) -> NDArray[np.uint8]:
    """Decimal text of ``scaled / 10**decimals``, (width, rows), right-aligned."""
    n = len(scaled)
    magnitude = np.abs(scaled)
    int_digits = len(str(int(magnitude.max(initial=0)) // 10**decimals))
    # sign, integer digits, point, decimals; at least 4 wide so that "-inf" fits
    width = max(4, 1 + int_digits + (decimals + 1 if decimals else 0))
    chars = np.zeros((width, n), np.uint8)
    q = magnitude.copy()
    r = np.empty_like(q)
    row = width - 1
    for _ in range(decimals):
        np.divmod(q, 10, out=(q, r))
        np.add(r, _ZERO, out=chars[row], casting="unsafe")
        row -= 1
    if decimals:
        chars[row] = _DOT
        row -= 1
    shown = np.ones(n, np.int64)
    np.divmod(q, 10, out=(q, r))
    np.add(r, _ZERO, out=chars[row], casting="unsafe")  # the units digit, even of 0
    for _ in range(int_digits - 1):
        row -= 1
        more = q > 0
        np.divmod(q, 10, out=(q, r))
        np.add(r, _ZERO, out=chars[row], where=more, casting="unsafe")
        shown += more
    negative = np.flatnonzero(scaled < 0)
    if len(negative):
        sign_row = width - 1 - (decimals + 1 if decimals else 0) - shown[negative]
        chars[sign_row, negative] = _MINUS
    return chars


def _text_chars(values: NDArray[np.str_]) -> NDArray[np.uint8]:
    """UTF-8 of the text, (width, rows), left-aligned."""
    n = len(values)
    if n and np.all(values == values[0]):  # the common case: one label for the whole block
        unique, inverse = values[:1], np.zeros(n, np.intp)
    else:
        unique, inverse = np.unique(values, return_inverse=True)
    encoded = np.array([str(u).encode() for u in unique], dtype=np.bytes_)
    width = encoded.dtype.itemsize
    return np.ascontiguousarray(encoded[inverse].view(np.uint8).reshape(n, width).T)
