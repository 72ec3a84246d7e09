"""Run every backend of :data:`~companion.bench.backends.BACKENDS` through Algorithm 1.

All rows share one Predictor (its weights and flags), one 4-motor batch of windows and its
first window as the single-window case, so every row times the same computation. Each row
also records how far its prediction lies from the NumPy reference, in standardized units,
as evidence that it computed the same thing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion.bench.backends import (
    BACKENDS,
    Backend,
    BackendUnavailableError,
    Prepare,
    steady_window,
)
from companion.bench.timing import REPEATS, Timing, algorithm1, warmup_calls
from companion.model import random_windows, reference
from companion.model.predictor import Predictor
from companion.util.progress import Progress

Status = Literal["measured", "not installed", "unavailable", "failed"]
BATCH_LABELS = {1: "1 window", 4: "4-motor batch"}
WINDOW_SEED = 1


@dataclass(frozen=True, slots=True)
class Row:
    """One backend at one batch size.

    Attributes:
        backend: what was run.
        batch: windows per call.
        status: "measured", or why not.
        reason: the explanation when not measured ("" when measured).
        timing: Algorithm 1's result when measured.
        max_err_std: the largest |prediction - NumPy reference| / y_std over the batch.
    """

    backend: Backend
    batch: int
    status: Status
    reason: str = ""
    timing: Timing | None = None
    max_err_std: float | None = None

    @property
    def batch_label(self) -> str:
        return BATCH_LABELS.get(self.batch, f"batch of {self.batch}")


def calls_for(backend: Backend, n: int, slow_n: int) -> int:
    """Calls per repetition: ``n``, or ``min(n, slow_n)`` for a slow backend."""
    return min(n, slow_n) if backend.slow else n


def bench_windows(predictor: Predictor) -> dict[int, NDArray[np.float32]]:
    """The windows every backend predicts: batch size -> (batch, n_hist, 6) float32."""
    four = random_windows(predictor.model, 4, seed=WINDOW_SEED)
    return {1: np.ascontiguousarray(four[:1]), 4: four}


def _max_err(
    predictor: Predictor, got: NDArray[np.floating], windows: NDArray[np.float32]
) -> float:
    want = reference.predict(predictor.model, windows)
    diff = np.abs(np.asarray(got, np.float64).reshape(want.shape) - want) / predictor.model.y_std
    return float(np.max(diff))


def _setup(backend: Backend, predictor: Predictor) -> Prepare | Row:
    """The backend's prepare function, or the row saying why there is none."""
    try:
        return backend.setup(predictor)
    except BackendUnavailableError as exc:
        status: Status = "not installed" if str(exc).startswith("not installed") else "unavailable"
        return Row(backend, 0, status, str(exc))
    except Exception as exc:
        if not backend.third_party:
            raise
        return Row(backend, 0, "failed", f"{type(exc).__name__}: {exc}")


def run_backend(
    backend: Backend,
    predictor: Predictor,
    windows: dict[int, NDArray[np.float32]],
    *,
    n: int,
    slow_n: int,
    quiet: bool = False,
) -> list[Row]:
    """Algorithm 1 for every batch size of one backend.

    Args:
        backend: what to run.
        predictor: the compiled model; every backend uses its weights.
        windows: from :func:`bench_windows`.
        n: calls per repetition for the fast backends.
        slow_n: at most this many for the slow ones.
        quiet: no progress bars.

    Returns:
        One row per batch size, measured or saying why not.
    """
    prepare = _setup(backend, predictor)
    if isinstance(prepare, Row):
        return [Row(backend, b, prepare.status, prepare.reason) for b in backend.batches]
    rows: list[Row] = []
    calls = calls_for(backend, n, slow_n)
    for batch in backend.batches:
        w = windows[batch]
        label = f"{backend.label} [{backend.scope}], {BATCH_LABELS.get(batch, batch)}"
        try:
            prepared = prepare(w)
            got = prepared.predict()
            # the stream predicts from the steady readings it was fed, not from `w`
            ref_w = steady_window(predictor.model) if backend.key == "stream" else w
            err = _max_err(predictor, got, ref_w)
            with Progress(warmup_calls(calls) + REPEATS * calls, label, quiet=quiet) as bar:
                timing = algorithm1(prepared.run, calls, predictions_per_call=batch, bar=bar)
        except Exception as exc:
            if not backend.third_party:
                raise
            rows.append(Row(backend, batch, "failed", f"{type(exc).__name__}: {exc}"))
            continue
        rows.append(Row(backend, batch, "measured", timing=timing, max_err_std=err))
    return rows


def run_suite(
    predictor: Predictor,
    *,
    n: int,
    slow_n: int,
    quiet: bool = False,
    backends: Sequence[Backend] = BACKENDS,
) -> list[Row]:
    """Every backend in turn (see :func:`run_backend`)."""
    windows = bench_windows(predictor)
    rows: list[Row] = []
    for backend in backends:
        rows.extend(run_backend(backend, predictor, windows, n=n, slow_n=slow_n, quiet=quiet))
    return rows
