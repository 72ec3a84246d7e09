"""``companion replay FILE|DIR``: a flight log through the live detector, with the report.

Exit codes (docs/replay.md): 0 replayed, no fault; 1 an error (a file that cannot be read, a
bad option; in a batch: any file failed); 2 bad usage (argparse); 3 a fault was found (any
motor, any file); 4 nothing could be judged (every motor of every file ``no_telemetry``,
``rate_too_low`` or ``not_judged``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from companion.errors import CompanionError
from companion.replay.run import Options, find_logs, replay_job, replay_path
from companion.util.progress import Progress

EXIT_OK, EXIT_ERROR, EXIT_FAULT, EXIT_NOTHING_JUDGED = 0, 1, 3, 4
EPILOG = """\
exit codes: 0 no fault, 1 error (batch: a file failed), 3 a fault was found,
            4 nothing could be judged (no telemetry, or too slow for the model)

examples:
  companion replay flight.ulg                       the report in the terminal
  companion replay flight.ulg --json report.json --plot plots/ --csv predictions.csv
  companion replay flight.tlog --what-if policy=land,min_height_m=5
  companion replay logs/ --jobs 2 --json all.json   every log under logs/
  companion replay logs/ --scheduler tcp://127.0.0.1:8786   on a Dask cluster
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = EPILOG
    p.add_argument(
        "path", type=Path, help="a .ulg, .tlog, CSV recording, input log, or a directory"
    )
    p.add_argument("--json", metavar="OUT", help="write the report as JSON ('-': stdout)")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write one PNG per motor into DIR")
    p.add_argument(
        "--csv", type=Path, metavar="OUT", help="write the predictions as a CSV recording"
    )
    p.add_argument(
        "--what-if",
        metavar="K=V,...",
        help="ask the response stage what it would have done: policy=land,min_height_m=5,"
        "params=FILE (the airframe's [safety]),calibration=FILE",
    )
    p.add_argument("--model", metavar="FILE", help="the model (default: the shipped one)")
    p.add_argument("--calibration", metavar="FILE", help="replay with this calibration")
    p.add_argument("--pwm-min", type=float, default=1000.0, help="raw output of throttle 0")
    p.add_argument("--pwm-max", type=float, default=2000.0, help="raw output of throttle 1")
    p.add_argument("--motors", type=int, metavar="N", help="take the first N output channels")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="a directory: N processes")
    p.add_argument("--scheduler", metavar="ADDR", help="a directory: run on this Dask scheduler")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _options(args: argparse.Namespace, keep_series: bool) -> Options:
    what_if = None
    calibration = args.calibration
    if args.what_if is not None:
        from companion.replay.what_if import parse_what_if  # noqa: PLC0415

        what_if = parse_what_if(args.what_if)
        calibration = dict(what_if).get("calibration", calibration)
    if args.pwm_max <= args.pwm_min:
        raise CompanionError(f"--pwm-max ({args.pwm_max:g}) must exceed --pwm-min")
    if args.motors is not None and args.motors < 1:
        raise CompanionError(f"--motors must be at least 1, got {args.motors}")
    return Options(
        model=args.model, calibration=calibration, pwm_min=args.pwm_min, pwm_max=args.pwm_max,
        n_motors=args.motors, what_if=what_if, keep_series=keep_series,
    )  # fmt: skip


def _write_json(target: str, obj: Any) -> None:
    text = json.dumps(obj, indent=2, allow_nan=False)
    if target == "-":
        print(text)
        return
    try:
        Path(target).write_text(text + "\n")
    except OSError as exc:
        raise CompanionError(f"{target}: cannot write the JSON: {exc.strerror or exc}") from exc


def exit_code(reports: list[dict[str, Any]]) -> int:
    """The exit code of a set of reports (module docstring)."""
    if any("error" in r for r in reports):
        return EXIT_ERROR
    verdicts = [m["verdict"] for r in reports for m in r["motors"]]
    if "fault" in verdicts:
        return EXIT_FAULT
    if not any(v == "healthy" for v in verdicts):
        return EXIT_NOTHING_JUDGED
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    path: Path = args.path
    if path.is_dir():
        return _run_batch(args, path)
    keep = args.plot is not None or args.csv is not None
    opts = _options(args, keep)
    result = replay_path(path, opts)
    from companion.replay.report import summary, to_json  # noqa: PLC0415

    report = to_json(result)
    if args.json != "-":
        print(summary(result, stage_asked=opts.what_if is not None))
    if args.json is not None:
        _write_json(args.json, report)
    if args.plot is not None:
        from companion.replay.plots import write_plots  # noqa: PLC0415

        for p in write_plots(result, args.plot, path.name):
            print(f"wrote {p}", file=sys.stderr)
    if args.csv is not None:
        from companion.replay.predictions_csv import write_predictions  # noqa: PLC0415

        rows = write_predictions(result, args.csv)
        print(f"wrote {args.csv} ({rows} rows)", file=sys.stderr)
    return exit_code([report])


# -- batch ----------------------------------------------------------------------------------


def _run_batch(args: argparse.Namespace, directory: Path) -> int:
    if args.plot is not None or args.csv is not None:
        raise CompanionError("--plot and --csv take one file, not a directory")
    if args.jobs < 1:
        raise CompanionError(f"--jobs must be at least 1, got {args.jobs}")
    opts = _options(args, keep_series=False)
    logs, others = find_logs(directory)
    if not logs:
        raise CompanionError(f"{directory}: no flight log in it ({len(others)} other files)")
    reports: list[dict[str, Any]] = []
    with Progress(len(logs), f"replay {directory}", quiet=args.quiet) as bar:
        for report in _batch_reports(logs, opts, args.jobs, args.scheduler):
            reports.append(report)
            bar.update(1)
    reports.sort(key=lambda r: str(r["source"]))
    if args.json != "-":
        print(batch_table(reports, directory))
        if others:
            print(f"({len(others)} files under {directory} are not flight logs: not replayed)")
    for r in reports:  # stderr too: with --json - the table is not printed
        if "error" in r:
            print(f"companion replay: failed: {r['error']}", file=sys.stderr)
    if args.json is not None:
        _write_json(args.json, {"schema": "companion-replay-batch/1", "reports": reports})
    return exit_code(reports)


def _batch_reports(
    logs: list[Path], opts: Options, jobs: int, scheduler: str | None
) -> Iterator[dict[str, Any]]:
    names = [str(p) for p in logs]
    if scheduler is not None:
        from companion.replay.fleet import dask_reports  # noqa: PLC0415

        yield from dask_reports(names, opts, scheduler)
    elif jobs == 1:
        for name in names:
            yield replay_job(name, opts)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            yield from pool.map(replay_job, names, [opts] * len(names))


def batch_table(reports: list[dict[str, Any]], root: Path) -> str:
    """One line per file: its verdicts by motor, first fault, samples, or its error."""
    from companion.replay.report import when  # noqa: PLC0415 (keep --help light)

    lines = [f"{'file':<40} {'format':<9} {'s':>7} {'samples':>8}  verdicts (motor: verdict)"]
    for r in reports:
        name = str(r["source"])
        with contextlib.suppress(ValueError):  # a path outside root keeps its full name
            name = str(Path(name).relative_to(root))
        if "error" in r:
            lines.append(f"{name:<40} FAILED: {r['error']}")
            continue
        verdicts = ", ".join(f"{m['motor']}: {m['verdict']}" for m in r["motors"])
        faults = [m["first_fault_t"] for m in r["motors"] if m["first_fault_t"] is not None]
        first = f"  first fault {when(min(faults))}" if faults else ""
        samples = sum(m["samples"] for m in r["motors"])
        duration = r["duration_s"] or 0.0
        lines.append(f"{name:<40} {r['format']:<9} {duration:7.1f} {samples:8d}  {verdicts}{first}")
    failed = sum("error" in r for r in reports)
    lines.append(f"{len(reports)} files, {failed} failed")
    return "\n".join(lines)
