"""Statistics of a throttle profile, to check a synthetic one against a real flight log.

The distribution (mean, spread, quantiles, time in mid-range), the roughness (mean ``|du|`` per
sample), the spectrum (Welch's PSD, summarized as the share of variance per frequency band and
the frequencies below which 50 % / 90 % of it lies) and how the motors move together (their
correlation matrix). :func:`compare_stats` lists where two profiles differ beyond tolerances.

Welch's method is written here with numpy only (scipy is not a dependency of the package).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from companion.sim.log_profiles import ProfileError, ThrottleProfile

F64 = NDArray[np.float64]
Detrend = Literal["constant", "linear"]

QUANTILES_PCT = (1.0, 5.0, 25.0, 50.0, 75.0, 95.0, 99.0)
BANDS_HZ: tuple[tuple[float, float], ...] = (
    (0.0, 0.5),
    (0.5, 2.0),
    (2.0, 5.0),
    (5.0, 10.0),
    (10.0, 20.0),
    (20.0, 50.0),
)
MID_RANGE = (0.2, 0.8)
SEGMENT_LENGTH = 1024  # 10.24 s at 100 Hz: 0.1 Hz resolution, five segments in a 31 s log
MIN_SEGMENT = 8

# Tolerances of compare_stats. Absolute, in the statistic's unit, for throttle-valued ones
# (mean, std, quantiles: throttle), shares (fraction_mid, band_fractions) and mean_correlation;
# relative (|a - b| / max(|a|, |b|)) for the scale-free ones whose size varies by orders of
# magnitude between profiles: mean |du| per sample and the 50 % / 90 % frequencies.
DEFAULT_TOLERANCES: Mapping[str, float] = {
    "mean": 0.05,
    "std": 0.04,
    "quantiles": 0.08,
    "fraction_mid": 0.10,
    "mean_abs_step_rel": 0.5,
    "band_fractions": 0.10,
    "f50_rel": 0.5,
    "f90_rel": 0.5,
    "mean_correlation": 0.15,
}
RELATIVE = frozenset({"mean_abs_step_rel", "f50_rel", "f90_rel"})


def welch_psd(
    x: NDArray[Any],
    rate_hz: float,
    segment_length: int = SEGMENT_LENGTH,
    detrend: Detrend = "constant",
) -> tuple[F64, F64]:
    """One-sided power spectral density by Welch's method.

    Segments of ``segment_length`` samples (the whole signal if it is shorter), 50 % overlap,
    each detrended (its mean, or its least-squares line, removed) and weighted by a periodic
    Hann window; the squared FFT magnitudes are averaged over segments. Scaled as a density, so
    ``psd.sum() * rate_hz / segment_length`` is the (windowed, detrended) variance of ``x``.

    Args:
        x: (N,) samples.
        rate_hz: sample rate, Hz.
        segment_length: samples per segment; frequency resolution is ``rate_hz / length``.
        detrend: ``"constant"`` or ``"linear"``, per segment.

    Returns:
        ``(freqs, psd)``: (L // 2 + 1,) in Hz, and in x's unit squared per Hz.

    Raises:
        ProfileError: ``x`` is not 1-D, not finite, or shorter than 8 samples; a bad rate,
            segment length or detrend.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or not np.isfinite(x).all():
        raise ProfileError(f"welch_psd needs a finite 1-D signal, got shape {x.shape}")
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ProfileError(f"rate_hz must be positive, got {rate_hz}")
    if segment_length < MIN_SEGMENT or x.size < MIN_SEGMENT:
        raise ProfileError(
            f"welch_psd needs at least {MIN_SEGMENT} samples per segment, got segment_length "
            f"{segment_length} and {x.size} samples"
        )
    if detrend not in ("constant", "linear"):
        raise ProfileError(f"detrend must be constant or linear, got {detrend!r}")
    n = min(segment_length, x.size)
    starts = np.arange(0, x.size - n + 1, n // 2)
    segments = x[starts[:, None] + np.arange(n)[None, :]]
    if detrend == "constant":
        segments = segments - segments.mean(axis=1, keepdims=True)
    else:
        k = np.arange(n, dtype=np.float64)
        design = np.stack([np.ones(n), k - k.mean()], axis=1)
        coef, *_ = np.linalg.lstsq(design, segments.T, rcond=None)
        segments = segments - (design @ coef).T
    # The periodic Hann window (not np.hanning's symmetric one) is the spectral-analysis
    # convention: with 50 % overlap its shifted copies sum to a constant.
    window = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)
    spectrum = np.abs(np.fft.rfft(segments * window, axis=1)) ** 2
    psd = spectrum.mean(axis=0) / (rate_hz * float(np.sum(window**2)))
    # One-sided: fold negative frequencies in, except DC and (for even n) Nyquist, which
    # have no mirror image.
    psd[1:] *= 2.0
    if n % 2 == 0:
        psd[-1] /= 2.0
    freqs: F64 = np.fft.rfftfreq(n, d=1.0 / rate_hz).astype(np.float64)
    return freqs, psd


@dataclass(frozen=True, eq=False)
class ThrottleStats:
    """Statistics of one profile. Throttle statistics pool every sample of every motor; the
    spectrum is the mean of the motors' spectra.

    Attributes:
        name: the profile's name.
        rate_hz, n_samples, n_motors, duration_s: of the profile.
        mean, std: throttle.
        quantiles: percent (1, 5, 25, 50, 75, 95, 99) -> throttle.
        fraction_mid: share of samples with throttle in [0.2, 0.8].
        mean_abs_step: mean ``|u[k+1] - u[k]|``, throttle per sample (depends on the rate).
        freqs, psd: Welch's PSD (see :func:`welch_psd`), Hz and throttle^2/Hz.
        psd_variance: the PSD's integral, the detrended variance it spreads over frequency.
        band_fractions: (lo, hi) Hz -> share of ``psd_variance`` with lo <= f < hi (the top
            band includes its upper edge); NaN when the throttle does not vary.
        f50_hz, f90_hz: lowest frequency bin where the cumulative share reaches 50 % / 90 %.
        motor_mean: per motor mean throttle.
        correlation: (n_motors, n_motors) Pearson correlation of the motors' throttle; NaN
            rows and columns for a motor whose throttle is constant.
        mean_correlation: mean of the finite off-diagonal correlations (NaN if none).
        segment_length: the Welch segment length used, samples.
    """

    name: str
    rate_hz: float
    n_samples: int
    n_motors: int
    duration_s: float
    mean: float
    std: float
    quantiles: Mapping[float, float]
    fraction_mid: float
    mean_abs_step: float
    freqs: F64
    psd: F64
    psd_variance: float
    band_fractions: Mapping[tuple[float, float], float]
    f50_hz: float
    f90_hz: float
    motor_mean: tuple[float, ...]
    correlation: F64
    mean_correlation: float
    segment_length: int

    def scalars(self) -> dict[str, float]:
        """Every compared statistic by name (``q5``, ``band_0.5-2Hz``, ...), for tables."""
        out = {"mean": self.mean, "std": self.std}
        out |= {f"q{q:g}": v for q, v in self.quantiles.items()}
        out |= {"fraction_mid": self.fraction_mid, "mean_abs_step": self.mean_abs_step}
        out |= {f"band_{lo:g}-{hi:g}Hz": v for (lo, hi), v in self.band_fractions.items()}
        out |= {"f50_hz": self.f50_hz, "f90_hz": self.f90_hz}
        out["mean_correlation"] = self.mean_correlation
        return out

    def summary(self) -> str:
        """Human-readable, one statistic per line."""
        head = (
            f"{self.name}: {self.n_motors} motors, {self.n_samples} samples at "
            f"{self.rate_hz:g} Hz ({self.duration_s:.2f} s), Welch segment {self.segment_length}"
        )
        lines = [head] + [f"  {key:<18} {value:.4g}" for key, value in self.scalars().items()]
        lines.append(f"  motor_mean         {', '.join(f'{m:.4f}' for m in self.motor_mean)}")
        return "\n".join(lines)


def throttle_statistics(
    profile: ThrottleProfile,
    segment_length: int = SEGMENT_LENGTH,
    bands: Sequence[tuple[float, float]] = BANDS_HZ,
    detrend: Detrend = "constant",
) -> ThrottleStats:
    """The statistics of ``profile`` (see :class:`ThrottleStats`).

    Raises:
        ProfileError: the profile is shorter than 8 samples, or bad Welch arguments.
    """
    u = profile.throttle
    # A motor whose throttle never changes has no spectrum; its detrended samples are
    # rounding residue (1e-17), whose spectrum would otherwise fill the bands with noise.
    varies = np.ptp(u, axis=0) > 0
    freqs: F64 = np.zeros(0)
    spectra = []
    for i in range(profile.n_motors):
        freqs, psd_i = welch_psd(u[:, i], profile.rate_hz, segment_length, detrend)
        spectra.append(psd_i if varies[i] else np.zeros_like(psd_i))
    psd: F64 = np.mean(spectra, axis=0)
    df = float(freqs[1] - freqs[0])
    power = psd * df
    total = float(power.sum())
    band_fractions: dict[tuple[float, float], float] = {}
    for k, (lo, hi) in enumerate(bands):
        top = k == len(bands) - 1
        in_band = (freqs >= lo) & ((freqs <= hi) if top else (freqs < hi))
        band_fractions[(float(lo), float(hi))] = (
            float(power[in_band].sum()) / total if total > 0 else math.nan
        )
    corr = _correlation(u, varies)
    off_diagonal = corr[~np.eye(profile.n_motors, dtype=bool)]
    finite = off_diagonal[np.isfinite(off_diagonal)]
    pooled = u.ravel()
    return ThrottleStats(
        name=profile.name,
        rate_hz=profile.rate_hz,
        n_samples=profile.n_samples,
        n_motors=profile.n_motors,
        duration_s=profile.duration_s,
        mean=float(pooled.mean()),
        std=float(pooled.std()),
        quantiles=dict(
            zip(QUANTILES_PCT, np.percentile(pooled, QUANTILES_PCT).tolist(), strict=True)
        ),
        fraction_mid=float(np.mean((pooled >= MID_RANGE[0]) & (pooled <= MID_RANGE[1]))),
        mean_abs_step=float(np.abs(np.diff(u, axis=0)).mean()) if profile.n_samples > 1 else 0.0,
        freqs=freqs,
        psd=psd,
        psd_variance=total,
        band_fractions=band_fractions,
        f50_hz=_share_frequency(freqs, power, 0.5),
        f90_hz=_share_frequency(freqs, power, 0.9),
        motor_mean=tuple(u.mean(axis=0).tolist()),
        correlation=corr,
        mean_correlation=float(finite.mean()) if finite.size else math.nan,
        segment_length=min(segment_length, profile.n_samples),
    )


def compare_stats(
    a: ThrottleStats, b: ThrottleStats, tolerances: Mapping[str, float] | None = None
) -> list[str]:
    """Where ``a`` and ``b`` differ by more than the tolerances, one line each.

    Args:
        a, b: the statistics to compare (e.g. synthetic, then the real log).
        tolerances: tolerances by group, over :data:`DEFAULT_TOLERANCES` (same keys and
            meaning, absolute or ``*_rel`` relative; ``quantiles`` and ``band_fractions`` apply
            to each of their entries). ``math.inf`` skips a group. Two NaNs agree; NaN against
            a number is a difference.

    Returns:
        Human-readable differences, empty when the profiles agree.

    Raises:
        ValueError: a tolerance key that is not one of :data:`DEFAULT_TOLERANCES`, or a
            negative or NaN tolerance.
    """
    given = dict(tolerances or {})
    unknown = sorted(set(given) - set(DEFAULT_TOLERANCES))
    if unknown:
        raise ValueError(f"unknown tolerance keys {unknown}; known: {sorted(DEFAULT_TOLERANCES)}")
    tol = {**DEFAULT_TOLERANCES, **given}
    bad = sorted(k for k, v in tol.items() if not v >= 0)
    if bad:
        raise ValueError(f"tolerances must be >= 0: {bad}")
    out: list[str] = []

    def check(key: str, group: str, va: float, vb: float) -> None:
        if tol[group] == math.inf or (math.isnan(va) and math.isnan(vb)):
            return
        diff = abs(va - vb)
        what = "|diff|"
        if group in RELATIVE:
            scale = max(abs(va), abs(vb))
            diff = diff / scale if scale > 0 else 0.0
            what = "relative diff"
        if math.isnan(diff) or diff > tol[group]:
            out.append(
                f"{key}: {a.name} {va:.4g} vs {b.name} {vb:.4g} ({what} {diff:.3g} > "
                f"{tol[group]:.3g})"
            )

    check("mean", "mean", a.mean, b.mean)
    check("std", "std", a.std, b.std)
    for q in sorted(set(a.quantiles) & set(b.quantiles)):
        check(f"q{q:g}", "quantiles", a.quantiles[q], b.quantiles[q])
    check("fraction_mid", "fraction_mid", a.fraction_mid, b.fraction_mid)
    if tol["mean_abs_step_rel"] != math.inf:
        if a.rate_hz == b.rate_hz:
            check("mean_abs_step", "mean_abs_step_rel", a.mean_abs_step, b.mean_abs_step)
        else:
            out.append(
                f"mean_abs_step: not comparable, it is per sample and the rates differ "
                f"({a.rate_hz:g} vs {b.rate_hz:g} Hz)"
            )
    if set(a.band_fractions) != set(b.band_fractions):
        out.append("band_fractions: the two use different bands; not compared")
    else:
        for lo, hi in a.band_fractions:
            va, vb = a.band_fractions[(lo, hi)], b.band_fractions[(lo, hi)]
            check(f"band {lo:g}-{hi:g} Hz", "band_fractions", va, vb)
    check("f50_hz", "f50_rel", a.f50_hz, b.f50_hz)
    check("f90_hz", "f90_rel", a.f90_hz, b.f90_hz)
    check("mean_correlation", "mean_correlation", a.mean_correlation, b.mean_correlation)
    return out


def _correlation(u: F64, varies: NDArray[np.bool_]) -> F64:
    """Pearson correlation of the columns of ``u``; NaN where a column does not vary
    (np.corrcoef would warn and divide by zero, or by rounding residue, there)."""
    centered = u - u.mean(axis=0)
    std = np.sqrt((centered**2).mean(axis=0))
    ok = varies & (std > 0)
    corr = np.full((u.shape[1], u.shape[1]), np.nan)
    if ok.any():
        c = centered[:, ok] / std[ok]
        sub = np.clip((c.T @ c) / u.shape[0], -1.0, 1.0)
        np.fill_diagonal(sub, 1.0)
        corr[np.ix_(ok, ok)] = sub
    return corr


def _share_frequency(freqs: F64, power: F64, share: float) -> float:
    """Lowest bin frequency where the cumulative share of ``power`` reaches ``share``."""
    total = float(power.sum())
    if not total > 0:
        return math.nan
    cumulative = np.cumsum(power) / total
    return float(freqs[int(np.argmax(cumulative >= share - 1e-12))])
