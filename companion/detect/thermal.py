"""The thermal signature: each ESC's temperature against what its own losses explain.

An ESC heats with the power it loses and cools into the air around it: a first-order model

    C dT/dt = f |V I| - (T - T_amb) / R_th

(``C`` its heat capacity, ``R_th`` its thermal resistance to the air, ``f`` the share of the
bus power ``V I`` it reports that it loses as heat; a braking ESC's regenerated power heats it
too, hence the magnitude). Blocked cooling (the simulator's hot ESC: ``R_th`` three
times the healthy one's), a failing MOSFET or a bad solder joint make the ESC warmer than its
losses explain; the error is the measured temperature less the model's. The model is driven by
the ESC's own telemetry, so a motor working harder than the others (a yaw trim, a heavy corner,
a manoeuvre) is not warmer than its model; what every ESC shares (the ambient air, the
constants being a few per cent off, the airflow of a climb) the channel's common-mode step
removes: the channel (``Channel("thermal", "temperature", ...)``, signed, common-mode) is the
motor's error against the median of the others'.

**Time scales.** The simulated ESC's time constant is ``R_th C`` = 90 s, and its sensor
reports kelvin as float16: 0.25 K steps near 300 K, beside 0.05 K of noise. The error is
therefore smoothed by a first-order filter of ``smoothing_s`` (5 s) inside the thermal state,
which, unlike the channels' windows, lives on while the motor idles, is held or is out of the
envelope: the temperature does not restart when the detector does. Measured during design
(closed loop, seeds of their own from 9,600,000: 36 healthy motor-runs of 300 s, 18 hot ESCs
of 60 s; a scratch script, not committed): healthy largest 0.14 K (random set-points, whose
motors differ most in load), a hot ESC 0.3-2.5 K at the end of its run. The benchmark
(docs/evaluation.md, "A hot ESC"): threshold 0.334 K, 28 of 30 hot ESCs confirmed, 13.5 s
after a mid-run onset at the median. It is slow by nature: a blocked fan takes tens of
seconds to show, and a hot ESC from take-off shows only once the ESC has warmed (the initial
heating rate ``f |V I| / C`` does not depend on ``R_th``).

Both forms step the model by backward Euler, unconditionally stable whatever the interval:

    T_hat_k = (T_hat_{k-1} + dt (f |V_k I_k| + T_amb / R_th) / C) / (1 + dt / (R_th C))
    r_k = r_{k-1} + dt / (smoothing_s + dt) (T_k - T_hat_k - b - r_{k-1})

with ``dt`` the time since the motor's previous valid reading (never negative: a reading
stamped before the one before does not move the state). The model starts from the motor's
first valid reading, and its ambient ``T_amb`` is that reading (an ESC starts at the air's
temperature). A single reading is up to half a sensor step (0.125 K) off, differently on each
ESC, which would stay in the error for the whole flight and the common mode could not remove
it: so the error's offset ``b`` is the mean of ``T - T_hat`` over the first ``settle_s`` (1 s),
during which the error is 0 (no evidence), and the filter starts from 0 after it. After more
than ``reset_gap_s`` without a valid reading the model restarts the same way from the
measurement (``T_hat = T``) and keeps its ambient. :func:`thermal_errors` (arrays, the batch
detector) and :class:`ThermalState` (one reading, the pipeline) compute the same numbers.

Its constants are the ESC's, which no datasheet gives; the defaults are the simulated X500's
(``companion.sim.vehicle_params.EscParams``; a test holds them together). Errors in them are
largely common to every ESC of an airframe, which the common-mode step removes; ``companion
train adapt`` refits the channel's threshold on the airframe's own healthy flights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import ConfigError

F64 = NDArray[np.float64]
NAN: Final = math.nan
CHUNK: Final = 256
"""Readings per vectorised step of the recurrences: a product of 256 decay factors stays far
above float64's range whatever the intervals (each factor is at least 1 / (1 + reset_gap /
time constant))."""


@dataclass(frozen=True, slots=True)
class ThermalModel:
    """An ESC's thermal constants (defaults: the simulated X500's).

    Attributes:
        loss_fraction: the share of the bus power the ESC turns into heat (0..0.5; default
            0.03, an efficiency of 0.97).
        resistance_k_per_w: ESC to air, with the arm's airflow (K/W; default 6).
        capacity_j_per_k: the ESC's heat capacity (J/K; default 15).
        smoothing_s: the error's first-order filter (s; default 5; module docstring).
        reset_gap_s: a longer time without a valid reading restarts the model from the
            measurement (s; default 1).
        settle_s: after a (re)start, the error's offset is its mean over this long, and the
            error is 0 meanwhile (s; default 1; module docstring).
    """

    loss_fraction: float = 0.03
    resistance_k_per_w: float = 6.0
    capacity_j_per_k: float = 15.0
    smoothing_s: float = 5.0
    reset_gap_s: float = 1.0
    settle_s: float = 1.0

    def __post_init__(self) -> None:
        checks = [
            (0.0 <= self.loss_fraction <= 0.5, "loss_fraction must be in [0, 0.5]"),
            (self.resistance_k_per_w > 0.0, "resistance_k_per_w must be > 0"),
            (self.capacity_j_per_k > 0.0, "capacity_j_per_k must be > 0"),
            (0.0 < self.smoothing_s <= 600.0, "smoothing_s must be in (0, 600] s"),
            (0.0 < self.reset_gap_s <= 60.0, "reset_gap_s must be in (0, 60] s"),
            (0.0 < self.settle_s <= 60.0, "settle_s must be in (0, 60] s"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(f"thermal model: {message}")


def _recurrence(a: F64, b: F64, x0: float) -> F64:
    """``x_k = a_k x_{k-1} + b_k`` from ``x0`` (every ``a_k`` > 0), vectorised by chunks."""
    out = np.empty(len(a))
    x = x0
    for lo in range(0, len(a), CHUNK):
        aa, bb = a[lo : lo + CHUNK], b[lo : lo + CHUNK]
        p = np.cumprod(aa)
        y = p * (x + np.cumsum(bb / p))
        out[lo : lo + CHUNK] = y
        x = float(y[-1])
    return out


def thermal_errors(
    t: ArrayLike,
    voltage: ArrayLike,
    current: ArrayLike,
    temperature: ArrayLike,
    valid: ArrayLike,
    model: ThermalModel,
    restart: ArrayLike | None = None,
) -> F64:
    """Per reading of one motor (time-ordered), the smoothed error of its temperature against
    its losses' (K; module docstring) after each valid reading; NaN before the first.

    ``restart``: (N,) readings after which the next valid one restarts the model, as after a
    gap (:meth:`ThermalState.restart`: a conflict of sources); None: none."""
    t_ = np.asarray(t, np.float64)
    ok = np.asarray(valid, bool)
    out = np.full(len(t_), NAN)
    k = np.flatnonzero(ok)
    if not len(k):
        return out
    tk = t_[k]
    volt, amp = np.asarray(voltage, np.float64)[k], np.asarray(current, np.float64)[k]
    p = model.loss_fraction * np.abs(volt * amp)
    temp = np.asarray(temperature, np.float64)[k]
    dt = np.maximum(np.diff(tk, prepend=tk[0]), 0.0)
    again = np.r_[True, dt[1:] > model.reset_gap_s]
    if restart is not None:  # a restart mark since the previous valid reading
        marks = np.cumsum(np.asarray(restart, bool))
        before = np.r_[0, marks][k]  # marks strictly before each valid reading
        again |= np.r_[False, before[1:] > before[:-1]]
    amb = float(temp[0])
    r_th, cap, tau = model.resistance_k_per_w, model.capacity_j_per_k, model.smoothing_s
    err = np.empty(len(k))
    starts = np.flatnonzero(again)
    for s, e in zip(starts, np.r_[starts[1:], len(k)], strict=True):
        d = dt[s + 1 : e]
        a = 1.0 / (1.0 + d / (r_th * cap))
        hat = _recurrence(a, a * d * (p[s + 1 : e] + amb / r_th) / cap, float(temp[s]))
        raw = np.r_[0.0, temp[s + 1 : e] - hat]
        # the settling readings: before the first one settle_s after the (re)start
        q = int(np.argmax(tk[s:e] - tk[s] >= model.settle_s)) or e - s
        err[s : s + q] = 0.0
        if q < e - s:
            offset = float(np.mean(raw[:q]))
            g = dt[s + q : e] / (tau + dt[s + q : e])
            err[s + q : e] = _recurrence(1.0 - g, g * (raw[q:] - offset), 0.0)
    out[k] = err
    # between valid readings the state holds: an invalid reading carries the last error
    last = np.maximum.accumulate(np.where(ok, np.arange(len(t_)), -1))
    held = ~ok & (last >= 0)
    out[held] = out[last[held]]
    return out


def step_constants(model: ThermalModel) -> tuple[float, float, float, float, float]:
    """What a reading's step reads of the model: the loss's drive ``f / C``, ``1 / (R_th C)``,
    the smoothing, the reset gap and the settling time (the :class:`ThermalState`'s and the
    compiled engine's, ``cext/cmp_engine.c``)."""
    return (
        model.loss_fraction / model.capacity_j_per_k,
        1.0 / (model.resistance_k_per_w * model.capacity_j_per_k),
        model.smoothing_s,
        model.reset_gap_s,
        model.settle_s,
    )


class ThermalState:
    """One motor's thermal model, a reading at a time (equal to :func:`thermal_errors`)."""

    __slots__ = (
        "_amb_c",
        "_hat",
        "_inv_rc",
        "_loss_c",
        "_n",
        "_offset",
        "_r",
        "_reset",
        "_settle",
        "_start",
        "_sum",
        "_t",
        "_tau",
    )

    def __init__(self, model: ThermalModel) -> None:
        # the constants as the step reads them (the pipeline pushes every reading of every
        # motor: docs/performance.md)
        self._loss_c, self._inv_rc, self._tau, self._reset, self._settle = step_constants(model)
        self._start = NAN
        self._sum = 0.0
        self._n = 0
        self._offset = NAN
        self._amb_c = NAN  # the ambient's drive, T_amb / (R_th C)
        self._hat = NAN
        self._r = NAN
        self._t = NAN

    @property
    def error(self) -> float:
        """The smoothed error after the newest valid reading (K; NaN before the first)."""
        return self._r

    def restart(self) -> None:
        """The next valid reading restarts the model, as after a gap (the readings since the
        last restart may not all have been this motor's: a conflict of sources)."""
        self._t = NAN

    def push(self, t: float, voltage: float, current: float, temperature: float) -> float:
        """Take a valid reading; the smoothed error after it (K)."""
        dt = t - self._t
        if not dt <= self._reset:  # the first reading (NaN) or after a gap: a (re)start
            if self._amb_c != self._amb_c:  # NaN: no ambient yet
                self._amb_c = temperature * self._inv_rc
            self._hat, self._r = temperature, 0.0
            self._start, self._sum, self._n, self._offset = t, 0.0, 1, NAN
            self._t = t
            return 0.0
        if dt < 0.0:  # noqa: PLR1730 (a stamp before the one before: max() is a call)
            dt = 0.0
        hat = self._hat = (
            self._hat + dt * (self._loss_c * abs(voltage * current) + self._amb_c)
        ) / (1.0 + dt * self._inv_rc)
        e = temperature - hat
        offset = self._offset
        if offset == offset:  # noqa: PLR0124 (settled: not NaN)
            r = self._r
            r += dt / (self._tau + dt) * (e - offset - r)
            self._r = r
        elif t - self._start < self._settle:
            self._sum += e
            self._n += 1
            r = 0.0
        else:
            offset = self._offset = self._sum / self._n
            r = self._r = dt / (self._tau + dt) * (e - offset)
        self._t = t
        return r
