"""Bench throttle profiles: the thesis' training and accuracy inputs, and random ones.

The thesis trained on one motor in a test stand (3.3): a 136,000-sample set-point profile at
100 Hz (22 min 40 s), "a collection of constant inputs, ramp inputs and step inputs" bound in
[0.2, 0.8] (3.2). Its figures of each kind (16-18) did not survive the text extraction, so the
segment lengths, ramp rates and step sizes below are this module's documented choices, within
what the thesis says: every value stays in [0.2, 0.8], and the three kinds are mixed at random.
The accuracy tests (4.3) used constant inputs at 0.2 and 0.7, ramps "at different ramping rates
between 0.2 and 0.8" and steps "at different varieties of differences between 0.2 and 0.8":
:func:`accuracy_profiles` builds one profile of each.

Every function is deterministic (a seed where there is randomness) and returns a
:class:`~companion.sim.log_profiles.ThrottleProfile` starting at t = 0, one column per motor
(``n_motors`` repeats the column: a bench profile drives every motor alike).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.sim.log_profiles import ProfileError, ThrottleProfile

F64 = NDArray[np.float64]

TRAINING_SAMPLES = 136_000
"""Samples of the thesis' training profile (3.3): 22 min 40 s at 100 Hz."""
TRAINING_BOUNDS = (0.2, 0.8)
"""The thesis' set-point bounds for training and validation (3.2)."""

# Training segments: kind -> probability of being drawn next. Equal shares by count; by time
# ramps take a little more (a slow ramp across the range lasts up to 30 s).
SEGMENT_PROBABILITIES: Mapping[str, float] = {"constant": 1 / 3, "ramp": 1 / 3, "step": 1 / 3}
CONSTANT_S = (1.0, 8.0)
"""Duration of a constant segment (s), uniform: long enough for the rotor and the ESC's
temperature to settle (rotor time constant ~0.06 s), short enough for many per profile."""
RAMP_RATE_PER_S = (0.02, 0.5)
"""Ramp rate (throttle per s), log-uniform: from a slow sweep (0.6 in 30 s) to a fast one (0.6
in 1.2 s, still ten rotor time constants per 0.05 of throttle)."""
STEP_HOLD_S = (1.0, 5.0)
"""Hold after a step (s), uniform: the step's response (~0.3 s to settle) and some steady
state."""
MIN_CHANGE = 0.05
"""Least change of level for a ramp or step (throttle): smaller ones are constants in effect."""

ACCURACY_RAMP_RATES = (0.05, 0.1, 0.2, 0.4)
"""Ramp rates of the accuracy set (throttle per s): a 0.2 -> 0.8 ramp takes 12, 6, 3, 1.5 s."""
ACCURACY_STEP_SIZES = (0.1, 0.2, 0.4, 0.6)
"""Step sizes of the accuracy set (throttle): 0.6 is the whole [0.2, 0.8] range."""
ACCURACY_HOLD_S = 3.0
"""Hold at each level of the accuracy ramps and steps (s): >= 2 s settles the rotor (~0.06 s
time constant) and the ESC's current filter with margin, and leaves a steady part to score."""
ACCURACY_CONSTANT_S = 30.0
"""Length of the accuracy constants (s)."""
ACCURACY_MIN_S = 24.0
"""Ramps and steps repeat their cycle until the profile is at least this long (s)."""


def _grid(n: int, rate_hz: float) -> F64:
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ProfileError(f"rate_hz must be positive, got {rate_hz}")
    if n < 1:
        raise ProfileError(f"a profile needs at least one sample, got {n}")
    return np.arange(n, dtype=np.float64) / rate_hz


def _samples(duration_s: float, rate_hz: float) -> int:
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ProfileError(f"duration_s must be positive, got {duration_s}")
    return max(round(duration_s * rate_hz), 1)


def _check_level(value: float, what: str) -> float:
    v = float(value)
    if not 0.0 <= v <= 1.0:
        raise ProfileError(f"{what} must lie in [0, 1], got {v}")
    return v


def _columns(u: F64, n_motors: int) -> F64:
    if n_motors < 1:
        raise ProfileError(f"n_motors must be >= 1, got {n_motors}")
    return np.repeat(u[:, None], n_motors, axis=1)


def _profile(
    u: F64, rate_hz: float, name: str, source: str, n_motors: int, metadata: dict[str, Any]
) -> ThrottleProfile:
    return ThrottleProfile(
        t=_grid(u.size, rate_hz),
        throttle=_columns(u, n_motors),
        rate_hz=rate_hz,
        name=name,
        source=source,
        metadata=metadata,
    )


def constant_profile(
    value: float,
    duration_s: float,
    rate_hz: float = 100.0,
    *,
    n_motors: int = 1,
    name: str | None = None,
) -> ThrottleProfile:
    """``value`` for ``duration_s`` seconds.

    Args:
        value: throttle in [0, 1].
        duration_s: s (rounded to whole samples, at least one).
        rate_hz: Hz.
        n_motors: columns, all alike.
        name: default ``constant_<value>``.

    Raises:
        ProfileError: a value outside [0, 1], a duration or rate that is not positive.
    """
    v = _check_level(value, "value")
    u = np.full(_samples(duration_s, rate_hz), v)
    return _profile(
        u,
        rate_hz,
        name or f"constant_{v:g}",
        f"companion.sim.profiles.constant_profile({v:g}, {duration_s:g} s)",
        n_motors,
        {"generator": "constant", "value": v},
    )


def _ramp_levels(start: float, end: float, rate_per_s: float, rate_hz: float) -> F64:
    """Samples of a ramp from ``start`` to ``end`` at ``rate_per_s``, excluding ``start``'s
    sample and ending exactly on ``end``."""
    n = max(math.ceil(abs(end - start) / rate_per_s * rate_hz), 1)
    out = np.asarray(start + (end - start) * np.arange(1, n + 1) / n, dtype=np.float64)
    out[-1] = end  # exactly, not end + rounding
    return out


def ramp_profile(
    start: float,
    end: float,
    rate_per_s: float,
    rate_hz: float = 100.0,
    *,
    hold_s: float = 2.0,
    n_motors: int = 1,
    name: str | None = None,
) -> ThrottleProfile:
    """Hold ``start``, ramp linearly to ``end`` at ``rate_per_s``, hold ``end``.

    Args:
        start, end: throttle in [0, 1].
        rate_per_s: ramp rate, throttle per second (> 0); the ramp takes
            ``|end - start| / rate_per_s`` seconds, rounded up to whole samples.
        rate_hz: Hz.
        hold_s: hold before and after the ramp (s, >= 0).
        n_motors: columns, all alike.
        name: default ``ramp_<start>_<end>_<rate>``.

    Raises:
        ProfileError: levels outside [0, 1], a rate or hold out of range.
    """
    a, b = _check_level(start, "start"), _check_level(end, "end")
    if not (np.isfinite(rate_per_s) and rate_per_s > 0):
        raise ProfileError(f"rate_per_s must be positive, got {rate_per_s}")
    if not (np.isfinite(hold_s) and hold_s >= 0):
        raise ProfileError(f"hold_s must be >= 0, got {hold_s}")
    _grid(1, rate_hz)
    n_hold = round(hold_s * rate_hz)
    u = np.concatenate(
        [np.full(n_hold + 1, a), _ramp_levels(a, b, rate_per_s, rate_hz), np.full(n_hold, b)]
    )
    return _profile(
        u,
        rate_hz,
        name or f"ramp_{a:g}_{b:g}_{rate_per_s:g}",
        f"companion.sim.profiles.ramp_profile({a:g}, {b:g}, {rate_per_s:g}/s, hold {hold_s:g} s)",
        n_motors,
        {"generator": "ramp", "start": a, "end": b, "rate_per_s": rate_per_s, "hold_s": hold_s},
    )


def step_profile(
    levels: Sequence[float],
    hold_s: float | Sequence[float],
    rate_hz: float = 100.0,
    *,
    n_motors: int = 1,
    name: str | None = None,
) -> ThrottleProfile:
    """Piecewise constant: each of ``levels`` held for ``hold_s`` (one value or one per level).

    Args:
        levels: throttle values in [0, 1], one per hold.
        hold_s: s per level (> 0), rounded to whole samples.
        rate_hz: Hz.
        n_motors: columns, all alike.
        name: default ``steps``.

    Raises:
        ProfileError: no level, a level outside [0, 1], a hold that is not positive, or a
            hold list of the wrong length.
    """
    values = [_check_level(v, "level") for v in levels]
    if not values:
        raise ProfileError("step_profile needs at least one level")
    holds = [float(hold_s)] * len(values) if isinstance(hold_s, int | float) else list(hold_s)
    if len(holds) != len(values) or not all(np.isfinite(h) and h > 0 for h in holds):
        raise ProfileError(f"need one positive hold per level, got {holds} for {len(values)}")
    counts = [_samples(h, rate_hz) for h in holds]
    u = np.repeat(np.array(values), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).tolist()
    return _profile(
        u,
        rate_hz,
        name or "steps",
        f"companion.sim.profiles.step_profile({len(values)} levels)",
        n_motors,
        {"generator": "steps", "levels": values, "hold_s": holds, "step_samples": starts},
    )


def training_profile(
    seed: int = 0,
    n_samples: int = TRAINING_SAMPLES,
    rate_hz: float = 100.0,
    lo: float = TRAINING_BOUNDS[0],
    hi: float = TRAINING_BOUNDS[1],
    *,
    n_motors: int = 1,
) -> ThrottleProfile:
    """The thesis' training set-points (3.3): a random mix of constant, ramp and step segments
    within [lo, hi], ``n_samples`` long.

    Segments follow each other, each drawn with :data:`SEGMENT_PROBABILITIES`:

    - constant: hold the current level for :data:`CONSTANT_S` seconds;
    - ramp: to a new level drawn uniformly in [lo, hi] (at least :data:`MIN_CHANGE` away) at a
      rate drawn log-uniformly in :data:`RAMP_RATE_PER_S`;
    - step: jump to such a new level and hold it for :data:`STEP_HOLD_S` seconds.

    The first level is drawn uniformly in [lo, hi]; the last segment is cut at ``n_samples``.
    ``metadata["segments"]`` lists each segment as a dict: ``kind``, ``start`` and ``end``
    (sample indices, end exclusive), ``from``/``to`` (levels), ``rate_per_s`` (ramps).

    Args:
        seed: the generator's seed.
        n_samples: samples (136,000 in the thesis).
        rate_hz: Hz (100 in the thesis: the ESC's status rate).
        lo, hi: bounds, 0 <= lo < hi <= 1 (0.2 and 0.8 in the thesis).
        n_motors: columns, all alike.

    Raises:
        ProfileError: bad bounds, rate or sample count.
    """
    lo, hi = _check_level(lo, "lo"), _check_level(hi, "hi")
    if not hi - lo > MIN_CHANGE:
        raise ProfileError(f"need lo < hi by more than {MIN_CHANGE}, got {lo}, {hi}")
    _grid(n_samples, rate_hz)
    rng = np.random.default_rng(seed)
    kinds = list(SEGMENT_PROBABILITIES)
    probs = np.array([SEGMENT_PROBABILITIES[k] for k in kinds])
    level = float(rng.uniform(lo, hi))
    pieces: list[F64] = []
    segments: list[dict[str, Any]] = []
    total = 0

    def new_level(current: float) -> float:
        while True:
            candidate = float(rng.uniform(lo, hi))
            if abs(candidate - current) >= MIN_CHANGE:
                return candidate

    while total < n_samples:
        kind = kinds[int(rng.choice(len(kinds), p=probs))]
        entry: dict[str, Any] = {"kind": kind, "start": total, "from": level}
        if kind == "constant":
            piece = np.full(max(round(float(rng.uniform(*CONSTANT_S)) * rate_hz), 1), level)
        elif kind == "ramp":
            target = new_level(level)
            rate = float(np.exp(rng.uniform(*np.log(RAMP_RATE_PER_S))))
            piece = _ramp_levels(level, target, rate, rate_hz)
            entry["rate_per_s"] = rate
            level = target
        else:
            level = new_level(level)
            piece = np.full(max(round(float(rng.uniform(*STEP_HOLD_S)) * rate_hz), 1), level)
        piece = piece[: n_samples - total]
        total += piece.size
        entry |= {"end": total, "to": level if kind != "ramp" else float(piece[-1])}
        pieces.append(piece)
        segments.append(entry)
    # Ramps end exactly on their target; rounding could only ever leave them a hair outside.
    u = np.clip(np.concatenate(pieces), lo, hi)
    time_share = {
        k: sum(s["end"] - s["start"] for s in segments if s["kind"] == k) / n_samples for k in kinds
    }
    return _profile(
        u,
        rate_hz,
        "training",
        f"companion.sim.profiles.training_profile(seed={seed}, n={n_samples}, [{lo:g}, {hi:g}])",
        n_motors,
        {
            "generator": "training",
            "seed": seed,
            "bounds": (lo, hi),
            "segments": segments,
            "time_share": time_share,
            "choices": {
                "segment_probabilities": dict(SEGMENT_PROBABILITIES),
                "constant_s": CONSTANT_S,
                "ramp_rate_per_s": RAMP_RATE_PER_S,
                "step_hold_s": STEP_HOLD_S,
                "min_change": MIN_CHANGE,
            },
        },
    )


def _ramp_cycle(rate_per_s: float, rate_hz: float, lo: float, hi: float, hold_s: float) -> F64:
    """Hold lo, ramp up, hold hi, ramp down; repeated to at least ACCURACY_MIN_S, then a hold."""
    n_hold = round(hold_s * rate_hz)
    cycle = np.concatenate(
        [
            np.full(n_hold, lo),
            _ramp_levels(lo, hi, rate_per_s, rate_hz),
            np.full(n_hold, hi),
            _ramp_levels(hi, lo, rate_per_s, rate_hz),
        ]
    )
    repeats = math.ceil((ACCURACY_MIN_S * rate_hz - n_hold) / cycle.size)
    return np.concatenate([np.tile(cycle, repeats), np.full(n_hold, lo)])


def _step_levels(size: float, lo: float, hi: float) -> list[float]:
    """Square waves of amplitude ``size`` (two up-down periods each) at evenly spaced bases
    from lo to hi - size (three bases, one where size spans the range), repeated until the
    holds reach ACCURACY_MIN_S. Every step is +-size except the moves between bases."""
    n_bases = 1 if hi - lo - size < 1e-9 else 3
    bases = np.linspace(lo, hi - size, n_bases).round(6).tolist()
    one = [round(v, 6) for b in bases for v in (b, b + size, b, b + size, b)]
    levels: list[float] = []
    while len(levels) * ACCURACY_HOLD_S < ACCURACY_MIN_S:
        # A repeat starts where the last one ended: continue from it rather than hold twice.
        levels += one[1:] if levels and levels[-1] == one[0] else one
    return levels


def accuracy_profiles(rate_hz: float = 100.0, *, n_motors: int = 1) -> dict[str, ThrottleProfile]:
    """The thesis' accuracy inputs (4.3), one profile per set, each 20-60 s.

    - ``constant_0.2``, ``constant_0.7``: 30 s at the thesis' "slow" and "fast" speeds.
    - ``ramp_<rate>`` for each of :data:`ACCURACY_RAMP_RATES`: between 0.2 and 0.8, up and
      down, holding :data:`ACCURACY_HOLD_S` at each end, cycles repeated to >= 24 s.
    - ``step_<size>`` for each of :data:`ACCURACY_STEP_SIZES`: square waves of that size at
      three bases from 0.2 to 0.8 - size (one base for 0.6), holding 3 s at each level, so
      the profile has steps up and down of that size all across [0.2, 0.8]. The moves between
      bases are steps of other sizes; ``metadata["step_sizes"]`` lists every step.

    Args:
        rate_hz: Hz.
        n_motors: columns, all alike.
    """
    lo, hi = TRAINING_BOUNDS
    out: dict[str, ThrottleProfile] = {}
    for value in (0.2, 0.7):
        out[f"constant_{value:g}"] = constant_profile(
            value, ACCURACY_CONSTANT_S, rate_hz, n_motors=n_motors
        )
    for rate in ACCURACY_RAMP_RATES:
        name = f"ramp_{rate:g}"
        out[name] = _profile(
            _ramp_cycle(rate, rate_hz, lo, hi, ACCURACY_HOLD_S),
            rate_hz,
            name,
            f"companion.sim.profiles.accuracy_profiles: ramps {lo:g}<->{hi:g} at {rate:g}/s",
            n_motors,
            {
                "generator": "accuracy_ramp",
                "rate_per_s": rate,
                "bounds": (lo, hi),
                "hold_s": ACCURACY_HOLD_S,
            },
        )
    for size in ACCURACY_STEP_SIZES:
        name = f"step_{size:g}"
        levels = _step_levels(size, lo, hi)
        p = step_profile(levels, ACCURACY_HOLD_S, rate_hz, n_motors=n_motors, name=name)
        sizes = np.round(np.diff(levels), 6).tolist()
        out[name] = ThrottleProfile(
            t=p.t,
            throttle=p.throttle,
            rate_hz=p.rate_hz,
            name=name,
            source=f"companion.sim.profiles.accuracy_profiles: steps of {size:g} in "
            f"[{lo:g}, {hi:g}]",
            metadata={
                **p.metadata,
                "generator": "accuracy_step",
                "step_size": size,
                "step_sizes": sizes,
            },
        )
    return out


def random_profile(
    seed: int,
    duration_s: float,
    rate_hz: float = 100.0,
    lo: float = 0.0,
    hi: float = 1.0,
    bandwidth_hz: float = 2.0,
    *,
    mean: float | None = None,
    std: float | None = None,
    n_motors: int = 1,
) -> ThrottleProfile:
    """Band-limited random throttle for robustness runs: Gaussian white noise through a
    low-pass, scaled, shifted and clipped to [lo, hi].

    The low-pass is a fourth-order Butterworth magnitude, ``1 / sqrt(1 + (f / bandwidth)^8)``,
    applied in the frequency domain (zero phase, one FFT): flat below ``bandwidth_hz`` and
    -48 dB per octave above, so the throttle has no content the bandwidth excludes. The result
    is scaled to ``std`` exactly (the realized series, not its expectation), so clipping is
    the only departure: with the defaults (mean mid-range, std a sixth of the range) about
    0.3 % of the samples are clipped.

    Args:
        seed: the generator's seed.
        duration_s: s.
        rate_hz: Hz.
        lo, hi: clipping bounds, 0 <= lo < hi <= 1.
        bandwidth_hz: low-pass corner (Hz, > 0 and below Nyquist); 2 Hz is about the
            bandwidth of a multicopter's attitude and altitude loops' throttle.
        mean: default (lo + hi) / 2.
        std: default (hi - lo) / 6.
        n_motors: columns, each its own draw (independent motors).

    Raises:
        ProfileError: bad bounds, duration, rate or bandwidth.
    """
    lo, hi = _check_level(lo, "lo"), _check_level(hi, "hi")
    if not hi > lo:
        raise ProfileError(f"need lo < hi, got {lo}, {hi}")
    n = _samples(duration_s, rate_hz)
    t = _grid(n, rate_hz)
    if not (np.isfinite(bandwidth_hz) and 0 < bandwidth_hz < rate_hz / 2):
        raise ProfileError(f"bandwidth_hz must be in (0, {rate_hz / 2:g}), got {bandwidth_hz}")
    if n_motors < 1:
        raise ProfileError(f"n_motors must be >= 1, got {n_motors}")
    m = (lo + hi) / 2 if mean is None else float(mean)
    s = (hi - lo) / 6 if std is None else float(std)
    rng = np.random.default_rng(seed)
    f = np.fft.rfftfreq(n, d=1.0 / rate_hz)
    gain = 1.0 / np.sqrt(1.0 + (f / bandwidth_hz) ** 8)
    gain[0] = 0.0  # the mean is set below
    noise = np.fft.irfft(np.fft.rfft(rng.standard_normal((n_motors, n)), axis=1) * gain, n, axis=1)
    spread = noise.std(axis=1, keepdims=True)
    spread[spread == 0] = 1.0
    u = np.clip(m + s * noise / spread, lo, hi).T
    return ThrottleProfile(
        t=t,
        throttle=u,
        rate_hz=rate_hz,
        name="random",
        source=f"companion.sim.profiles.random_profile(seed={seed}, {duration_s:g} s, "
        f"{bandwidth_hz:g} Hz, [{lo:g}, {hi:g}])",
        metadata={
            "generator": "random",
            "seed": seed,
            "bandwidth_hz": bandwidth_hz,
            "mean": m,
            "std": s,
            "bounds": (lo, hi),
            "clipped_fraction": float(np.mean((u <= lo) | (u >= hi))),
        },
    )


__all__ = [
    "ACCURACY_HOLD_S",
    "ACCURACY_RAMP_RATES",
    "ACCURACY_STEP_SIZES",
    "TRAINING_BOUNDS",
    "TRAINING_SAMPLES",
    "accuracy_profiles",
    "constant_profile",
    "ramp_profile",
    "random_profile",
    "step_profile",
    "training_profile",
]
