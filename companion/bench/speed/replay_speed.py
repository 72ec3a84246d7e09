"""How fast ``companion replay`` runs: ``python -m companion.bench.speed.replay_speed``.

- the Pipeline path: a simulated 4-motor 100 Hz flight as a log (ESC readings and set-points,
  interleaved as a ULog's topics are) through :func:`companion.replay.engine.replay`, in
  motor-samples per second of one core (the target: 40,000; 50,000 for replay as a whole);
- the batch detector over the same samples (predictions, statistics, common mode, decisions:
  what the tests hold equal to the Pipeline decision for decision);
- batch replay of copies of the tlog fixture with ``--jobs`` 1 and 2 (and Dask workers, with
  ``--dask``), in files per second.

``--e2e``: ``companion replay`` end to end (reading the file, deciding, writing the JSON report)
on a 20-minute 4-motor 100 Hz flight (``--flight-seconds``) written once as a CSV recording and
as a ULog (:mod:`companion.bench.speed.replay_files`; ``--data DIR`` keeps and reuses them). Per
format, best of ``--repeat``: the loading alone (:func:`companion.io.logs.sources.load`, what
replay calls, and the parser's share of it), the deciding three ways in one run (``replay()`` as
the engine is now; the old path, every record through the session loop, kept here; the new path,
the compiled engine's ``Pipeline.run`` over the log's arrays, checked to decide the same states),
the report, and the whole command as a subprocess (wall, and CPU from the child's resource
usage). Then ``companion replay DIR --jobs 1`` and ``--jobs 2`` over ``--copies`` copies (and,
with ``--dask``, ``--scheduler`` on a LocalCluster of 1 and 2 workers).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.bench.speed.replay_files import copies, csv_head, flight_files
from companion.core.assemble import build_pipeline
from companion.core.session import Session
from companion.detect import engine
from companion.detect.arrays import MotorArrays
from companion.detect.assessment import Assessment, Event
from companion.detect.batch import decide, motor_stats, predictions, remove_common_mode
from companion.detect.engine import INPUT_DTYPE
from companion.detect.stream import Pipeline
from companion.io.logs.detect import (
    ESC,
    SAMPLE,
    SETPOINT,
    VEHICLE,
    EscTable,
    FlightLog,
    SetpointTable,
    time_order,
)
from companion.io.logs.sources import load
from companion.kinds import STATES
from companion.replay.engine import replay
from companion.replay.run import Options, replay_job
from companion.respond.stage import Action, Judgement
from companion.telemetry import EscReading, MotorSample, Setpoint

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
    parser.add_argument("--e2e", action="store_true", help="companion replay end to end")
    parser.add_argument("--flight-seconds", type=float, default=1200.0, help="--e2e flight (s)")
    parser.add_argument("--copies", type=int, default=4, help="--e2e: files in the batch")
    parser.add_argument("--batch-format", choices=("csv", "ulog"), default="csv")
    parser.add_argument("--data", type=Path, help="--e2e: keep the files here (and reuse)")
    args = parser.parse_args(argv)
    if args.e2e:
        return run_e2e(args)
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


# -- end to end (--e2e) ---------------------------------------------------------------------

ROOT = Path(__file__).resolve().parents[3]
REPLAYED = (0, 3, 4)  # companion replay's exits for a replayed log: no fault, fault, nothing judged
SIGNAL_NAMES = ("rpm", "voltage", "current", "temperature")


def _source(log: FlightLog) -> str:
    """The throttle source a log's set-points reach the session as (as replay gives them)."""
    return "mavlink" if log.format in ("ulog", "tlog") else "raw_command"


def engine_inputs(log: FlightLog) -> NDArray[np.void]:
    """The log's records, in its order, as the compiled engine's inputs: what the session pushes
    without a response stage (readings; set-points, from another clock in a ULog or a tlog;
    paired samples). Vehicle states and ticks reach no detector without a stage: left out."""
    kinds, rows = log.order
    keep = np.isin(kinds, (ESC, SETPOINT, SAMPLE))
    kinds, rows = kinds[keep], rows[keep]
    out = np.zeros(len(kinds), INPUT_DTYPE)
    out["node"] = -1
    esc, sp, smp = log.esc, log.setpoints, log.samples
    if esc is not None:
        sel = np.flatnonzero(kinds == ESC)
        r = rows[sel]
        out["kind"][sel], out["t"][sel], out["motor"][sel] = engine.READING, esc.t[r], esc.motor[r]
        out["throttle"][sel] = out["age"][sel] = np.nan
        for name in SIGNAL_NAMES:
            out[name][sel] = getattr(esc, name)[r]
        out["error_count"][sel], out["flags"][sel] = esc.error_count[r], engine.HAS_ERROR_COUNT
    if sp is not None:
        sel = np.flatnonzero(kinds == SETPOINT)
        r = rows[sel]
        mavlink = _source(log) == "mavlink"
        out["kind"][sel] = engine.SETPOINT_ELSEWHERE if mavlink else engine.SETPOINT
        out["t"][sel], out["motor"][sel], out["throttle"][sel] = (
            sp.t[r],
            sp.motor[r],
            sp.throttle[r],
        )
    if smp is not None:
        sel = np.flatnonzero(kinds == SAMPLE)
        r = rows[sel]
        out["kind"][sel], out["t"][sel], out["motor"][sel] = engine.SAMPLE, smp.t[r], smp.motor[r]
        out["throttle"][sel], out["age"][sel] = smp.throttle[r], smp.setpoint_age[r]
        for name in SIGNAL_NAMES:
            out[name][sel] = getattr(smp, name)[r]
        out["error_count"][sel], out["flags"][sel] = smp.error_count[r], engine.HAS_ERROR_COUNT
    return out


class _States:
    """The old path's observer: each assessment's state, in order (the session's Observer)."""

    def __init__(self) -> None:
        self.states: list[str] = []

    def assessment(self, a: Assessment) -> None:
        self.states.append(a.state)

    def event(self, e: Event) -> None:
        pass

    def decision(self, item: Action | Judgement) -> None:
        pass


def session_loop(log: FlightLog, pipeline: Pipeline) -> list[str]:
    """The old path, kept here to time beside the new: every record of the log through the
    session loop, one Python call and one record object each (``companion replay`` before the
    whole-array rewrite). Returns the assessments' states in order."""
    obs = _States()
    source = _source(log)
    session = Session(pipeline, None, source=source, logger=None, observer=obs)

    def cols(table: Any, names: tuple[str, ...]) -> list[list[Any]]:
        return [getattr(table, n).tolist() if table is not None else [] for n in names]

    E = cols(log.esc, ("t", "motor", *SIGNAL_NAMES, "error_count", "source_t"))
    S = cols(log.setpoints, ("t", "motor", "throttle", "source_t"))
    M = cols(log.samples, ("t", "motor", "throttle", *SIGNAL_NAMES, "setpoint_age", "error_count"))
    kinds, rows = log.order
    for kind, row in zip(kinds.tolist(), rows.tolist(), strict=True):
        if kind == ESC:
            session.reading(EscReading(E[0][row], E[1][row], E[2][row], E[3][row], E[4][row],
                                       E[5][row], E[6][row], 0, E[7][row]))  # fmt: skip
        elif kind == SETPOINT:
            session.setpoint(Setpoint(S[0][row], S[1][row], S[2][row], S[3][row]), source)
        elif kind == SAMPLE:
            session.sample(MotorSample(M[0][row], M[1][row], M[2][row], M[3][row], M[4][row],
                                       M[5][row], M[6][row], M[7][row]), M[8][row])  # fmt: skip
        elif kind == VEHICLE:
            session.vehicle(log.vehicle[row])
    return obs.states


def _cli(*args: str) -> tuple[float, float, int]:
    """``companion ARGS`` as a subprocess of this tree: wall and CPU (s, the child's resource
    usage and its own children's: a process pool's workers) and the exit code.

    Raises:
        RuntimeError: the command failed (its stderr's end is in the message).
    """
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}  # fmt: skip
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "companion", *args], env=env, check=False,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    if done.returncode not in REPLAYED and "--help" not in args:
        raise RuntimeError(f"companion {' '.join(args)}: exit {done.returncode}: "
                           f"{done.stderr[-2000:]}")  # fmt: skip
    return wall, cpu, done.returncode


def _best_cli(repeat: int, *args: str) -> tuple[float, float]:
    """The best of ``repeat`` runs: (the least wall, the least CPU), s."""
    runs = [_cli(*args)[:2] for _ in range(repeat)]
    return min(w for w, _ in runs), min(c for _, c in runs)


def _rate(samples: int, seconds: float) -> str:
    return f"{samples / seconds:,.0f} motor-samples/s" if seconds > 0 else "-"


class _Clock:
    """The least wall and the least CPU time (s) of the blocks timed with it: on a loaded
    machine the CPU time is the one to read (the wall includes waiting for a core).

    The objects alive before a block are frozen out of the garbage collector's sight while it
    runs, so that a block pays for its own objects only, as in the command's fresh process (the
    benchmark's process holds both flights and their results; replay's per-record objects make
    the collector's passes cost in proportion to everything alive)."""

    def __init__(self) -> None:
        self.wall = self.cpu = math.inf

    @contextlib.contextmanager
    def __call__(self) -> Iterator[None]:
        gc.collect()
        gc.freeze()
        w, c = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.wall = min(self.wall, time.perf_counter() - w)
            self.cpu = min(self.cpu, time.process_time() - c)
            gc.unfreeze()

    def text(self, samples: int = 0, digits: int = 2) -> str:
        rate = f" ({_rate(samples, self.cpu)} of CPU)" if samples else ""
        return f"{self.wall:.{digits}f} s wall, {self.cpu:.{digits}f} s CPU{rate}"


def _time_decide(log: FlightLog, repeat: int) -> tuple[dict[str, _Clock], bool]:
    """The deciding, best of ``repeat``: the Pipeline's build, replay() as it is, the old path,
    the new path; and whether old and new decided the same states."""
    clocks = {key: _Clock() for key in ("build", "replay", "old", "inputs", "run")}
    same = True
    for _ in range(repeat):
        with clocks["build"]():
            p = build_pipeline(None, None, log.n_motors)
        with clocks["replay"]():
            replay(log, p)
        p = build_pipeline(None, None, log.n_motors)
        with clocks["old"]():
            old = session_loop(log, p)
        p = build_pipeline(None, None, log.n_motors)
        with clocks["inputs"]():
            inputs = engine_inputs(log)
        with clocks["run"]():
            run = p.run(inputs)
        same = same and [STATES[c] for c in run.assessments["state"].tolist()] == old
    clocks["new"] = new = _Clock()
    new.wall = clocks["inputs"].wall + clocks["run"].wall
    new.cpu = clocks["inputs"].cpu + clocks["run"].cpu
    return clocks, same


def _time_report(log: FlightLog, out: Path, repeat: int) -> _Clock:
    """The report, best of ``repeat``: the JSON dict, the terminal summary, the JSON file."""
    from companion.replay.report import summary, to_json  # noqa: PLC0415

    result = replay(log, build_pipeline(None, None, log.n_motors))
    clock = _Clock()
    for _ in range(repeat):
        with clock():
            report = to_json(result)
            summary(result)
            out.write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    return clock


def _time_format(fmt: str, path: Path, tmp: Path, repeat: int) -> None:
    """Every phase of one format's replay, printed."""
    from companion.io.logs.recording import read_recording  # noqa: PLC0415
    from companion.io.logs.ulog import read_ulog  # noqa: PLC0415

    parse_name, parse = (
        ("pyulog's parse (read_ulog)", read_ulog) if fmt == "ulog"
        else ("read_recording", read_recording)
    )  # fmt: skip
    loading, parsing = _Clock(), _Clock()
    for _ in range(repeat):
        with loading():
            log = load(path)
        with parsing():
            parse(path)
    table = log.samples if log.samples is not None else log.esc
    n = len(table) if table is not None else 0
    mb = path.stat().st_size / 1e6
    print(f"[{fmt}] {path.name}: {mb:.1f} MB, {n:,} motor-samples, {log.n_motors} motors "
          f"(load average {_load_avg()})")  # fmt: skip
    print(f"[{fmt}] load (sources.load): {loading.text(n)}, {mb / loading.cpu:.0f} MB/s; of it "
          f"{parse_name} {parsing.text()}")  # fmt: skip
    d, same = _time_decide(log, repeat)
    print(f"[{fmt}] pipeline build (model, calibration): {d['build'].text(digits=3)}")
    print(f"[{fmt}] decide, replay() as the engine is now: {d['replay'].text(n)}")
    print(f"[{fmt}] decide, the old path's floor (each record through the session loop, "
          f"without replay's accumulator): {d['old'].text(n)}")  # fmt: skip
    print(f"[{fmt}] decide, new path (Pipeline.run over the log's arrays, inputs built "
          f"included): {d['new'].text(n)}, of it the inputs {d['inputs'].text()}; same "
          f"states as the session loop: "
          f"{'yes' if same else 'NO'}")  # fmt: skip
    report = _time_report(log, tmp / f"inproc_{fmt}.json", repeat)
    print(f"[{fmt}] report (to_json, summary, JSON file): {report.text(digits=3)}")
    out = tmp / f"e2e_{fmt}.json"
    wall, cpu = _best_cli(repeat, "replay", str(path), "--json", str(out))
    verdicts = [m["verdict"] for m in json.loads(out.read_text())["motors"]]
    print(f"[{fmt}] companion replay FILE --json OUT: {wall:.2f} s wall, {cpu:.2f} s CPU "
          f"({_rate(n, wall)} wall, {_rate(n, cpu)} of CPU); target <= 3 s wall: "
          f"{'met' if wall <= 3.0 else 'NOT met'}; verdicts {', '.join(verdicts)}")  # fmt: skip
    parts = (loading, d["build"], d["replay"], report)
    for what, total, got in (("CPU", cpu, [c.cpu for c in parts]),
                             ("wall", wall, [c.wall for c in parts])):  # fmt: skip
        print(f"[{fmt}]   {what} {total:.2f} s = load {got[0]:.2f} + build {got[1]:.2f} + "
              f"decide {got[2]:.2f} + report {got[3]:.2f} + the rest (start-up, imports, "
              f"summary) {total - sum(got):.2f}")  # fmt: skip


def _time_batch(directory: Path, samples: int, files: int, tmp: Path, repeat: int) -> None:
    """``companion replay DIR --jobs 1`` and ``--jobs 2``, printed."""
    walls = {}
    for jobs in (1, 2):
        out = str(tmp / f"batch_{jobs}.json")
        wall, cpu = _best_cli(repeat, "replay", str(directory), "--jobs", str(jobs), "--quiet",
                              "--json", out)  # fmt: skip
        walls[jobs] = wall
        print(f"companion replay DIR --jobs {jobs} ({files} files): wall {wall:.2f} s, CPU "
              f"{cpu:.2f} s, {files / wall:.2f} files/s ({_rate(samples, wall)})"
              + (f"; x{walls[1] / wall:.2f} of --jobs 1" if jobs > 1 else ""))  # fmt: skip


def _time_dask(directory: Path, warm: Path, samples: int, files: int, tmp: Path) -> None:
    """``companion replay DIR --scheduler`` on a LocalCluster of 1 and 2 workers, warmed up on a
    short flight first (a fleet's workers are up before the batch), printed."""
    import distributed  # noqa: PLC0415

    dist: Any = distributed  # partly typed
    walls = {}
    for workers in (1, 2):
        cluster = dist.LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True,
            host="127.0.0.1", dashboard_address=None,
        )  # fmt: skip
        try:
            addr = cluster.scheduler_address
            for _ in range(workers):
                _cli("replay", str(warm), "--scheduler", addr, "--quiet")
            out = str(tmp / f"dask_{workers}.json")
            wall, _ = _cli("replay", str(directory), "--scheduler", addr, "--quiet", "--json", out)[
                :2
            ]
        finally:
            cluster.close()
        walls[workers] = wall
        print(f"companion replay DIR --scheduler (Dask, {workers} workers, {files} files): wall "
              f"{wall:.2f} s, {files / wall:.2f} files/s ({_rate(samples, wall)})"
              + (f"; x{walls[1] / wall:.2f} of 1 worker" if workers > 1 else ""))  # fmt: skip


def run_e2e(args: argparse.Namespace) -> int:
    """``--e2e``: the module docstring's end-to-end measurements, printed."""
    print(f"load average at start: {_load_avg()} ({os.cpu_count()} cores)")
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        files = flight_files(args.data or tmp / "data", args.flight_seconds)
        made = (f"simulated in {files.simulate_s:.1f} s, written in {files.write_s:.1f} s"
                if files.simulate_s else "found written")  # fmt: skip
        print(f"flight: {files.seconds:g} s, 4 motors, 100 Hz ({made}, {files.csv.parent})")
        for fmt, path in (("csv", files.csv), ("ulog", files.ulog)):
            _time_format(fmt, path, tmp, args.repeat)
        start, start_cpu = _best_cli(args.repeat, "replay", "--help")
        print(
            f"start-up alone (companion replay --help): {start:.2f} s wall, {start_cpu:.2f} s CPU"
        )
        src = files.csv if args.batch_format == "csv" else files.ulog
        log = load(src)
        table = log.samples if log.samples is not None else log.esc
        samples = args.copies * (len(table) if table is not None else 0)
        batch = copies(src, tmp / "batch", args.copies)
        _time_batch(batch, samples, args.copies, tmp, 1)
        if args.dask:
            warm = tmp / "warm"
            warm.mkdir()
            csv_head(files.csv, warm / "warm.csv", 4 * 3000)
            _time_dask(batch, warm, samples, args.copies, tmp)
    print(f"load average at end: {_load_avg()}")
    return 0


def _load_avg() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


if __name__ == "__main__":
    raise SystemExit(main())
