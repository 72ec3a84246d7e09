"""The replay benchmark's flights as files (``replay_speed --e2e``): one simulated flight written
as the project's CSV recording (:class:`~companion.io.logs.recording_writer.RecordingWriter`,
as ``companion dataset sim`` writes one) and as a PX4 ULog (:mod:`.ulog_writer`).

Both hold the same flight: the simulator's 4 motors at 100 Hz (each ESC on its own jittered
clock, with its lost frames). The CSV keeps every reading, paired with its set-point, in time
order; the ULog has what PX4 logs: one ``esc_status`` per 10 ms with every motor's newest
reading (a lost frame repeats the one before, as a PX4 topic does) and the set-points in
``actuator_motors`` just before it.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from companion.analysis.scenarios import RATE_HZ, Scenario, simulate_batch
from companion.bench.speed.ulog_writer import px4_flight
from companion.io.logs.recording_writer import RecordingWriter

SEED: Final = 42
STEM: Final = "flight"


@dataclass(frozen=True)
class FlightFiles:
    """The files of one flight: ``csv`` and ``ulog`` paths, ``seconds`` flown, and how long the
    simulation and the writing took (s; 0 for files found already written)."""

    csv: Path
    ulog: Path
    seconds: float
    simulate_s: float = 0.0
    write_s: float = 0.0


def flight_files(directory: Path, seconds: float, seed: int = SEED) -> FlightFiles:
    """The flight's two files in ``directory``, simulated and written unless already there
    (names carry the duration and seed, so a kept directory serves later runs)."""
    directory.mkdir(parents=True, exist_ok=True)
    stem = f"{STEM}_{seconds:g}s_s{seed}"
    csv, ulog = directory / f"{stem}.csv", directory / f"{stem}.ulg"
    if csv.is_file() and ulog.is_file():
        return FlightFiles(csv, ulog, seconds)
    t0 = time.perf_counter()
    runs = simulate_batch([Scenario("flight", "healthy", seed, seconds)])
    t1 = time.perf_counter()
    arrays = [r.arrays for r in runs]
    errors = [np.zeros(len(a.t), np.int64) if a.error_count is None else a.error_count
              for a in arrays]  # fmt: skip
    t = np.concatenate([a.t for a in arrays])
    order = np.argsort(t, kind="stable")
    cols = {
        "t": t,
        "motor": np.concatenate([np.full(len(a.t), m) for m, a in enumerate(arrays)]),
        "throttle": np.concatenate([a.throttle for a in arrays]),
        "error_count": np.concatenate(errors),
        "label": np.concatenate(
            [np.full(len(a.t), r.label) for r, a in zip(runs, arrays, strict=True)]
        ),
    }
    measured = np.concatenate([a.measured for a in arrays])
    for k, name in enumerate(("rpm", "voltage", "current", "temperature")):
        cols[name] = measured[:, k]
    meta: dict[str, str | float] = {
        "source": "simulator (replay benchmark)", "vehicle": "X500", "mode": "vehicle",
        "profile": "flight", "seed": seed, "rate_hz": RATE_HZ, "condition": "healthy",
    }  # fmt: skip
    with RecordingWriter(csv, meta, overwrite=True) as w:
        w.write_arrays(**{name: col[order] for name, col in cols.items()})
    # the ULog: every motor's newest reading at each 10 ms tick where all have reported
    grid = np.arange(max(a.t[0] for a in arrays), min(a.t[-1] for a in arrays), 1.0 / RATE_HZ)
    idx = [np.searchsorted(a.t, grid, side="right") - 1 for a in arrays]
    esc = {
        name: np.stack([a.measured[i, k] for a, i in zip(arrays, idx, strict=True)], axis=1)
        for k, name in enumerate(("rpm", "voltage", "current", "temperature"))
    }
    esc["error_count"] = np.stack([e[i] for e, i in zip(errors, idx, strict=True)], axis=1)
    throttle = np.stack([a.throttle[i] for a, i in zip(arrays, idx, strict=True)], axis=1)
    px4_flight(ulog, grid, throttle, esc)
    return FlightFiles(csv, ulog, seconds, t1 - t0, time.perf_counter() - t1)


def copies(src: Path, directory: Path, n: int) -> Path:
    """``directory`` holding ``n`` copies of ``src`` (a batch of flights to replay)."""
    directory.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        dst = directory / f"{src.stem}_{k}{src.suffix}"
        if not dst.exists():
            shutil.copy(src, dst)
    return directory


def csv_head(src: Path, dst: Path, rows: int) -> Path:
    """The first ``rows`` data rows of a CSV recording (with its metadata and header): a short
    flight to warm workers up with."""
    with open(src, encoding="utf-8") as f, open(dst, "w", encoding="utf-8") as out:
        data = 0
        for line in f:
            out.write(line)
            if line[:1].isdigit() or line[:1] == "-":
                data += 1
                if data >= rows:
                    break
    return dst
