"""How fast the detector decides, the Python rules beside the compiled engine in one run:
``python -m companion.bench.speed.detect_speed``.

Over one simulated X500 flight (4 motors, 100 Hz, paired readings in time order):
- the oracle's ``push`` (the Python rules the engine replaced, :mod:`companion.detect.oracle`),
  per reading: what the live service paid before;
- ``Pipeline.push``, the engine one reading at a time from Python (an ``Assessment`` made per
  reading: the live session's path until the live path leaves Python per frame);
- the engine's ``step``: one tick's readings of the 4 motors per call (``Pipeline.step`` on 4
  records), per reading, and the predictor's share (the two compiled streams alone over the same
  readings);
- the engine's ``run`` over the whole flight, in motor-samples per second of one core;
- the batch detector (the arrays calibration and the benchmark still use), the same way.

``--instructions`` counts instructions per reading of ``run`` and of the predictor's streams
under ``valgrind --tool=callgrind`` (the Pi projection: instructions do not depend on the load).
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.detect.arrays import FREE_RUN_OUTPUTS
from companion.detect.batch import (
    decide,
    motor_stats,
    predictions,
    remove_common_mode,
)
from companion.detect.engine import sample_inputs
from companion.detect.oracle import OraclePipeline
from companion.detect.stream import Pipeline
from companion.telemetry import MotorSample

STEP_READINGS = 4
"""Readings per ``step`` call: one tick of a quadrotor's four ESCs."""


def _flight(seconds: float) -> tuple[list[MotorSample], NDArray[np.void], list[object]]:
    runs = simulate_batch([Scenario("flight", "healthy", 42, seconds)])
    order = sorted((float(r.arrays.t[i]), r.motor, i) for r in runs for i in range(len(r.arrays)))
    samples = [
        MotorSample(
            t, m, float(runs[m].arrays.throttle[i]), *map(float, runs[m].arrays.measured[i])
        )
        for t, m, i in order
    ]
    inputs = sample_inputs(
        [s.t for s in samples],
        [s.motor for s in samples],
        [s.throttle for s in samples],
        [(s.rpm, s.voltage, s.current, s.temperature) for s in samples],
    )
    return samples, inputs, [r.arrays for r in runs]


def _best(fn: Callable[[], float], repeat: int) -> tuple[float, float]:
    """(best, mean) of ``repeat`` timings (s)."""
    times = [fn() for _ in range(repeat)]
    return min(times), float(np.mean(times))


def _streams_time(pipe: Pipeline, inputs: NDArray[np.void]) -> float:
    """The two compiled streams alone over the readings (the predictor's part of a reading)."""
    cfg = pipe.config
    one = pipe.predictor.stream(pipe.n_motors, anchor_throttle=cfg.idle_throttle)
    free = pipe.predictor.stream(
        pipe.n_motors,
        closed_loop=FREE_RUN_OUTPUTS,
        anchor_throttle=cfg.idle_throttle,
        anchor_period=cfg.free_run_horizon,
    )
    motor = np.ascontiguousarray(inputs["motor"], np.int32)
    t = np.ascontiguousarray(inputs["t"])
    cols = ("throttle", "rpm", "voltage", "current", "temperature")
    values = np.ascontiguousarray(np.stack([inputs[c] for c in cols], axis=1), np.float32)
    out = np.empty((len(inputs), 4), np.float32)
    t0 = time.perf_counter()
    one.push_many(motor, t, values, out)
    free.push_many(motor, t, values, out)
    return time.perf_counter() - t0


def _batch_time(pipe: Pipeline, arrays: list[object]) -> float:
    cal, cfg, pred = pipe.calibration, pipe.config, pipe.predictor
    t0 = time.perf_counter()
    preds = predictions(pred, arrays, cfg)  # type: ignore[arg-type]
    stats = [
        motor_stats(a, p1, pf, pred.model.envelope, cfg)  # type: ignore[arg-type]
        for a, (p1, pf) in zip(arrays, preds, strict=True)
    ]
    stats = remove_common_mode([a.t for a in arrays], stats, cfg.channels)  # type: ignore[attr-defined]
    for st in stats:
        decide(st, cfg.channels, cal.bias, cal.thresholds, cfg.confirm_samples)
    return time.perf_counter() - t0


def timings(seconds: float, repeat: int) -> list[str]:
    """The benchmark's lines."""
    samples, inputs, arrays = _flight(seconds)
    n = len(samples)
    lines = [f"{n:,} readings of 4 motors ({seconds:.0f} s flight); best of {repeat} (mean)"]

    def oracle() -> float:
        p = OraclePipeline.from_files()
        t0 = time.perf_counter()
        for s in samples:
            p.push(s)
        return time.perf_counter() - t0

    def push() -> float:
        p = Pipeline.from_files()
        t0 = time.perf_counter()
        for s in samples:
            p.push(s)
        return time.perf_counter() - t0

    chunks = [inputs[k : k + STEP_READINGS] for k in range(0, n, STEP_READINGS)]

    def step() -> float:
        p = Pipeline.from_files()
        t0 = time.perf_counter()
        for c in chunks:
            p.step(c)
        return time.perf_counter() - t0

    def run() -> float:
        p = Pipeline.from_files()
        t0 = time.perf_counter()
        p.run(inputs)
        return time.perf_counter() - t0

    pipe = Pipeline.from_files()
    for name, fn in (("oracle push (Python rules, before)", oracle), ("Pipeline.push", push)):
        best, mean = _best(fn, repeat)
        lines.append(f"{name}: {1e6 * best / n:.2f} us per reading ({1e6 * mean / n:.2f})")
    best, mean = _best(step, repeat)
    pred, _ = _best(lambda: _streams_time(pipe, inputs), repeat)
    lines.append(
        f"engine step ({STEP_READINGS} readings a call): {1e6 * best / n:.2f} us per reading "
        f"({1e6 * mean / n:.2f}); the predictor's two streams {1e6 * pred / n:.2f} us of it"
    )
    best, mean = _best(run, repeat)
    lines.append(f"engine run: {n / best:,.0f} motor-samples/s ({n / mean:,.0f}), one core")
    best, mean = _best(lambda: _batch_time(pipe, arrays), repeat)
    lines.append(f"batch detector: {n / best:,.0f} motor-samples/s ({n / mean:,.0f}), one core")
    return lines


def _callgrind(args: list[str]) -> int:
    """Instructions valgrind counted for this script with ``args``."""
    cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable]
    done = subprocess.run(
        [*cmd, "-m", "companion.bench.speed.detect_speed", *args],
        capture_output=True,
        text=True,
        check=True,
    )
    found = re.search(r"Collected\s*:\s*(\d+)", done.stderr)
    if not found:
        raise RuntimeError(f"no instruction count in valgrind's output:\n{done.stderr[-2000:]}")
    return int(found.group(1))


def instructions(seconds: float) -> list[str]:
    """Instructions per reading of the engine's run and of the predictor's streams: a run over
    the flight less the same run over its first tick only (imports and set-up cancel)."""
    if shutil.which("valgrind") is None:
        return ["valgrind not found (apt-get install valgrind): no instruction counts"]
    n = int(seconds * 100) * 4
    out = []
    for what in ("run", "streams"):
        full = _callgrind(["--body", what, "--seconds", str(seconds), "--limit", str(n)])
        base = _callgrind(["--body", what, "--seconds", str(seconds), "--limit", "4"])
        out.append(f"{what}: {(full - base) / (n - 4):,.0f} instructions per reading")
    return out


def _body(what: str, seconds: float, limit: int) -> None:
    _, inputs, _ = _flight(seconds)
    inputs = inputs[:limit]
    pipe = Pipeline.from_files()
    if what == "run":
        pipe.run(inputs)
    else:
        _streams_time(pipe, inputs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="simulated flight (s)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--instructions", action="store_true", help="also count instructions (valgrind)"
    )
    parser.add_argument("--body", choices=("run", "streams"), help=argparse.SUPPRESS)
    parser.add_argument("--limit", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.body:
        _body(args.body, args.seconds, args.limit)
        return 0
    for line in timings(args.seconds, args.repeat):
        print(line, flush=True)
    if args.instructions:
        for line in instructions(min(args.seconds, 20.0)):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
