"""PX4's actuator outputs as throttle set-points: which channels are motors, and the mapping to
[0, 1] (the rules are in :mod:`companion.io.logs.ulog`'s docstring, "Throttle mapping").

The ULog reader (``actuator_motors``, ``actuator_outputs``) and the tlog reader
(ACTUATOR_OUTPUT_STATUS, SERVO_OUTPUT_RAW) both use these, so that a raw output means the same
throttle whichever log it came from.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.io.logs.detect import LogError

F64 = NDArray[np.float64]
Bool = NDArray[np.bool_]


def pwm_throttle(x: F64, pwm_min: float, pwm_max: float) -> tuple[F64, Bool]:
    """(throttle in [0, 1], stopped) of raw outputs ``x``: ``(x - pwm_min) / (pwm_max -
    pwm_min)`` clipped; NaN or below ``pwm_min`` (a disarmed pulse, or none) is stopped, 0."""
    stopped = ~np.isfinite(x) | (x < pwm_min)
    scaled = (np.where(np.isfinite(x), x, pwm_min) - pwm_min) / (pwm_max - pwm_min)
    return np.clip(np.where(stopped, 0.0, scaled), 0.0, 1.0), stopped


def pwm_motor_channels(x: F64, pwm_min: float, pwm_max: float) -> list[int]:
    """Motor channels of raw outputs ``x`` (N, C), by the heuristic of the ULog reader's
    docstring: the channels that move above ``pwm_min`` while staying PWM-like, else the ones
    parked at a disarmed value."""
    span = pwm_max - pwm_min
    driven: list[int] = []
    parked: list[int] = []
    for i in range(x.shape[1]):
        v = x[:, i][np.isfinite(x[:, i])]
        if v.size == 0 or v.min() < 0.0 or v.max() > pwm_max + span / 2:
            continue  # unused (NaN), or not PWM-like: some other unit
        if v.max() > v.min() and v.max() > pwm_min:
            driven.append(i)
        elif v.max() == v.min() and pwm_min - span / 2 <= v[0] <= pwm_min:
            parked.append(i)
    return driven or parked


def declared_outputs(data: Mapping[str, NDArray[Any]], n_fields: int) -> int:
    """How many output channels the log says are in use: the largest ``noutputs``, or all
    fields when ``noutputs`` is missing or always 0 (then it tells nothing)."""
    if "noutputs" not in data:
        return n_fields
    declared = int(np.asarray(data["noutputs"]).max(initial=0))
    return n_fields if declared <= 0 else min(declared, n_fields)


def control_channels(
    raw: F64, n_motors: int | None, *, path: Path, topic: str, instance: int
) -> list[int]:
    """Motor channels of normalized controls (``actuator_motors``): the first ``n_motors``, or
    channels 0 up to the last one with any finite sample.

    Raises:
        LogError: fewer channels than ``n_motors``, or NaN on every channel.
    """
    if n_motors is not None:
        if n_motors > raw.shape[1]:
            raise LogError(
                f"{path}: {topic} has {raw.shape[1]} channels, n_motors={n_motors} asked for more"
            )
        return list(range(n_motors))
    used = np.flatnonzero(np.isfinite(raw).any(axis=0))
    if used.size == 0:
        raise LogError(
            f"{path}: {topic} (instance {instance}) is NaN on every channel in "
            f"every sample: no motor was configured; pass n_motors to read it anyway"
        )
    return list(range(int(used[-1]) + 1))


def output_channels(
    raw: F64,
    declared: int,
    n_motors: int | None,
    pwm_min: float,
    pwm_max: float,
    *,
    path: Path,
    topic: str,
    instance: int,
) -> list[int]:
    """Motor channels of raw outputs (``actuator_outputs``): the first ``n_motors``, or
    :func:`pwm_motor_channels` among the first ``declared``.

    Raises:
        LogError: fewer channels than ``n_motors``, or no channel looks like a motor.
    """
    if n_motors is not None:
        if n_motors > raw.shape[1]:
            raise LogError(
                f"{path}: {topic} has {raw.shape[1]} channels, n_motors={n_motors} asked for more"
            )
        return list(range(n_motors))
    channels = pwm_motor_channels(raw[:, :declared], pwm_min, pwm_max)
    if not channels:
        ranges = ", ".join(
            f"{i}: {np.nanmin(raw[:, i]):g}..{np.nanmax(raw[:, i]):g}"
            if np.isfinite(raw[:, i]).any()
            else f"{i}: NaN"
            for i in range(declared)
        )
        raise LogError(
            f"{path}: no motor channel among the first {declared} outputs of "
            f"{topic} instance {instance}: none moves above pwm_min={pwm_min:g} "
            f"and none sits at a disarmed value below it (channel ranges {ranges}); "
            f"pass n_motors to read it anyway"
        )
    return channels
