"""``companion evaluate accuracy``: the thesis' accuracy study (4.3, 5.2, 5.4; Tables 4-7) in
the simulator, with the tables on stdout, ``--json``, ``--markdown`` and ``--plots``.

Imported by ``companion --help`` for its options: numpy, the simulator and the model come in at
run time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from companion.errors import CompanionError

DEFAULT_PROPELLERS = ("T", "S1", "S2", "D1", "D2", "D3", "D4")
"""companion.sim.conditions.PROPELLERS, written out so that ``--help`` imports nothing (a test
holds them equal)."""

DESCRIPTION = """\
The thesis' accuracy study, simulated: each of the 7 propellers (T, S1, S2 healthy; D1-D4
damaged) runs the thesis' constant (0.2, 0.7), ramp and step inputs on the test stand, and flies
flight-controller-like missions on motor 0 of the X500. The model predicts every sample one
step ahead exactly as the onboard stream does, and each table cell is the max / mean / std of
the unsmoothed per-sample normalized errors E_rpm, E_P, E_T (thesis eqs. 15-17) pooled over
the case's profiles and seeds: Tables 4 (constant), 5 (ramp), 6 (step) and 7 (flight)."""

EPILOG = """\
what it prints:
  the four tables in the thesis' layout (rows signal x propeller, columns max/mean/std), the
  samples pooled in each cell, and a comparison generated from the numbers: which damaged
  propellers' mean exceeds T's max (separable by a plain threshold), every propeller's mean
  E_P relative to T's beside the thesis' D2/T ratio (9.6 in flight), and where D2 and D3 are
  not above T. The model's path and sha256, the seeds and the wall time head it.

the plots (--plots DIR; none without it):
  DIR/eval_accuracy_bench.png   thesis Figure 25: rows rpm/power/temperature, columns
                                constant/ramp/step, one line per propeller
  DIR/eval_accuracy_flight.png  thesis Figure 26: the three errors in flight
  Each line is the case's first profile and first seed, smoothed by a 10-sample trailing
  mean (the detector's n_filt), as the detector sees it. Needs matplotlib (the plot extra).

examples:
  companion evaluate accuracy                                   # the study, default seeds
  companion evaluate accuracy --seeds 0,1,2 --json acc.json --markdown acc.md --plots docs/img
  companion evaluate accuracy --model models/my-rnn.npz --flight-seeds '' # bench cases only
"""


class AccuracyCommandError(CompanionError):
    """Arguments the study cannot run with (the message says which and why)."""


def _default_model_text() -> str:
    """Where the shipped default model is, found without importing numpy (``--help``)."""
    from importlib import resources  # noqa: PLC0415

    try:
        found = sorted(
            str(f)
            for f in resources.files("companion._models.default").iterdir()
            if f.name.endswith(".npz")
        )
    except (ModuleNotFoundError, OSError):
        found = []
    return found[0] if len(found) == 1 else "the shipped default model"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="PATH",
        help=f"the model under test (default: {_default_model_text()})",
    )
    parser.add_argument(
        "--seeds", default="0", help="bench seeds, comma-separated; each runs every profile (0)"
    )
    parser.add_argument(
        "--flight-seeds",
        default="0,1,2",
        help="one flight mission per seed, comma-separated; '' skips the flight case (0,1,2)",
    )
    parser.add_argument(
        "--flight-duration",
        type=float,
        default=60.0,
        metavar="S",
        help="length of each mission in seconds (60)",
    )
    parser.add_argument(
        "--propellers",
        default=",".join(DEFAULT_PROPELLERS),
        metavar="LIST",
        help="the propellers, comma-separated, T among them (the ratios are to T's); a blade "
        "damage may be made louder for the sensitivity study: D2*4 is D2 four times as loud "
        f"(default {','.join(DEFAULT_PROPELLERS)})",
    )
    parser.add_argument(
        "--json", type=Path, default=None, metavar="OUT", help="write everything as JSON"
    )
    parser.add_argument(
        "--markdown", type=Path, default=None, metavar="OUT", help="write the tables (Markdown)"
    )
    parser.add_argument(
        "--plots",
        type=Path,
        default=None,
        metavar="DIR",
        help="write Figures 25-26 as PNGs into DIR (default: no plots)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_seeds(text: str, option: str, *, allow_empty: bool = False) -> tuple[int, ...]:
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise AccuracyCommandError(
            f"{option}: expected comma-separated integers, got {text!r}"
        ) from None
    if not seeds and not allow_empty:
        raise AccuracyCommandError(f"{option}: none given")
    if any(s < 0 for s in seeds):
        raise AccuracyCommandError(f"{option}: seeds must be >= 0, got {text!r}")
    return seeds


def parse_propellers(text: str) -> tuple[str, ...]:
    """The ``--propellers`` list: known labels (a blade damage may be louder), T among them."""
    from companion.sim.conditions import FAULTS, effect  # noqa: PLC0415 (keep --help light)
    from companion.sim.vehicle_params import X500  # noqa: PLC0415

    props = tuple(dict.fromkeys(p.strip() for p in text.split(",") if p.strip()))
    if "T" not in props:
        raise AccuracyCommandError(
            f"--propellers: T must be among them (the ratios are to T's), got {text!r}"
        )
    for prop in props:
        if prop in FAULTS:
            raise AccuracyCommandError(f"--propellers: {prop!r} is a fault, not a propeller")
        try:
            effect(prop, X500.propeller, X500.arm_blockage)
        except ValueError as exc:
            raise AccuracyCommandError(f"--propellers: {exc}") from None
    return props


def command_line(
    model: Path | None,
    seeds: tuple[int, ...],
    flight_seeds: tuple[int, ...],
    duration: float,
    propellers: tuple[str, ...] = DEFAULT_PROPELLERS,
) -> str:
    """The canonical command that reproduces a report (outputs left out)."""
    parts = ["companion", "evaluate", "accuracy"]
    if model is not None:
        parts += ["--model", str(model)]
    parts += ["--seeds", ",".join(map(str, seeds))]
    parts += ["--flight-seeds", ",".join(map(str, flight_seeds)) or "''"]
    parts += ["--flight-duration", f"{duration:g}"]
    if propellers != DEFAULT_PROPELLERS:
        parts += ["--propellers", "'" + ",".join(propellers) + "'"]
    return " ".join(parts)


def _write(path: Path, text: str, what: str) -> None:
    try:
        if path.parent != Path():
            path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        raise AccuracyCommandError(f"--{what}: cannot write {path}: {exc}") from exc


def run(args: argparse.Namespace) -> int:
    seeds = parse_seeds(args.seeds, "--seeds")
    flight_seeds = parse_seeds(args.flight_seeds, "--flight-seeds", allow_empty=True)
    duration = float(args.flight_duration)
    propellers = parse_propellers(args.propellers)
    if flight_seeds and not (5.0 <= duration <= 3600.0):
        raise AccuracyCommandError(
            f"--flight-duration: expected 5 to 3600 seconds, got {args.flight_duration:g}"
        )

    from companion.analysis.accuracy import (  # noqa: PLC0415 (keep --help light)
        plan,
        run_accuracy,
        total_samples,
    )
    from companion.model import Predictor  # noqa: PLC0415
    from companion.model.default import default_model_path  # noqa: PLC0415
    from companion.util.progress import Progress  # noqa: PLC0415

    model_path: Path = args.model if args.model is not None else default_model_path()
    predictor = Predictor.from_file(model_path)  # ModelError names the file and the problem
    total = total_samples(
        plan(
            seeds=seeds,
            flight_seeds=flight_seeds,
            flight_duration_s=duration,
            propellers=propellers,
            flight_propellers=propellers,
        )
    )
    with Progress(total, "accuracy study (simulated samples)", quiet=args.quiet) as bar:

        def tick(done: int, _total: int) -> None:
            bar.update(done - bar.done)

        report = run_accuracy(
            predictor,
            seeds=seeds,
            flight_seeds=flight_seeds,
            flight_duration_s=duration,
            propellers=propellers,
            flight_propellers=propellers,
            model_path=model_path,
            progress=tick,
        )
    report.command = command_line(args.model, seeds, flight_seeds, duration, propellers)
    text = report.markdown()
    sys.stdout.write(text)
    if args.markdown is not None:
        _write(args.markdown, text, "markdown")
        print(f"companion evaluate accuracy: tables in {args.markdown}", file=sys.stderr)
    if args.json is not None:
        doc: dict[str, Any] = report.to_json()
        _write(args.json, json.dumps(doc, allow_nan=False) + "\n", "json")
        print(f"companion evaluate accuracy: JSON in {args.json}", file=sys.stderr)
    if args.plots is not None:
        from companion.analysis.accuracy_plots import plot_errors  # noqa: PLC0415 (matplotlib)

        pngs = plot_errors(report, args.plots)
        print(
            f"companion evaluate accuracy: plots {', '.join(str(p) for p in pngs)}",
            file=sys.stderr,
        )
    return 0
