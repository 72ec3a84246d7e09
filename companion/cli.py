"""The ``companion`` command line. Each subcommand lives beside the code it drives and is
imported only when used, so ``companion --help`` stays fast on a Raspberry Pi."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from companion.util import commands

# name -> (module with add_arguments(parser) and run(args) -> int, one-line help); a command
# made of subcommands (dataset, evaluate, train) gets those two from companion.util.commands
COMMANDS: dict[str, tuple[str, str]] = {
    "bench": (
        "companion.bench.command",
        "time the compiled predictor against the thesis kernel, NumPy, torch and ONNX Runtime",
    ),
    "dataset": (
        "companion.dataset.command",
        "make training data: simulated recordings (sim), recordings of the DroneCAN rig "
        "(rig) and training windows (windows)",
    ),
    "demo": (
        "companion.demo.demo_command",
        "the SITL demo: a simulated X500 breaks a propeller, the onboard service finds it and "
        "acts, the mock PX4 obeys; a live view and the timeline (no hardware, no broker)",
    ),
    "evaluate": (
        "companion.analysis.command",
        "the thesis' accuracy study (accuracy) and the detection benchmark against the "
        "baselines (detection), with tables, plots and --json",
    ),
    "monitor": (
        "companion.monitor.monitor_command",
        "the ground station: a live terminal view or a browser dashboard of every vehicle on "
        "an MQTT broker, --once --json for scripts",
    ),
    "recording": (
        "companion.io.logs.flight_export:RECORDING",
        "the flight recorder's files: export a .flight file to the CSV and input log of DESIGN.md",
    ),
    "replay": (
        "companion.replay.replay_command",
        "a PX4 .ulg, a .tlog, a recording or a directory of them through the live detector: "
        "verdicts, events, plots, --json, --what-if",
    ),
    "run": (
        "companion.service.run_command",
        "the onboard service: watch every motor live, act through MAVSDK as the params say, "
        "tell the ground station (MQTT, STATUSTEXT)",
    ),
    "safety": (
        "companion.analysis.safety_command",
        "how high must I fly and how fast must I detect: impact energy, parachute, time budget",
    ),
    "train": (
        "companion.train.command",
        "fit a prediction model on a windows file (fit), search architectures (search), "
        "adapt a model to an airframe (adapt), set the detector's thresholds (calibrate)",
    ),
}


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``companion``: each command's options are added only once it is chosen."""
    parser = argparse.ArgumentParser(
        prog="companion",
        description=(
            "Onboard, real-time fault diagnosis of UAV motors and propellers: a compiled "
            "recurrent network predicts each motor's ESC telemetry, and a fault is a "
            "prediction the motor stops following."
        ),
        epilog="Run 'companion COMMAND --help' for the options of a command.",
    )
    commands.add_subcommands(parser, COMMANDS, dest="command", metavar="COMMAND")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``companion ...``: the command's exit code (see :func:`companion.util.commands.main`)."""
    return commands.main(build_parser(), COMMANDS, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
