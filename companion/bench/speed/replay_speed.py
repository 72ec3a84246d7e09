"""How fast ``companion replay`` runs: ``python -m companion.bench.speed.replay_speed``.

- the Pipeline path: a simulated 4-motor 100 Hz flight as a log (ESC readings and set-points,
  interleaved as a ULog's topics are) through :func:`companion.replay.engine.replay`, in
  motor-samples per second of one core (the target: 40,000; 50,000 for replay as a whole);
- the batch detector over the same samples (predictions, statistics, common mode, decisions:
  what the tests hold equal to the Pipeline decision for decision);
- batch replay of copies of the tlog fixture with ``--jobs`` 1 and 2 (and Dask workers, with
  ``--dask``), in files per second.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.detect.arrays import MotorArrays
from companion.detect.batch import decide, motor_stats, predictions, remove_common_mode
from companion.detect.stream import Pipeline
from companion.io.logs.detect import ESC, SETPOINT, EscTable, FlightLog, SetpointTable, time_order
from companion.replay.engine import replay
from companion.replay.run import Options, replay_job

FIXTURE = Path(__file__).resolve().parents[3] / "tests" / "fixtures" / "sim_flight.tlog"


def flight_log(seconds: float) -> tuple[FlightLog, list[MotorArrays]]:
    runs = simulate_batch([Scenario("flight", "healthy", 42, seconds)])
    arrays = [r.arrays for r in runs]
    t = np.concatenate([a.t for a in arrays])
    motor = np.concatenate([np.full(len(a.t), m) for m, a in enumerate(arrays)])
    meas = np.concatenate([a.measured for a in arrays])
    u = np.concatenate([a.throttle for a in arrays])
    esc = EscTable(t, motor, meas[:, 0], meas[:, 1], meas[:, 2], meas[:, 3],
                   np.zeros(len(t), np.int64), t)  # fmt: skip
    sp = SetpointTable(t - 1e-4, motor, u, t)
    log = FlightLog(
        path=Path("<simulated>"), format="ulog", esc=esc, setpoints=sp, samples=None,
        vehicle=(), order=time_order([(SETPOINT, sp.t), (ESC, esc.t)]), duration_s=seconds,
        n_motors=len(arrays),
    )  # fmt: skip
    return log, arrays


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="simulated flight (s)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--files", type=int, default=8, help="tlog copies for the batch")
    parser.add_argument("--dask", action="store_true", help="also time a Dask LocalCluster")
    args = parser.parse_args(argv)
    log, arrays = flight_log(args.seconds)
    n = len(log.esc) if log.esc is not None else 0
    best = min(replay(log, Pipeline.from_files(n_motors=4)).wall_s for _ in range(args.repeat))
    rate = n / best
    print(
        f"Pipeline path: {rate:,.0f} motor-samples/s ({n:,} in {best:.2f} s, best of "
        f"{args.repeat}); a 20-minute 4-motor 100 Hz flight: {480_000 / rate:.1f} s"
    )
    p = Pipeline.from_files(n_motors=4)
    cfg = p.calibration.config
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        preds = predictions(p.predictor, arrays, cfg)
        stats = [motor_stats(a, p1, pf, p.predictor.model.envelope, cfg)
                 for a, (p1, pf) in zip(arrays, preds, strict=True)]  # fmt: skip
        stats = remove_common_mode([a.t for a in arrays], stats, cfg.channels)
        for s in stats:
            decide(s, cfg.channels, p.calibration.bias, p.calibration.thresholds,
                   cfg.confirm_samples, not_monitoring_s=cfg.not_monitoring_s)  # fmt: skip
        times.append(time.perf_counter() - t0)
    print(f"batch detector: {n / min(times):,.0f} motor-samples/s (best of {args.repeat})")
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for k in range(args.files):
            dst = Path(tmp) / f"f{k}.tlog"
            shutil.copy(FIXTURE, dst)
            paths.append(str(dst))
        from concurrent.futures import ProcessPoolExecutor  # noqa: PLC0415

        for jobs in (1, 2):
            t0 = time.perf_counter()
            if jobs == 1:
                for path in paths:
                    replay_job(path, Options())
            else:
                with ProcessPoolExecutor(jobs) as pool:
                    list(pool.map(replay_job, paths, [Options()] * len(paths)))
            wall = time.perf_counter() - t0
            print(f"batch --jobs {jobs}: {len(paths) / wall:.2f} files/s ({wall:.1f} s)")
        if args.dask:
            import distributed  # noqa: PLC0415

            dist: Any = distributed  # partly typed

            from companion.replay.fleet import dask_reports  # noqa: PLC0415

            for workers in (1, 2):
                cluster = dist.LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True,
                    host="127.0.0.1", dashboard_address=None,
                )  # fmt: skip
                try:
                    list(dask_reports(paths[:1], Options(), cluster.scheduler_address))  # warm
                    t0 = time.perf_counter()
                    list(dask_reports(paths, Options(), cluster.scheduler_address))
                    wall = time.perf_counter() - t0
                finally:
                    cluster.close()
                print(f"Dask {workers} workers: {len(paths) / wall:.2f} files/s ({wall:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
