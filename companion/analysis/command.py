"""``companion evaluate``: the thesis' accuracy study (``accuracy``) and the detection benchmark
(``detection``), each a sub-subcommand beside the code it drives.

``companion --help`` imports this module for its options, so it imports nothing heavy.
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any

# name -> (module with add_arguments(parser) and run(args) -> int, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "accuracy": (
        "companion.analysis.accuracy_command",
        "the thesis' accuracy study (4.3, Tables 4-7): 7 propellers x constant, ramp and step "
        "inputs on the stand, and flight-controller-like flights; max/mean/std of E_rpm, E_P, E_T",
    ),
    "detection": (
        "companion.analysis.detection_command",
        "the detection benchmark: every simulated condition, onset and profile over many seeds; "
        "our detector against the thesis' threshold, a static model and PX4's motor-failure check",
    ),
}


def positive_number(text: str) -> float:
    """argparse type: a finite number > 0 (the evaluation and calibration commands' hours)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _load(module: str) -> Any:
    return importlib.import_module(module)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The sub-subcommands of ``companion evaluate``, one per entry of :data:`SUBCOMMANDS`."""
    sub = parser.add_subparsers(dest="evaluate_command", metavar="SUBCOMMAND")
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        _load(module).add_arguments(p)
    parser.set_defaults(evaluate_parser=parser)


def run(args: argparse.Namespace) -> int:
    """Run the chosen sub-subcommand; without one, print the help and return 2."""
    name = getattr(args, "evaluate_command", None)
    if name is None:
        args.evaluate_parser.print_help()
        return 2
    return int(_load(SUBCOMMANDS[name][0]).run(args))
