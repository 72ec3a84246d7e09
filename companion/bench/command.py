"""``companion bench``: the thesis' Algorithm 1 on the compiled predictor and its rivals.

``companion --help`` imports this module for its options, so it imports nothing heavy: the
benchmark itself is :mod:`companion.bench.runner`, imported when the command runs (and torch
and ONNX Runtime only by their backends, when those run).
"""

from __future__ import annotations

import argparse

from companion.bench.options import DEFAULT_N, DEFAULT_SLOW_N, ISA_CHOICES, QUICK_N


def _positive(text: str) -> int:
    try:
        value = int(text.replace("_", "").replace(",", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``companion bench``."""
    parser.add_argument(
        "--model",
        metavar="PATH",
        help="model file to time (default: the shipped fixture random-rnn-1x72.npz, random "
        "weights, untrained, which is fine for timing)",
    )
    parser.add_argument(
        "--isa",
        choices=ISA_CHOICES,
        default="auto",
        help="instruction set of the compiled kernel (default: auto, the best this CPU has)",
    )
    size = parser.add_mutually_exclusive_group()
    size.add_argument(
        "--n",
        type=_positive,
        default=None,
        metavar="N",
        help=f"calls per repetition (default {DEFAULT_N:,}, the thesis' Algorithm 1)",
    )
    size.add_argument("--quick", action="store_true", help=f"shorthand for --n {QUICK_N}")
    parser.add_argument(
        "--slow-n",
        type=_positive,
        default=DEFAULT_SLOW_N,
        metavar="N",
        help="at most this many calls per repetition for the slow backends (thesis kernel, "
        f"NumPy, torch eager; default {DEFAULT_SLOW_N:,})",
    )
    parser.add_argument(
        "--json",
        nargs="?",
        const="-",
        metavar="FILE",
        help="print the whole report as JSON instead of the table, or with FILE write it there "
        "(and print the table)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print (or write) the report.

    Returns:
        0 once the report is out (a target not met is a result, not an error).

    Raises:
        ModelError: the model file is missing or unusable.
        BenchError: the instruction set is not available, or the JSON file cannot be written.
    """
    from companion.bench.runner import run_bench  # noqa: PLC0415 (see the module docstring)

    return run_bench(args)
