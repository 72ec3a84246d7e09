"""``companion recording export``: a flight log (``.flight``, :mod:`companion.io.logs.flight_log`)
to the two text files of DESIGN.md that the recorder wrote before it went binary: the CSV
recording with its prediction columns and the ``companion-input-log/1`` input log, line for
line what the per-record recorder wrote (the floats exact, the same keys)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.io.logs import input_log
from companion.io.logs.flight_log import FlightLogReader
from companion.io.logs.input_log import InputLogError, OtherRecord
from companion.io.logs.recording import DECIMALS, RecordingError
from companion.io.logs.recording_writer import BLOCK_ROWS, RecordingWriter
from companion.telemetry import EscReading, Setpoint, VehicleState
from companion.util.commands import Subcommands

SUFFIX: Final = ".flight"
# RecordingWriter refuses |x| >= 1e17 / 10**decimals (its fixed-point bound); a decade below
# it, a value is written as the infinity of its sign instead (a garbage frame's rpm, say):
# the CSV keeps its row, the flight log and the text input log the exact value.
_LIMITS: Final = tuple((name, 1e16 / 10.0**d) for name, d in DECIMALS.items())


def export(
    path: str | os.PathLike[str], out_dir: str | os.PathLike[str] | None = None
) -> tuple[Path, Path, int]:
    """Write ``<stem>.csv`` and ``<stem>.inputs.jsonl`` beside ``path`` (or into ``out_dir``).

    Returns:
        The CSV, the input log and how many torn tails were dropped (0 or 1).

    Raises:
        InputLogError: not a flight log, or a damaged one (the byte offset named).
        RecordingError: an output file exists or cannot be written.
    """
    src = Path(path)
    stem = src.name.removesuffix(SUFFIX)
    out = Path(out_dir) if out_dir is not None else src.parent
    csv_path, log_path = out / f"{stem}.csv", out / f"{stem}.inputs.jsonl"
    with FlightLogReader(src) as reader:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordingError(f"{out}: cannot create: {exc.strerror or exc}") from exc
        header = reader.header
        metadata = {**header["metadata"], "input_log": log_path.name}
        _write_input_log(reader, log_path, metadata)
        skipped = reader.skipped
    with FlightLogReader(src) as reader, RecordingWriter(csv_path, metadata, predictions=True) as w:
        pending: list[dict[str, NDArray[Any]]] = []
        size = 0
        for cols in reader.rows():
            pending.append(cols)
            size += len(cols["t"])
            if size >= BLOCK_ROWS:
                _write_rows(w, pending)
                pending, size = [], 0
        _write_rows(w, pending)
    return csv_path, log_path, skipped


def _write_input_log(reader: FlightLogReader, path: Path, metadata: dict[str, Any]) -> None:
    header = reader.header
    first = input_log.encode_line(
        {
            "format": input_log.FORMAT,
            "versions": header.get("versions", {}),
            "model_fingerprint": header.get("model_fingerprint", ""),
            "metadata": metadata,
        }
    )
    try:
        with open(path, "xb") as f:
            f.write(first)
            lines: list[bytes] = []
            for rec in reader:
                lines.append(_line(rec))
                if len(lines) >= 4096:
                    f.write(b"".join(lines))
                    lines.clear()
            f.write(b"".join(lines))
    except FileExistsError:
        raise RecordingError(f"{path}: exists (remove it to export again)") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot write: {exc.strerror or exc}") from exc


def _line(rec: input_log.InputRecord) -> bytes:
    if isinstance(rec, EscReading):
        return input_log.reading_line(rec)
    if isinstance(rec, Setpoint):
        return input_log.setpoint_line(rec)
    if isinstance(rec, VehicleState):
        return input_log.vehicle_line(rec)
    assert isinstance(rec, OtherRecord)
    return input_log.other_line(rec.kind, rec.t, rec.fields)


def _write_rows(w: RecordingWriter, parts: list[dict[str, NDArray[Any]]]) -> None:
    if not parts:
        return
    cols = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    for name, limit in _LIMITS:
        x = np.asarray(cols[name], np.float64)
        cols[name] = np.where(np.abs(x) >= limit, np.copysign(np.inf, x), x)  # NaN stays
    w.write_arrays(**cols)


# -- the command ------------------------------------------------------------------------------


def add_export_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Turn the recorder's .flight files into the CSV recording and the text input log of "
        "DESIGN.md (<stem>.csv, <stem>.inputs.jsonl), beside each file or into --out."
    )
    parser.add_argument("files", nargs="+", type=Path, help="the .flight files")
    parser.add_argument("-o", "--out", type=Path, default=None, help="directory to write into")


def run_export(args: argparse.Namespace) -> int:
    failed = 0
    for f in args.files:
        try:
            csv_path, log_path, skipped = export(f, args.out)
        except (InputLogError, RecordingError) as exc:
            print(f"companion recording export: error: {exc}", file=sys.stderr)
            failed += 1
            continue
        torn = " (a torn last chunk dropped)" if skipped else ""
        print(f"{f} -> {csv_path}, {log_path}{torn}")
    return 1 if failed else 0


class _Export:
    add_arguments = staticmethod(add_export_arguments)
    run = staticmethod(run_export)


EXPORT: Final = _Export()
RECORDING: Final = Subcommands(
    "recording",
    {
        "export": (
            "companion.io.logs.flight_export:EXPORT",
            "a .flight file to its CSV and input log",
        )
    },
    title="subcommands",
    name_subcommands=True,
)
