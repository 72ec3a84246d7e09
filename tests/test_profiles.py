"""Bench throttle profiles (companion.sim.profiles): the thesis' training profile (3.3), the
accuracy sets (4.3), band-limited random throttle, the helpers; and ThrottleProfile.inflow."""

from __future__ import annotations

import itertools
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.sim.log_profiles import ProfileError, ThrottleProfile
from companion.sim.profile_stats import welch_psd
from companion.sim.profiles import (
    ACCURACY_RAMP_RATES,
    ACCURACY_STEP_SIZES,
    CONSTANT_S,
    MIN_CHANGE,
    RAMP_RATE_PER_S,
    STEP_HOLD_S,
    accuracy_profiles,
    constant_profile,
    ramp_profile,
    random_profile,
    step_profile,
    training_profile,
)

# -- training profile --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def training() -> ThrottleProfile:
    return training_profile(seed=0)


def test_training_profile_is_the_thesis_size_and_bounds(training: ThrottleProfile) -> None:
    assert training.n_samples == 136_000
    assert training.rate_hz == 100.0
    assert training.duration_s == pytest.approx(22 * 60 + 40)
    assert training.n_motors == 1
    assert training.throttle.min() >= 0.2
    assert training.throttle.max() <= 0.8
    np.testing.assert_array_equal(training.t, np.arange(136_000) / 100.0)


def test_training_segments_cover_the_profile_and_mix_all_kinds(training: ThrottleProfile) -> None:
    segments = training.metadata["segments"]
    assert segments[0]["start"] == 0
    assert segments[-1]["end"] == training.n_samples
    for a, b in itertools.pairwise(segments):
        assert a["end"] == b["start"]
    counts = Counter(s["kind"] for s in segments)
    assert set(counts) == {"constant", "ramp", "step"}
    # Drawn with equal probability: each kind is a sizeable share by count and by time.
    for kind in ("constant", "ramp", "step"):
        assert 0.2 < counts[kind] / len(segments) < 0.47, counts
        assert 0.15 < training.metadata["time_share"][kind] < 0.6
    assert sum(training.metadata["time_share"].values()) == pytest.approx(1.0)


def test_training_segments_are_what_they_say(training: ThrottleProfile) -> None:
    u = training.motor(0)
    rate = training.rate_hz
    for s in training.metadata["segments"][:-1]:  # the last one is cut at n_samples
        piece = u[s["start"] : s["end"]]
        duration = piece.size / rate
        if s["kind"] == "constant":
            assert np.ptp(piece) == 0.0
            assert CONSTANT_S[0] - 0.01 <= duration <= CONSTANT_S[1] + 0.01
        elif s["kind"] == "step":
            assert np.ptp(piece) == 0.0
            assert abs(piece[0] - s["from"]) >= MIN_CHANGE - 1e-12
            assert STEP_HOLD_S[0] - 0.01 <= duration <= STEP_HOLD_S[1] + 0.01
        else:
            assert RAMP_RATE_PER_S[0] <= s["rate_per_s"] <= RAMP_RATE_PER_S[1]
            steps = np.diff(np.concatenate([[s["from"]], piece]))
            assert np.all(np.sign(steps) == np.sign(s["to"] - s["from"]))
            assert np.abs(steps).max() * rate <= s["rate_per_s"] * (1 + 1e-6)
            assert piece[-1] == s["to"]


def test_training_profile_is_deterministic_per_seed(training: ThrottleProfile) -> None:
    again = training_profile(seed=0)
    np.testing.assert_array_equal(again.throttle, training.throttle)
    other = training_profile(seed=1)
    assert not np.array_equal(other.throttle, training.throttle)


def test_training_profile_options() -> None:
    p = training_profile(seed=3, n_samples=5000, rate_hz=50.0, lo=0.3, hi=0.6, n_motors=4)
    assert p.throttle.shape == (5000, 4)
    assert p.rate_hz == 50.0
    assert p.throttle.min() >= 0.3
    assert p.throttle.max() <= 0.6
    np.testing.assert_array_equal(p.throttle[:, 0], p.throttle[:, 3])
    with pytest.raises(ProfileError):
        training_profile(lo=0.5, hi=0.52)
    with pytest.raises(ProfileError):
        training_profile(n_samples=0)


# -- accuracy sets -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def accuracy() -> dict[str, ThrottleProfile]:
    return accuracy_profiles()


def test_accuracy_set_names(accuracy: dict[str, ThrottleProfile]) -> None:
    expected = {"constant_0.2", "constant_0.7"}
    expected |= {f"ramp_{r:g}" for r in (0.05, 0.1, 0.2, 0.4)}
    expected |= {f"step_{s:g}" for s in (0.1, 0.2, 0.4, 0.6)}
    assert set(accuracy) == expected
    assert ACCURACY_RAMP_RATES == (0.05, 0.1, 0.2, 0.4)
    assert ACCURACY_STEP_SIZES == (0.1, 0.2, 0.4, 0.6)
    for name, p in accuracy.items():
        assert p.name == name
        assert 20.0 <= p.duration_s <= 60.0, (name, p.duration_s)
        assert p.throttle.min() >= 0.2, name
        assert p.throttle.max() <= 0.8, name


def test_accuracy_constants(accuracy: dict[str, ThrottleProfile]) -> None:
    for value in (0.2, 0.7):
        u = accuracy[f"constant_{value:g}"].motor(0)
        np.testing.assert_array_equal(u, np.full(u.size, value))


def _runs(u: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of each run of equal consecutive values."""
    change = np.flatnonzero(np.diff(u) != 0) + 1
    edges = np.concatenate([[0], change, [u.size]])
    return list(zip(edges[:-1].tolist(), edges[1:].tolist(), strict=True))


@pytest.mark.parametrize("rate", [0.05, 0.1, 0.2, 0.4])
def test_accuracy_ramps(accuracy: dict[str, ThrottleProfile], rate: float) -> None:
    p = accuracy[f"ramp_{rate:g}"]
    u = p.motor(0)
    assert u.min() == 0.2
    assert u.max() == 0.8
    du = np.diff(u) * p.rate_hz
    moving = du[du != 0]
    # Every moving sample is the ramp's rate, up or down, and there are ramps both ways.
    np.testing.assert_allclose(np.abs(moving), rate, rtol=0.02)
    assert (moving > 0).any()
    assert (moving < 0).any()
    # Holds at the ends are long enough to settle.
    holds = [(b - a) / p.rate_hz for a, b in _runs(u) if b - a > 1]
    assert min(holds) >= 2.0


@pytest.mark.parametrize("size", [0.1, 0.2, 0.4, 0.6])
def test_accuracy_steps(accuracy: dict[str, ThrottleProfile], size: float) -> None:
    p = accuracy[f"step_{size:g}"]
    u = p.motor(0)
    jumps = np.round(np.diff(u)[np.diff(u) != 0], 6)
    assert np.isclose(jumps, size).sum() >= 4
    assert np.isclose(jumps, -size).sum() >= 4
    # Most steps are of the set's size (the rest move between bases).
    assert np.mean(np.isclose(np.abs(jumps), size)) >= 0.75
    assert sorted(np.round(np.abs(jumps), 6).tolist()) == sorted(
        np.round(np.abs(p.metadata["step_sizes"]), 6).tolist()
    )
    holds = [(b - a) / p.rate_hz for a, b in _runs(u)]
    assert min(holds) >= 2.0
    assert u.min() == 0.2
    assert np.isclose(u.max(), 0.8)


# -- random profile ----------------------------------------------------------------------------


def test_random_profile_is_band_limited_clipped_and_deterministic() -> None:
    p = random_profile(seed=5, duration_s=120.0, bandwidth_hz=2.0)
    u = p.motor(0)
    assert p.n_samples == 12_000
    assert u.min() >= 0.0
    assert u.max() <= 1.0
    assert abs(u.mean() - 0.5) < 0.03
    assert abs(u.std() - 1 / 6) < 0.01
    assert p.metadata["clipped_fraction"] < 0.02
    freqs, psd = welch_psd(u, p.rate_hz)
    # 1.5 octaves above the corner the filter is -72 dB: that part of the variance
    # (expected 1e-4 of it) is nearly gone, while the pass band keeps most of it.
    assert psd[freqs > 6.0].sum() / psd.sum() < 1e-3
    assert psd[freqs < 2.0].sum() / psd.sum() > 0.8
    np.testing.assert_array_equal(random_profile(5, 120.0).throttle, p.throttle)
    assert not np.array_equal(random_profile(6, 120.0).throttle, p.throttle)


def test_random_profile_bounds_and_motors() -> None:
    p = random_profile(1, 30.0, lo=0.2, hi=0.8, bandwidth_hz=5.0, n_motors=3)
    assert p.throttle.shape == (3000, 3)
    assert p.throttle.min() >= 0.2
    assert p.throttle.max() <= 0.8
    corr = np.asarray(np.corrcoef(p.throttle.T), dtype=np.float64).reshape(3, 3)
    assert abs(corr[0, 1]) < 0.3  # each motor its own draw
    with pytest.raises(ProfileError):
        random_profile(0, 10.0, bandwidth_hz=60.0)
    with pytest.raises(ProfileError):
        random_profile(0, 10.0, lo=0.6, hi=0.4)


# -- helpers -----------------------------------------------------------------------------------


def test_constant_ramp_step_helpers() -> None:
    c = constant_profile(0.35, 2.5, n_motors=2)
    assert c.throttle.shape == (250, 2)
    assert np.all(c.throttle == 0.35)
    r = ramp_profile(0.2, 0.6, 0.2, hold_s=1.0)
    u = r.motor(0)
    assert u[0] == 0.2
    assert u[-1] == 0.6
    assert r.n_samples == 101 + 200 + 100
    assert np.all(np.diff(u) >= 0)
    down = ramp_profile(0.8, 0.2, 0.5, hold_s=0.0).motor(0)
    assert np.all(np.diff(down) <= 0)
    assert down[-1] == 0.2
    s = step_profile([0.2, 0.5, 0.3], [1.0, 2.0, 0.5])
    np.testing.assert_array_equal(s.motor(0), np.repeat([0.2, 0.5, 0.3], [100, 200, 50]))
    assert s.metadata["step_samples"] == [0, 100, 300]


@pytest.mark.parametrize(
    "call",
    [
        lambda: constant_profile(1.2, 1.0),
        lambda: constant_profile(0.5, 0.0),
        lambda: constant_profile(0.5, 1.0, rate_hz=0.0),
        lambda: constant_profile(0.5, 1.0, n_motors=0),
        lambda: ramp_profile(0.2, 0.8, 0.0),
        lambda: ramp_profile(0.2, 0.8, 0.1, hold_s=-1.0),
        lambda: step_profile([], 1.0),
        lambda: step_profile([0.2, 0.3], [1.0]),
        lambda: step_profile([0.2, -0.1], 1.0),
    ],
)
def test_helpers_reject_bad_arguments(call: object) -> None:
    assert callable(call)
    with pytest.raises(ProfileError):
        call()


@settings(max_examples=40, deadline=None)
@given(
    start=st.floats(0.0, 1.0),
    end=st.floats(0.0, 1.0),
    rate=st.floats(0.01, 5.0),
    hold=st.floats(0.0, 2.0),
)
def test_ramp_profile_property(start: float, end: float, rate: float, hold: float) -> None:
    u = ramp_profile(start, end, rate, hold_s=hold).motor(0)
    assert u[0] == start
    assert u[-1] == end
    assert min(start, end) <= u.min()
    assert u.max() <= max(start, end)
    assert np.abs(np.diff(u)).max(initial=0.0) * 100.0 <= rate * (1 + 1e-9) + 1e-12


# -- ThrottleProfile.inflow --------------------------------------------------------------------


def test_profile_inflow_is_validated_read_only_and_windowed() -> None:
    t = np.arange(10) / 100.0
    u = np.full((10, 2), 0.5)
    assert ThrottleProfile(t, u, 100.0, "p").inflow is None
    inflow = np.arange(20.0).reshape(10, 2)
    p = ThrottleProfile(t, u, 100.0, "p", inflow=inflow)
    assert p.inflow is not None
    np.testing.assert_array_equal(p.inflow, inflow)
    assert not p.inflow.flags.writeable
    inflow[0, 0] = 99.0  # a copy: the caller's array does not reach the profile
    assert p.inflow[0, 0] == 0.0
    w = p.window(0.02, 0.05)
    assert w.inflow is not None
    np.testing.assert_array_equal(w.inflow, np.arange(20.0).reshape(10, 2)[2:6])
    with pytest.raises(ProfileError, match="shape"):
        ThrottleProfile(t, u, 100.0, "p", inflow=np.zeros((10, 3)))
    with pytest.raises(ProfileError, match="finite"):
        ThrottleProfile(t, u, 100.0, "p", inflow=np.full((10, 2), np.nan))
