"""``companion train calibrate``: our detector's thresholds for a model, from simulated healthy
flights of the X500 (the shipped calibration file is made by this command).

``companion --help`` imports this module for its options, so it imports nothing heavy.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from companion.analysis.command import positive_number
from companion.errors import CompanionError

DESCRIPTION = """\
Set the detector's thresholds for a model from simulated healthy flights: every channel's
bias (the model's own offset) and a threshold at the target rate of confirmed false faults
(default one per 1,000 flight hours per vehicle), fitted to the block maxima of the healthy
statistics (docs/evaluation.md, "Thresholds"). Writes NAME.calibration.json beside the model
unless -o says otherwise; the pipeline loads it from there.

For a real airframe use 'companion train adapt' on a healthy recording of it instead: the
simulated X500 is not your vehicle."""

EPILOG = """\
examples:
  companion train calibrate                      the shipped model, 20 simulated hours per loop
  companion train calibrate --model my.npz --hours 40 --workers 4"""


class CalibrateCommandError(CompanionError):
    """Arguments that cannot be calibrated with (the message says why)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--model", type=Path, help="the model (default: the shipped one)")
    parser.add_argument(
        "-o", "--output", type=Path, help="the calibration to write (default: beside the model)"
    )
    parser.add_argument(
        "--hours",
        type=positive_number,
        default=20.0,
        help="simulated healthy vehicle hours (default 20; at least ~0.3 are needed)",
    )
    parser.add_argument(
        "--target-rate",
        type=positive_number,
        default=1e-3,
        help="confirmed false faults per flight hour per vehicle (default 0.001)",
    )
    parser.add_argument(
        "--loop",
        choices=("open", "closed", "both"),
        default="both",
        help="how the healthy flights are flown: open (set-points for ideal rotors), closed "
        "(the simulated flight controller answers the rotors, as on an aircraft) or both, "
        "--hours of each (default both: thresholds that hold in either)",
    )
    parser.add_argument("--workers", type=int, default=None, help="processes (default: CPUs, <=4)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing file")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace  # noqa: PLC0415 (keep --help light)

    from companion.analysis.detection import Plan, calibrate_ours, default_workers  # noqa: PLC0415
    from companion.analysis.scenarios import Loop  # noqa: PLC0415
    from companion.detect.calibration import calibration_path_for  # noqa: PLC0415
    from companion.detect.config import DetectorConfig  # noqa: PLC0415
    from companion.model.default import default_model_path  # noqa: PLC0415
    from companion.util.progress import Progress  # noqa: PLC0415

    model = args.model or default_model_path()
    if not Path(model).is_file():
        raise CalibrateCommandError(f"{model}: no such model file")
    out = args.output or calibration_path_for(model)
    if out.exists() and not args.overwrite:
        raise CalibrateCommandError(f"{out} exists; --overwrite replaces it")
    if not 0 < args.target_rate < 1:
        raise CalibrateCommandError("--target-rate must be below 1 per hour")
    workers = args.workers or default_workers()
    # both: the open-loop suite the earlier calibrations were made on, and as many closed-loop
    # hours of other missions (detection.CALIBRATION_SEEDS)
    loop: Loop = "closed" if args.loop == "closed" else "open"
    extra: tuple[Loop, ...] = ("closed",) if args.loop == "both" else ()
    plan = Plan(calibration_hours=args.hours, loop=loop)
    ours = replace(DetectorConfig(), target_false_faults_per_hour=args.target_rate)
    t0 = time.perf_counter()
    with Progress(0, "calibrate", quiet=args.quiet) as bar:

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.done)

        cal = calibrate_ours(
            Path(model), plan, ours=ours, workers=workers, progress=progress, extra_loops=extra
        )
    cal.save(out)
    print(
        f"wrote {out} ({time.perf_counter() - t0:.0f} s, "
        f"{cal.data['motor_hours_active']:.1f} active motor-hours)"
    )
    floors = cal.data.get("floors", {})
    for c in cal.channels:
        floored = floors.get(c.name)
        why = f"; at the KV tolerance, fitted {floored['fitted']:.4f}" if floored else ""
        print(
            f"  {c.name:16s} bias {c.bias:+.4f}  threshold {c.threshold:.4f}  "
            f"(GEV shape {c.gev_shape:+.2f}, {c.n_blocks} blocks, observed max "
            f"{c.observed_max:.4f}{why})"
        )
    sys.stdout.flush()
    return 0
