"""The flight recorder's file (``companion-input-log/2``): the input log and the CSV recording's
rows in one binary file, written a block at a time so that the live path pays one ``write``
per block instead of two text lines per reading (docs/recorder.md has the format in full).

A file is a JSON header line, then chunks::

    {"format":"companion-input-log/2","versions":{...},"model_fingerprint":"...",
     "metadata":{...},"layout":{"input":[...],"assessment":[...]},"codes":{...},"states":[...]}
    <chunk> <chunk> ...

Each chunk is a 24-byte little-endian header (``CFLB``, type, 0, n, m, payload bytes, CRC-32
of the payload) and its payload:

- ``BLOCK`` (1): ``n`` inputs as raw records of the header's ``input`` layout (the engine's
  ``cmp_input``), their ``n`` source stamps (``<f8``), their ``n`` power ratings (``<i4``, -1
  for a set-point), then ``m`` assessments of the ``assessment`` layout, one per reading of
  the block, in order;
- ``LINES`` (2): ``n`` input-log lines of :mod:`companion.io.logs.input_log` (the records given
  one at a time: vehicle states, events, a reading or set-point given alone);
- ``ROW`` (3): one CSV row given alone (:meth:`FlightRecorder.assessment`): :data:`ROW_HEAD`
  (the :data:`ROW_FLOATS` as doubles, ``motor`` and ``error_count`` as ``<i8``, the byte
  lengths of the label and the state) and the label and state in UTF-8.

A reading or set-point given alone (:meth:`FlightRecorder.reading`, ``setpoint``) is a
``BLOCK`` of one input and no assessment, packed by hand (``struct``), not a text line.

The header carries the layouts, the kind and flag codes and the state names, so this reader
needs nothing of the engine and an older file reads after the engine's records change.
Floats are the doubles themselves: NaN and the infinities exact, as the text log's ``repr``.

Crash safety: a chunk is one ``write``; a reader stops at a chunk cut short by the end of the
file, one whose CRC fails at the end of the file, or the NUL padding a power cut leaves (all
counted in ``skipped``); anything else damaged is an :class:`InputLogError` naming the byte
offset.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.io.logs import input_log
from companion.io.logs.input_log import InputLogError, InputRecord, decode_line
from companion.kinds import CONFLICTING_SOURCES, NODE_CHANGED
from companion.telemetry import EscReading, Setpoint

FORMAT: Final = "companion-input-log/2"
MAGIC: Final = b"CFLB"
CHUNK: Final = struct.Struct("<4sHHIIII")
"""magic, type, reserved (0), n, m, payload bytes, CRC-32 of the payload."""
BLOCK, LINES, ROW = 1, 2, 3
# the CSV columns a ROW chunk holds, beside label and state (the recording's own names)
ROW_FLOATS: Final = (
    "t", "throttle", "rpm", "voltage", "current", "temperature", "setpoint_age",
    "rpm_hat", "voltage_hat", "current_hat", "temperature_hat", "e_rpm", "e_power", "e_temp",
)  # fmt: skip
ROW_KEYS: Final = (*ROW_FLOATS, "motor", "error_count", "label", "state")
# the input fields a reader reads, in the order _block_records unpacks them
_INPUT_FIELDS: Final = (
    "t", "motor", "throttle", "rpm", "voltage", "current", "temperature", "error_count", "kind",
    "flags", "node",
)  # fmt: skip
ROW_HEAD: Final = struct.Struct(f"<{len(ROW_FLOATS)}dqqHH")
"""A ROW chunk's payload before its label and state: the floats, motor, error_count, the
label's and the state's byte lengths."""
# rows of consecutive ROW chunks given to the exporter at once
_ROWS_AT_ONCE: Final = 4096


# -- writing --------------------------------------------------------------------------------------


def dtype_layout(dtype: np.dtype[Any]) -> dict[str, Any]:
    """A structured dtype as JSON: each field's name, type, shape and offset, and the size."""
    assert dtype.fields is not None
    fields = [
        [name, sub.base.str, list(sub.shape), int(offset)]
        for name, (sub, offset, *_) in dtype.fields.items()
    ]
    return {"fields": fields, "itemsize": int(dtype.itemsize)}


def layout_dtype(layout: Mapping[str, Any]) -> np.dtype[np.void]:
    """The dtype :func:`dtype_layout` described (ValueError if it is not one)."""
    fields = layout["fields"]
    return np.dtype(
        {
            "names": [str(f[0]) for f in fields],
            "formats": [(np.dtype(f[1]), tuple(f[2])) if f[2] else np.dtype(f[1]) for f in fields],
            "offsets": [int(f[3]) for f in fields],
            "itemsize": int(layout["itemsize"]),
        }
    )


def header_line(
    metadata: Mapping[str, str | float],
    model_fingerprint: str,
    *,
    input_dtype: np.dtype[Any],
    assessment_dtype: np.dtype[Any],
    codes: Mapping[str, int],
    states: Sequence[str],
) -> bytes:
    """The first line of a flight log.

    Args:
        codes: ``reading``, ``setpoint``, ``setpoint_elsewhere`` (input kinds) and
            ``conflict``, ``node_changed``, ``error_count`` (input flag bits).
        states: the state names by the assessments' state code.
    """
    return input_log.encode_line(
        {
            "format": FORMAT,
            "versions": input_log.versions(),
            "model_fingerprint": model_fingerprint,
            "metadata": dict(metadata),
            "layout": {
                "input": dtype_layout(input_dtype),
                "assessment": dtype_layout(assessment_dtype),
            },
            "codes": dict(codes),
            "states": list(states),
        }
    )


def chunk(kind: int, n: int, m: int, parts: Sequence[Any]) -> list[Any]:
    """A chunk's header and payload parts (bytes or contiguous arrays), ready for one
    ``writev``."""
    crc, size = 0, 0
    for p in parts:
        crc = zlib.crc32(p, crc)
        size += len(p) if isinstance(p, bytes) else p.nbytes
    return [CHUNK.pack(MAGIC, kind, 0, n, m, size, crc), *parts]


def lines_chunk(lines: Sequence[bytes]) -> list[Any]:
    """Input-log lines as one ``LINES`` chunk."""
    return chunk(LINES, len(lines), 0, [b"".join(lines)])


def chunk_bytes(kind: int, n: int, m: int, payload: bytes) -> bytes:
    """A chunk of one payload as one bytes object (one ``write``): the per-record path."""
    return CHUNK.pack(MAGIC, kind, 0, n, m, len(payload), zlib.crc32(payload)) + payload


# -- reading --------------------------------------------------------------------------------------


class FlightLogReader:
    """The records of a flight log in file order, as :class:`InputLogReader` gives a text
    log's (so replay reads both alike); :meth:`rows` gives the CSV rows instead.

    Attributes:
        path: the file. header: the header line's object. skipped: 1 once a torn tail was
        dropped. chunks: chunks read so far.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.skipped = 0
        self.chunks = 0
        self.lines = 0
        try:
            self._file: IO[bytes] = open(self.path, "rb")  # noqa: SIM115 (closed by close())
        except OSError as exc:
            raise InputLogError(f"{self.path}: cannot read: {exc.strerror or exc}") from exc
        try:
            self.header = self._read_header()
        except BaseException:
            self._file.close()
            raise
        self._records = self._iter_records()

    def _read_header(self) -> dict[str, Any]:
        first = self._file.readline()
        if not first.endswith(b"\n"):
            raise InputLogError(f"{self.path}: the header line is torn")
        try:
            obj = json.loads(first)
            if obj["format"] != FORMAT:
                raise InputLogError(f"{self.path}: format {obj['format']!r}, not {FORMAT!r}")
            self._in = layout_dtype(obj["layout"]["input"])
            names = self._in.names or ()
            self._fields = tuple(names.index(k) for k in _INPUT_FIELDS)  # ValueError: one lacks
            self._as = layout_dtype(obj["layout"]["assessment"])
            codes = {str(k): int(v) for k, v in obj["codes"].items()}
            self._states = [str(s) for s in obj["states"]]
            self._reading = codes["reading"]
            self._setpoints = (codes["setpoint"], codes["setpoint_elsewhere"])
            self._flags = (
                (codes["conflict"], CONFLICTING_SOURCES),
                (codes["node_changed"], NODE_CHANGED),
            )
        except InputLogError:
            raise
        except (ValueError, KeyError, TypeError, IndexError, UnicodeDecodeError) as exc:
            raise InputLogError(f"{self.path}: a damaged flight-log header ({exc!r})") from None
        self.lines = 1
        return obj  # type: ignore[no-any-return]

    # -- chunks

    def _chunks(self) -> Iterator[tuple[int, int, int, bytes, int]]:
        """(type, n, m, payload, offset) of each whole chunk; a torn tail ends it."""
        f = self._file
        while True:
            offset = f.tell()
            head = f.read(CHUNK.size)
            if not head:
                return
            if len(head) < CHUNK.size:
                self._torn(head + f.read())
                return
            magic, kind, _, n, m, size, crc = CHUNK.unpack(head)
            if magic != MAGIC:
                self._torn(head + f.read(), offset, "not a chunk")
                return
            payload = f.read(size)
            if len(payload) < size:
                self.skipped = 1  # cut short by the end of the file: the write in flight
                return
            if zlib.crc32(payload) != crc:
                if f.read(1):
                    raise InputLogError(f"{self.path}: byte {offset}: a damaged chunk (CRC)")
                self.skipped = 1  # the last chunk, half on the card when the power went
                return
            self.chunks += 1
            yield kind, n, m, payload, offset

    def _torn(self, rest: bytes, offset: int = -1, why: str = "") -> None:
        if offset >= 0 and rest.strip(b"\x00"):
            raise InputLogError(f"{self.path}: byte {offset}: {why}")
        self.skipped = 1

    def _block(self, n: int, m: int, payload: bytes, offset: int) -> tuple[Any, ...]:
        k_in, k_as = self._in.itemsize, self._as.itemsize
        if len(payload) != n * (k_in + 12) + m * k_as:
            raise InputLogError(f"{self.path}: byte {offset}: a block of the wrong size")
        inputs = np.frombuffer(payload, self._in, n)
        source_t = np.frombuffer(payload, "<f8", n, n * k_in)
        power = np.frombuffer(payload, "<i4", n, n * (k_in + 8))
        assessments = np.frombuffer(payload, self._as, m, n * (k_in + 12))
        if m and m != int(np.count_nonzero(inputs["kind"] == self._reading)):
            raise InputLogError(f"{self.path}: byte {offset}: assessments without readings")
        return inputs, source_t, power, assessments

    # -- records

    def __iter__(self) -> Iterator[InputRecord]:
        return self

    def __next__(self) -> InputRecord:
        try:
            return next(self._records)
        except StopIteration:
            self.close()
            raise

    def _iter_records(self) -> Iterator[InputRecord]:
        for kind, n, m, payload, offset in self._chunks():
            if kind == BLOCK:
                yield from self._block_records(*self._block(n, m, payload, offset))
            elif kind == LINES:
                for k, line in enumerate(payload.splitlines(keepends=True)):
                    yield decode_line(line, f"{self.path}: byte {offset}, line {k + 1}")
            elif kind != ROW:
                raise InputLogError(f"{self.path}: byte {offset}: chunk type {kind} unknown")

    def _block_records(
        self, inputs: NDArray[np.void], source_t: NDArray[Any], power: NDArray[Any], _: Any
    ) -> Iterator[InputRecord]:
        # one tolist() of the records (tuples in the layout's field order): a block of one
        # input, the per-record path's, costs a few us, not a dozen column conversions
        t, mo, th, rp, vo, cu, te, ec, ki, fl, no = self._fields
        for r, st, pwr in zip(inputs.tolist(), source_t.tolist(), power.tolist(), strict=True):
            kind = r[ki]
            if kind == self._reading:
                yield EscReading(
                    r[t], r[mo], r[rp], r[vo], r[cu], r[te], r[ec], pwr, st, node=r[no],
                    source_check=self._source_check(r[fl]),
                )  # fmt: skip
            elif kind in self._setpoints:
                yield Setpoint(r[t], r[mo], r[th], st)
            else:
                raise InputLogError(f"{self.path}: an input of kind {kind} in a block")

    def _source_check(self, flags: int) -> str:
        for bit, name in self._flags:
            if flags & bit:
                return name
        return ""

    # -- rows

    def rows(self) -> Iterator[dict[str, NDArray[Any]]]:
        """The CSV rows, a chunk's at a time, as columns (``label`` and ``state`` text); the
        values as recorded (the CSV's clamping of huge values is the exporter's)."""
        rows: list[tuple[Any, ...]] = []  # consecutive ROW chunks', given together
        for kind, n, m, payload, offset in self._chunks():
            if kind == BLOCK and m:
                if rows:
                    yield _columns(rows)
                    rows = []
                inputs, _, _, a = self._block(n, m, payload, offset)
                yield self._block_rows(inputs[inputs["kind"] == self._reading], a)
            elif kind == ROW:
                rows.append(self._row(payload, offset))
                if len(rows) >= _ROWS_AT_ONCE:
                    yield _columns(rows)
                    rows = []
        if rows:
            yield _columns(rows)

    def _row(self, payload: bytes, offset: int) -> tuple[Any, ...]:
        """A ROW chunk's values in :data:`ROW_KEYS` order."""
        k = ROW_HEAD.size
        if len(payload) < k:
            raise InputLogError(f"{self.path}: byte {offset}: a row of the wrong size")
        *values, n_label, n_state = ROW_HEAD.unpack_from(payload)
        if len(payload) != k + n_label + n_state:
            raise InputLogError(f"{self.path}: byte {offset}: a row of the wrong size")
        try:
            label = payload[k : k + n_label].decode()
            state = payload[k + n_label :].decode()
        except UnicodeDecodeError:
            raise InputLogError(f"{self.path}: byte {offset}: a row's text is not UTF-8") from None
        return (*values, label, state)

    def _block_rows(self, reads: NDArray[np.void], a: NDArray[np.void]) -> dict[str, NDArray[Any]]:
        pred, err = a["predicted"], a["errors"]
        states = np.asarray([*self._states, "?"])[np.clip(a["state"], 0, len(self._states))]
        return {
            "t": a["t"], "motor": a["motor"].astype(np.int64), "throttle": a["throttle"],
            "rpm": reads["rpm"], "voltage": reads["voltage"], "current": reads["current"],
            "temperature": reads["temperature"],
            "error_count": reads["error_count"].astype(np.int64),
            "label": np.full(len(a), ""), "setpoint_age": a["age"],
            "rpm_hat": pred[:, 0], "voltage_hat": pred[:, 1], "current_hat": pred[:, 2],
            "temperature_hat": pred[:, 3], "e_rpm": err[:, 0], "e_power": err[:, 1],
            "e_temp": err[:, 2], "state": states,
        }  # fmt: skip

    def close(self) -> None:
        """Close the file (idempotent)."""
        self._file.close()

    def __enter__(self) -> FlightLogReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _columns(rows: list[tuple[Any, ...]]) -> dict[str, NDArray[Any]]:
    """ROW chunks' values as the columns :meth:`FlightLogReader.rows` gives."""
    cols = list(zip(*rows, strict=True))
    out: dict[str, NDArray[Any]] = {}
    for k, name in enumerate(ROW_KEYS):
        if name in ("motor", "error_count"):
            out[name] = np.asarray(cols[k], np.int64)
        elif name in ("label", "state"):
            out[name] = np.asarray(cols[k], str)
        else:
            out[name] = np.asarray(cols[k], np.float64)
    return out
