"""``companion evaluate faults``: the fault-injection campaign (issue 27).

``companion --help`` imports this module for its options, so it imports nothing heavy.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from companion.campaign.runner import Run

DESCRIPTION = """\
The fault-injection campaign: every failure mode of the parts around the detector, crossed
with five flight phases (climb, cruise, a commanded descent at 2-6 m/s, hover, landing), each
healthy and with a real fault (motor stop, prop loss, D2) striking motor 2 during it, over
many seeds, in virtual time.

Failure modes: the service stalled 0.05-3 s, a silent ESC, every ESC silent, a second node on
an ESC index, a node id used twice, a rogue node with impossible values, a spoofed vehicle,
the wall clock and the records' clock stepped, the set-points lost, telemetry at 50 and 25 Hz,
the MQTT broker down, MAVLink down, a full disk, garbage CAN frames and MAVLink datagrams, a
burst of 50,000 frames; and "none", the control.

Each run is the real chain as `companion run` wires it: DroneCAN frames from simulated ESC
nodes through the TelemetryDecoder, the Session, the shipped Pipeline and the response stage
(policy parachute, X500 v1), the mock PX4's MAVLink bytes through the service's source gate
(its commands answered by the mock), the MQTT outbox drained by a virtual broker into the
ground station's state, the flight recorder. A healthy flight to the onset (12 s) is forked
into every scenario, so a scenario costs only the seconds after it.

Judged per run: no action and no fault unless a real one (false actions, false faults); the
real fault confirmed on motor 2 where the mode leaves it observable, and acted on where a
command can get through (delays from the onset); the blindness named where it is not; at most
one state STATUSTEXT per kind a second; no kept MQTT event dropped, all delivered in order.
Exit status 1 when any run misses a target (each one listed)."""

EPILOG = """\
examples:
  companion evaluate faults --seeds 1                  # every scenario once (what CI runs)
  companion evaluate faults                            # the full size: 20 seeds
  companion evaluate faults --modes "stall 0.2 s" "silent ESC" --phases descent --seeds 5
  companion evaluate faults --markdown faults.md --json faults.json --runs runs.jsonl
  companion evaluate faults --report runs.jsonl             # the table of a saved (partial) run"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from companion.campaign.modes import FAULTS, MODES  # noqa: PLC0415 (--help stays light)
    from companion.campaign.phases import PHASES  # noqa: PLC0415

    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "--seeds", type=int, default=20, metavar="N", help="seeds per scenario (default 20)"
    )
    parser.add_argument(
        "--first-seed",
        type=int,
        default=1,
        metavar="S",
        help="the first seed (default 1): seeds S..S+N-1",
    )
    parser.add_argument(
        "--phases",
        nargs="+",
        choices=list(PHASES),
        default=list(PHASES),
        metavar="PHASE",
        help=f"flight phases (default all: {', '.join(PHASES)})",
    )
    parser.add_argument(
        "--modes",
        nargs="+",
        choices=list(MODES),
        default=list(MODES),
        metavar="MODE",
        help='failure modes (default all; names as in the table, quoted: "stall 0.2 s")',
    )
    parser.add_argument(
        "--faults",
        nargs="+",
        choices=[*FAULTS, "healthy"],
        default=[*FAULTS, "healthy"],
        metavar="FAULT",
        help=f"real faults, and healthy (default all: {', '.join(FAULTS)}, healthy)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        metavar="N",
        help="runs at once (default: the CPUs)",
    )
    parser.add_argument("--json", type=Path, metavar="FILE", help="every mode's counts and delays")
    parser.add_argument("--markdown", type=Path, metavar="FILE", help="the table, for docs")
    parser.add_argument(
        "--runs",
        type=Path,
        metavar="FILE",
        help="every run's outcome, a JSON line each, written as it ends (a "
        "long campaign stopped early keeps what it did)",
    )
    parser.add_argument(
        "--report",
        type=Path,
        metavar="FILE",
        help="run nothing: the table of a --runs file (a whole campaign or the part that ran)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1 or args.jobs < 1:
        print("companion evaluate faults: --seeds and --jobs must be at least 1", file=sys.stderr)
        return 2
    from companion.campaign.report import as_json, summarise, table  # noqa: PLC0415
    from companion.campaign.runner import (  # noqa: PLC0415
        run_campaign,
        run_from_json,
        run_to_json,
        scenarios,
    )

    if args.report is not None:
        try:
            lines = args.report.read_text().splitlines()
            saved = [run_from_json(line) for line in lines if line.strip()]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(
                f"companion evaluate faults: {args.report}: not a runs file: {exc}", file=sys.stderr
            )
            return 2
        rows = summarise(saved)
        n_seeds = len({r.seed for r in saved})
        print(table(rows, n_seeds))
        problems = [p for r in rows.values() for p in r.problems]
        print(f"{len(saved)} runs from {args.report}; {len(problems)} missed targets")
        for p in problems:
            print(f"  MISSED {p}")
        return 1 if problems else 0

    # the runs' own warnings (a recorder on a full disk) are what the modes are about: the
    # table reports them; the terminal stays for the progress
    logging.getLogger("companion").setLevel(logging.CRITICAL)
    logging.getLogger("can").setLevel(logging.ERROR)  # each forked bus, "not shut down"
    faults = [None if f == "healthy" else f for f in args.faults]
    cells = scenarios(args.phases, args.modes, faults)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    start = time.monotonic()
    last = [start]

    for out_path in (args.json, args.markdown):  # found now, not after an hour of runs
        if out_path is not None and not out_path.parent.is_dir():
            print(f"companion evaluate faults: {out_path}: no such directory "
                  f"{out_path.parent}", file=sys.stderr)  # fmt: skip
            return 2
    try:
        runs_file = None if args.runs is None else args.runs.open("w", encoding="utf-8")
    except OSError as exc:
        print(f"companion evaluate faults: {args.runs}: {exc.strerror or exc}", file=sys.stderr)
        return 2

    def progress(r: Run, done: int, total: int) -> None:
        if runs_file is not None:
            runs_file.write(run_to_json(r) + "\n")
            runs_file.flush()
        now = time.monotonic()
        if args.quiet or (now - last[0] < 5.0 and done != total):
            return
        last[0] = now
        eta = (now - start) / done * (total - done)
        print(
            f"  {done}/{total} runs, {now - start:.0f} s, about {eta:.0f} s left "
            f"(last: {r.scenario.label}, seed {r.seed})",
            file=sys.stderr,
            flush=True,
        )

    print(
        f"companion evaluate faults: {len(cells)} scenarios x {len(seeds)} seeds = "
        f"{len(cells) * len(seeds)} runs, {args.jobs} at a time",
        file=sys.stderr,
    )
    try:
        runs = list(run_campaign(cells, seeds, jobs=args.jobs, progress=progress))
    finally:
        if runs_file is not None:
            runs_file.close()
    seconds = time.monotonic() - start
    rows = summarise(runs)
    text = table(rows, len(seeds))
    print(text)
    problems = [p for r in rows.values() for p in r.problems]
    cpu = sum(r.seconds for r in runs)
    print(
        f"{len(runs)} runs in {seconds:.0f} s ({cpu:.0f} s of CPU in the runs, "
        f"{args.jobs} jobs); {len(problems)} missed targets"
    )
    for p in problems:
        print(f"  MISSED {p}")
    if args.markdown is not None:
        args.markdown.write_text(text)
    if args.json is not None:
        args.json.write_text(json.dumps(as_json(rows, runs, seconds), indent=1) + "\n")
    return 1 if problems else 0
