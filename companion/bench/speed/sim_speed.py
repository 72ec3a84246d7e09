"""Simulator speed, as the simulator issue states its targets.

``python -m companion.bench.speed.sim_speed``.

1. The 136,000-sample training profile for all 7 propellers on the test stand (target
   <= 30 s): physics and sensor effects, as ``companion dataset sim`` runs them, without the
   CSV writing (which ``--preset thesis-sweep`` adds; docs/simulator.md has that timing).
2. Simulated motor-hours per minute for false-alarm runs (target >= 100): 250 X500s (1,000
   motors on their batteries) flying a constant hover-like throttle, physics and sensors.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from companion.sim.conditions import PROPELLERS
from companion.sim.physics import simulate
from companion.sim.profiles import training_profile
from companion.sim.scenario import BENCH_SUPPLY_V
from companion.sim.sensors import sense
from companion.sim.vehicle_params import X500


def sweep_seconds() -> float:
    prof = training_profile(seed=0)
    params = X500.with_bench_supply(BENCH_SUPPLY_V)
    u = np.broadcast_to(prof.throttle[:, None, :1], (prof.n_samples, len(PROPELLERS), 1))
    t0 = time.perf_counter()
    state = simulate(params, u, [[c] for c in PROPELLERS])
    sense(state, params)
    return time.perf_counter() - t0


def motor_hours_per_minute(vehicles: int = 250, seconds: float = 60.0) -> float:
    n = int(seconds * 100)
    rng = np.random.default_rng(0)
    u = np.clip(0.46 + 0.03 * rng.standard_normal((n, vehicles, 4)), 0, 1)
    t0 = time.perf_counter()
    state = simulate(X500, u, [["T"] * 4 for _ in range(vehicles)])
    sense(state, X500)
    elapsed = time.perf_counter() - t0
    return vehicles * 4 * seconds / 3600.0 / elapsed * 60.0


def main() -> int:
    s = sweep_seconds()
    print(f"136,000-sample profile x {len(PROPELLERS)} propellers: {s:.1f} s (target <= 30 s)")
    mh = motor_hours_per_minute()
    print(f"false-alarm runs, 1,000 motors: {mh:.0f} motor-hours per minute (target >= 100)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
