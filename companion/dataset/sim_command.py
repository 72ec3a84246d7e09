"""``companion dataset sim``: simulated CSV recordings of chosen propellers, faults,
profiles and seeds (and, with ``--windows``, the training windows file in the same go).

Imported by ``companion --help`` for its options: the simulator itself comes in at run time.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from companion.errors import CompanionError

if TYPE_CHECKING:
    from companion.sim.log_profiles import ThrottleProfile
    from companion.sim.mission import Mission
    from companion.sim.scenario import Mode

CONDITION_GROUPS = {
    "propellers": ("T", "S1", "S2", "D1", "D2", "D3", "D4"),
    "healthy": ("T", "S1", "S2"),
    "damaged": ("D1", "D2", "D3", "D4"),
    "faults": ("prop_loss", "motor_stop", "bearing_wear", "magnet_weakening", "hot_esc"),
}
CONDITION_GROUPS["all"] = CONDITION_GROUPS["propellers"] + CONDITION_GROUPS["faults"]

# preset -> list of (profile, conditions, seeds, initial state of charge): one documented
# command per data set
PRESETS: dict[str, tuple[tuple[str, str, tuple[int, ...], float], ...]] = {
    # the thesis' 2.4 experiment: one input pattern, every propeller (Figures 7-11)
    "thesis-sweep": (("training", "propellers", (0,), 1.0),),
    # the thesis' 4.3 accuracy sets, every propeller
    "accuracy": (("accuracy", "propellers", (0,), 1.0),),
    # the data the default model is trained on: healthy propellers only, on the bench
    # (the 136,000-sample profile, three seeds) and in flight (flight-controller-like) on a
    # full battery and, with seeds of their own, on a battery at 75, 50 and 25 % charge: a
    # 120 s flight sags about 0.9 V, so together they cover the usable discharge under
    # load, about 14.0-16.8 V
    "training": (
        ("training", "healthy", (0, 1, 2), 1.0),
        ("flight", "healthy", (0, 1, 2, 3), 1.0),
        ("flight", "healthy", (10,), 0.75),
        ("flight", "healthy", (11,), 0.5),
        ("flight", "healthy", (12,), 0.25),
    ),
}
PRESET_LOOP = {"training": "open"}
"""How a preset's flights are flown when not closed loop: the default model's training
flights are the open-loop profiles it was trained on (healthy propellers only, so the two
loops differ only by the controller's answer to the battery's sag and the wind)."""
FLIGHT_PROFILES = ("flight", "sitl_like")
"""Profiles with a mission, which ``--loop closed`` flies on the motors' physics."""

DESCRIPTION = """\
Simulate recordings: the X500's motor, propeller, ESC and battery physics (docs/simulator.md)
driven by a throttle profile, with the ESC's reported telemetry (100 Hz, float16, int18,
jitter, lost frames) written as CSV recordings, one per condition and seed."""

EPILOG = """\
profiles (--profile):
  training          the thesis' 136,000-sample mix of constant, ramp and step inputs in [0.2, 0.8]
  accuracy          the accuracy sets of thesis 4.3 (constants 0.2/0.7, ramps, steps): one
                    recording per set; accuracy:NAME for one of them (e.g. accuracy:ramp_0.1)
  random            band-limited random throttle over [0, 1] (--duration)
  flight            a flight-controller-like quadcopter mission (4 motors, --duration)
  sitl_like         the take-off/climb/hover of PX4's SITL sample log
  constant:U        a constant throttle U for --duration seconds
  ulog:PATH         the motor set-points of a PX4 log (actuator_motors or actuator_outputs)

conditions (--conditions, comma-separated names or groups):
  propellers = T,S1,S2,D1,D2,D3,D4    healthy = T,S1,S2    damaged = D1,D2,D3,D4
  faults = prop_loss,motor_stop,bearing_wear,magnet_weakening,hot_esc    all = both

Bench profiles drive one motor on the test stand (a 16 V supply); flight profiles drive
all four motors of an X500 on its battery, with the condition on --faulty-motor, starting at
--initial-soc (a recording's name says a charge below full: ..._soc50_s0.csv).

Flight and sitl_like missions are flown closed loop by default (--loop closed): the simulated
flight controller flies the damaged motor, so the set-points change at the fault (the
recording's metadata says "loop", and "crashed_at_s" if the vehicle came down). --loop open
plays the set-points made for ideal rotors, as the training preset does.

examples:
  companion dataset sim --preset thesis-sweep --plot          # Figures 7-11 of the thesis
  companion dataset sim --preset training --windows data/training_windows.npz
  companion dataset sim --profile flight --conditions D2,prop_loss --onset 20 --seeds 0,1
  companion dataset sim --profile flight --conditions healthy --initial-soc 0.3
"""


class SimCommandError(CompanionError):
    """Arguments that cannot be simulated (the message says which and why)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--preset", choices=sorted(PRESETS), help="a documented data set")
    parser.add_argument("--profile", default="training", help="see below (default training)")
    parser.add_argument(
        "--conditions", default="propellers", help="names or groups, see below (default propellers)"
    )
    parser.add_argument(
        "--seeds", default="0", help="comma-separated seeds, one recording each (default 0)"
    )
    parser.add_argument(
        "--onset",
        type=float,
        default=None,
        metavar="S",
        help="the condition appears S seconds into the run (default: present from the start)",
    )
    parser.add_argument(
        "--mode",
        choices=("bench", "vehicle"),
        default=None,
        help="test stand or whole vehicle (default: by profile)",
    )
    parser.add_argument("--faulty-motor", type=int, default=0, help="vehicle runs (default 0)")
    parser.add_argument(
        "--loop",
        choices=("open", "closed"),
        default="closed",
        help="flight/sitl_like vehicle runs: closed (the flight controller answers the damage; "
        "default) or open (set-points for ideal rotors)",
    )
    parser.add_argument(
        "--duration", type=float, default=120.0, metavar="S", help="random/flight/constant (120)"
    )
    parser.add_argument(
        "--initial-soc",
        type=float,
        default=1.0,
        metavar="SOC",
        help="vehicle runs: battery state of charge at the start, in (0, 1] (default 1.0, full)",
    )
    parser.add_argument(
        "-o", "--out", type=Path, default=Path("recordings/sim"), help="output folder"
    )
    parser.add_argument("--plot", action="store_true", help="PNGs of rpm and power (OUT/plots)")
    parser.add_argument(
        "--windows", type=Path, default=None, metavar="NPZ", help="also write the windows file"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing recordings")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


@dataclass(frozen=True)
class Job:
    profile: ThrottleProfile
    mode: Mode
    conditions: tuple[str, ...]
    seed: int
    initial_soc: float = 1.0
    loop: str = "open"
    """``closed``: the profile's mission flown on the motors' physics (vehicle runs)."""
    mission: Mission | None = None


def parse_conditions(text: str) -> tuple[str, ...]:
    from companion.sim.conditions import CONDITIONS  # noqa: PLC0415 (keep --help light)

    out: list[str] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        names = CONDITION_GROUPS.get(part, (part,))
        for name in names:
            if name not in CONDITIONS:
                raise SimCommandError(
                    f"--conditions: unknown {name!r}; known: {', '.join(CONDITIONS)} or groups "
                    f"{', '.join(CONDITION_GROUPS)}"
                )
            if name not in out:
                out.append(name)
    if not out:
        raise SimCommandError("--conditions: none given")
    return tuple(out)


def parse_seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise SimCommandError(f"--seeds: expected comma-separated integers, got {text!r}") from None
    if not seeds:
        raise SimCommandError("--seeds: none given")
    return seeds


def resolve_profiles(  # noqa: PLR0911 (one return per kind of profile reads best)
    name: str, seed: int, duration_s: float
) -> list[tuple[ThrottleProfile, Mode]]:
    """The profiles a ``--profile`` name stands for, each with its natural mode."""
    from companion.sim import flight, profiles  # noqa: PLC0415
    from companion.sim.log_profiles import profile_from_ulog  # noqa: PLC0415

    if name == "training":
        return [(profiles.training_profile(seed=seed), "bench")]
    if name == "accuracy":
        return [(p, "bench") for p in profiles.accuracy_profiles().values()]
    if name.startswith("accuracy:"):
        sets = profiles.accuracy_profiles()
        key = name.split(":", 1)[1]
        if key not in sets:
            raise SimCommandError(f"--profile {name}: no such set; have {', '.join(sets)}")
        return [(sets[key], "bench")]
    if name == "random":
        return [(profiles.random_profile(seed, duration_s), "bench")]
    if name == "flight":
        return [(flight.flight_profile(seed=seed, duration_s=duration_s), "vehicle")]
    if name == "sitl_like":
        prof = flight.flight_profile(seed=seed, duration_s=duration_s, mission="sitl_like")
        return [(prof, "vehicle")]
    if name.startswith("constant:"):
        try:
            value = float(name.split(":", 1)[1])
        except ValueError:
            raise SimCommandError(
                f"--profile {name}: expected constant:U with U in [0, 1]"
            ) from None
        if not 0.0 <= value <= 1.0:
            raise SimCommandError(f"--profile {name}: throttle must be in [0, 1]")
        return [(profiles.constant_profile(value, duration_s), "bench")]
    if name.startswith("ulog:"):
        prof = profile_from_ulog(name.split(":", 1)[1])
        return [(prof, "vehicle" if prof.n_motors == 4 else "bench")]
    raise SimCommandError(f"--profile {name!r}: unknown; see companion dataset sim --help")


def plan(args: argparse.Namespace) -> list[Job]:
    """The simulation jobs the arguments ask for."""
    entries: tuple[tuple[str, str, tuple[int, ...], float], ...]
    if args.preset:
        entries = PRESETS[args.preset]
    else:
        soc = args.initial_soc
        if not 0.0 < soc <= 1.0:
            raise SimCommandError(f"--initial-soc: must be in (0, 1], got {soc:g}")
        entries = ((args.profile, args.conditions, parse_seeds(args.seeds), soc),)
    jobs: list[Job] = []
    # (callers that build their own Namespace, as older scripts do, get the default loop)
    loop_arg = getattr(args, "loop", "closed")
    preset_loop = PRESET_LOOP.get(args.preset, loop_arg) if args.preset else loop_arg
    for profile_name, cond_text, seeds, initial_soc in entries:
        conditions = parse_conditions(cond_text)
        for seed in seeds:
            for prof, natural in resolve_profiles(profile_name, seed, args.duration):
                mode: Mode = args.mode or natural
                if mode == "vehicle" and prof.n_motors != 4:
                    raise SimCommandError(
                        f"--mode vehicle needs a 4-motor profile; {prof.name!r} has "
                        f"{prof.n_motors} (use a flight or ulog profile)"
                    )
                if mode == "bench" and initial_soc != 1.0:
                    raise SimCommandError(
                        f"--initial-soc {initial_soc:g}: the test stand runs on a bench supply; "
                        "a battery's charge needs a vehicle run (--profile flight, --mode vehicle)"
                    )
                loop, mission = "open", None
                if (
                    profile_name in FLIGHT_PROFILES
                    and mode == "vehicle"
                    and preset_loop == "closed"
                ):
                    loop, mission = "closed", flown_mission(profile_name, seed, args.duration)
                jobs.append(Job(prof, mode, conditions, seed, initial_soc, loop, mission))
    return jobs


def flown_mission(profile_name: str, seed: int, duration_s: float) -> Mission:
    """The mission behind a flight profile (the one :func:`resolve_profiles` flew open loop)."""
    from companion.sim.mission import random_mission, sitl_like_mission  # noqa: PLC0415

    return sitl_like_mission() if profile_name == "sitl_like" else random_mission(seed, duration_s)


def recording_name(job: Job, condition: str, faulty_motor: int) -> str:
    where = "bench" if job.mode == "bench" else f"m{faulty_motor}"
    soc = "" if job.initial_soc == 1.0 else f"_soc{100.0 * job.initial_soc:g}"
    return f"{job.profile.name}_{where}_{condition}{soc}_s{job.seed}.csv"


def run(args: argparse.Namespace) -> int:
    from companion.io.logs.recording import RecordingError  # noqa: PLC0415
    from companion.io.logs.recording_writer import RecordingWriter  # noqa: PLC0415
    from companion.sim.scenario import (  # noqa: PLC0415
        simulate_closed_loop_recordings,
        simulate_recordings,
    )
    from companion.sim.vehicle_params import X500  # noqa: PLC0415
    from companion.util.progress import Progress  # noqa: PLC0415

    jobs = plan(args)
    out: Path = args.out
    names = [recording_name(job, c, args.faulty_motor) for job in jobs for c in job.conditions]
    existing = [n for n in names if (out / n).exists()]
    if existing and not args.overwrite:
        raise SimCommandError(
            f"{out / existing[0]} exists ({len(existing)} of {len(names)} recordings); "
            "pass --overwrite to replace them"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SimCommandError(f"cannot create {out}: {exc}") from exc
    total = sum(job.profile.n_samples for job in jobs)
    written: list[Path] = []
    by_profile: dict[tuple[str, int, str], list[Any]] = {}
    with Progress(total, "simulating", quiet=args.quiet) as bar:
        for job in jobs:
            done = [0]

            def tick(k: int, _n: int, done: list[int] = done) -> None:
                bar.update(k - done[0])
                done[0] = k

            params = replace(X500, battery=replace(X500.battery, initial_soc=job.initial_soc))
            if job.mission is not None:
                recs = simulate_closed_loop_recordings(
                    job.mission,
                    job.conditions,
                    duration_s=job.profile.n_samples / job.profile.rate_hz,
                    onset_s=args.onset,
                    seed=job.seed,
                    faulty_motor=args.faulty_motor,
                    params=params,
                    progress=tick,
                )
            else:
                recs = simulate_recordings(
                    job.profile,
                    job.conditions,
                    mode=job.mode,
                    onset_s=args.onset,
                    seed=job.seed,
                    faulty_motor=args.faulty_motor,
                    params=params,
                    progress=tick,
                )
            for cond, rec in zip(job.conditions, recs, strict=True):
                path = out / recording_name(job, cond, args.faulty_motor)
                try:
                    with RecordingWriter(path, metadata=rec.metadata, overwrite=True) as w:
                        w.write_arrays(**rec.columns)
                except RecordingError as exc:
                    raise SimCommandError(str(exc)) from exc
                written.append(path)
            by_profile.setdefault((job.profile.name, job.seed, job.mode), []).extend(recs)
    rows = sum(1 for _ in written)
    print(f"companion dataset sim: wrote {rows} recording(s) to {out}", file=sys.stderr)
    if args.plot:
        from companion.sim.plots import plot_sweep  # noqa: PLC0415

        for (name, seed, _mode), recs in by_profile.items():
            pngs = plot_sweep(
                recs,
                out / "plots",
                motor=args.faulty_motor if _mode == "vehicle" else 0,
                stem=f"{name}_s{seed}",
            )
            print(f"  plots: {', '.join(str(p) for p in pngs)}", file=sys.stderr)
    if args.windows is not None:
        from companion.train.windows import (  # noqa: PLC0415
            save_windows,
            windows_from_recordings,
        )

        ws = windows_from_recordings(written)
        save_windows(args.windows, ws)
        print(f"  windows: {len(ws.targets)} in {args.windows}", file=sys.stderr)
    for line in textwrap.wrap(", ".join(p.name for p in written[:12]), 96):
        print(f"  {line}", file=sys.stderr)
    if len(written) > 12:
        print(f"  ... and {len(written) - 12} more", file=sys.stderr)
    return 0
