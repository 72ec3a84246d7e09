"""A synthetic flight's throttle against a real PX4 log's, on what the log can tell."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from companion.sim.log_profiles import (
    ThrottleProfile,
    profile_from_ulog,
    trim_idle,
    uniform_grid,
    zoh,
)
from companion.sim.profile_stats import (
    DEFAULT_TOLERANCES,
    RELATIVE,
    ThrottleStats,
    compare_stats,
    throttle_statistics,
)

LOG_RATE_HZ = 10.0
"""The shared PX4 logs' actuator_motors rate (Hz): what |du| can be compared at."""
BANDS_BELOW_5HZ: tuple[tuple[float, float], ...] = ((0.0, 0.5), (0.5, 2.0), (2.0, 5.0))
"""The bands compared: a 10 Hz log's zero-order hold has no real content at or above 5 Hz
(its Nyquist frequency); its 100 Hz spectrum there is the hold's staircase."""

SITL_TOLERANCES: Mapping[str, float] = {
    "mean": 0.05,
    "std": 0.04,
    "quantiles": 0.08,
    "fraction_mid": 0.10,
    "band_fractions": 0.10,
    "f50_rel": math.inf,
    "f90_rel": 0.5,
    "mean_abs_step_rel": 0.5,
    "mean_correlation": 0.05,
}
"""Tolerances of :func:`compare_with_log`, fixed before the model was run against the log.

- ``mean`` 0.05, ``std`` 0.04, ``quantiles`` 0.08 (throttle), ``fraction_mid`` 0.10:
  :data:`~companion.sim.profile_stats.DEFAULT_TOLERANCES`. The physical scale is the hover
  throttle's spread: it goes as about 1/V over a 4S pack (16.8 to 14.8 V: +-6 %, +-0.03) and
  differs between airframes and props (PX4's SITL x500 hovers near 0.49, the physics' X500
  at 0.46), so two honest simulations of one mission can differ by ~0.05 in level and a
  little more in a quantile.
- ``band_fractions`` 0.10 (share of variance), bands below 5 Hz only (see
  :data:`BANDS_BELOW_5HZ`): a tenth of the variance moving between bands is a visible
  change of character (e.g. manoeuvres against hover), smaller shifts are within what two
  flights of one mission differ by.
- ``f50_rel`` not compared: in a 12 s flight half the variance lies in the first bin or two
  of any Welch spectrum (0.17-0.2 Hz bins with :func:`flight_segment_length`, 0.1 Hz with
  1024 samples), so one bin either way is a 50-100 % relative change that says nothing (the
  0-0.5 Hz band covers it). ``f90_rel`` 0.5 (a factor of 2): a gentle flight keeps 90 % of
  its variance below 1 Hz, a dynamic one reaches several Hz.
- ``mean_abs_step_rel`` 0.5 (a factor of 2), at the log's 10 Hz (both decimated by zero-order
  hold): at 100 Hz the log's |du| is the hold's staircase (nine zero steps and one jump per
  0.1 s). A factor of 2 separates a gentle flight from a manoeuvring one; a 12 s flight's
  |du| is dominated by a few ramps (spool-up, landing), so it cannot be asked for more.
- ``mean_correlation`` 0.05, tighter than the default 0.15: with the log's collective spread
  (std 0.12), a cross-motor correlation of 0.95 is a differential (attitude) throttle of
  about 0.03 rms, the difference between calm air (SITL: 0.999) and a gusty day.
"""


def flight_segment_length(n_samples: int) -> int:
    """Welch segment length for a short flight record: half of it, so that three
    half-overlapping segments tile the whole record.

    The statistics' default (1024 samples) is made for long logs. On a 12 s flight it is one
    segment: a single periodogram (each bin as uncertain as its value) that covers the first
    10.24 s only, so a flight 2 s longer or shorter puts its landing inside or outside the
    spectrum. Three averaged segments over every sample, with 0.17-0.2 Hz bins (three in the
    0-0.5 Hz band), are the least averaging that keeps the lowest band resolved.
    """
    return max(n_samples // 2, 8)


@dataclass(frozen=True, eq=False)
class LogComparison:
    """The outcome of :func:`compare_with_log`.

    Attributes:
        synthetic, log: statistics of the in-flight parts at the profiles' rate (100 Hz).
        synthetic_log_rate, log_log_rate: the same decimated to :data:`LOG_RATE_HZ`.
        differences: :func:`~companion.sim.profile_stats.compare_stats` lines, empty = pass.
        rows: (statistic, synthetic, log, tolerance, kind "abs"/"rel"/"skip", passed).
        tolerances: the tolerances used.
    """

    synthetic: ThrottleStats
    log: ThrottleStats
    synthetic_log_rate: ThrottleStats
    log_log_rate: ThrottleStats
    differences: list[str]
    rows: list[tuple[str, float, float, float, str, bool]]
    tolerances: Mapping[str, float]

    @property
    def passed(self) -> bool:
        return not self.differences

    def table(self) -> str:
        """A Markdown table of every statistic compared."""
        lines = [
            "| statistic | synthetic | log | tolerance | pass |",
            "| --- | ---: | ---: | ---: | :---: |",
        ]
        for key, a, b, tol, kind, ok in self.rows:
            tol_s = (
                "not compared"
                if kind == "skip"
                else (f"{tol:g} rel" if kind == "rel" else f"{tol:g}")
            )
            mark = "-" if kind == "skip" else ("yes" if ok else "**no**")
            lines.append(f"| {key} | {a:.4g} | {b:.4g} | {tol_s} | {mark} |")
        return "\n".join(lines)


def decimate(profile: ThrottleProfile, rate_hz: float = LOG_RATE_HZ) -> ThrottleProfile:
    """``profile`` at ``rate_hz`` by zero-order hold (each new sample is the newest old one at
    or before it), as PX4's logger samples a topic."""
    grid = uniform_grid(float(profile.t[0]), float(profile.t[-1]), rate_hz)
    return ThrottleProfile(
        t=grid,
        throttle=zoh(profile.t, profile.throttle, grid),
        rate_hz=rate_hz,
        name=profile.name,
        source=f"{profile.source}, zero-order hold at {rate_hz:g} Hz",
        metadata=dict(profile.metadata),
    )


def compare_with_log(
    profile: ThrottleProfile,
    log_path: str | Path,
    *,
    tolerances: Mapping[str, float] | None = None,
    idle_threshold: float = 0.05,
) -> LogComparison:
    """Compare a synthetic profile's flight with a real log's, on what the log can tell.

    Both are cut to their flight by :func:`~companion.sim.log_profiles.trim_idle` (first to
    last sample with a motor above ``idle_threshold``). At the profiles' 100 Hz: mean, std,
    quantiles, time in [0.2, 0.8], the spectrum's bands below 5 Hz and f90, and the mean
    cross-motor correlation. At :data:`LOG_RATE_HZ`, after a zero-order-hold decimation of
    both: the mean ``|du|`` per sample. Welch segments: :func:`flight_segment_length` of each
    record. Tolerances: :data:`SITL_TOLERANCES`, or those given.

    Args:
        profile: the synthetic profile (same number of motors as the log).
        log_path: a PX4 ULog.
        tolerances: over :data:`SITL_TOLERANCES` (keys of ``DEFAULT_TOLERANCES``).
        idle_threshold: throttle below which a motor idles (on the ground).

    Raises:
        LogError: the log cannot be read; ProfileError: nothing above the threshold.
        ValueError: the motor counts differ, or an unknown tolerance key.
    """
    tol = {**SITL_TOLERANCES, **dict(tolerances or {})}
    log_profile = profile_from_ulog(log_path)
    if log_profile.n_motors != profile.n_motors:
        raise ValueError(
            f"the log has {log_profile.n_motors} motors, the profile {profile.n_motors}"
        )
    syn = trim_idle(profile, idle_threshold)
    real = trim_idle(log_profile, idle_threshold)
    s_syn, s_log, d_syn, d_log = (
        throttle_statistics(
            p, segment_length=flight_segment_length(p.n_samples), bands=BANDS_BELOW_5HZ
        )
        for p in (syn, real, decimate(syn), decimate(real))
    )
    at_rate = {**tol, "mean_abs_step_rel": math.inf}
    only_step = dict.fromkeys(DEFAULT_TOLERANCES, math.inf) | {
        "mean_abs_step_rel": tol["mean_abs_step_rel"]
    }
    differences = compare_stats(s_syn, s_log, at_rate) + compare_stats(d_syn, d_log, only_step)

    rows: list[tuple[str, float, float, float, str, bool]] = []

    def row(key: str, group: str, a: float, b: float) -> None:
        t_ = tol[group]
        if t_ == math.inf:
            rows.append((key, a, b, t_, "skip", True))
            return
        diff = abs(a - b)
        kind = "abs"
        if group in RELATIVE:
            scale = max(abs(a), abs(b))
            diff = diff / scale if scale > 0 else 0.0
            kind = "rel"
        rows.append((key, a, b, t_, kind, bool(diff <= t_)))

    row("mean", "mean", s_syn.mean, s_log.mean)
    row("std", "std", s_syn.std, s_log.std)
    for qq in sorted(s_log.quantiles):
        row(f"q{qq:g}", "quantiles", s_syn.quantiles[qq], s_log.quantiles[qq])
    row("fraction_mid", "fraction_mid", s_syn.fraction_mid, s_log.fraction_mid)
    for band in BANDS_BELOW_5HZ:
        row(
            f"band {band[0]:g}-{band[1]:g} Hz",
            "band_fractions",
            s_syn.band_fractions[band],
            s_log.band_fractions[band],
        )
    row("f50_hz", "f50_rel", s_syn.f50_hz, s_log.f50_hz)
    row("f90_hz", "f90_rel", s_syn.f90_hz, s_log.f90_hz)
    row(
        f"mean |du| at {LOG_RATE_HZ:g} Hz",
        "mean_abs_step_rel",
        d_syn.mean_abs_step,
        d_log.mean_abs_step,
    )
    row("mean_correlation", "mean_correlation", s_syn.mean_correlation, s_log.mean_correlation)
    return LogComparison(
        synthetic=s_syn,
        log=s_log,
        synthetic_log_rate=d_syn,
        log_log_rate=d_log,
        differences=differences,
        rows=rows,
        tolerances=tol,
    )


__all__ = [
    "BANDS_BELOW_5HZ",
    "LOG_RATE_HZ",
    "SITL_TOLERANCES",
    "LogComparison",
    "compare_with_log",
    "decimate",
    "flight_segment_length",
]
