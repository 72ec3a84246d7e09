"""``companion evaluate``: the thesis' accuracy study (``accuracy``), the detection benchmark
(``detection``), the fault-injection campaign (``faults``) and the compiled engine against the
Python oracle (``parity``), each a sub-subcommand beside the code it drives (the campaign's in
:mod:`companion.campaign`, a floor above: named here by its module path only, imported when
run).

``companion --help`` imports this module for its options, so it imports nothing heavy.
"""

from __future__ import annotations

import argparse

from companion.util.commands import Subcommands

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
    "faults": (
        "companion.campaign.command",
        "the fault-injection campaign: stalls, silent or duplicated ESCs, spoofed vehicle, clock "
        "steps, lost links, full disk, garbage x 5 flight phases x real faults, in virtual time",
    ),
    "parity": (
        "companion.analysis.parity_command",
        "the compiled engine against the Python oracle: the benchmark's scenarios, the demo's "
        "flights and failing live streams, every assessment and event compared bit for bit",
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


EVALUATE = Subcommands("evaluate", SUBCOMMANDS)
# the command's two functions (companion.cli.COMMANDS): the sub-subcommand's options, and the
# sub-subcommand run (without one: the help, and 2)
add_arguments = EVALUATE.add_arguments
run = EVALUATE.run
