"""One log through a fresh Pipeline, as a picklable job: what ``companion replay`` runs for a
file, for each file of a directory on a process pool (``--jobs``), and on Dask workers
(``--scheduler``).
"""

from __future__ import annotations

import os
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from companion.core.assemble import build_pipeline
from companion.detect.calibration import CalibrationError
from companion.detect.stream import Pipeline
from companion.errors import CompanionError
from companion.io.logs.sources import load
from companion.replay.engine import ReplayResult, replay
from companion.replay.report import to_json
from companion.respond.stage import ResponseStage


@dataclass(frozen=True)
class Options:
    """How to replay (the command's options that reach a worker).

    Attributes:
        model, calibration: files (None: the shipped model and its calibration).
        pwm_min, pwm_max, n_motors: the raw-output mapping (ULog ``actuator_outputs``, tlog).
        what_if: ``key=value`` settings of the response stage (None: do not ask it).
        keep_series: keep the per-motor series (plots, CSV).
    """

    model: str | None = None
    calibration: str | None = None
    pwm_min: float = 1000.0
    pwm_max: float = 2000.0
    n_motors: int | None = None
    what_if: tuple[tuple[str, str], ...] | None = None
    keep_series: bool = False


def make_pipeline(opts: Options, n_motors: int) -> Pipeline:
    """A fresh Pipeline over the options' model and calibration for ``n_motors`` motors (the
    calibration's count when the log names none), as every session builds one
    (:func:`companion.core.assemble.build_pipeline`)."""
    return build_pipeline(opts.model, opts.calibration, n_motors)


def make_stage(opts: Options, pipeline: Pipeline) -> ResponseStage | None:
    """The response stage the options ask for (``--what-if``), or None."""
    if opts.what_if is None:
        return None
    from companion.replay.what_if import build_stage  # noqa: PLC0415

    return build_stage(dict(opts.what_if), pipeline)


def replay_path(path: str | os.PathLike[str], opts: Options) -> ReplayResult:
    """Load and replay one log.

    Raises:
        CompanionError: the log, the model, the calibration or the what-if settings cannot
            be used (the message says which).
    """
    log = load(path, pwm_min=opts.pwm_min, pwm_max=opts.pwm_max, n_motors=opts.n_motors)
    try:
        pipeline = make_pipeline(opts, log.n_motors)
    except CalibrationError as exc:
        raise CalibrationError(
            f"{path}: {log.n_motors} motor(s) in the log (--motors N if the vehicle has more): "
            f"{exc}"
        ) from exc
    return replay(log, pipeline, stage=make_stage(opts, pipeline), keep_series=opts.keep_series)


def replay_job(path: str, opts: Options) -> dict[str, Any]:
    """:func:`replay_path` for a batch: the JSON report, or ``{"source", "error"}`` when the
    file fails (a batch never stops for one file). A bug is reported as such, with its
    traceback's last line, rather than killing the worker pool."""
    try:
        return to_json(replay_path(path, opts))
    except CompanionError as exc:
        text = str(exc)
    except Exception as exc:  # one bad file must not stop a fleet's batch
        last = traceback.format_exception_only(exc)[-1].strip()
        text = f"internal error: {last}"
    # the error names its file, so a batch's failures can be found (issue 27, finding 8)
    return {"source": str(path), "error": text if str(path) in text else f"{path}: {text}"}


LOG_SUFFIXES: Final = (".ulg", ".tlog", ".csv", ".jsonl", ".flight")
"""Names that say a file is a flight log (a PX4 log, a tlog, a companion recording or input
log, the flight recorder's ``.flight`` file): such a file is replayed whatever its content, so
an empty or corrupt one is a named failure of the batch, never a silently counted "other
file" (issue 27, finding 8)."""


def find_logs(directory: Path) -> tuple[list[Path], list[Path]]:
    """The files under ``directory`` (recursively, sorted) to replay, and the others.

    To replay: every file that is a log by its content, every file named as one
    (:data:`LOG_SUFFIXES`) whatever its content, and every file that cannot be read (its
    replay fails with the reason, and the batch exits 1). The others (notes, plots) are
    counted only."""
    from companion.io.logs.detect import sniff  # noqa: PLC0415

    logs: list[Path] = []
    others: list[Path] = []
    for p in sorted(x for x in directory.rglob("*") if x.is_file()):
        try:
            with open(p, "rb") as f:
                head = f.read(4096)
        except OSError:
            logs.append(p)  # its replay names the reason (permission denied, say)
            continue
        named = p.name.lower().endswith(LOG_SUFFIXES)
        (logs if named or sniff(head) is not None else others).append(p)
    return logs, others
