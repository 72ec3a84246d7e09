"""``companion dataset``: make training data. Sub-subcommands: ``windows`` (CSV recordings to a
training windows file), ``sim`` (simulated recordings) and ``rig`` (the DroneCAN rig).

``companion --help`` imports this module for its options, so it imports nothing heavy: NumPy
and the windowing come in when a sub-subcommand runs.
"""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING

from companion.util.commands import Subcommands

if TYPE_CHECKING:
    from companion.train.windows import WindowSet

# name -> (target, one-line help), a companion.util.commands.Table: "package.module" or
# "package.module:Object", so a sub-subcommand can live beside the code it drives.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "windows": (
        "companion.dataset.command:WindowsCommand",
        "cut CSV recordings into the training windows file (.npz) the model is fitted on",
    ),
    "sim": (
        "companion.dataset.sim_command",
        "simulate recordings of chosen propellers, faults, profiles and seeds (CSV)",
    ),
    "rig": (
        "companion.dataset.rig_command",
        "drive ESCs over DroneCAN from a profile and record their telemetry (CSV); "
        "simulated ESC nodes in virtual time by default, or real ones on socketcan/slcan",
    ),
}


DATASET = Subcommands("dataset", SUBCOMMANDS)
# the command's two functions (companion.cli.COMMANDS): the sub-subcommand's options, and the
# sub-subcommand run (without one: the help, and 2)
add_arguments = DATASET.add_arguments
run = DATASET.run


# -- companion dataset windows ----------------------------------------------------------------

WINDOWS_DESCRIPTION = """\
Cut CSV recordings into the training windows file that the model is fitted on.

A window is what the model sees for one prediction: the last N_HIST samples of one motor,
oldest first, each row (throttle, dt, rpm, voltage, current, temperature), where each
measurement is paired with the set-point that followed it. Its target is the measured (rpm,
voltage, current, temperature) of the next sample. Windows are cut per motor exactly as the
onboard predictor forms them: a NaN or a gap longer than --max-gap restarts that motor's
history, so a clean run of N samples gives N - N_HIST - 1 windows."""

WINDOWS_EPILOG = """\
The output is a NumPy .npz:
  windows     (N, n_hist, 6) float32  inputs, physical units (s, rpm, V, A, degC)
  targets     (N, 4) float32          the measured rpm, voltage, current, temperature
  recording   (N,) int64              index into recordings
  recordings  (R,) str                the recordings' names (paths relative to their folder)
  label       (N,) str                the propeller/fault label at the target sample
  t           (N,) float64            the target sample's time in its recording, s
  meta        JSON                    n_hist, input_filter, max_gap_s, each recording's
                                      metadata and sha256, and a hash of all inputs
Split it for validation by recording, never by window (windows of one run are alike).

example:
  companion dataset windows runs/*.csv -o data/windows.npz"""


def _positive_int(text: str) -> int:
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _non_negative_int(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return value


class WindowsCommand:
    """``companion dataset windows REC.csv [REC.csv ...] -o OUT.npz``."""

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.description = WINDOWS_DESCRIPTION
        parser.epilog = WINDOWS_EPILOG
        parser.formatter_class = argparse.RawDescriptionHelpFormatter
        parser.add_argument("recordings", nargs="+", metavar="REC.csv", help="CSV recordings")
        parser.add_argument(
            "-o", "--output", required=True, metavar="OUT.npz", help="the windows file to write"
        )
        parser.add_argument(
            "--n-hist",
            type=_positive_int,
            default=5,
            metavar="N",
            help="samples per window, the model's history length (default 5)",
        )
        parser.add_argument(
            "--input-filter",
            type=_non_negative_int,
            default=0,
            metavar="N",
            help="moving average of N samples over every input (thesis eq. 19), as the model "
            "will be fed; 0 = none (default 0)",
        )
        parser.add_argument(
            "--max-gap",
            type=_seconds,
            default=0.03,
            metavar="S",
            help="a longer gap between two samples of a motor restarts its history, seconds "
            "(default 0.03: three periods at 100 Hz)",
        )
        parser.add_argument("--quiet", action="store_true", help="no progress bar")

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        """Write the windows file and print a summary.

        Returns:
            0 once the file is written.

        Raises:
            RecordingError: a recording is missing or malformed.
            DatasetError: bad parameters, no windows at all, or the output cannot be written.
        """
        # NumPy and the windowing only now (see the module docstring)
        from companion.train.windows import (  # noqa: PLC0415
            DatasetError,
            save_windows,
            windows_from_recordings,
        )

        output = Path(args.output)
        if output.resolve() in {Path(r).resolve() for r in args.recordings}:
            raise DatasetError(f"{output}: the output would overwrite a recording")
        found = windows_from_recordings(
            args.recordings, args.n_hist, args.input_filter, args.max_gap, quiet=args.quiet
        )
        if not len(found):
            raise DatasetError(
                f"no windows in {len(found.recordings)} recording(s): each motor needs "
                f"{args.n_hist + 2} consecutive valid samples without a gap > {args.max_gap} s"
            )
        save_windows(output, found)
        print(summary(found, output))
        return 0


def summary(found: WindowSet, output: Path) -> str:
    """What ``windows`` wrote: counts per label, skipped lines, recordings without windows."""
    meta = found.meta
    lines = [
        f"wrote {output}: {len(found):,} windows of {meta['n_hist']} samples from "
        f"{len(found.recordings)} recording(s) (input filter {meta['input_filter']}, "
        f"max gap {meta['max_gap_s']} s)",
        f"  {'label':<16} {'windows':>12}",
    ]
    for label, count in found.label_counts().items():
        lines.append(f"  {label or '(unknown)':<16} {count:>12,}")
    sources = meta["recordings"]
    skipped = [s for s in sources if s["skipped"]]
    if skipped:
        names = ", ".join(s["name"] for s in skipped)
        total = sum(s["skipped"] for s in skipped)
        lines.append(f"skipped {total} torn last line(s): {names}")
    empty = [s["name"] for s in sources if not s["windows"]]
    if empty:
        lines.append(
            textwrap.shorten(
                f"no windows (too short, or gaps and NaN throughout): {', '.join(empty)}",
                width=200,
            )
        )
    return "\n".join(lines)
