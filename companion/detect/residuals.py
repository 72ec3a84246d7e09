"""Normalized prediction errors (thesis eqs. 15-17, shared/DESIGN.md "Residuals").

``E_rpm = |(rpm_hat - rpm) / rpm_hat|``, ``E_P = |(P_hat - P) / P_hat|`` with ``P = v c``,
``E_T = |(T_hat - T) / T_hat|`` in kelvin. The signed forms (measured minus predicted, over the
same denominators) are what the detector smooths: a damaged propeller shifts power one way, so
the sign carries information that the absolute value of a smoothed error throws away.

Guards, as DESIGN.md states them:
- denominators are floored: ``rpm_hat >= 300 rpm``, ``|P_hat| >= 2 W``. The power floor is on
  the magnitude: the bus current is signed (a decelerating motor regenerates), and flooring a
  negative prediction at +2 W would turn a 40 W braking pulse into an error of 20;
- below idle throttle (``u < 0.1``: the set-point says "stopped") the residual is undefined
  (NaN) and the detector skips it. A motor that stops while commanded above idle is not
  "stopped" in this sense: that is the fault, and its error is 1.
"""

from __future__ import annotations

from math import isnan
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.telemetry import KELVIN_OFFSET

RPM_FLOOR: Final = 300.0
"""Smallest rpm denominator (rpm)."""
POWER_FLOOR_W: Final = 2.0
"""Smallest power denominator magnitude (W)."""
IDLE_THROTTLE: Final = 0.1
"""Below this set-point the residuals are undefined (NaN)."""
SIGNALS: Final = ("rpm", "power", "temperature")
"""The residuals' names, in the order of the last axis of :func:`signed_errors`."""

F64 = NDArray[np.float64]
NAN = float("nan")


def signed_errors(
    predicted: ArrayLike,
    measured: ArrayLike,
    throttle: ArrayLike,
    *,
    rpm_floor: float = RPM_FLOOR,
    power_floor_w: float = POWER_FLOOR_W,
    idle_throttle: float = IDLE_THROTTLE,
) -> F64:
    """Signed normalized errors ``(measured - predicted) / floored |predicted|``.

    Args:
        predicted: (..., 4) rpm, voltage, current, temperature (degC) predicted.
        measured: (..., 4) the same, measured.
        throttle: (...) the set-point of each sample, in [0, 1].
        rpm_floor, power_floor_w, idle_throttle: the guards (defaults: DESIGN.md).

    Returns:
        (..., 3) float64 errors of rpm, power, temperature; NaN below idle throttle or
        where a prediction or measurement is missing (NaN).

    Raises:
        ValueError: the shapes do not agree.
    """
    p = np.asarray(predicted, np.float64)
    m = np.asarray(measured, np.float64)
    u = np.asarray(throttle, np.float64)
    if p.shape != m.shape or p.shape[-1:] != (4,) or u.shape != p.shape[:-1]:
        raise ValueError(
            f"signed_errors: predicted and measured (..., 4) and throttle (...) must agree, "
            f"got {p.shape}, {m.shape}, {u.shape}"
        )
    out = np.empty((*p.shape[:-1], 3), np.float64)
    with np.errstate(invalid="ignore"):
        out[..., 0] = (m[..., 0] - p[..., 0]) / np.maximum(p[..., 0], rpm_floor)
        p_hat = p[..., 1] * p[..., 2]
        out[..., 1] = (m[..., 1] * m[..., 2] - p_hat) / np.maximum(np.abs(p_hat), power_floor_w)
        t_hat = p[..., 3] + KELVIN_OFFSET
        out[..., 2] = (m[..., 3] - p[..., 3]) / t_hat
        out[~(u >= idle_throttle)] = np.nan
    return out


def errors(
    predicted: ArrayLike,
    measured: ArrayLike,
    throttle: ArrayLike,
    **guards: float,
) -> F64:
    """The thesis' normalized errors E_rpm, E_P, E_T: the magnitude of :func:`signed_errors`."""
    return np.abs(signed_errors(predicted, measured, throttle, **guards))


Quad = tuple[float, float, float, float]
Triple = tuple[float, float, float]


def signed_errors_one(
    p: Quad,
    m: Quad,
    u: float,
    idle: float,
    rpm_floor: float = RPM_FLOOR,
    power_floor: float = POWER_FLOOR_W,
) -> Triple:
    """:func:`signed_errors` for one sample, in plain floats: the streaming detector's, per
    reading (a NumPy call per sample would cost more than the prediction)."""
    if not u >= idle:
        return (NAN, NAN, NAN)
    p_hat = p[1] * p[2]
    return (
        (m[0] - p[0]) / max(p[0], rpm_floor) if not isnan(p[0]) else NAN,
        (m[1] * m[2] - p_hat) / max(abs(p_hat), power_floor) if not isnan(p_hat) else NAN,
        (m[3] - p[3]) / (p[3] + KELVIN_OFFSET),
    )


def errors_one(p: Quad, m: Quad, u: float, idle: float) -> Triple:
    """:func:`errors` for one sample (the default floors), in plain floats."""
    e = signed_errors_one(p, m, u, idle)
    return (abs(e[0]), abs(e[1]), abs(e[2]))


def summary(values: ArrayLike) -> dict[str, float]:
    """max, mean and std of the defined (non-NaN) values, as the thesis' Tables 4-7 report.

    An empty or all-NaN input gives NaN for all three.
    """
    x = np.asarray(values, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"max": float("nan"), "mean": float("nan"), "std": float("nan")}
    return {"max": float(x.max()), "mean": float(x.mean()), "std": float(x.std())}
