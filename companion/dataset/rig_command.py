"""``companion dataset rig``: record ESC telemetry from the DroneCAN rig (CSV recordings).

Imported by ``companion --help`` for its options: python-can, NumPy and the simulator come
in at run time (:mod:`companion.dataset.rig`).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from companion.errors import CompanionError

if TYPE_CHECKING:
    from companion.dataset.rig import RigConfig, RigResult
    from companion.sim.log_profiles import ThrottleProfile

DEFAULT_NODES = "20,21,22,23"
T = TypeVar("T")

DESCRIPTION = """\
Drive ESCs over DroneCAN from a throttle profile and record what they report.

At every sample of the profile (100 Hz) the rig sends one uavcan.equipment.esc.RawCommand,
cmd = round(throttle * 8191), and writes every uavcan.equipment.esc.Status that comes back as a
row of a CSV recording: t is the receive time (the first command at the profile's start time),
throttle the command in force when the status arrived, label the propeller/fault condition.

By default the ESCs are simulated: one node per --nodes id, each a motor on the test stand
(the X500's motor and propeller on a 16 V supply, the physics of 'companion dataset sim'), on
an in-process virtual CAN bus, in virtual time: the simulation advances the clock itself, so a
22-minute profile with four ESCs takes a few minutes, and a seed gives the same recording
every time.
--clock wall runs the same simulated nodes in real time (a demo).

With --can socketcan:IFACE or --can slcan:DEVICE the rig drives real ESCs in real time. It
waits for every node's NodeStatus first, refuses to run while another node (a flight
controller) sends RawCommand, and on Ctrl-C or any error sends zero commands so the motors
stop; what was recorded is kept. Set-up, wiring and safety: docs/rig.md."""

EPILOG = """\
ESCs (--nodes, --esc-index, --motors):
  --nodes 20,21,22,23   DroneCAN node ids of the ESCs (the Myxa's default ids are set per ESC)
  --esc-index 0,1,2,3   each ESC's index: the RawCommand element it obeys and the index it
                        reports (default 0, 1, ...); --motors maps them to the recording's
                        motor column (default: motor = ESC index)
  A bench profile (one column) drives every ESC alike; a 4-motor flight profile gives each
  motor its own column.

conditions (--conditions): one for all ESCs or one per ESC, e.g. T or T,T,D2,T. Simulated
  nodes run them (names of 'companion dataset sim --help'); on hardware they are the labels
  written (what the stand carries).

profiles (--profile, --slice): as 'companion dataset sim' (training, accuracy, accuracy:NAME,
  random, flight, sitl_like, constant:U, ulog:PATH); --slice 60:120 plays seconds 60 to 120.

examples:
  companion dataset rig --profile training --slice 60:120 --nodes 20 --seed 0
  companion dataset rig --profile accuracy --conditions T,S1,D2,D4
  companion dataset rig --profile constant:0.5 --duration 10 --clock wall
  sudo ip link set can0 up type can bitrate 1000000
  companion dataset rig --can socketcan:can0 --nodes 20 --profile constant:0.3 \\
      --duration 10 --conditions T --yes
"""

SAFETY = """\
WARNING: --can {can} drives REAL motors.
  - Remove the propellers, or bolt the motor to a stand with a guard; keep clear of the rotor.
  - Keep the power switch within reach; the ESCs stop 0.5 s after the last command they hear.
  - The flight controller must not command the ESCs (disarm or unplug it): the rig aborts then.
  - Ctrl-C stops the motors (zero commands) and keeps what was recorded.
Re-run with --yes once the stand is safe."""

_LABEL = re.compile(r"[A-Za-z0-9_.\-]+\Z")


class RigCommandError(CompanionError):
    """Arguments the rig cannot run (the message says which and why)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--profile", default="training", help="see below (default training)")
    parser.add_argument(
        "--slice", default=None, metavar="A:B", help="play seconds A to B of the profile"
    )
    parser.add_argument(
        "--duration", type=float, default=120.0, metavar="S", help="random/flight/constant (120)"
    )
    parser.add_argument(
        "--nodes", default=DEFAULT_NODES, help=f"ESC node ids (default {DEFAULT_NODES})"
    )
    parser.add_argument("--esc-index", default=None, help="ESC index per node (default 0, 1, ..)")
    parser.add_argument("--motors", default=None, help="motor per node (default its ESC index)")
    parser.add_argument(
        "--conditions", default=None, help="one, or one per node (default T; hardware: none)"
    )
    parser.add_argument(
        "--onset",
        type=float,
        default=None,
        metavar="S",
        help="simulated: the conditions appear S seconds into the run (default: from the start)",
    )
    parser.add_argument("--seed", type=int, default=0, help="simulated nodes' seed (default 0)")
    parser.add_argument(
        "--can",
        default=None,
        metavar="SPEC",
        help="socketcan:can0, slcan:/dev/ttyACM0[@1M] (hardware) or virtual:NAME; "
        "default: simulated ESCs on a private virtual bus",
    )
    parser.add_argument(
        "--clock",
        choices=("virtual", "wall"),
        default=None,
        help="simulated ESCs: virtual time (default, fast, deterministic) or real time",
    )
    parser.add_argument(
        "--yes", action="store_true", help="hardware: confirm the stand is safe (see below)"
    )
    parser.add_argument(
        "-o", "--out", type=Path, default=Path("recordings/rig"), help="output folder"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing recordings")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _ints(text: str, what: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise RigCommandError(f"--{what}: expected integers like 1,2,3, got {text!r}") from None
    if not values:
        raise RigCommandError(f"--{what}: none given")
    return values


def _per_node(values: list[T], n: int, what: str) -> list[T]:
    """One value for every node, or one per node."""
    if len(values) == 1:
        return values * n
    if len(values) != n:
        raise RigCommandError(f"--{what}: one value, or one per node ({n}), not {len(values)}")
    return values


def _slice(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    a, colon, b = text.partition(":")
    try:
        start, end = float(a), float(b)
    except ValueError:
        raise RigCommandError(f"--slice: expected A:B in seconds, got {text!r}") from None
    if not colon or not 0 <= start < end:
        raise RigCommandError(f"--slice: expected 0 <= A < B, got {text!r}")
    return start, end


def build_config(args: argparse.Namespace) -> RigConfig:
    """The rig set-up the arguments describe.

    Raises:
        RigCommandError: inconsistent lists, an unknown condition, a virtual clock on
            hardware, hardware without ``--yes``.
    """
    from companion.config.bus_spec import parse_bus_spec  # noqa: PLC0415
    from companion.dataset.rig import RigConfig  # noqa: PLC0415
    from companion.sim.conditions import CONDITIONS  # noqa: PLC0415
    from companion.sitl.esc_nodes import EscNodeConfig  # noqa: PLC0415

    hardware = args.can is not None and parse_bus_spec(args.can).interface != "virtual"
    if hardware and args.clock == "virtual":
        raise RigCommandError(f"--can {args.can}: real ESCs run in real time, not --clock virtual")
    if hardware and args.onset is not None:
        raise RigCommandError("--onset: only simulated ESCs can grow a fault on cue")
    if hardware and not args.yes:
        raise RigCommandError(SAFETY.format(can=args.can))
    nodes = _ints(args.nodes, "nodes")
    n = len(nodes)
    indices = (
        _per_node(_ints(args.esc_index, "esc-index"), n, "esc-index")
        if args.esc_index
        else list(range(n))
    )
    default_label = "" if hardware else "T"
    labels = [c.strip() for c in (args.conditions or default_label).split(",")]
    conditions = _per_node(labels, n, "conditions")
    for c in conditions:
        if hardware and c and not _LABEL.match(c):
            raise RigCommandError(f"--conditions: {c!r} is not a label (letters, digits, _.-)")
        if not hardware and c not in CONDITIONS:
            known = ", ".join(CONDITIONS)
            raise RigCommandError(f"--conditions: unknown {c!r}; known: {known}")
    esc_to_motor = None
    if args.motors:
        motors = _per_node(_ints(args.motors, "motors"), n, "motors")
        esc_to_motor = dict(zip(indices, motors, strict=True))
        if len(set(esc_to_motor.values())) != n:
            raise RigCommandError(f"--motors: two ESCs on one motor: {args.motors}")
    try:
        configs = tuple(
            EscNodeConfig(node, esc_index=index, condition=cond, onset_s=args.onset)
            for node, index, cond in zip(nodes, indices, conditions, strict=True)
        )
        return RigConfig(
            nodes=configs,
            can=args.can,
            clock="wall" if hardware else (args.clock or "virtual"),
            esc_to_motor=esc_to_motor,
            seed=args.seed,
        )
    except ValueError as exc:
        raise RigCommandError(str(exc)) from exc


def _profiles(args: argparse.Namespace) -> list[tuple[ThrottleProfile, str]]:
    """Each profile to play and its recording's stem."""
    from companion.dataset.sim_command import resolve_profiles  # noqa: PLC0415

    window = _slice(args.slice)
    out = []
    for whole, _mode in resolve_profiles(args.profile, args.seed, args.duration):
        if window is None:
            out.append((whole, whole.name))
            continue
        # B exclusive: --slice 60:120 is 60 s of samples
        part = whole.window(window[0], window[1] - 0.5 / whole.rate_hz)
        out.append((part, f"{whole.name}_{window[0]:g}-{window[1]:g}s"))
    return out


def recording_name(stem: str, config: RigConfig) -> str:
    conditions = "-".join(n.condition or "unlabelled" for n in config.nodes)
    where = "hw" if config.hardware else "rig"
    return f"{stem}_{where}_{conditions}_s{config.seed}.csv"


def run(args: argparse.Namespace) -> int:
    """Play the profiles on the rig, one recording each; 130 if Ctrl-C stopped it."""
    from companion.dataset.rig import run_rig  # noqa: PLC0415
    from companion.io.dronecan.can_bus import open_bus  # noqa: PLC0415
    from companion.util.progress import Progress  # noqa: PLC0415

    config = build_config(args)
    jobs = _profiles(args)
    out: Path = args.out
    paths = [out / recording_name(stem, config) for _, stem in jobs]
    existing = [p for p in paths if p.exists()]
    if existing and not args.overwrite:
        raise RigCommandError(f"{existing[0]} exists; pass --overwrite to replace it")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RigCommandError(f"cannot create {out}: {exc}") from exc
    if config.hardware:
        open_bus(args.can).shutdown()  # fail now, with the fix in the message, not mid-bar
        print(f"companion dataset rig: driving real ESCs on {args.can} (--yes)", file=sys.stderr)
    total = sum(p.n_samples for p, _ in jobs)
    results: list[RigResult] = []
    with Progress(total, f"rig ({config.clock} time)", quiet=args.quiet) as bar:
        for (profile, _), path in zip(jobs, paths, strict=True):
            results.append(run_rig(profile, config, path, overwrite=True, progress=bar.update))
            if results[-1].interrupted:
                break
    for result in results:
        print(summary(result), file=sys.stderr)
    last = results[-1]
    if last.interrupted:
        print(
            "companion dataset rig: interrupted: zero commands sent (motors stopped); "
            f"kept {last.rows:,} rows in {last.path}",
            file=sys.stderr,
        )
        return 130
    return 0


def summary(result: RigResult) -> str:
    """What a run wrote and what the bus looked like."""
    s = result.reader
    lines = [
        f"wrote {result.path}: {result.rows:,} rows; {result.commands:,} commands sent"
        + (f", {result.late_commands} skipped (late)" if result.late_commands else ""),
        f"  bus: {s.frames:,} frames, {s.accepted:,} transfers, {s.readings:,} ESC readings, "
        f"{s.node_status} NodeStatus, dropped {s.dropped_readings}",
    ]
    if s.rejections:
        lines.append(
            "  rejected: " + ", ".join(f"{k} {v}" for k, v in sorted(s.rejections.items()))
        )
    if s.unmapped:
        lines.append(f"  from ESC indices not configured: {s.unmapped}")
    return "\n".join(lines)
