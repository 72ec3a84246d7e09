"""Throttle profiles: the type every simulator profile uses, and profiles read from PX4 logs.

A :class:`ThrottleProfile` is a uniform grid of throttle set-points, one column per motor. The
simulator's generated profiles (training, ramp, step, flight-controller-like) and the ones read
here from ``actuator_motors`` / ``actuator_outputs`` share it, so the simulator does not care
where a profile came from.

Logs hold set-points at the logger's rate (about 10 Hz in the shared logs), irregularly; they
are put on the simulator's grid (100 Hz) by zero-order hold: each grid time takes the newest
logged set-point at or before it. Set-points are piecewise constant: the flight controller
holds each command until it sends the next, and the ESC spins to what it was sent. Linear
interpolation would invent intermediate commands the ESC never received, smooth every step
(lowering ``|du|`` statistics and the spectrum above a few Hz), and look ahead to the next
sample, which the live pipeline cannot do ("newest set-point at or before", DESIGN.md).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import CompanionError
from companion.io.logs.ulog import ThrottleSeries, ThrottleSource, read_ulog

F64 = NDArray[np.float64]

# A grid is uniform if every time is within this fraction of a period of t0 + k / rate.
_GRID_TOLERANCE = 1e-3
# Longer than any flight: a span beyond it is a corrupt timestamp, not a grid to allocate.
_MAX_SPAN_S = 48 * 3600.0


class ProfileError(CompanionError, ValueError):
    """A throttle profile that breaks its invariants (uniform grid, 2-D throttle in [0, 1]),
    or times and values that cannot be resampled."""


@dataclass(frozen=True, eq=False)
class ThrottleProfile:
    """Throttle set-points on a uniform grid; arrays are read-only copies.

    Attributes:
        t: (N,) seconds, ``t[k] = t[0] + k / rate_hz``.
        throttle: (N, n_motors) in [0, 1], finite.
        rate_hz: samples per second.
        name: short identifier (``"ramp"``, ``"sample_px4_events"``, ...).
        source: where it came from, for humans (a generator and its parameters, a log file).
        metadata: anything else worth keeping (read-only).
        inflow: (N, n_motors) axial inflow through each rotor, m/s, positive in climb (the
            ``axial_speed`` of :func:`companion.sim.physics.simulate`), finite; None when the
            profile does not know it (bench profiles, logs), which the physics takes as still
            air.

    Raises:
        ProfileError: on construction, if any of the above does not hold.
    """

    t: F64
    throttle: F64
    rate_hz: float
    name: str
    source: str = ""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    inflow: F64 | None = None

    def __post_init__(self) -> None:
        rate = float(self.rate_hz)
        if not (np.isfinite(rate) and rate > 0):
            raise ProfileError(f"profile {self.name!r}: rate_hz must be positive, got {rate}")
        t = np.array(self.t, dtype=np.float64)
        u = np.array(self.throttle, dtype=np.float64)
        if t.ndim != 1 or t.size == 0:
            raise ProfileError(f"profile {self.name!r}: t must be 1-D and non-empty: {t.shape}")
        if u.ndim != 2 or u.shape[0] != t.size or u.shape[1] == 0:
            raise ProfileError(
                f"profile {self.name!r}: throttle must be (N, n_motors) with N = {t.size}, "
                f"got {u.shape}"
            )
        if not np.isfinite(t).all() or not np.isfinite(u).all():
            raise ProfileError(f"profile {self.name!r}: t and throttle must be finite")
        if u.min() < 0.0 or u.max() > 1.0:
            raise ProfileError(
                f"profile {self.name!r}: throttle must lie in [0, 1], got {u.min():g}..{u.max():g}"
            )
        ideal = t[0] + np.arange(t.size) / rate
        if np.abs(t - ideal).max() > _GRID_TOLERANCE / rate:
            raise ProfileError(f"profile {self.name!r}: t is not a uniform {rate:g} Hz grid")
        if self.inflow is not None:
            inflow = np.array(self.inflow, dtype=np.float64)
            if inflow.shape != u.shape:
                raise ProfileError(
                    f"profile {self.name!r}: inflow must have the throttle's shape {u.shape}, "
                    f"got {inflow.shape}"
                )
            if not np.isfinite(inflow).all():
                raise ProfileError(f"profile {self.name!r}: inflow must be finite")
            inflow.flags.writeable = False
            object.__setattr__(self, "inflow", inflow)
        t.flags.writeable = False
        u.flags.writeable = False
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "throttle", u)
        object.__setattr__(self, "rate_hz", rate)
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    @property
    def n_samples(self) -> int:
        return int(self.t.size)

    @property
    def n_motors(self) -> int:
        return int(self.throttle.shape[1])

    @property
    def duration_s(self) -> float:
        """Seconds covered: each of the N samples holds for one period, so N / rate_hz."""
        return self.n_samples / self.rate_hz

    def motor(self, i: int) -> F64:
        """Motor ``i``'s throttle, (N,), read-only.

        Raises:
            IndexError: ``i`` is not a motor of this profile.
        """
        if not 0 <= i < self.n_motors:
            raise IndexError(f"profile {self.name!r} has motors 0..{self.n_motors - 1}, not {i}")
        return self.throttle[:, i]

    def window(self, t_start: float | None = None, t_end: float | None = None) -> ThrottleProfile:
        """The samples with ``t_start <= t <= t_end`` (seconds; None = unbounded).

        Raises:
            ProfileError: no sample lies in the window.
        """
        keep = np.ones(self.n_samples, dtype=bool)
        if t_start is not None:
            keep &= self.t >= t_start
        if t_end is not None:
            keep &= self.t <= t_end
        if not keep.any():
            raise ProfileError(
                f"profile {self.name!r} ({self.t[0]:.3f}..{self.t[-1]:.3f} s) has no sample in "
                f"[{t_start}, {t_end}] s"
            )
        rows = np.flatnonzero(keep)
        return ThrottleProfile(
            t=self.t[rows],
            throttle=self.throttle[rows],
            rate_hz=self.rate_hz,
            name=self.name,
            source=self.source,
            metadata={
                **self.metadata,
                "window_s": (float(self.t[rows[0]]), float(self.t[rows[-1]])),
            },
            inflow=None if self.inflow is None else self.inflow[rows],
        )


def uniform_grid(t0: float, t1: float, rate_hz: float) -> F64:
    """Times ``t0 + k / rate_hz`` for k = 0, 1, ... up to and including ``t1`` (seconds).

    Raises:
        ProfileError: non-finite bounds, ``t1 < t0`` or a rate that is not positive.
    """
    if not (np.isfinite(t0) and np.isfinite(t1) and t1 >= t0):
        raise ProfileError(f"grid bounds must be finite with t1 >= t0, got {t0}, {t1}")
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ProfileError(f"rate_hz must be positive, got {rate_hz}")
    # The small slack keeps t1 itself on the grid when (t1 - t0) * rate is an integer that
    # floating point renders as n - 1e-13.
    n = int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1
    grid = t0 + np.arange(n) / rate_hz
    return grid[grid <= t1 + _GRID_TOLERANCE / rate_hz]


def zoh(t: F64, values: NDArray[Any], grid: F64) -> NDArray[Any]:
    """Zero-order hold: for each grid time, the row of ``values`` at the newest ``t`` at or
    before it (of equal times, the last row).

    Args:
        t: (N,) sample times, nondecreasing, seconds.
        values: (N, ...) one row per sample.
        grid: (M,) times to sample at, none before ``t[0]``.

    Raises:
        ProfileError: shapes disagree, ``t`` is empty or decreases, or a grid time precedes
            ``t[0]`` (there is nothing to hold there).
    """
    t = np.asarray(t, dtype=np.float64)
    values = np.asarray(values)
    grid = np.asarray(grid, dtype=np.float64)
    if t.ndim != 1 or t.size == 0 or values.shape[:1] != t.shape:
        raise ProfileError(f"need (N,) times and (N, ...) values, got {t.shape}, {values.shape}")
    if np.any(np.diff(t) < 0):
        raise ProfileError("sample times must be nondecreasing")
    if grid.size and grid.min() < t[0]:
        raise ProfileError(f"grid starts at {grid.min()} s, before the first sample at {t[0]} s")
    return values[np.searchsorted(t, grid, side="right") - 1]


def resample(
    series: ThrottleSeries, rate_hz: float = 100.0, name: str | None = None
) -> ThrottleProfile:
    """A log's throttle on a uniform grid from its first to its last sample, by :func:`zoh`.

    Times stay seconds from the log start, so the profile lines up with the log's ESC
    telemetry. ``metadata`` keeps the log's file, topic, channels, native rate, largest gap
    between samples (held across by the ZOH) and each motor's fraction of time stopped.

    Raises:
        ProfileError: ``rate_hz`` is not positive, the series is empty, or it spans more than
            48 hours (a corrupt timestamp).
    """
    if series.t.size == 0:
        raise ProfileError(f"{series.path}: {series.source} holds no samples to resample")
    if series.t[-1] - series.t[0] > _MAX_SPAN_S:
        raise ProfileError(
            f"{series.path}: {series.source} spans {series.t[-1] - series.t[0]:.0f} s, more "
            f"than any flight: a corrupt timestamp?"
        )
    grid = uniform_grid(float(series.t[0]), float(series.t[-1]), rate_hz)
    span = float(series.t[-1] - series.t[0])
    native = (series.t.size - 1) / span if span > 0 else float("nan")
    stopped = zoh(series.t, series.stopped, grid)
    return ThrottleProfile(
        t=grid,
        throttle=zoh(series.t, series.throttle, grid),
        rate_hz=rate_hz,
        name=name if name is not None else series.path.stem,
        source=f"{series.path} {series.source}[{series.instance}] channels {list(series.channels)}",
        metadata={
            "path": str(series.path),
            "topic": series.source,
            "instance": series.instance,
            "channels": list(series.channels),
            "native_rate_hz": native,
            "max_gap_s": float(np.diff(series.t).max(initial=0.0)),
            "stopped_fraction": stopped.mean(axis=0).tolist(),
        },
    )


def profile_from_ulog(
    path: str | os.PathLike[str],
    *,
    source: ThrottleSource = "auto",
    instance: int = 0,
    pwm_min: float = 1000.0,
    pwm_max: float = 2000.0,
    n_motors: int | None = None,
    rate_hz: float = 100.0,
) -> ThrottleProfile:
    """Read a PX4 log's throttle set-points and put them on a ``rate_hz`` grid.

    Arguments after ``path`` are those of
    :meth:`companion.io.logs.ulog.UlogData.motor_throttle` and :func:`resample`.

    Raises:
        LogError: the file cannot be read or lacks throttle (see ``read_ulog``).
        ValueError: bad arguments (``ProfileError`` for the rate).
    """
    log = read_ulog(path)
    series = log.motor_throttle(source, instance, pwm_min, pwm_max, n_motors)
    profile = resample(series, rate_hz)
    if series.source == "actuator_outputs":
        profile = _with_metadata(profile, pwm_min=pwm_min, pwm_max=pwm_max)
    return _with_metadata(profile, truncated=log.truncated, log_duration_s=log.duration_s)


def trim_idle(profile: ThrottleProfile, threshold: float = 0.05) -> ThrottleProfile:
    """The span from the first to the last sample where some motor's throttle exceeds
    ``threshold``: a flight without its time on the ground before take-off and after landing.

    Raises:
        ProfileError: no motor ever exceeds ``threshold``.
    """
    active = np.flatnonzero(profile.throttle.max(axis=1) > threshold)
    if active.size == 0:
        raise ProfileError(f"profile {profile.name!r}: no throttle above {threshold:g}")
    return profile.window(float(profile.t[active[0]]), float(profile.t[active[-1]]))


def _with_metadata(profile: ThrottleProfile, **extra: Any) -> ThrottleProfile:
    return ThrottleProfile(
        t=profile.t,
        throttle=profile.throttle,
        rate_hz=profile.rate_hz,
        name=profile.name,
        source=profile.source,
        metadata={**profile.metadata, **extra},
        inflow=profile.inflow,
    )
