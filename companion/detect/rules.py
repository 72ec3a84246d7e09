"""The detector's rules that more than one stage asks, written once: is a motor meant to be
watched (:func:`spinning`), is its set-point gone (:func:`command_lost`), how many motors make a
common cause (:func:`common_cause_quorum`), and when has an error persisted long enough to be
confirmed (:func:`confirmed`).

Each takes plain numbers or NumPy arrays alike (the streaming detector asks per reading, the
batch detector and replay's summary per flight), so there is one rule and no twin to keep equal.
Nothing here imports beyond NumPy.
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np
from numpy.typing import NDArray

B = NDArray[np.bool_]
F = NDArray[np.float64]


@overload
def command_lost(throttle: float, setpoint_age: float, timeout_s: float) -> bool: ...
@overload
def command_lost(throttle: F, setpoint_age: F | None, timeout_s: float) -> B: ...
def command_lost(throttle: float | F, setpoint_age: float | F | None, timeout_s: float) -> bool | B:
    """A reading without a set-point (NaN throttle), or paired with one older than
    ``timeout_s`` (``setpoint_age`` None: the ages are unknown and only NaN counts)."""
    if isinstance(throttle, np.ndarray):
        lost = ~np.isfinite(throttle)
        if setpoint_age is not None:
            with np.errstate(invalid="ignore"):
                lost |= ~(np.asarray(setpoint_age) <= timeout_s)
        return np.asarray(lost, bool)
    return not (math.isfinite(throttle) and setpoint_age is not None and setpoint_age <= timeout_s)


@overload
def spinning(throttle: float, rpm: float, lost: bool, idle: float, rpm_floor: float) -> bool: ...
@overload
def spinning(throttle: F, rpm: F, lost: B, idle: float, rpm_floor: float) -> B: ...
def spinning(
    throttle: float | F, rpm: float | F, lost: bool | B, idle: float, rpm_floor: float
) -> bool | B:
    """A motor that should be watched: its throttle at or above ``idle``, or, without a fresh
    set-point to tell (``lost``), its measured rpm at least ``rpm_floor``. A motor that
    spins and is not in a deciding state is "not monitoring", never silently off."""
    if isinstance(lost, np.ndarray):
        with np.errstate(invalid="ignore"):
            return np.asarray(np.where(lost, rpm >= rpm_floor, throttle >= idle), bool)
    return bool(rpm >= rpm_floor) if lost else bool(throttle >= idle)


def common_cause_quorum(n_motors: int) -> int:
    """Motors that must be alarming together to be one common cause rather than a motor:
    ceil(n/2) + 1 (3 of 4, 4 of 6, 5 of 8); above ``n_motors`` (never) for one motor."""
    return -(-n_motors // 2) + 1


def confirmed(run_length: int | NDArray[np.int64], confirm_samples: int) -> bool | B:
    """An error is confirmed once it has persisted ``confirm_samples`` consecutive samples
    (``run_length``: the current run of samples over the threshold, one or many)."""
    if isinstance(run_length, np.ndarray):
        return np.asarray(run_length >= confirm_samples, bool)
    return run_length >= confirm_samples
