"""``companion train``: its subcommands ``fit`` (one prediction model on a windows file),
``search`` (the thesis' architecture search), ``adapt`` and ``calibrate``.

``companion --help`` imports this module for its options, so it imports nothing heavy: torch,
NumPy and the training code come in when a subcommand runs. ``adapt`` and ``calibrate`` live
beside the code they drive (their modules are light at parse time as well).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from companion.errors import CompanionError
from companion.util.commands import Subcommands

if TYPE_CHECKING:
    from companion.train.config import TrainConfig

OVERVIEW = """\
Train the prediction model, and bring it and the detector's thresholds to an airframe.

  companion train fit WINDOWS.npz -o MODEL.npz [options]   fit one model (torch)
  companion train search WINDOWS.npz -o DIR [options]      the architecture search (3.4)
  companion train adapt RECORDING ... -o OUT [options]     bring a model to a new airframe
  companion train calibrate [--model M] [options]          the detector's thresholds from
                                                           simulated healthy flights

Run 'companion train SUBCOMMAND --help' for the options of each."""

OVERVIEW_EPILOG = """\
examples:
  companion dataset sim --preset training --windows data/training_windows.npz
  companion train fit data/training_windows.npz -o models/rnn-1x72.npz --arch rnn --hidden 72
  companion train search data/training_windows.npz -o search/ --epochs 15
  companion train calibrate --model models/rnn-1x72.npz"""

FIT_DESCRIPTION = """\
Fit a prediction model on a training windows file (companion dataset windows / sim --windows)
and write it as a companion-model/1 file that the onboard predictor runs.

The thesis' training (3.2, 4.2): the weighted Euclidean loss of eq. 13 on standardized outputs
with w = (0.3, 0.3, 0.3, 0.1), Adam, lr(epoch) = lr * exp(-lr_decay * epoch) (eq. 14), batch
128, at most 3000 epochs; early stopping on a validation split made by whole recordings; the
standardization and the envelope fitted on the training split only. The file is reloaded and
the compiled predictor checked against torch on the validation windows (max abs error 1e-5)."""

FIT_EPILOG = """\
files beside MODEL.npz:
  MODEL.ckpt       checkpoint, written every --checkpoint-every epochs and on ^C or a crash;
                   --resume continues from it (with more --epochs, say)
  MODEL.loss.png   training and validation loss per epoch (needs matplotlib)

example:
  companion train fit data/training_windows.npz -o models/rnn-1x72.npz --arch rnn --hidden 72"""

SEARCH_DESCRIPTION = """\
The thesis' architecture search (3.4) on a training windows file: from --start (6x128) take
away layers (--layer-step at a time) while the loss is similar or better (within --tolerance
of the best kept), then cells (--cell-step or --widths), then add layers; every candidate gets
the same budget (the training options) and is trained as 'companion train fit' would."""

SEARCH_EPILOG = """\
DIR gets search.json (every result: --resume continues an interrupted search), table2.md
(Table 2's layout) and each candidate's model.

example:
  companion train search data/training_windows.npz -o search/ --epochs 15 --max-windows 150000"""

# name -> (target, one-line help), a companion.util.commands.Table: fit and search are here,
# adapt and calibrate live beside the code they drive
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "fit": (
        "companion.train.command:FitCommand",
        "fit one prediction model on a windows file (torch)",
    ),
    "search": (
        "companion.train.command:SearchCommand",
        "the thesis' architecture search: candidates, their losses and Table 2",
    ),
    "adapt": (
        "companion.train.adapt_command",
        "recalibrate (or fine-tune) a model for a new airframe from a healthy recording",
    ),
    "calibrate": (
        "companion.analysis.calibrate_command",
        "set the detector's thresholds for a model from simulated healthy X500 flights",
    ),
}


class TrainCommandError(CompanionError):
    """Arguments that cannot be trained on (the message says which and why)."""


def _number(
    kind: Callable[[str], float | int], what: str, lo: float, strict: bool
) -> Callable[[str], float | int]:
    def parse(text: str) -> float | int:
        try:
            value = kind(text.replace("_", ""))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not (value > lo if strict else value >= lo) or not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    return parse


POSITIVE_INT = _number(int, "a positive integer", 0, strict=True)
NON_NEGATIVE_INT = _number(int, "an integer >= 0", 0, strict=False)
POSITIVE = _number(float, "a positive number", 0.0, strict=True)
NON_NEGATIVE = _number(float, "a number >= 0", 0.0, strict=False)


def _hidden(text: str) -> tuple[int, ...]:
    from companion.train.config import TrainError, parse_hidden  # noqa: PLC0415 (light --help)

    try:
        return parse_hidden(text)
    except TrainError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--hidden: ")) from None


def _fraction(text: str) -> float:
    value = float(_number(float, "a fraction between 0 and 1", 0.0, strict=True)(text))
    if value >= 1:
        raise argparse.ArgumentTypeError(f"expected a fraction between 0 and 1, got {text!r}")
    return value


def _widths(text: str) -> tuple[int, ...]:
    return tuple(int(POSITIVE_INT(part)) for part in text.split(","))


def _say_what_to_do(parser: argparse.ArgumentParser) -> int:
    """``companion train`` alone: the usage and what there is to do, on stderr; 2."""
    parser.print_usage(sys.stderr)
    print(
        "companion train: error: say what to do: companion train fit, search, adapt or "
        "calibrate (companion train --help describes each)",
        file=sys.stderr,
    )
    return 2


TRAIN = Subcommands(
    "train", SUBCOMMANDS, title="subcommands", name_subcommands=True, missing=_say_what_to_do
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``companion train`` and its subcommands, each with its own options."""
    parser.description = OVERVIEW
    parser.epilog = OVERVIEW_EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    TRAIN.add_arguments(parser)


class FitCommand:
    """``companion train fit WINDOWS.npz -o MODEL.npz``."""

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.description = FIT_DESCRIPTION
        parser.epilog = FIT_EPILOG
        parser.formatter_class = argparse.RawDescriptionHelpFormatter
        _add_inputs(parser, "the model to write (.npz)")
        _add_model(parser)
        _add_training(parser)
        parser.set_defaults(train_parser=parser)

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        return _run_torch(args, search=False)


class SearchCommand:
    """``companion train search WINDOWS.npz -o DIR``."""

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.description = SEARCH_DESCRIPTION
        parser.epilog = SEARCH_EPILOG
        parser.formatter_class = argparse.RawDescriptionHelpFormatter
        _add_inputs(parser, "the output folder")
        _add_training(parser)
        _add_search(parser)
        parser.set_defaults(train_parser=parser, arch=None, hidden=None)

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        return _run_torch(args, search=True)


def _add_inputs(parser: argparse.ArgumentParser, output_help: str) -> None:
    parser.add_argument("windows", type=Path, metavar="WINDOWS.npz", help="the windows file")
    parser.add_argument(
        "-o", "--output", required=True, type=Path, metavar="PATH", help=output_help
    )


def _add_model(parser: argparse.ArgumentParser) -> None:
    model = parser.add_argument_group("model")
    model.add_argument(
        "--arch", choices=("rnn", "lstm", "nn"), default=None, help="architecture (default rnn)"
    )
    model.add_argument(
        "--hidden",
        type=_hidden,
        default=None,
        metavar="SPEC",
        help="hidden layers: 72, 2x72 or 72,72 (default 72)",
    )


def _add_training(parser: argparse.ArgumentParser) -> None:
    fit = parser.add_argument_group("training (the budget of every candidate in a search)")
    fit.add_argument("--epochs", type=POSITIVE_INT, default=3000, help="at most (default 3000)")
    fit.add_argument(
        "--patience",
        type=POSITIVE_INT,
        default=50,
        help="stop after this many epochs without improvement (default 50)",
    )
    fit.add_argument(
        "--min-rel-improvement",
        type=NON_NEGATIVE,
        default=1e-4,
        metavar="R",
        help="an improvement is a validation loss below best*(1-R) (default 1e-4)",
    )
    fit.add_argument("--batch", type=POSITIVE_INT, default=128, help="batch size (default 128)")
    fit.add_argument("--lr", type=POSITIVE, default=1e-3, help="initial learning rate (0.001)")
    fit.add_argument(
        "--lr-decay",
        type=NON_NEGATIVE,
        default=1e-3,
        metavar="K",
        help="lr(epoch) = lr * exp(-K epoch) (default 0.001)",
    )
    fit.add_argument(
        "--input-filter",
        type=NON_NEGATIVE_INT,
        default=None,
        metavar="N",
        help="input moving average of N samples (thesis eq. 19; 0 = none); another "
        "value than the windows file's rebuilds the windows from its recordings "
        "(default: the file's)",
    )
    split = fit.add_mutually_exclusive_group()
    split.add_argument(
        "--val-fraction",
        type=_fraction,
        default=0.2,
        metavar="F",
        help="share of windows held out, by whole recordings (default 0.2)",
    )
    split.add_argument(
        "--val-recordings",
        default=None,
        metavar="NAMES",
        help="comma-separated recording names to hold out instead",
    )
    fit.add_argument("--seed", type=NON_NEGATIVE_INT, default=0, help="default 0")
    fit.add_argument(
        "--max-windows",
        type=POSITIVE_INT,
        default=None,
        metavar="N",
        help="subsample the windows (both splits alike) to about N, for speed",
    )
    fit.add_argument(
        "--time-limit",
        type=POSITIVE,
        default=None,
        metavar="MIN",
        help="stop before an epoch would pass MIN minutes (of this invocation)",
    )
    fit.add_argument(
        "--threads",
        type=POSITIVE_INT,
        default=1,
        help="torch threads (default 1: a batch of 128 through 72 cells is too small to share; "
        "a second thread only waits, and on a busy machine it is many times slower)",
    )
    fit.add_argument(
        "--checkpoint-every",
        type=POSITIVE_INT,
        default=1,
        metavar="N",
        help="write the checkpoint every N epochs (default 1)",
    )
    fit.add_argument(
        "--resume",
        action="store_true",
        help="continue from the checkpoint (search: from search.json)",
    )
    fit.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_search(parser: argparse.ArgumentParser) -> None:
    search = parser.add_argument_group("search")
    search.add_argument(
        "--archs",
        default=None,
        metavar="LIST",
        help="architectures to search, of nn,rnn,lstm (default all three)",
    )
    search.add_argument(
        "--start",
        type=_hidden,
        default=None,
        metavar="LxN",
        help="the overestimate to start from (default 6x128)",
    )
    search.add_argument(
        "--layer-step",
        type=POSITIVE_INT,
        default=None,
        metavar="N",
        help="layers taken away per step (default 2: Table 2's 6, 4, 2, 1)",
    )
    ladder = search.add_mutually_exclusive_group()
    ladder.add_argument(
        "--cell-step",
        type=POSITIVE_INT,
        default=None,
        metavar="N",
        help="cells taken away per step (default 16, as thesis 3.4 says)",
    )
    ladder.add_argument(
        "--widths",
        type=_widths,
        default=None,
        metavar="LIST",
        help="explicit widths to shrink through instead, e.g. 102,96,72,48 (Table 2's rows)",
    )
    search.add_argument(
        "--tolerance",
        type=NON_NEGATIVE,
        default=None,
        metavar="R",
        help="'similar': at most R worse than the best kept, relatively (default 0.02)",
    )


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` the options ask for.

    Raises:
        TrainError: an option out of range (see :func:`companion.train.config.check_config`).
    """
    from companion.train.config import TrainConfig  # noqa: PLC0415 (light --help)

    names = tuple(n.strip() for n in (args.val_recordings or "").split(",") if n.strip())
    return TrainConfig(
        arch=args.arch or "rnn",
        hidden=tuple(args.hidden or (72,)),
        epochs=args.epochs,
        patience=args.patience,
        min_rel_improvement=args.min_rel_improvement,
        batch=args.batch,
        lr=args.lr,
        lr_decay=args.lr_decay,
        input_filter=args.input_filter,
        val_fraction=args.val_fraction,
        val_recordings=names,
        seed=args.seed,
        max_windows=args.max_windows,
        time_limit_min=args.time_limit,
        threads=args.threads,
        checkpoint_every=args.checkpoint_every,
    )


def run(args: argparse.Namespace) -> int:
    """Run the subcommand asked for.

    Returns:
        0 once the model (or the search's table, the adapted model, the calibration) is
        written; 2 (with the usage) when no subcommand is given.

    Raises:
        TrainCommandError: torch missing.
        TrainError: see :mod:`companion.train.data`, :mod:`companion.train.fit` and
            :mod:`companion.train.export`; the errors of ``adapt`` and ``calibrate``.
    """
    return TRAIN.run(args)


def _run_torch(args: argparse.Namespace, *, search: bool) -> int:
    """``fit`` or ``search``, once torch is known to be there (it is imported only now)."""
    if importlib.util.find_spec("torch") is None:
        raise TrainCommandError("training needs torch: pip install 'companion[train]'")
    from companion.train.cli_run import run_search, run_train  # noqa: PLC0415 (torch)

    config = config_from_args(args)
    if search:
        return run_search(args, args.windows, config)
    return run_train(args, args.windows, config)
