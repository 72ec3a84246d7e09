"""The thesis' Algorithm 1: time many prediction calls, repeat three times, divide.

A :data:`Runner` makes ``calls`` prediction calls and returns the nanoseconds they took, timed
as tightly as the backend allows (``time.perf_counter_ns`` around a bare Python loop, or the C
timer of ``Predictor.time_kernel``). Each repetition is cut into a few chunks so that the
progress bar can be redrawn between them; only the chunks themselves are timed, so drawing
the bar costs the measurement nothing.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass

from companion.util.progress import Progress

Runner = Callable[[int], int]
"""Make ``calls`` prediction calls; return the elapsed nanoseconds."""

REPEATS = 3
# A chunk of a repetition: about a twentieth of it, but never so small that the two timer
# reads around a chunk weigh in (500 calls of the fastest backend take about 0.5 ms).
CHUNKS_PER_REPEAT = 20
MIN_CHUNK = 500


@dataclass(frozen=True, slots=True)
class Timing:
    """Algorithm 1's result for one backend and one batch size.

    Attributes:
        calls_per_repeat: prediction calls timed in each repetition.
        predictions_per_call: windows per call (1, or 4 for the 4-motor batch).
        repeat_ns: elapsed nanoseconds of each repetition.
        warmup_calls: untimed calls made before the first repetition.
    """

    calls_per_repeat: int
    predictions_per_call: int
    repeat_ns: tuple[int, ...]
    warmup_calls: int

    @property
    def repeats(self) -> int:
        return len(self.repeat_ns)

    @property
    def per_call_us(self) -> tuple[float, ...]:
        """Microseconds per call of each repetition."""
        return tuple(ns / self.calls_per_repeat / 1e3 for ns in self.repeat_ns)

    @property
    def mean_us(self) -> float:
        """Microseconds per call, the mean of the repetitions (the thesis' figure)."""
        return statistics.fmean(self.per_call_us)

    @property
    def best_us(self) -> float:
        """Microseconds per call of the fastest repetition."""
        return min(self.per_call_us)

    @property
    def calls_per_s(self) -> float:
        return 1e6 / self.mean_us if self.mean_us > 0 else math.inf

    @property
    def predictions_per_s(self) -> float:
        """Windows predicted per second: ``predictions_per_call`` times calls per second."""
        return self.predictions_per_call * self.calls_per_s

    @property
    def predictions_measured(self) -> int:
        """Windows predicted in all timed repetitions together."""
        return self.calls_per_repeat * self.predictions_per_call * self.repeats


def warmup_calls(calls: int) -> int:
    """Untimed calls before timing: enough to fault in code and data and settle caches."""
    return max(10, min(2_000, calls // 20))


def chunk_sizes(calls: int) -> list[int]:
    """How one repetition of ``calls`` is cut into timed chunks (the sizes sum to ``calls``)."""
    size = max(MIN_CHUNK, math.ceil(calls / CHUNKS_PER_REPEAT))
    sizes = [size] * (calls // size)
    if calls % size:
        sizes.append(calls % size)
    return sizes


def algorithm1(
    run: Runner,
    calls: int,
    *,
    predictions_per_call: int,
    repeats: int = REPEATS,
    bar: Progress | None = None,
) -> Timing:
    """Time ``repeats`` repetitions of ``calls`` calls of ``run``, after a warm-up.

    Args:
        run: the backend's runner.
        calls: calls per repetition (the thesis: 100,000).
        predictions_per_call: windows each call predicts.
        repeats: repetitions (the thesis: 3).
        bar: advanced by the number of calls after every chunk (warm-up included).

    Returns:
        The elapsed time of every repetition.

    Raises:
        ValueError: ``calls`` or ``repeats`` is not positive.
    """
    if calls < 1 or repeats < 1:
        raise ValueError(f"calls and repeats must be positive, got {calls} and {repeats}")
    warm = warmup_calls(calls)
    run(warm)
    if bar is not None:
        bar.update(warm)
    sizes = chunk_sizes(calls)
    elapsed: list[int] = []
    for _ in range(repeats):
        total = 0
        for size in sizes:
            total += run(size)
            if bar is not None:
                bar.update(size)
        elapsed.append(total)
    return Timing(
        calls_per_repeat=calls,
        predictions_per_call=predictions_per_call,
        repeat_ns=tuple(elapsed),
        warmup_calls=warm,
    )
