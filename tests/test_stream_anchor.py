"""The free run's bounded horizon: ``anchor_period`` re-anchors a closed-loop stream."""

from __future__ import annotations

import numpy as np
import pytest

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.errors import ConfigError
from companion.model.default import default_model_path
from companion.model.predictor import Predictor, push_many


@pytest.fixture(scope="module")
def recording() -> tuple[np.ndarray, np.ndarray]:
    (run,) = simulate_batch([Scenario("bench", "healthy", 1, 20.0)])
    a = run.arrays
    values = np.column_stack([a.throttle, a.measured]).astype(np.float32)
    return a.t, values


def test_anchor_period_restarts_the_free_run_from_measurements(
    recording: tuple[np.ndarray, np.ndarray],
) -> None:
    t, values = recording
    pred = Predictor.from_file(default_model_path())
    T, P = pred.n_hist, 40
    lane = np.zeros(len(t), np.int32)
    one = push_many(pred.stream(1), lane, t, values)
    free = push_many(pred.stream(1, closed_loop=("rpm", "current")), lane, t, values)
    bounded = push_many(
        pred.stream(1, closed_loop=("rpm", "current"), anchor_period=P), lane, t, values
    )
    # the push whose history is n_hist measurements again predicts as the one-step stream;
    # its own prediction is the first to feed back (pushes counted from the first with a dt)
    k = np.arange(len(t)) - 1
    fresh = (k >= P) & (k % P == T) & (values[:, 0] >= 0.1)
    assert fresh.sum() > 10
    np.testing.assert_array_equal(bounded[fresh], one[fresh])
    # in between it runs free, and differs from both the one-step and the unbounded free run
    later = (k >= P) & (k % P > T + 5)
    assert np.nanmax(np.abs(bounded[later, 0] - one[later, 0])) > 1.0
    assert np.nanmax(np.abs(bounded[later, 0] - free[later, 0])) > 1.0
    # period 0 is the unbounded free run, bit for bit
    again = push_many(
        pred.stream(1, closed_loop=("rpm", "current"), anchor_period=0), lane, t, values
    )
    np.testing.assert_array_equal(again, free)


def test_anchor_period_must_exceed_the_history() -> None:
    pred = Predictor.from_file(default_model_path())
    for bad in (-1, 1, pred.n_hist):
        with pytest.raises(ConfigError, match="anchor_period"):
            pred.stream(1, anchor_period=bad)
    assert pred.stream(1, anchor_period=pred.n_hist + 1).anchor_period == pred.n_hist + 1
