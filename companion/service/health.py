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
    """One latency (s) over the whole run: a histogram of log-spaced buckets (2.3 % wide, from
    1 us to 100 s), so a 10-minute or a 10-hour run's percentiles cover all of it in a fixed
    few kB; the exact maximum beside it. ``size``: the newest samples also kept as they were
    (``samples``; the loop's lag reads its newest)."""

    BUCKETS_PER_DECADE: Final = 100
    LOW: Final = -6.0  # log10 of the first bucket's lower edge (1 us)
    N_BUCKETS: Final = 800  # to 100 s

    def __init__(self, size: int = 1000) -> None:
        self.samples: deque[float] = deque(maxlen=size)
        self.count = 0
        self.max = 0.0
        self._hist = np.zeros(self.N_BUCKETS + 2, np.int64)  # under the first, over the last

    def _bucket(self, seconds: NDArray[np.float64]) -> NDArray[np.int64]:
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.floor((np.log10(seconds) - self.LOW) * self.BUCKETS_PER_DECADE)
        k = np.where(np.isnan(k), 0, k)  # NaN and <= 0: the lowest
        out: NDArray[np.int64] = np.clip(k + 1, 0, self.N_BUCKETS + 1).astype(np.int64)
        return out

    def add(self, seconds: float) -> None:
        self.samples.append(seconds)
        self.count += 1
        self.max = max(self.max, seconds)
        k = 0  # NaN and <= 0: the lowest, as _bucket
        if seconds == math.inf:
            k = self.N_BUCKETS
        elif seconds > 0:
            k = math.floor((math.log10(seconds) - self.LOW) * self.BUCKETS_PER_DECADE)
        self._hist[min(max(k + 1, 0), self.N_BUCKETS + 1)] += 1

    def extend(self, seconds: NDArray[np.float64]) -> None:
        """Many samples at once (the live intake's block)."""
        if not len(seconds):
            return
        self.samples.extend(seconds[-self.samples.maxlen :].tolist() if self.samples.maxlen else [])
        self.count += len(seconds)
        self.max = max(self.max, float(np.nanmax(seconds)) if np.isfinite(seconds).any() else 0.0)
        self._hist += np.bincount(self._bucket(seconds), minlength=self.N_BUCKETS + 2)

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0..100) of every sample (s, the upper edge of its bucket,
        within 2.3 %; never above the maximum); NaN when empty."""
        if not self.count:
            return math.nan
        rank = min(self.count, max(1, math.ceil(q / 100.0 * self.count)))
        k = int(np.searchsorted(np.cumsum(self._hist), rank))
        edge = 10.0 ** (self.LOW + k / self.BUCKETS_PER_DECADE)
        return min(edge, self.max)

    def summary_ms(self) -> dict[str, float | int | None]:
        def ms(x: float) -> float | None:
            return None if math.isnan(x) else round(x * 1e3, 3)

        return {
            "count": self.count,
            "p50_ms": ms(self.percentile(50)),
            "p99_ms": ms(self.percentile(99)),
            "max_ms": ms(self.max) if self.count else None,
        }
