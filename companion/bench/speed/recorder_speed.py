"""Speed of the flight recorder: ``python -m companion.bench.speed.recorder_speed``.

Three ways of recording the same stream (4 ESCs, one set-point and one reading each per
sample, every reading assessed by the engine beforehand, so only the recorder is timed), each
into its own temporary directory, the write syscalls included (no fsync, as in the service):

- ``text per record``: the recorder before issue 29, rebuilt from its parts: a CSV row
  (``RecordingWriter.write_row``) and two input-log lines (``reading_line``,
  ``setpoint_line``, one ``write`` each) per reading;
- ``per record``: today's :class:`FlightRecorder` through ``setpoint``, ``reading``,
  ``assessment`` (a chunk each);
- ``block``: today's :meth:`FlightRecorder.block` at ``--block`` readings a call (the live
  path hands it one block per tick: 4 readings at 100 Hz, 40 at 10 Hz).

Prints us per reading (median of ``--repeat`` runs). Target (issue 29): the block path <= 5 us.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from companion.detect.assessment import Assessment
from companion.detect.engine import HAS_ERROR_COUNT, INPUT_DTYPE, READING, SETPOINT
from companion.detect.stream import Pipeline
from companion.io.logs import input_log
from companion.io.logs.recording_writer import RecordingWriter
from companion.kinds import STATES
from companion.service.recorder import FlightRecorder
from companion.telemetry import EscReading, Setpoint
from companion.util.hostinfo import cpu_model

TARGET_US = 5.0


def stream(readings: int, seed: int = 1) -> NDArray[np.void]:
    """Set-point then reading, for 4 motors at 100 Hz each (the X500's traffic)."""
    rng = np.random.default_rng(seed)
    x = np.zeros(2 * readings, INPUT_DTYPE)
    k = np.arange(readings)
    t = k * 0.0025
    x["kind"][0::2], x["kind"][1::2] = SETPOINT, READING
    x["t"][0::2], x["t"][1::2] = t, t + 1e-4
    x["motor"][0::2] = x["motor"][1::2] = k % 4
    x["throttle"][0::2] = 0.45 + 0.05 * np.sin(t)
    x["rpm"][1::2] = 6000.0 + 50 * rng.standard_normal(readings)
    x["voltage"][1::2] = 16.0 + 0.01 * rng.standard_normal(readings)
    x["current"][1::2] = 4.2 + 0.1 * rng.standard_normal(readings)
    x["temperature"][1::2] = 31.5 + 0.01 * t
    x["flags"][1::2] = HAS_ERROR_COUNT
    x["node"] = -1
    return x


def _objects(
    x: NDArray[np.void], a: NDArray[np.void]
) -> list[tuple[Setpoint, EscReading, Assessment]]:
    out = []
    for j in range(len(a)):
        s, r, e = x[2 * j], x[2 * j + 1], a[j]
        sp = Setpoint(float(s["t"]), int(s["motor"]), float(s["throttle"]), float(s["t"]) + 1e3)
        rd = EscReading(
            float(r["t"]), int(r["motor"]), float(r["rpm"]), float(r["voltage"]),
            float(r["current"]), float(r["temperature"]), 0, 50, float(r["t"]) + 1e3,
        )  # fmt: skip
        m = (rd.rpm, rd.voltage, rd.current, rd.temperature)
        p = tuple(float(v) for v in e["predicted"])
        er = tuple(float(v) for v in e["errors"])
        state = STATES[int(e["state"])]
        out.append((sp, rd, Assessment(
            float(e["t"]), int(e["motor"]), state, float(e["throttle"]), m, p, p, er,  # type: ignore[arg-type]
            (), (), "", float(e["age"]),
        )))  # fmt: skip
    return out


def text_per_record(d: Path, objs: list[tuple[Setpoint, EscReading, Assessment]]) -> None:
    fd = os.open(d / "x.inputs.jsonl", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    with RecordingWriter(d / "x.csv", {"source": "bench"}, predictions=True) as w:
        for sp, r, a in objs:
            os.write(fd, input_log.setpoint_line(sp))
            os.write(fd, input_log.reading_line(r))
            w.write_row(
                t=a.t, motor=a.motor, throttle=a.throttle, rpm=a.measured[0],
                voltage=a.measured[1], current=a.measured[2], temperature=a.measured[3],
                error_count=0, label="", setpoint_age=a.setpoint_age,
                rpm_hat=a.predicted[0], voltage_hat=a.predicted[1],
                current_hat=a.predicted[2], temperature_hat=a.predicted[3],
                e_rpm=a.errors[0], e_power=a.errors[1], e_temp=a.errors[2], state=a.state,
            )  # fmt: skip
    os.close(fd)


def per_record(d: Path, objs: list[tuple[Setpoint, EscReading, Assessment]]) -> None:
    with FlightRecorder(d, metadata={"source": "bench"}, rotate_mb=1e4, keep_mb=1e4) as rec:
        for sp, r, a in objs:
            rec.setpoint(sp)
            rec.reading(r)
            rec.assessment(a)


def block(d: Path, x: NDArray[np.void], a: NDArray[np.void], size: int) -> None:
    st = x["t"] + 1e3
    pwr = np.where(x["kind"] == READING, 50, -1).astype(np.int32)
    with FlightRecorder(d, metadata={"source": "bench"}, rotate_mb=1e4, keep_mb=1e4) as rec:
        for j in range(0, len(a), size):
            rec.block(x[2 * j : 2 * (j + size)], st[2 * j : 2 * (j + size)],
                      pwr[2 * j : 2 * (j + size)], a[j : j + size])  # fmt: skip


def timed(runs: Sequence[Callable[[Path], None]], repeat: int) -> list[float]:
    """The median time of each run; the runs take turns (one of each per round), so a load
    that comes and goes on a shared machine weighs on all of them alike."""
    times: list[list[float]] = [[] for _ in runs]
    for _ in range(repeat):
        for k, run in enumerate(runs):
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                run(Path(tmp))
                times[k].append(time.perf_counter() - t0)
    return [statistics.median(t) for t in times]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--readings", type=int, default=40_000, help="readings per run (40,000)")
    ap.add_argument("--block", type=int, nargs="+", default=[4, 40], help="readings per block")
    ap.add_argument("--repeat", type=int, default=5, help="runs of each, median (5)")
    args = ap.parse_args(argv)
    if args.readings < 1 or args.repeat < 1 or min(args.block) < 1:
        ap.error("--readings, --repeat and --block: at least 1")
    x = stream(args.readings)
    a = Pipeline.from_files().run(x).assessments.copy()
    objs = _objects(x, a)
    n = args.readings
    print(f"machine: {platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}")  # fmt: skip
    print(f"{n} readings (and {n} set-points, {n} assessments), median of {args.repeat} runs")
    runs: list[tuple[str, Callable[[Path], None]]] = [
        ("text per record (before issue 29)", functools.partial(text_per_record, objs=objs)),
        ("per record (flight log)", functools.partial(per_record, objs=objs)),
    ]
    runs += [
        (f"block of {b} readings", functools.partial(block, x=x, a=a, size=b)) for b in args.block
    ]
    rows = list(zip([r[0] for r in runs], timed([r[1] for r in runs], args.repeat), strict=True))
    worst = 0.0
    for name, s in rows:
        print(f"  {name:36s} {s / n * 1e6:8.2f} us/reading")
        if name.startswith("block"):
            worst = max(worst, s / n * 1e6)
    verdict = "PASS" if worst <= TARGET_US else "FAIL"
    print(f"block path: {verdict} (target <= {TARGET_US:g} us/reading)")
    return 0 if worst <= TARGET_US else 1


if __name__ == "__main__":
    sys.exit(main())
