"""``companion evaluate detection``: the detection benchmark, every detector in one run.

``companion --help`` imports this module for its options, so it imports nothing heavy.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.analysis.command import positive_number
from companion.errors import CompanionError

if TYPE_CHECKING:
    from companion.analysis.detection import Fitted, Plan
    from companion.analysis.scenarios import Loop
    from companion.detect.calibration import Calibration
    from companion.model.predictor import Predictor

DESCRIPTION = """\
The detection benchmark over simulated scenarios: every condition of the simulator (D1-D4,
prop_loss, motor_stop, bearing_wear, magnet_weakening, hot_esc), present from the start or
appearing mid-run, on the test stand (the thesis' constant/ramp/step mix), with random and
with flight-controller-like set-points, many seeds; and healthy runs for false faults.

Detectors, all judged on the same runs: ours (free-running and one-step model errors,
smoothed, common mode removed, confirmed; the shipped thresholds); the thesis' plain threshold
on unsmoothed E_P; a static model (rpm and power as f(throttle, voltage)) with our detector;
PX4's motor-failure check with its defaults and tuned to the airframe. Every threshold but the
shipped one is set here, on healthy runs of other seeds, at the same target rate.

Per class: detection rate, delay from onset (median, p95); false faults per hour on healthy
runs with the 95 % upper bound; the diagnosis of each detected fault and its severity. Then,
at the same thresholds: the sensitivity study (D1-D4 made 2 and 4 times as loud, 4 being as
loud in E_P as the thesis' real damage) and the thesis' bench sweep (D1-D4 per constant, ramp
and step profile on the stand), and the adaptation study (another airframe). The default
plan is the committed docs/evaluation.md; --quick is a few minutes' look."""

EPILOG = """\
examples:
  companion evaluate detection --quick
  companion evaluate detection --json eval.json --markdown eval.md --plots docs/img
  companion evaluate detection --healthy-hours 200 --workers 4
  companion evaluate detection --loop both --markdown eval.md   # open and closed, side by side"""


class DetectionCommandError(CompanionError):
    """Arguments the benchmark cannot run with (the message says why)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--model", type=Path, help="the model (default: the shipped one)")
    parser.add_argument(
        "--calibration",
        type=Path,
        help="our thresholds (default: the model's own NAME.calibration.json; without one they "
        "are calibrated here like the baselines')",
    )
    plan = parser.add_argument_group("plan (defaults: the committed evaluation)")
    plan.add_argument(
        "--healthy-hours",
        type=positive_number,
        default=100.0,
        help="healthy vehicle hours for false faults (default 100)",
    )
    plan.add_argument(
        "--bench-hours",
        type=positive_number,
        default=10.0,
        help="healthy test-stand hours (default 10)",
    )
    plan.add_argument(
        "--fault-seeds",
        type=int,
        default=20,
        help="runs per condition, kind and onset (default 20)",
    )
    plan.add_argument(
        "--fault-seed0",
        type=int,
        default=4_000_000,
        help="first seed of the fault runs (default 4000000, the evaluation's own; the "
        "diagnosis rules were last corrected on it: e.g. 8000000 for held-apart seeds)",
    )
    plan.add_argument(
        "--calibration-hours",
        type=positive_number,
        default=20.0,
        help="healthy hours the baselines' thresholds are set on (default 20)",
    )
    plan.add_argument(
        "--fit-hours",
        type=positive_number,
        default=3.0,
        help="healthy hours the static model and PX4's tuned current slope are fitted on "
        "(default 3)",
    )
    plan.add_argument(
        "--quick",
        action="store_true",
        help="a small plan (2 healthy hours, 2 seeds, 3 calibration hours)",
    )
    out = parser.add_argument_group("output")
    out.add_argument("--json", type=Path, metavar="OUT", help="everything, as JSON")
    out.add_argument("--markdown", type=Path, metavar="OUT", help="the tables, as Markdown")
    out.add_argument(
        "--plots",
        type=Path,
        metavar="DIR",
        help="write eval_detection_examples.png there (default: no plots)",
    )
    plan.add_argument(
        "--loop",
        choices=("open", "closed", "both"),
        default="closed",
        help="how the flight scenarios are flown: closed (the simulated flight controller "
        "answers the damaged motor; default), open (set-points for ideal rotors, as before), "
        "or both, each with its own fit and calibration, reported side by side",
    )
    plan.add_argument(
        "--no-adaptation",
        action="store_true",
        help="skip the adaptation study (another airframe, unadapted vs adapted)",
    )
    plan.add_argument(
        "--no-sensitivity",
        action="store_true",
        help="skip the sensitivity study (D1-D4 made 2 and 4 times as loud: 4 is as loud in "
        "the free-running power error as the thesis' real D2) and the thesis' bench sweep "
        "(D1-D4 on each of its constant, ramp and step profiles)",
    )
    parser.add_argument("--workers", type=int, default=None, help="processes (default: CPUs, <=4)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Fit, calibrate and evaluate each loop asked for, the extra studies and the adaptation
    study; print the Markdown report, and write the files asked for."""
    from companion.analysis import detection as det  # noqa: PLC0415 (keep --help light)
    from companion.analysis.detection_report import markdown, plot_examples  # noqa: PLC0415
    from companion.analysis.detection_score import score, verdicts_json  # noqa: PLC0415
    from companion.detect.calibration import model_fingerprint  # noqa: PLC0415
    from companion.model.default import default_model_path  # noqa: PLC0415
    from companion.model.predictor import Predictor  # noqa: PLC0415
    from companion.util.hostinfo import cpu_model, source_revision  # noqa: PLC0415

    model_path = Path(args.model or default_model_path())
    if not model_path.is_file():
        raise DetectionCommandError(f"{model_path}: no such model file")
    predictor = Predictor.from_file(model_path)
    shipped, source = _shipped_calibration(args.calibration, model_path, predictor)
    plan = _plan(args)
    loops: tuple[Loop, ...] = ("open", "closed") if args.loop == "both" else (args.loop,)
    workers = args.workers or det.default_workers()
    machine = f"{cpu_model()}, {os.cpu_count()} cores, revision {source_revision()}"
    t0 = time.perf_counter()
    progress = _progress_bars(args.quiet)
    by_loop: dict[str, dict[str, Any]] = {}
    for loop in loops:
        plan = dataclasses.replace(plan, loop=loop)
        fitted = det.fit_and_calibrate(
            model_path, plan, shipped=shipped, workers=workers, progress=progress
        )
        verdicts = det.evaluate(model_path, plan, fitted, workers=workers, progress=progress)
        scored = score(verdicts)
        by_loop[loop] = {"fitted": fitted, "verdicts": verdicts, "scored": scored}
    extra = None
    if not args.no_sensitivity:
        from companion.analysis import sensitivity  # noqa: PLC0415

        # 5 seeds per cell (the benchmark's closed-loop plan), fewer in a smaller plan, one in
        # --quick's (a few minutes' look)
        seeds = 1 if args.quick else min(sensitivity.SENSITIVITY_SEEDS, plan.fault_seeds)
        splan = sensitivity.SensitivityPlan(fault_seeds=seeds, sweep_seeds=seeds)
        extra = sensitivity.extra_studies(
            model_path, plan, fitted, splan, workers=workers, progress=progress
        )
    adaptation = None
    if shipped is not None and not args.no_adaptation:
        adaptation = _adaptation(args.quick, model_path, shipped, workers, progress)
    report: dict[str, Any] = {
        "command": "companion evaluate detection"
        + (" --quick" if args.quick else "")
        + f" --loop {args.loop}",
        "loop": plan.loop,
        "model": str(model_path),
        "model_sha256": model_fingerprint(predictor.model),
        "calibration_source": source,
        "plan": dataclasses.asdict(plan),
        "workers": workers,
        "machine": machine,
        "wall_s": time.perf_counter() - t0,
        "c2t_tuned": fitted.c2t,
        "calibrations": _calibrations_json(fitted),
        "ours_recalibrated_here": {s: c.to_json() for s, c in fitted.ours_recalibrated.items()},
        "scored": scored,
        "adaptation": adaptation,
        "sensitivity": extra,
    }
    text = markdown(report) if len(by_loop) == 1 else _by_loop_text(report, by_loop)
    print(text)
    if args.markdown:
        args.markdown.write_text(text)
    if args.plots:
        examples = det.examples(model_path, fitted)
        print(f"wrote {plot_examples(examples, args.plots / 'eval_detection_examples.png')}")
    if args.json:
        report["verdicts"] = verdicts_json(verdicts)
        args.json.write_text(json.dumps(report, indent=1, default=_nan_none))
    return 0


def _shipped_calibration(
    asked: Path | None, model_path: Path, predictor: Predictor
) -> tuple[Calibration | None, str]:
    """The calibration file of the model (``--calibration``, or the one beside it) when there
    is one, checked against the model; and the report's words for where ours came from."""
    from companion.detect.calibration import (  # noqa: PLC0415
        CalibrationError,
        calibration_path_for,
        load_calibration,
    )

    cal_path = asked or calibration_path_for(model_path)
    if cal_path.is_file():
        shipped = load_calibration(cal_path)
        try:
            shipped.check_model(predictor.model, str(cal_path))
        except CalibrationError as exc:
            raise DetectionCommandError(str(exc)) from exc
        return shipped, f"`{cal_path.name}` (shipped)"
    if asked:
        raise DetectionCommandError(f"{cal_path}: no such calibration file")
    return None, "calibrated in this run (no calibration file)"


def _plan(args: argparse.Namespace) -> Plan:
    """The benchmark's plan: ``--quick``'s few minutes, or the options' sizes."""
    from companion.analysis.detection import Plan  # noqa: PLC0415

    if args.quick:
        plan = Plan(
            healthy_hours=2.0,
            bench_hours=0.5,
            fault_seeds=2,
            calibration_hours=3.0,
            fit_hours=1.0,
            max_vehicles=16,
        )
    else:
        plan = Plan(
            healthy_hours=args.healthy_hours,
            bench_hours=args.bench_hours,
            fault_seeds=args.fault_seeds,
            fault_seed0=args.fault_seed0,
            calibration_hours=args.calibration_hours,
            fit_hours=args.fit_hours,
        )
    if plan.fault_seeds < 1:
        raise DetectionCommandError("--fault-seeds must be at least 1")
    if not 0 <= plan.fault_seed0 <= 2**31:
        raise DetectionCommandError(f"--fault-seed0 must be 0..2^31, got {plan.fault_seed0}")
    return plan


def _progress_bars(quiet: bool) -> Callable[[str, int, int], None]:
    """``progress(phase, done, total)``: a bar per phase, closed when the phase is done."""
    from companion.util.progress import Progress  # noqa: PLC0415

    bars: dict[str, Progress] = {}

    def progress(phase: str, done: int, total: int) -> None:
        bar = bars.get(phase)
        if bar is None:
            bar = bars[phase] = Progress(total, phase, quiet=quiet).__enter__()
        bar.update(done - bar.done)
        if done >= total:
            bar.__exit__(None, None, None)
            del bars[phase]  # the next loop's phase of the same name gets a bar of its own

    return progress


def _adaptation(
    quick: bool,
    model_path: Path,
    shipped: Calibration,
    workers: int,
    progress: Callable[[str, int, int], None],
) -> dict[str, Any]:
    """The adaptation study, at ``--quick``'s size or the benchmark's."""
    from companion.analysis.detection_adaptation import (  # noqa: PLC0415
        AdaptationPlan,
        adaptation_study,
    )

    aplan = AdaptationPlan(healthy_hours=1.0, fault_seeds=1) if quick else AdaptationPlan()
    return adaptation_study(model_path, shipped, aplan, workers=workers, progress=progress)


def _calibrations_json(fitted: Fitted) -> dict[str, Any]:
    return {
        setup: {name: cal.to_json() for name, cal in cals.items()}
        for setup, cals in fitted.calibrations.items()
    }


def _by_loop_text(report: dict[str, Any], by_loop: dict[str, dict[str, Any]]) -> str:
    """Each loop's whole report (its own fit and calibration), then the comparison; the
    report gets ``scored_by_loop``."""
    from companion.analysis.detection_report import markdown  # noqa: PLC0415

    parts = []
    for name, got in by_loop.items():
        fit = got["fitted"]
        one = dict(report, loop=name, scored=got["scored"], c2t_tuned=fit.c2t)
        one["calibrations"] = _calibrations_json(fit)
        parts.append(f"# Flights flown {name} loop\n\n{markdown(one)}")
    parts.append(loop_comparison({k: v["scored"] for k, v in by_loop.items()}))
    report["scored_by_loop"] = {k: v["scored"] for k, v in by_loop.items()}
    return "\n\n".join(parts)


def loop_comparison(scored: dict[str, dict[str, Any]], detector: str = "companion") -> str:
    """A Markdown table: per condition, ``detector``'s detection rate and median delay with
    the flights flown open and closed loop, and the false faults per hour."""
    loops = list(scored)
    head = " | ".join(f"{lp} rate | {lp} delay (s)" for lp in loops)
    lines = [
        f"## Open against closed loop ({detector})",
        "",
        f"| condition | {head} |",
        "| --- |" + " ---: |" * (2 * len(loops)),
    ]
    conditions = sorted({c for s in scored.values() for c in s["detection"]})
    for cond in conditions:
        cells = []
        for lp in loops:
            row = scored[lp]["detection"].get(cond, {}).get(detector, {})
            rate, delay = row.get("rate"), row.get("delay_median_s")
            cells.append("-" if rate is None else f"{rate:.2f}")
            cells.append("-" if delay is None else f"{delay:.2f}")
        lines.append(f"| {cond} | " + " | ".join(cells) + " |")
    ff = [
        f"{lp}: {scored[lp]['false_faults']['vehicle']['detectors'][detector]['per_hour']}"
        for lp in loops
    ]
    lines += ["", "False faults per vehicle hour: " + ", ".join(ff) + "."]
    return "\n".join(lines)


def _nan_none(x: Any) -> Any:
    return None
