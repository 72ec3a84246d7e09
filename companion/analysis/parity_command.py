"""``companion evaluate parity``: the compiled engine against the Python oracle over the
benchmark's scenarios, the demo's flights and the live streams.

``companion --help`` imports this module for its options, so it imports nothing heavy.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

from companion.errors import CompanionError

DESCRIPTION = """\
The detector is compiled (cext/cmp_engine.c, bound as companion._rnn.Engine, behind
detect/stream.Pipeline); its rules are also written in Python (detect/oracle.py,
OraclePipeline). This feeds both the same inputs and compares everything: per reading every
field of the assessment (state, reason, throttle, measured, predictions, errors, statistics,
set-point age, events), every event, and at the end the states, reasons, diagnoses, reading
periods and counters. The engine is fed one input at a time (push, push_setpoint, tick) and
the whole flight at once (Pipeline.run); each is compared with the oracle, exactly: floats
bit for bit, NaN equal to NaN.

The flights: the detection benchmark's scenarios (healthy runs of each kind; every fault
condition x kind x onset in both of its seed ranges, 4000000 and the held-apart 8000000;
closed loop), each as recorded samples and as live ESC readings after their set-points; the
demo's flights (the mock X500's DroneCAN bus through the real decoder into the service's
core, in virtual time); and live streams that fail as live streams do (set-points on another
clock, overtaken or late, a clock stepping back, a silent motor, conflicting sources, a node
change, jumping error counters, NaN and impossible values, slow motors, a common cause,
envelope excursions).

One difference is allowed, reported apart: a tie, a statistic within 1e-6 (relative) of its
threshold deciding one reading apart. Anything else is a mismatch: the command exits 1."""

EPILOG = """\
examples:
  companion evaluate parity                        # one run per cell, every class
  companion evaluate parity --classes live,demo    # the live-shaped streams only
  companion evaluate parity --seeds 3 --jobs 4 --json parity.json
  companion evaluate parity --classes D2,prop_loss --duration 20"""


class ParityCommandError(CompanionError):
    """Options the parity run cannot take (the message says which)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "--seeds",
        type=int,
        default=1,
        metavar="N",
        help="runs per condition, kind and onset in each of the benchmark's two seed ranges, "
        "healthy runs per kind, and demo flights per fault (default 1)",
    )
    parser.add_argument(
        "--classes",
        default="",
        metavar="LIST",
        help="comma-separated classes to run (default: all): healthy, D1, D2, D3, D4, "
        "prop_loss, motor_stop, bearing_wear, magnet_weakening, hot_esc, demo, live",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="shorten every benchmark run to S seconds, a mid-run onset at the same share "
        "(default: the benchmark's, 60 s fault runs and 300 s healthy ones)",
    )
    parser.add_argument(
        "--jobs", type=int, default=None, help="processes (default: CPUs, at most 4)"
    )
    parser.add_argument("--model", type=Path, help="the model (default: the shipped one)")
    parser.add_argument(
        "--calibration",
        type=Path,
        help="its calibration (default: the model's NAME.calibration.json)",
    )
    parser.add_argument("--json", type=Path, metavar="FILE", help="everything, as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress line")


def _classes(text: str) -> tuple[str, ...]:
    from companion.analysis.parity_report import CLASSES  # noqa: PLC0415 (keep --help light)

    if not text.strip():
        return CLASSES
    asked = tuple(c.strip() for c in text.split(",") if c.strip())
    unknown = [c for c in asked if c not in CLASSES]
    if unknown:
        raise ParityCommandError(f"--classes: unknown {unknown}; known: {', '.join(CLASSES)}")
    return asked


def run(args: argparse.Namespace) -> int:
    """The run: a progress line, the table per class, the first differences; 1 on any
    mismatch."""
    from companion.analysis import parity_report as rep  # noqa: PLC0415 (keep --help light)
    from companion.detect.calibration import calibration_path_for  # noqa: PLC0415
    from companion.model.default import default_model_path  # noqa: PLC0415
    from companion.util.progress import Progress  # noqa: PLC0415

    if args.seeds < 1:
        raise ParityCommandError(f"--seeds must be at least 1, got {args.seeds}")
    if args.duration is not None and not 1.0 <= args.duration <= 3600.0:
        raise ParityCommandError(f"--duration must be 1..3600 s, got {args.duration}")
    jobs_n = args.jobs if args.jobs is not None else max(1, min(4, os.cpu_count() or 1))
    if jobs_n < 1:
        raise ParityCommandError(f"--jobs must be at least 1, got {jobs_n}")
    classes = _classes(args.classes)
    model = Path(args.model or default_model_path())
    cal = Path(args.calibration or calibration_path_for(model))
    for what, p in (("model", model), ("calibration", cal)):
        if not p.is_file():
            raise ParityCommandError(f"{p}: no such {what} file")
    jobs = rep.plan_jobs(args.seeds, classes, duration_s=args.duration)
    t0 = time.perf_counter()
    with Progress(len(jobs), "parity: oracle against engine", quiet=args.quiet) as bar:
        parts = rep.run_parity(
            jobs, model, cal, workers=jobs_n, progress=lambda d, _n: bar.update(d - bar.done)
        )
    wall = time.perf_counter() - t0
    results = [r for part in parts for r in part]
    print(rep.report_text(results, wall))
    if args.json:
        meta: dict[str, Any] = {
            "command": "companion evaluate parity",
            "seeds": args.seeds,
            "classes": list(classes),
            "duration_s": args.duration,
            "jobs": jobs_n,
            "model": str(model),
            "calibration": str(cal),
            "wall_s": wall,
        }
        args.json.write_text(json.dumps(rep.report_json(jobs, parts, meta), indent=1))
    return 1 if any(r.mismatches for r in results) else 0
