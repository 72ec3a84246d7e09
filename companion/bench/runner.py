"""The body of ``companion bench``: load, run every backend, measure RSS, report.

Kept apart from :mod:`companion.bench.command` (the shared names are in
:mod:`companion.bench.options`) so that ``companion --help`` does not import
numpy and the kernels just to list the options.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from companion.bench import report
from companion.bench.backends import ORT_THREADS, TORCH_THREADS
from companion.bench.machine import machine_info
from companion.bench.options import DEFAULT_N, QUICK_N, BenchError, command_line
from companion.bench.rss import measure_rss
from companion.bench.suite import run_suite
from companion.bench.timing import REPEATS
from companion.model.fixtures import fixture_path
from companion.model.predictor import ISAS, Predictor, isa_available


def _model_info(path: Path, predictor: Predictor, shipped: bool) -> dict[str, Any]:
    model = predictor.model
    hidden = model.hidden
    shape = f"{len(hidden)}x{hidden[0]}" if len(set(hidden)) == 1 else "-".join(map(str, hidden))
    trained = model.provenance.get("trained")
    if trained is False:
        weights = "random weights, untrained: fine for timing, meaningless as predictions"
    elif trained is True:
        weights = "trained weights"
    else:
        weights = "weights of unknown provenance"
    return {
        "path": str(path),
        "shipped_fixture": shipped,
        "arch": model.arch,
        "hidden": list(hidden),
        "n_hist": model.n_hist,
        "label": f"{model.arch.upper()} {shape}",
        "trained": trained,
        "weights": weights,
        "macs_performed": predictor.macs_performed,
        "macs_eq20": predictor.macs_eq20,
    }


def run_bench(args: argparse.Namespace) -> int:
    """``companion bench`` with the options of :func:`companion.bench.command.add_arguments`.

    Returns:
        0 once the report is out (a target not met is a result, not an error).

    Raises:
        ModelError: the model file is missing or unusable.
        BenchError: the instruction set is not available, or the JSON file cannot be written.
    """
    if args.isa != "auto" and not isa_available(args.isa):
        have = ", ".join(name for name in ISAS if name != "auto" and isa_available(name))
        raise BenchError(f"--isa {args.isa} is not available on this CPU (available: {have})")
    json_file: Path | None = None
    if args.json not in (None, "-"):
        json_file = Path(args.json)
        if not json_file.parent.is_dir():
            raise BenchError(f"--json {json_file}: directory {json_file.parent} does not exist")
    shipped = args.model is None
    path = fixture_path() if shipped else Path(args.model)
    # a bad model file (ModelError) or COMPANION_ISA (ConfigError) is a CompanionError
    predictor = Predictor.from_file(path, isa=args.isa)
    n = QUICK_N if args.quick else args.n or DEFAULT_N
    quiet = bool(args.quiet)
    model_info = _model_info(path, predictor, shipped)
    if shipped and not quiet:
        print(
            f"companion bench: model {path.name} (shipped fixture): {model_info['weights']}",
            file=sys.stderr,
        )

    rows = run_suite(predictor, n=n, slow_n=args.slow_n, quiet=quiet)
    rss = measure_rss(path, args.isa)
    doc = report.report_json(
        command=command_line(args),
        machine=machine_info(predictor.isa),
        model=model_info,
        settings={
            "n": n,
            "slow_n": args.slow_n,
            "slow_calls": min(n, args.slow_n),
            "repeats": REPEATS,
            "torch_threads": TORCH_THREADS,
            "ort_threads": ORT_THREADS,
            "isa_requested": args.isa,
        },
        rows=rows,
        rss=rss,
    )
    text = json.dumps(doc, indent=2) + "\n"
    if json_file is None and args.json == "-":
        sys.stdout.write(text)
        return 0
    if json_file is not None:
        try:
            json_file.write_text(text)
        except OSError as exc:
            raise BenchError(f"--json {json_file}: cannot write: {exc.strerror}") from exc
    sys.stdout.write(report.render_text(doc, rows, rss))
    return 0
