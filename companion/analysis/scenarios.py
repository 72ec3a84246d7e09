"""The detection benchmark's scenarios, simulated in batches.

A scenario is one simulated run: a profile kind (``bench``: the thesis' constant/ramp/step
mix on the test stand; ``random``: band-limited random set-points on the vehicle's battery;
``flight``: a flight-controller-like mission), a condition on one motor (from the start or
appearing at an onset), a seed and the battery's initial charge. Healthy runs put a healthy
propeller (T, S1 or S2, drawn per motor) on every motor.

A ``flight`` with ``loop="closed"`` (what the detection benchmark's plan flies by default)
is flown by :mod:`companion.sim.closed_loop`: the flight controller answers the damaged
motor, the set-points change at the fault; with ``loop="open"`` (the default of a scenario
made by hand, and of the adaptation study), as before: set-points computed for
ideal rotors and played into the damaged ones. Both fly the same mission, wind and noise
for a seed, so the two can be compared run for run.

Many scenarios of one kind and length run as one vectorized simulation with a different
profile per vehicle (:func:`companion.sim.physics.simulate` takes (N, V, M) set-points), so
a hundred flight hours take minutes.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from companion.detect.arrays import MotorArrays
from companion.sim.closed_loop import ClosedLoop
from companion.sim.conditions import HEALTHY
from companion.sim.flight import flight_profile
from companion.sim.log_profiles import ThrottleProfile
from companion.sim.mission import random_mission
from companion.sim.physics import simulate
from companion.sim.profiles import accuracy_profiles, random_profile, training_profile
from companion.sim.scenario import BENCH_SUPPLY_V
from companion.sim.sensors import sense
from companion.sim.vehicle_params import X500, VehicleParams

Kind = Literal["bench", "random", "flight"]
KINDS: tuple[Kind, ...] = ("bench", "random", "flight")
Loop = Literal["open", "closed"]
FLIGHT_SEED0 = 70_000
"""A flight scenario's mission, wind and noise seed is this plus its seed (both loops)."""
RATE_HZ = 100.0


@dataclass(frozen=True, slots=True)
class Scenario:
    """One simulated run.

    Attributes:
        kind: the profile kind (module docstring).
        condition: on ``faulty_motor``; "healthy" for a healthy run.
        seed: the profile's, the physics' and the sensors' seeds derive from it.
        duration_s: s.
        onset_s: when the condition appears, s from the start; None = from the start.
        initial_soc: the battery's charge at the start (vehicle kinds).
        faulty_motor: the motor that gets the condition (0 on the bench).
        loop: ``flight`` only: ``closed`` (the controller flies the damaged motors) or
            ``open`` (set-points for ideal rotors); the other kinds have no controller. A
            scenario or suite made without saying keeps the open loop it was written for;
            the detection benchmark's plan (``detection.Plan.loop``) asks for closed.
        profile: ``bench`` only: one of the thesis' accuracy profiles
            (:func:`companion.sim.profiles.accuracy_profiles`: ``constant_0.2``,
            ``ramp_0.1``, ``step_0.4``, ...) instead of the training mix; ``duration_s``
            must be its length (:func:`bench_sweep_suite` makes such runs).
    """

    kind: Kind
    condition: str
    seed: int
    duration_s: float
    onset_s: float | None = None
    initial_soc: float = 1.0
    faulty_motor: int = 0
    loop: Loop = "open"
    profile: str = ""

    def __post_init__(self) -> None:
        if self.profile and self.kind != "bench":
            raise ValueError(f"a {self.kind} scenario has no profile of its own: {self.profile!r}")

    @property
    def healthy(self) -> bool:
        return self.condition == "healthy"

    @property
    def n_motors(self) -> int:
        return 1 if self.kind == "bench" else 4

    @property
    def name(self) -> str:
        onset = "start" if self.onset_s is None else f"t{self.onset_s:g}"
        kind: str = "flight-closed" if self.closed_loop else self.kind  # open-loop names as before
        if self.profile:
            kind = f"{kind}-{self.profile}"
        return f"{kind}_{self.condition}_{onset}_soc{self.initial_soc:g}_s{self.seed}"

    @property
    def closed_loop(self) -> bool:
        """Flown by the closed-loop vehicle."""
        return self.kind == "flight" and self.loop == "closed"


@dataclass(frozen=True, slots=True)
class MotorRun:
    """One motor of one scenario, with what the benchmark needs to score it.

    Attributes:
        scenario: the run. motor: index. arrays: the motor's telemetry.
        faulty: the motor carries the scenario's condition.
        onset_t: when the condition appears on the arrays' clock (s), None if never.
        label: the condition on this motor (T, S1, S2, D2, ...).
    """

    scenario: Scenario
    motor: int
    arrays: MotorArrays
    faulty: bool
    onset_t: float | None
    label: str


def _profile(sc: Scenario) -> ThrottleProfile:
    n = round(sc.duration_s * RATE_HZ)
    if sc.profile:
        return _accuracy_profile(sc.profile)
    if sc.kind == "bench":
        return training_profile(seed=50_000 + sc.seed, n_samples=n)
    if sc.kind == "random":
        # a multicopter's throttle: 2 Hz band, around hover, inside the trained range
        return random_profile(
            60_000 + sc.seed, sc.duration_s, lo=0.15, hi=0.8, mean=0.47, std=0.1, n_motors=4
        )
    return flight_profile(seed=FLIGHT_SEED0 + sc.seed, duration_s=sc.duration_s)


def _accuracy_profile(name: str) -> ThrottleProfile:
    profiles = accuracy_profiles(RATE_HZ)
    if name not in profiles:
        raise ValueError(f"unknown bench profile {name!r}; known: {', '.join(profiles)}")
    return profiles[name]


def _labels(sc: Scenario) -> list[str]:
    rng = np.random.default_rng(80_000 + sc.seed)
    labels = [str(rng.choice(HEALTHY)) for _ in range(sc.n_motors)]
    if not sc.healthy:
        labels[sc.faulty_motor] = sc.condition
    return labels


def simulate_batch(
    scenarios: Sequence[Scenario], params: VehicleParams = X500, *, seed: int = 0
) -> list[MotorRun]:
    """Simulate scenarios of one kind, duration, initial charge and loop together.

    Raises:
        ValueError: scenarios that do not share kind, duration, initial charge and loop.
    """
    if not scenarios:
        return []
    first = scenarios[0]
    if any(_group(s) != _group(first) for s in scenarios):
        raise ValueError(
            "simulate_batch: scenarios must share kind, duration, initial charge and loop"
        )
    M = first.n_motors
    N = round(first.duration_s * RATE_HZ)
    u = inflow = None
    if not first.closed_loop:
        profiles = [_profile(s) for s in scenarios]
        N = min(p.n_samples for p in profiles)
        u = np.stack([p.throttle[:N, :M] for p in profiles], axis=1)
    if first.kind == "flight" and not first.closed_loop:
        inflow = np.stack(
            [p.inflow[:N, :M] if p.inflow is not None else np.zeros((N, M)) for p in profiles],
            axis=1,
        )
    if first.kind == "bench":
        params = params.with_bench_supply(BENCH_SUPPLY_V)
    else:
        params = replace(params, battery=replace(params.battery, initial_soc=first.initial_soc))
    table = [_labels(s) for s in scenarios]
    onset = np.full((len(scenarios), M), np.nan)
    for v, s in enumerate(scenarios):
        if not s.healthy and s.onset_s is not None:
            onset[v, s.faulty_motor] = s.onset_s
    if first.closed_loop:
        # the same mission, wind and noise as the open loop's profile of the seed
        seeds = [FLIGHT_SEED0 + s.seed for s in scenarios]
        loop = ClosedLoop(
            [random_mission(k, s.duration_s) for k, s in zip(seeds, scenarios, strict=True)],
            table,
            duration_s=first.duration_s,
            params=params,
            rate_hz=RATE_HZ,
            onset_s=onset,
            seeds=seeds,
            motor_seed=seed,
        )
        state = loop.run(N, vehicle_state=False).motors
    else:
        assert u is not None
        state = simulate(
            params, u, table, rate_hz=RATE_HZ, onset_s=onset, axial_speed=inflow, seed=seed
        )
    tel = sense(state, params, seed=seed + 1_000_003)
    runs: list[MotorRun] = []
    for v, s in enumerate(scenarios):
        for m in range(M):
            keep = tel.present[:, v, m]
            arrays = MotorArrays(
                t=tel.t[keep, v, m].astype(np.float64),
                throttle=tel.throttle[keep, v, m].astype(np.float64),
                measured=np.column_stack(
                    [
                        tel.rpm[keep, v, m],
                        tel.voltage[keep, v, m],
                        tel.current[keep, v, m],
                        tel.temperature[keep, v, m],
                    ]
                ).astype(np.float64),
                error_count=tel.error_count[keep, v, m].astype(np.int64),
            )
            faulty = (not s.healthy) and m == s.faulty_motor
            onset_t = None
            if faulty:
                onset_t = float(arrays.t[0]) if s.onset_s is None else float(s.onset_s)
            runs.append(MotorRun(s, m, arrays, faulty, onset_t, table[v][m]))
    return runs


def _group(s: Scenario) -> tuple[str, float, float, bool]:
    return (s.kind, s.duration_s, s.initial_soc, s.closed_loop)


CLOSED_LOOP_BATCH_FACTOR = 4
"""Closed-loop flights go in batches this many times larger: the closed loop's cost per step
is mostly numpy's per-call overhead, so four times the vehicles cost about 1.5 times the time
(docs/performance.md); at 128 vehicles of 300 s a batch holds about 2.5 GB."""


def batches(scenarios: Sequence[Scenario], max_vehicles: int = 64) -> Iterator[list[Scenario]]:
    """Scenarios grouped by (kind, duration, initial charge, loop), at most ``max_vehicles``
    each (closed-loop flights: :data:`CLOSED_LOOP_BATCH_FACTOR` times as many)."""
    groups: dict[tuple[str, float, float, bool], list[Scenario]] = {}
    for s in scenarios:
        groups.setdefault(_group(s), []).append(s)
    for key, group in groups.items():
        size = max_vehicles * (CLOSED_LOOP_BATCH_FACTOR if key[3] else 1)
        for i in range(0, len(group), size):
            yield group[i : i + size]


SOCS = (1.0, 0.7, 0.45, 0.25)
"""Initial charges of vehicle runs: full to a quarter (14.0-16.8 V under load)."""


def healthy_suite(
    hours: float, *, seed0: int, duration_s: float = 300.0, loop: Loop = "open"
) -> list[Scenario]:
    """Healthy runs totalling ``hours`` of vehicle (or stand) time, the kinds in turn;
    flights in ``loop``."""
    n = max(1, round(hours * 3600.0 / duration_s))
    out = []
    for i in range(n):
        kind = KINDS[i % len(KINDS)]
        soc = 1.0 if kind == "bench" else SOCS[(i // len(KINDS)) % len(SOCS)]
        out.append(Scenario(kind, "healthy", seed0 + i, duration_s, None, soc, loop=loop))
    return out


def fault_suite(
    conditions: Sequence[str],
    seeds_per_cell: int,
    *,
    seed0: int,
    duration_s: float = 60.0,
    loop: Loop = "open",
) -> list[Scenario]:
    """Every condition x kind x (from the start, mid-run) with ``seeds_per_cell`` seeds each.

    Mid-run onsets are drawn uniformly in [40 %, 70 %] of the run, the faulty motor and the
    initial charge per seed (the same draws for either ``loop``, which only the flights use).
    """
    out = []
    rng = np.random.default_rng(seed0)
    seed = seed0
    for cond in conditions:
        for kind in KINDS:
            for mid in (False, True):
                for _ in range(seeds_per_cell):
                    onset = float(rng.uniform(0.4, 0.7) * duration_s) if mid else None
                    soc = 1.0 if kind == "bench" else float(rng.choice(SOCS))
                    motor = 0 if kind == "bench" else int(rng.integers(4))
                    out.append(Scenario(kind, cond, seed, duration_s, onset, soc, motor, loop))
                    seed += 1
    return out


SWEEP_ONSET = 0.4
"""Where in a bench-sweep profile the condition appears (a share of its length): after the
detector's warm-up, with 60 % of the profile (16 s or more) left to find it."""


def bench_sweep_suite(
    conditions: Sequence[str], seeds_per_cell: int, *, seed0: int
) -> list[Scenario]:
    """The thesis' own bench sweep (4.3): each of its constant, ramp and step profiles on the
    test stand, each condition appearing at :data:`SWEEP_ONSET` of the profile, and healthy
    runs of every profile, ``seeds_per_cell`` seeds each (noise, propeller spread)."""
    out = []
    seed = seed0
    for name, prof in accuracy_profiles(RATE_HZ).items():
        duration = prof.n_samples / prof.rate_hz
        for cond in ("healthy", *conditions):
            onset = None if cond == "healthy" else round(SWEEP_ONSET * duration, 2)
            for _ in range(seeds_per_cell):
                out.append(Scenario("bench", cond, seed, duration, onset, profile=name))
                seed += 1
    return out
