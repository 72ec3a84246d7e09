"""Closed-loop vehicle speed, as the closed-loop issue states its target.

``python -m companion.bench.speed.closed_loop_speed [--seconds S] [--vehicles 1,32,128,512]``.

Target: >= 500 x real time per core for a 4-motor vehicle at the simulator's internal rate
(controller and rigid body at the 100 Hz ESC command rate, motor physics at 400 Hz), with the
loop vectorized over vehicles, so that 100 closed-loop flight hours fit in the detection
benchmark's time on 2 cores.

Measured: simulated vehicle-seconds per CPU-second of this process (``time.process_time``,
so a shared machine's other jobs count less than in wall time), the set-up (missions, wind
series, the controller's thrust map) apart; then the same for a whole batch of the detection
benchmark (:func:`companion.analysis.scenarios.simulate_batch`, sensors and per-motor arrays
included) at its closed-loop batch size (32 x ``CLOSED_LOOP_BATCH_FACTOR`` = 128 vehicles).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from companion.analysis.scenarios import CLOSED_LOOP_BATCH_FACTOR, Scenario, simulate_batch
from companion.sim.closed_loop import ClosedLoop
from companion.sim.mission import random_mission
from companion.sim.vehicle import thrust_map
from companion.sim.vehicle_params import X500

TARGET_X_REAL_TIME = 500.0


def loop_speed(vehicles: int, seconds: float) -> tuple[float, float]:
    """(x real time per core of the stepping, set-up CPU seconds) for ``vehicles`` X500s
    flying ``seconds`` of seeded random missions."""
    thrust_map(X500)  # once per process, as in the benchmark's workers
    t0 = time.process_time()
    missions = [random_mission(s, seconds) for s in range(vehicles)]
    loop = ClosedLoop(missions, [["T"] * 4] * vehicles, duration_s=seconds)
    setup = time.process_time() - t0
    n = round(seconds * loop.rate_hz)
    t0 = time.process_time()
    for _ in range(n):
        loop.step()
    cpu = time.process_time() - t0
    return vehicles * seconds / cpu, setup


def batch_speed(vehicles: int = 32 * CLOSED_LOOP_BATCH_FACTOR, seconds: float = 60.0) -> float:
    """x real time per core of :func:`simulate_batch` on closed-loop flights, sensors and
    arrays included."""
    scenarios = [
        Scenario("flight", "healthy", s, seconds, None, 0.7, loop="closed") for s in range(vehicles)
    ]
    t0 = time.process_time()
    simulate_batch(scenarios, seed=1)
    return vehicles * seconds / (time.process_time() - t0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="simulated s (30)")
    parser.add_argument("--vehicles", default="1,32,128,512", help="vehicle counts")
    args = parser.parse_args(argv)
    load = os.getloadavg()[0]
    print(f"closed loop, X500 (4 motors, 100 Hz control, 400 Hz physics); load {load:.2f}")
    print("vehicles   x real time per core   set-up (CPU s)")
    for v in (int(x) for x in args.vehicles.split(",")):
        x, setup = loop_speed(v, args.seconds)
        mark = "meets" if x >= TARGET_X_REAL_TIME else "below"
        print(f"{v:8d}   {x:20.0f}   {setup:14.2f}   {mark} the {TARGET_X_REAL_TIME:.0f}x target")
    n = 32 * CLOSED_LOOP_BATCH_FACTOR
    xb = batch_speed(n)
    hours_s = 100 * 3600 / (2 * xb)
    print(
        f"simulate_batch, {n} closed-loop 60 s flights with sensors: {xb:.0f} x real time per "
        f"core; 100 flight hours on 2 cores: {hours_s / 60:.0f} min"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
