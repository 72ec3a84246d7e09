"""``companion run``: the onboard service (docs/operator.md)."""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
from pathlib import Path

from companion.config.airframe import shipped_params_path
from companion.config.params import effective_text, load_settings, params_help
from companion.core.assemble import check_against_calibration
from companion.errors import ConfigError

DESCRIPTION = """\
The onboard service: reads the ESC telemetry and the throttle off the DroneCAN bus (or PX4's
actuator outputs over MAVLink), predicts every motor's response, and when a motor or propeller
fails, acts through MAVSDK as the params' [response] policy says (advisory by default: report
only) and tells the ground station (MQTT, STATUSTEXT). Everything is configured in one params
file; --check validates it and prints the effective configuration without connecting.

First flights: --dry-run decides and reports every action but sends none."""

EPILOG = """\
examples:
  companion run --check params/x500_v1.toml      validate a params file, print what it means
  companion run --help-params                     every setting: unit, range, default
  companion run --params /etc/companion/x500_v1.toml --dry-run

exit codes: 0 stopped cleanly; 78 (EX_CONFIG) a params file that is refused, or a file it
names that the start refuses (not UTF-8, an empty password file, a CA file that is no
certificate): the message names the file, the key and the reason, and systemd does not
restart on it; 1 another start-up error (a corrupt response latch, say); 130 interrupted."""

EX_CONFIG = 78
"""sysexits.h: configuration error. The systemd unit's RestartPreventExitStatus."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = DESCRIPTION
    p.epilog = EPILOG
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument(
        "--params",
        type=Path,
        metavar="FILE",
        help="the vehicle's params TOML (default: the shipped params/x500_v1.toml)",
    )
    p.add_argument(
        "--check",
        type=Path,
        metavar="FILE",
        nargs="?",
        const=True,
        default=None,
        help="validate FILE (or --params) against the model and calibration, print the "
        "effective configuration, and exit",
    )
    p.add_argument(
        "--help-params", action="store_true", help="every setting of the params file and exit"
    )
    p.add_argument(
        "--dry-run", action="store_true", help="decide and report actions, never send one"
    )


def run(args: argparse.Namespace) -> int:
    if args.help_params:
        _print(params_help())
        return 0
    path = args.params
    if isinstance(args.check, Path):
        path = args.check
    if path is None:
        path = shipped_params_path()
    try:
        settings = load_settings(path)
        model, calibration = check_against_calibration(settings)
    except ConfigError as exc:
        return _config_error(path, exc)
    if args.check is not None:
        _print(
            f"{effective_text(settings)}\n# model: {model}\n# calibration: {calibration}\n"
            f"# {path}: OK"
        )
        return 0
    # imported here: `companion run --check` must work where the native pieces are missing
    from companion.service.app import Service  # noqa: PLC0415
    from companion.service.logs import setup_logging  # noqa: PLC0415

    setup_logging(settings.log.level, settings.log.format)  # type: ignore[arg-type]
    try:
        service = Service(settings, dry_run=args.dry_run, handle_signals=True)
        return asyncio.run(service.run())
    except ConfigError as exc:
        # what only the service's start finds (a TLS file the ssl module refuses, say): still
        # a params error, so exit 78 and systemd does not restart into it (issue 27, finding 7)
        return _config_error(path, exc)
    except KeyboardInterrupt:
        print("companion run: interrupted", file=sys.stderr)
        return 130


def _config_error(path: Path, exc: ConfigError) -> int:
    """``companion run: error: FILE: ...`` on stderr (the params file named once), and 78."""
    text = str(exc)
    if str(path) not in text:
        text = f"{path}: {text}"
    print(f"companion run: error: {text}", file=sys.stderr)
    return EX_CONFIG


def _print(text: str) -> None:
    """Print, quietly stopping when the reader goes away (``... --help-params | head``)."""
    try:
        print(text)
        sys.stdout.flush()
    except BrokenPipeError:
        # the rest is not wanted; point stdout at nothing so the interpreter's own flush at
        # exit does not raise again
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
