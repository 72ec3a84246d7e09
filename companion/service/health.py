"""The service's own health, for the status topic: CPU, memory, loop lag, latencies.

Cheap enough to read once a second on a Raspberry Pi: CPU from ``time.process_time`` deltas,
RSS from ``/proc/self/statm`` (``resource``'s peak where there is no /proc), and latencies as
bounded rings of the newest samples, summarised by percentile when asked.
"""

from __future__ import annotations

import math
import os
import resource
import sys
import time
from collections import deque
from collections.abc import Callable
from typing import Final

import numpy as np
from numpy.typing import NDArray

_PAGE: Final = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def rss_mb() -> float:
    """Resident memory now (MB); the peak where /proc is missing."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * _PAGE / 1e6
    except (OSError, ValueError, IndexError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 1e6 if sys.platform == "darwin" else peak / 1e3


class CpuMeter:
    """Share of one core the process used since the previous call (%)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._t = clock()
        self._cpu = time.process_time()

    def percent(self) -> float:
        t, cpu = self._clock(), time.process_time()
        dt = t - self._t
        out = 100.0 * (cpu - self._cpu) / dt if dt > 0 else math.nan
        self._t, self._cpu = t, cpu
        return out


class Latencies:
    """The newest ``size`` samples of one latency (s), and their count."""

    def __init__(self, size: int = 10_000) -> None:
        self.samples: deque[float] = deque(maxlen=size)
        self.count = 0
        self.max = 0.0

    def add(self, seconds: float) -> None:
        self.samples.append(seconds)
        self.count += 1
        self.max = max(self.max, seconds)

    def extend(self, seconds: NDArray[np.float64]) -> None:
        """Many samples at once (the live intake's block)."""
        if not len(seconds):
            return
        self.samples.extend(seconds.tolist())
        self.count += len(seconds)
        self.max = max(self.max, float(seconds.max()))

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0..100) of the kept samples (s); NaN when empty."""
        if not self.samples:
            return math.nan
        ordered = sorted(self.samples)
        k = min(len(ordered) - 1, max(0, math.ceil(q / 100.0 * len(ordered)) - 1))
        return ordered[k]

    def summary_ms(self) -> dict[str, float | int | None]:
        def ms(x: float) -> float | None:
            return None if math.isnan(x) else round(x * 1e3, 3)

        return {
            "count": self.count,
            "p50_ms": ms(self.percentile(50)),
            "p99_ms": ms(self.percentile(99)),
            "max_ms": ms(self.max) if self.count else None,
        }
