"""The flight recorder's chunks (:mod:`companion.io.logs.flight_log`) made from what it is
given: a block of the live path checked and laid out for one ``writev``
(:func:`block_parts`), and the one-record chunks of the per-record methods (:func:`reading`,
:func:`setpoint`, :func:`row`), packed by hand with ``struct`` into the engine's input layout
and the ``ROW`` layout: one ``bytes``, one ``write``, no JSON (issue 29: the per-record path
costs no more than the text recorder it replaced; docs/performance.md)."""

from __future__ import annotations

import functools
import re
import struct
import zlib
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.detect.assessment import Assessment
from companion.detect.engine import (
    ASSESSMENT_DTYPE,
    CONFLICT,
    HAS_ERROR_COUNT,
    INPUT_DTYPE,
    NODE_CHANGED_FLAG,
    READING,
    SETPOINT,
    SETPOINT_ELSEWHERE,
)
from companion.errors import CompanionError
from companion.io.logs import flight_log
from companion.kinds import CONFLICTING_SOURCES, NODE_CHANGED
from companion.telemetry import EscReading, Setpoint

CODES: Final = {
    "reading": READING,
    "setpoint": SETPOINT,
    "setpoint_elsewhere": SETPOINT_ELSEWHERE,
    "conflict": CONFLICT,
    "node_changed": NODE_CHANGED_FLAG,
    "error_count": HAS_ERROR_COUNT,
}
"""The engine's input kinds and flag bits, written into every file's header."""
_FORBIDDEN_TEXT: Final = re.compile(r"[,\"\r\n\x00]")
_SOURCE_FLAGS: Final[dict[str, int]] = {
    "": 0,
    CONFLICTING_SOURCES: CONFLICT,
    NODE_CHANGED: NODE_CHANGED_FLAG,
}

# One input of INPUT_DTYPE, its source stamp and its power rating: a block's payload of n = 1.
# The fields in the engine's order (checked against the dtype below; a test holds the bytes
# to NumPy's): t throttle age rpm voltage current temperature error_count kind motor flags node
_INPUT_FIELDS: Final = (
    "t", "throttle", "age", "rpm", "voltage", "current", "temperature", "error_count",
    "kind", "motor", "flags", "node",
)  # fmt: skip
ONE_INPUT: Final = struct.Struct("<7dqiiIidi")
if (
    tuple(sorted(INPUT_DTYPE.names or (), key=lambda k: INPUT_DTYPE.fields[k][1])) != _INPUT_FIELDS  # type: ignore[index]
    or ONE_INPUT.size != INPUT_DTYPE.itemsize + 12
    or any(INPUT_DTYPE.fields[k][0].byteorder == ">" for k in _INPUT_FIELDS)  # type: ignore[index]
):  # pragma: no cover (the engine's layout changed: this packer must follow it)
    raise ImportError("recorder_chunks: ONE_INPUT no longer matches the engine's INPUT_DTYPE")
# every one-input chunk's header up to its CRC (magic, BLOCK, 0, n = 1, m = 0, size)
_ONE_HEAD: Final = flight_log.CHUNK.pack(
    flight_log.MAGIC, flight_log.BLOCK, 0, 1, 0, ONE_INPUT.size, 0
)[:-4]


class RecorderError(CompanionError, ValueError):
    """Recorder arguments that cannot work: a size out of range, metadata the files cannot
    hold (the message names the key), a block of the wrong dtypes, lengths or kinds. I/O
    errors are never raised: they are counted."""


def text(value: str) -> str:
    """Text the CSV can hold (no comma, quote, line break or NUL: they become ``_``)."""
    return _FORBIDDEN_TEXT.sub("_", value)


@functools.lru_cache(maxsize=256)
def _text_bytes(value: str) -> bytes:
    # a handful of states and labels, over and over: each one's cleaning and encoding once
    return text(value).encode()


def block_parts(
    inputs: NDArray[np.void],
    source_t: NDArray[np.float64],
    power_pct: NDArray[np.int32],
    assessments: NDArray[np.void],
) -> tuple[list[Any], int, int]:
    """A block's chunk (header and payload parts, for one ``writev``), its inputs and rows.

    Raises:
        RecorderError: what :meth:`FlightRecorder.block` refuses.
    """
    if not isinstance(inputs, np.ndarray) or not isinstance(assessments, np.ndarray):
        raise RecorderError("recorder block: inputs and assessments are NumPy arrays")
    n, m = len(inputs), len(assessments)
    if inputs.dtype != INPUT_DTYPE or assessments.dtype != ASSESSMENT_DTYPE:
        raise RecorderError("recorder block: inputs INPUT_DTYPE, assessments ASSESSMENT_DTYPE")
    st = np.ascontiguousarray(source_t, "<f8")
    pwr = np.ascontiguousarray(power_pct, "<i4")
    if st.shape != (n,) or pwr.shape != (n,):
        raise RecorderError(f"recorder block: {n} inputs, {st.shape} stamps, {pwr.shape} powers")
    # a few dozen kinds: counted in Python, a fraction of a NumPy call's overhead each
    kinds = inputs["kind"].tolist()
    n_read = kinds.count(READING)
    if n_read + kinds.count(SETPOINT) + kinds.count(SETPOINT_ELSEWHERE) != n:
        raise RecorderError("recorder block: readings and set-points only")
    if m != n_read:
        raise RecorderError(f"recorder block: {m} assessments for {n_read} readings")
    parts = [np.ascontiguousarray(inputs), st, pwr, np.ascontiguousarray(assessments)]
    return flight_log.chunk(flight_log.BLOCK, n, m, parts), n, m


def lines(data: bytes) -> bytes:
    """Input-log lines (a vehicle state, an event) as one ``LINES`` chunk."""
    return flight_log.chunk_bytes(flight_log.LINES, data.count(b"\n"), 0, data)


def _one(payload: bytes) -> bytes:
    return _ONE_HEAD + zlib.crc32(payload).to_bytes(4, "little") + payload


def reading(r: EscReading) -> bytes:
    """A reading as a block of one input (every field the text log held, and the node).

    Raises:
        TypeError, ValueError, OverflowError, struct.error: a field the layout cannot hold.
    """
    flags = _SOURCE_FLAGS.get(r.source_check)
    if flags is None:
        raise ValueError(f"source_check {r.source_check!r}: not one of {tuple(_SOURCE_FLAGS)}")
    return _one(
        ONE_INPUT.pack(
            r.t, 0.0, 0.0, r.rpm, r.voltage, r.current, r.temperature, int(r.error_count),
            READING, int(r.motor), flags | HAS_ERROR_COUNT, int(r.node), r.source_t,
            int(r.power_rating_pct),
        )
    )  # fmt: skip


def setpoint(sp: Setpoint) -> bytes:
    """A set-point as a block of one input (its power rating -1, as the live path's).

    Raises:
        TypeError, ValueError, OverflowError, struct.error: a field the layout cannot hold.
    """
    return _one(
        ONE_INPUT.pack(
            sp.t, sp.throttle, 0.0, 0.0, 0.0, 0.0, 0.0, 0, SETPOINT, int(sp.motor), 0, -1,
            sp.source_t, -1,
        )
    )  # fmt: skip


def row(a: Assessment, label: str, error_count: int) -> bytes:
    """One CSV row as a ``ROW`` chunk: the assessment's values exact, label and state as the
    CSV holds them.

    Raises:
        TypeError, ValueError, struct.error: a value of the wrong type.
    """
    m, p, e = a.measured, a.predicted, a.errors
    label_b, state_b = _text_bytes(label), _text_bytes(a.state)
    head = flight_log.ROW_HEAD.pack(
        a.t, a.throttle, m[0], m[1], m[2], m[3], a.setpoint_age, p[0], p[1], p[2], p[3],
        e[0], e[1], e[2], a.motor, error_count, len(label_b), len(state_b),
    )  # fmt: skip
    return flight_log.chunk_bytes(flight_log.ROW, 1, 0, head + label_b + state_b)
