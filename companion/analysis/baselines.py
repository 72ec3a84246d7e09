"""The detectors ours is compared with (``companion evaluate detection``).

- The thesis' plain threshold: the per-sample one-step E_P, unsmoothed, one sample over the
  threshold is a fault (thesis 5.4: "fault diagnosis can be performed by simple
  thresholding"), its threshold set from healthy data at the same target rate as ours.
- A static model: rpm and power as a polynomial in throttle and voltage, fitted on healthy
  data, with our detector (smoothing, common-mode removal, confirmation, calibration): what is
  left when the recurrent model's dynamics are taken away.
- PX4's motor-failure check (FailureDetector, v1.14 era): under-current, ``|u| > FD_ACT_MOT_THR``
  (0.2) and ``current < |u| * FD_ACT_MOT_C2T`` (2.0 A per unit of normalized thrust in PX4's
  code) for ``FD_ACT_MOT_TOUT`` (100 ms). With PX4's defaults, and tuned to this airframe
  (C2T at half the healthy current per unit throttle), which is what a careful integrator
  would do.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from companion.detect.arrays import MotorArrays
from companion.detect.config import Channel, DetectorConfig

F64 = NDArray[np.float64]

THESIS_CHANNELS = (Channel("one_step", "power", n_filt=1, signed=False),)
STATIC_CHANNELS = (
    Channel("free_run", "power", n_filt=20, signed=True, common_mode=True),
    Channel("free_run", "rpm", n_filt=20, signed=True, common_mode=True),
)


def thesis_config(base: DetectorConfig) -> DetectorConfig:
    """The thesis' plain threshold on unsmoothed E_P: no smoothing, no confirmation."""
    return replace(base, channels=THESIS_CHANNELS, confirm_samples=1)


def static_config(base: DetectorConfig) -> DetectorConfig:
    """Our detector's smoothing and confirmation on the static model's errors."""
    return replace(base, channels=STATIC_CHANNELS)


def _features(u: F64, v: F64) -> F64:
    """Cubic polynomial terms in throttle and voltage."""
    return np.column_stack(
        [np.ones_like(u), u, v, u * u, u * v, v * v, u**3, u * u * v, u * v * v, v**3]
    )


@dataclass(slots=True)
class StaticModel:
    """rpm and power (W) as cubic polynomials in throttle and voltage, by least squares.

    Accumulate normal equations motor by motor (:meth:`add`), then :meth:`solve`.
    """

    xtx: F64
    xty: F64
    v_center: float = 15.5
    coef: F64 | None = None

    @classmethod
    def empty(cls) -> StaticModel:
        return cls(np.zeros((10, 10)), np.zeros((10, 2)))

    def add(self, m: MotorArrays, use: NDArray[np.bool_]) -> None:
        """Add the samples ``use`` (healthy, above idle, valid) of one motor."""
        u, v = m.throttle[use], m.measured[use, 1] - self.v_center
        x = _features(u, v)
        y = np.column_stack([m.measured[use, 0], m.measured[use, 1] * m.measured[use, 2]])
        self.xtx += x.T @ x
        self.xty += x.T @ y

    def merge(self, other: StaticModel) -> None:
        self.xtx += other.xtx
        self.xty += other.xty

    def solve(self) -> None:
        scale = np.sqrt(np.maximum(np.diag(self.xtx), 1e-12))
        a = self.xtx / np.outer(scale, scale)
        self.coef = (
            np.linalg.solve(a + 1e-9 * np.eye(10), self.xty / scale[:, None]) / scale[:, None]
        )

    def predict(self, m: MotorArrays) -> NDArray[np.float32]:
        """(N, 4) in the predictor's layout: rpm, the measured voltage, current = P / V, and
        the measured temperature (the static model says nothing about it)."""
        if self.coef is None:
            raise RuntimeError("StaticModel.predict before solve")
        v = m.measured[:, 1]
        y = _features(m.throttle, v - self.v_center) @ self.coef
        with np.errstate(invalid="ignore", divide="ignore"):
            current = y[:, 1] / v
        out = np.column_stack([y[:, 0], v, current, m.measured[:, 3]])
        return out.astype(np.float32)


@dataclass(frozen=True, slots=True)
class Px4Check:
    """PX4's under-current motor-failure check; parameters as PX4 names them."""

    thr: float = 0.2
    """FD_ACT_MOT_THR: normalized thrust above which the check runs."""
    c2t: float = 2.0
    """FD_ACT_MOT_C2T: expected current per unit of normalized thrust (A)."""
    tout_s: float = 0.1
    """FD_ACT_MOT_TOUT: how long the condition must hold (s)."""

    def fault_index(self, m: MotorArrays) -> int:
        """The sample where PX4 would declare the motor failed, or -1."""
        u = np.abs(m.throttle)
        current = m.measured[:, 2]
        with np.errstate(invalid="ignore"):
            cond = (u > self.thr) & (current < u * self.c2t)
        if not cond.any():
            return -1
        idx = np.arange(len(cond))
        start = np.where(cond & ~np.r_[False, cond[:-1]], idx, -1)
        run_start = np.maximum.accumulate(start)
        held = cond & (m.t - m.t[np.maximum(run_start, 0)] >= self.tout_s)
        hits = np.flatnonzero(held)
        return int(hits[0]) if hits.size else -1


def tuned_c2t(current_per_throttle: F64) -> float:
    """Half the healthy median current per unit throttle: an integrator's tuning that flags a
    motor drawing less than half of what it should."""
    return 0.5 * float(np.median(current_per_throttle))
