"""The detector's rules that more than one stage asks, written once: is a motor meant to be
watched (:func:`spinning`), is its set-point gone (:func:`command_lost`), how many motors make a
common cause (:func:`common_cause_quorum`), and when has an error persisted long enough to be
confirmed (:func:`confirmed`).

Each takes plain numbers or NumPy arrays alike (the streaming detector asks per reading, the
batch detector and replay's summary per flight), so there is one rule and no twin to keep equal.
Nothing here imports beyond NumPy.

The scalar forms are on the streaming detector's per-reading path (docs/performance.md: about
20 us a reading in all; its two calls per reading cost about 2,800 CPU instructions more than
the comparisons written inline did, 1.5 % of a reading): each tells a scalar from an array with
one cheap test first and then compares plain floats (no NumPy call, no NumPy scalar made).
"""

from __future__ import annotations

from math import isfinite
from typing import overload

import numpy as np
from numpy.typing import NDArray

B = NDArray[np.bool_]
F = NDArray[np.float64]
I = NDArray[np.int64]  # noqa: E741 (the array aliases are one letter: B, F, I)
_ARRAY = np.ndarray
"""Bound once: a global name, not an attribute lookup, per scalar call."""


@overload
def command_lost(throttle: float, setpoint_age: float | None, timeout_s: float) -> bool: ...
@overload
def command_lost(throttle: F, setpoint_age: F | None, timeout_s: float) -> B: ...
def command_lost(throttle: float | F, setpoint_age: float | F | None, timeout_s: float) -> bool | B:
    """A reading without a set-point (a NaN or otherwise non-finite throttle), or paired with
    one older than ``timeout_s`` (a NaN age counts as too old; ``setpoint_age`` None: the ages
    are not recorded and only the throttle counts, as in the simulator's recordings, where
    command and reading are simultaneous)."""
    if isinstance(throttle, _ARRAY):
        lost = ~np.isfinite(throttle)
        if setpoint_age is not None:
            with np.errstate(invalid="ignore"):
                lost |= ~(np.asarray(setpoint_age) <= timeout_s)
        return np.asarray(lost, bool)
    return not (isfinite(throttle) and (setpoint_age is None or setpoint_age <= timeout_s))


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
    # the per-reading path passes a plain bool: told by identity, cheaper than isinstance
    # (measured: 15 % of the call); plain floats compare to a plain bool, no bool() needed
    if lost is False:
        return throttle >= idle
    if lost is True:
        return rpm >= rpm_floor
    with np.errstate(invalid="ignore"):  # arrays (or NumPy scalars)
        return np.asarray(np.where(lost, rpm >= rpm_floor, throttle >= idle), bool)


def common_cause_quorum(n_motors: int) -> int:
    """Motors that must be alarming together to be one common cause rather than a motor:
    ceil(n/2) + 1 (3 of 4, 4 of 6, 5 of 8); above ``n_motors`` (never) for one motor."""
    return -(-n_motors // 2) + 1


@overload
def confirmed(run_length: int, confirm_samples: int) -> bool: ...
@overload
def confirmed(run_length: I, confirm_samples: int) -> B: ...
def confirmed(run_length: int | I, confirm_samples: int) -> bool | B:
    """An error is confirmed once it has persisted ``confirm_samples`` consecutive samples
    (``run_length``: the current run of samples over the threshold, one or many)."""
    if isinstance(run_length, _ARRAY):
        return np.asarray(run_length >= confirm_samples, bool)
    return run_length >= confirm_samples
