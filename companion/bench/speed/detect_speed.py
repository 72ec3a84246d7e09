"""How fast the detection core runs: ``python -m companion.bench.speed.detect_speed``.

- ``Pipeline.push``: one ESC reading through alignment, both compiled streams, residuals,
  smoothing, common-mode removal, thresholds and the state machine, per call (what the
  onboard app pays per reading; 4 motors at 100 Hz is 400 calls a second);
- the batch detector (calibration, the benchmark): motor-hours of 100 Hz telemetry decided
  per minute of one core, predictions included, simulation excluded.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.detect.batch import decide, motor_stats, predictions, remove_common_mode
from companion.detect.stream import Pipeline
from companion.telemetry import MotorSample


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="simulated flight (s)")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    runs = simulate_batch([Scenario("flight", "healthy", 42, args.seconds)])
    order = sorted((float(r.arrays.t[i]), r.motor, i) for r in runs for i in range(len(r.arrays)))
    samples = [
        MotorSample(
            t, m, float(runs[m].arrays.throttle[i]), *map(float, runs[m].arrays.measured[i])
        )
        for t, m, i in order
    ]
    per_call = []
    for _ in range(args.repeat):
        p = Pipeline.from_files()
        t0 = time.perf_counter()
        for sample in samples:
            p.push(sample)
        per_call.append((time.perf_counter() - t0) / len(samples))
    print(
        f"Pipeline.push: {1e6 * min(per_call):.1f} us per reading (best of {args.repeat}; "
        f"mean {1e6 * float(np.mean(per_call)):.1f}), {len(samples):,} readings of 4 motors"
    )
    cal = Pipeline.from_files().calibration
    cfg = cal.config
    pred = Pipeline.from_files().predictor
    arrays = [r.arrays for r in runs]
    rates = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        preds = predictions(pred, arrays, cfg)
        stats = [
            motor_stats(a, p1, pf, pred.model.envelope, cfg)
            for a, (p1, pf) in zip(arrays, preds, strict=True)
        ]
        stats = remove_common_mode([a.t for a in arrays], stats, cfg.channels)
        for st in stats:
            decide(st, cfg.channels, cal.bias, cal.thresholds, cfg.confirm_samples)
        dt = time.perf_counter() - t0
        rates.append(len(arrays) * args.seconds / 3600.0 / (dt / 60.0))
    print(
        f"batch detector: {max(rates):.0f} motor-hours per minute (best of {args.repeat}; "
        f"mean {float(np.mean(rates)):.0f}), one core, predictions included"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
