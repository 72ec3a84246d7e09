"""Throttle profiles (type, zero-order-hold resampling, profiles from PX4 logs) and their
statistics (Welch's PSD against known signals, distribution, correlation, comparison)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from companion.io.logs.ulog import ThrottleSeries
from companion.sim.log_profiles import (
    ProfileError,
    ThrottleProfile,
    profile_from_ulog,
    resample,
    trim_idle,
    uniform_grid,
    zoh,
)
from companion.sim.profile_stats import (
    DEFAULT_TOLERANCES,
    compare_stats,
    throttle_statistics,
    welch_psd,
)

EVENTS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ulog"
EVENTS_LOG = EVENTS / "sample_px4_events.ulg"


def events_log() -> Path:
    if not EVENTS_LOG.is_file():
        pytest.skip(f"{EVENTS_LOG} is absent (CI lays shared/ beside the clone)")
    return EVENTS_LOG


def profile(u: np.ndarray, rate_hz: float = 100.0, name: str = "p") -> ThrottleProfile:
    u = np.asarray(u, dtype=np.float64)
    u2 = u[:, None] if u.ndim == 1 else u
    return ThrottleProfile(np.arange(u2.shape[0]) / rate_hz, u2, rate_hz, name)


# -- ThrottleProfile -------------------------------------------------------------------------


def test_profile_basics() -> None:
    u = np.linspace(0.0, 1.0, 200).reshape(100, 2)
    p = ThrottleProfile(1.5 + np.arange(100) / 50.0, u, 50.0, "ramp", "test", {"k": 1})
    assert (p.n_samples, p.n_motors, p.duration_s) == (100, 2, 2.0)
    np.testing.assert_array_equal(p.motor(1), u[:, 1])
    assert not p.t.flags.writeable
    assert not p.throttle.flags.writeable
    with pytest.raises(TypeError):
        p.metadata["k"] = 2  # type: ignore[index]
    with pytest.raises(IndexError):
        p.motor(2)
    w = p.window(1.6, 1.7)
    np.testing.assert_allclose(w.t, [1.6, 1.62, 1.64, 1.66, 1.68, 1.7])
    with pytest.raises(ProfileError, match="no sample"):
        p.window(10.0)


@pytest.mark.parametrize(
    ("t", "u", "rate", "match"),
    [
        (np.arange(4) / 100, np.zeros(4), 100.0, "throttle must be"),
        (np.arange(4) / 100, np.zeros((3, 1)), 100.0, "throttle must be"),
        (np.arange(4) / 100, np.zeros((4, 0)), 100.0, "throttle must be"),
        (np.zeros(0), np.zeros((0, 1)), 100.0, "non-empty"),
        (np.arange(4) / 100, np.full((4, 1), 1.5), 100.0, r"\[0, 1\]"),
        (np.arange(4) / 100, np.full((4, 1), np.nan), 100.0, "finite"),
        (np.array([0.0, 0.01, 0.03, 0.04]), np.zeros((4, 1)), 100.0, "uniform"),
        (np.arange(4) / 100, np.zeros((4, 1)), 0.0, "rate_hz"),
    ],
)
def test_profile_invariants(t: np.ndarray, u: np.ndarray, rate: float, match: str) -> None:
    with pytest.raises(ProfileError, match=match):
        ThrottleProfile(t, u, rate, "bad")


# -- zero-order hold -------------------------------------------------------------------------

sample_times = hnp.arrays(
    np.float64,
    st.integers(1, 40),
    elements=st.floats(0.0, 5.0, allow_nan=False),
).map(np.sort)


@settings(max_examples=200, deadline=None)
@given(t=sample_times, rate=st.sampled_from([10.0, 50.0, 100.0, 333.0]), seed=st.integers(0, 99))
def test_zoh_holds_the_newest_sample_at_or_before(t: np.ndarray, rate: float, seed: int) -> None:
    values = np.random.default_rng(seed).random((t.size, 3))
    grid = uniform_grid(float(t[0]), float(t[-1]), rate)
    assert grid[0] == t[0]
    assert grid[-1] <= t[-1] + 1e-9
    assert t[-1] - grid[-1] < 1.0 / rate
    np.testing.assert_allclose(np.diff(grid), 1.0 / rate, rtol=0, atol=1e-9)
    held = zoh(t, values, grid)
    for k, g in enumerate(grid):
        newest = int(np.flatnonzero(t <= g)[-1])  # of equal times, the last row
        np.testing.assert_array_equal(held[k], values[newest])


def test_zoh_rejects_what_cannot_be_held() -> None:
    with pytest.raises(ProfileError, match="nondecreasing"):
        zoh(np.array([0.0, 2.0, 1.0]), np.zeros(3), np.array([2.5]))
    with pytest.raises(ProfileError, match="before the first sample"):
        zoh(np.array([1.0, 2.0]), np.zeros(2), np.array([0.5]))
    with pytest.raises(ProfileError, match="values"):
        zoh(np.array([1.0, 2.0]), np.zeros(3), np.array([1.5]))
    with pytest.raises(ProfileError, match="t1 >= t0"):
        uniform_grid(1.0, 0.0, 100.0)


def test_resample_series_is_a_staircase() -> None:
    series = ThrottleSeries(
        t=np.array([0.05, 0.15, 0.25]),
        throttle=np.array([[0.1, 0.9], [0.4, 0.6], [0.7, 0.3]]),
        stopped=np.array([[True, False], [False, False], [False, False]]),
        source="actuator_motors",
        instance=0,
        channels=(0, 1),
        path=Path("x.ulg"),
    )
    p = resample(series, 100.0)
    assert p.name == "x"
    np.testing.assert_allclose(p.t, 0.05 + np.arange(21) / 100.0)
    np.testing.assert_array_equal(p.motor(0), [0.1] * 10 + [0.4] * 10 + [0.7])
    assert p.metadata["stopped_fraction"] == pytest.approx([10 / 21, 0.0])
    assert p.metadata["native_rate_hz"] == pytest.approx(10.0)
    assert p.metadata["max_gap_s"] == pytest.approx(0.1)


# -- profiles from the real log --------------------------------------------------------------


def test_profile_from_the_events_log() -> None:
    p = profile_from_ulog(events_log())
    assert p.rate_hz == 100.0
    assert (p.n_samples, p.n_motors) == (3111, 4)
    assert p.t[0] == pytest.approx(0.008)
    assert p.metadata["topic"] == "actuator_motors"
    assert p.metadata["native_rate_hz"] == pytest.approx(10.0, rel=0.01)
    assert p.throttle.max() == pytest.approx(0.5555, abs=1e-4)
    flight = trim_idle(p)
    assert flight.t[0] == pytest.approx(16.3, abs=0.1)
    assert flight.t[-1] == pytest.approx(28.2, abs=0.1)
    pwm = profile_from_ulog(events_log(), source="actuator_outputs", rate_hz=50.0)
    assert pwm.metadata["pwm_min"] == 1000.0
    assert pwm.n_samples == 1556
    with pytest.raises(ProfileError, match="no throttle above"):
        trim_idle(p, threshold=0.9)


def test_events_log_statistics() -> None:
    # The numbers the simulator's flight-controller-like profiles are to match (in flight).
    s = throttle_statistics(trim_idle(profile_from_ulog(events_log())))
    assert s.n_motors == 4
    assert s.mean == pytest.approx(0.416, abs=0.005)
    assert s.quantiles[50.0] == pytest.approx(0.475, abs=0.005)
    assert s.fraction_mid == pytest.approx(0.89, abs=0.01)
    assert s.mean_correlation > 0.99
    assert sum(s.band_fractions.values()) == pytest.approx(1.0)
    assert s.band_fractions[(0.0, 0.5)] + s.band_fractions[(0.5, 2.0)] > 0.95


# -- Welch's PSD -----------------------------------------------------------------------------


@pytest.mark.parametrize("detrend", ["constant", "linear"])
def test_welch_sine_peak_and_parseval(detrend: str) -> None:
    rate, n, amplitude, f0 = 100.0, 8192, 0.3, 12.5  # f0 on a bin of a 1024 segment
    t = np.arange(n) / rate
    x = 0.5 + amplitude * np.sin(2 * np.pi * f0 * t)
    freqs, psd = welch_psd(x, rate, 1024, detrend)  # type: ignore[arg-type]
    df = freqs[1] - freqs[0]
    assert df == pytest.approx(rate / 1024)
    assert freqs[-1] == pytest.approx(rate / 2)
    assert freqs[np.argmax(psd)] == pytest.approx(f0)
    assert psd.sum() * df == pytest.approx(amplitude**2 / 2, rel=1e-3)
    near = np.abs(freqs - f0) <= 2 * df  # the Hann main lobe holds nearly all of it
    assert psd[near].sum() / psd.sum() > 0.999


def test_welch_white_noise_is_flat_with_its_variance() -> None:
    rate, sigma = 100.0, 0.05
    x = np.random.default_rng(1).normal(0.4, sigma, 50_000)
    freqs, psd = welch_psd(x, rate, 256)
    df = freqs[1] - freqs[0]
    assert psd.sum() * df == pytest.approx(sigma**2, rel=0.03)
    inner = psd[2:-2]  # one-sided white density is 2 sigma^2 / rate
    assert inner.mean() == pytest.approx(2 * sigma**2 / rate, rel=0.03)
    assert inner.std() / inner.mean() < 0.15


def test_welch_linear_detrend_removes_a_ramp() -> None:
    x = np.linspace(0.0, 1.0, 4096)
    _, psd_linear = welch_psd(x, 100.0, 512, "linear")
    _, psd_constant = welch_psd(x, 100.0, 512, "constant")
    assert psd_linear.max() < 1e-20
    assert psd_constant.max() > 1e-4


def test_welch_short_signals() -> None:
    freqs, _ = welch_psd(np.arange(100.0), 100.0, 1024)  # one segment of the whole signal
    assert freqs.size == 51
    with pytest.raises(ProfileError, match="at least 8"):
        welch_psd(np.zeros(5), 100.0)
    with pytest.raises(ProfileError, match="finite"):
        welch_psd(np.array([0.0, np.nan] * 10), 100.0)


# -- statistics ------------------------------------------------------------------------------


def test_statistics_of_a_ramp() -> None:
    n = 1001
    ramp = np.linspace(0.0, 1.0, n)
    s = throttle_statistics(profile(np.stack([ramp, ramp, 1.0 - ramp], axis=1)))
    assert s.mean == pytest.approx(0.5)
    assert s.std == pytest.approx(1 / math.sqrt(12), rel=1e-2)
    assert s.quantiles[25.0] == pytest.approx(0.25, abs=1e-3)
    assert s.quantiles[99.0] == pytest.approx(0.99, abs=1e-3)
    assert s.fraction_mid == pytest.approx(0.6, abs=2e-3)
    assert s.mean_abs_step == pytest.approx(1 / (n - 1))
    np.testing.assert_allclose(s.correlation, [[1, 1, -1], [1, 1, -1], [-1, -1, 1]], atol=1e-12)
    assert s.mean_correlation == pytest.approx(-1 / 3)
    assert s.motor_mean == pytest.approx((0.5, 0.5, 0.5))


def test_statistics_bands_and_share_frequencies() -> None:
    t = np.arange(4096) / 100.0
    slow = 0.5 + 0.2 * np.sin(2 * np.pi * 1.0 * t)  # all variance at 1 Hz
    s = throttle_statistics(profile(slow))
    assert s.band_fractions[(0.5, 2.0)] > 0.999
    assert s.f50_hz == pytest.approx(1.0, abs=0.1)
    assert s.f90_hz == pytest.approx(1.0, abs=0.2)
    mixed = slow + 0.1 * np.sin(2 * np.pi * 30.0 * t)  # 0.02 at 1 Hz, 0.005 at 30 Hz
    s = throttle_statistics(profile(mixed))
    assert s.band_fractions[(20.0, 50.0)] == pytest.approx(0.2, abs=0.01)
    assert s.f90_hz == pytest.approx(30.0, abs=0.2)


def test_constant_profile_has_undefined_shares() -> None:
    s = throttle_statistics(profile(np.full((64, 2), 0.3)))
    assert s.std == pytest.approx(0.0, abs=1e-12)
    assert all(math.isnan(v) for v in s.band_fractions.values())
    assert math.isnan(s.f50_hz)
    assert np.isnan(s.correlation).all()
    assert math.isnan(s.mean_correlation)


# -- compare_stats ---------------------------------------------------------------------------


def test_compare_stats() -> None:
    rng = np.random.default_rng(3)
    base = np.clip(0.45 + 0.1 * rng.standard_normal((2048, 4)), 0, 1)
    a = throttle_statistics(profile(base, name="synthetic"))
    assert compare_stats(a, a) == []
    b = throttle_statistics(profile(np.clip(base + 0.2, 0, 1), name="real"))
    diffs = compare_stats(a, b)
    assert any(d.startswith("mean: synthetic 0.45") and "real 0.65" in d for d in diffs)
    assert any(d.startswith("q50:") for d in diffs)
    assert all("std" not in d for d in diffs)
    skip_all = dict.fromkeys(DEFAULT_TOLERANCES, math.inf)
    assert compare_stats(a, b, skip_all) == []
    slow = throttle_statistics(profile(base[::2], rate_hz=50.0))
    assert any("rates differ" in d for d in compare_stats(a, slow))
    with pytest.raises(ValueError, match="unknown tolerance"):
        compare_stats(a, b, {"median": 0.1})
    with pytest.raises(ValueError, match=">= 0"):
        compare_stats(a, b, {"mean": -1.0})


def test_compare_relative_tolerances() -> None:
    t = np.arange(2048) / 100.0
    a = throttle_statistics(profile(0.5 + 0.1 * np.sin(2 * np.pi * 1.0 * t), name="a"))
    b = throttle_statistics(profile(0.5 + 0.1 * np.sin(2 * np.pi * 3.0 * t), name="b"))
    diffs = compare_stats(a, b)
    assert any(d.startswith("f50_hz: a 0.9766 vs b 3.027 (relative diff 0.677") for d in diffs)
    assert any(d.startswith("mean_abs_step:") for d in diffs)
    assert (
        compare_stats(
            a, b, {"f50_rel": 0.7, "f90_rel": 0.7, "mean_abs_step_rel": 0.7, "band_fractions": 1.0}
        )
        == []
    )


def test_resample_refuses_a_corrupt_span() -> None:
    series = ThrottleSeries(
        t=np.array([0.0, 1e7]),
        throttle=np.zeros((2, 1)),
        stopped=np.zeros((2, 1), dtype=bool),
        source="actuator_motors",
        instance=0,
        channels=(0,),
        path=Path("x.ulg"),
    )
    with pytest.raises(ProfileError, match="corrupt timestamp"):
        resample(series)
