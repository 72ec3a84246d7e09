"""The detector over one motor's whole recording at once: calibration and bulk evaluation.

It decides exactly what :class:`companion.pipeline.Pipeline` decides sample by sample (the
tests hold the two together); arrays instead of a loop make hundreds of simulated flight
hours affordable. Predictions come from the same compiled streams the pipeline runs
(:func:`predictions`), so the only difference is where the loop is.

Per sample, in order of precedence (the state the pipeline reports):
1. ``fault`` once confirmed (latched);
2. ``sensor_invalid``: a NaN or physically impossible reading, or a jumping error counter
   (the streams get NaN for it, which restarts their history);
3. ``out_of_envelope``: throttle or voltage outside the model's training envelope (plus a
   margin). Measured rpm and temperature are not checked against the envelope: they are the
   model's outputs, and leaving their training range is evidence of a fault, not a reason to
   abstain;
4. ``warning`` when a statistic is above its threshold (even while another channel's longer
   window is still filling);
5. ``starting``: below idle throttle, too little history, the spool-up grace after a motor
   (re)enters the defined region, or a smoothing window not yet full; else ``ok``.
A channel's fault is confirmed when its statistic stays above its threshold for
``confirm_samples`` consecutive samples.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.detect.config import SIGNAL_INDEX, STATES, Channel, DetectorConfig
from companion.detect.residuals import signed_errors

F64 = NDArray[np.float64]
B = NDArray[np.bool_]
STATE_CODE: Mapping[str, int] = {name: i for i, name in enumerate(STATES)}
FREE_RUN_OUTPUTS = ("rpm", "current")
"""Outputs the free-running stream feeds back; voltage and temperature stay measured."""


@dataclass(frozen=True, slots=True)
class MotorArrays:
    """One motor's samples, time-ordered.

    Attributes:
        t: s (N,). throttle: [0, 1] (N,). measured: (N, 4) rpm, V, A, degC.
        error_count: (N,) the ESC's counter, or None where the source has none.
    """

    t: F64
    throttle: F64
    measured: F64
    error_count: NDArray[np.int64] | None = None

    @classmethod
    def from_columns(cls, cols: Mapping[str, NDArray[Any]]) -> MotorArrays:
        """From recording columns: t, throttle, rpm, voltage, current, temperature and optionally
        error_count."""
        meas = np.column_stack(
            [np.asarray(cols[k], np.float64) for k in ("rpm", "voltage", "current", "temperature")]
        )
        ec = cols.get("error_count")
        return cls(
            np.asarray(cols["t"], np.float64),
            np.asarray(cols["throttle"], np.float64),
            meas,
            None if ec is None else np.asarray(ec, np.int64),
        )

    def __len__(self) -> int:
        return len(self.t)

    @property
    def period_s(self) -> float:
        """The median sample period (s); 0.01 s with fewer than two samples."""
        return float(np.median(np.diff(self.t))) if len(self.t) > 1 else 0.01


def valid_mask(m: MotorArrays, cfg: DetectorConfig) -> B:
    """Readings that are finite, physically possible and not under a jumping error counter."""
    x = m.measured
    ok = np.isfinite(m.t) & np.isfinite(m.throttle) & np.all(np.isfinite(x), axis=1)
    for col, (lo, hi) in enumerate(
        (cfg.rpm_range, cfg.voltage_range, cfg.current_range, cfg.temperature_range)
    ):
        with np.errstate(invalid="ignore"):
            ok &= (x[:, col] >= lo) & (x[:, col] <= hi)
    if m.error_count is not None and len(m):
        # increments within the last error_window_s (the reading itself included)
        ec = m.error_count.astype(np.float64)
        start = np.searchsorted(m.t, m.t - cfg.error_window_s, side="left")
        start = np.minimum(start, np.arange(len(m)))
        ok &= (ec - ec[start]) < cfg.error_jump
    return np.asarray(ok, bool)


def envelope_mask(m: MotorArrays, envelope: Mapping[str, tuple[float, float]], margin: float) -> B:
    """Throttle and voltage inside the model's envelope widened by ``margin`` of its span."""
    ok = np.ones(len(m), bool)
    for key, values in (("throttle", m.throttle), ("voltage", m.measured[:, 1])):
        if key in envelope:
            lo, hi = envelope[key]
            pad = margin * (hi - lo)
            with np.errstate(invalid="ignore"):
                ok &= (values >= lo - pad) & (values <= hi + pad)
    return ok


def _stream_values(m: MotorArrays, keep: B) -> NDArray[np.float32]:
    v = np.column_stack([m.throttle, m.measured]).astype(np.float32)
    v[~keep] = np.nan  # what the pipeline pushes for a reading it cannot use: a restart
    return np.ascontiguousarray(v)


def predictions(
    predictor: Any,
    motors: Sequence[MotorArrays],
    cfg: DetectorConfig,
    envelope: Mapping[str, tuple[float, float]] | None = None,
) -> list[tuple[NDArray[np.float32], NDArray[np.float32]]]:
    """One-step and free-run predictions (N, 4) of every motor, from the compiled streams.

    Each motor gets its own lane of one stream per mode, pushed in one call (the streams are
    independent per lane, so this equals the pipeline's sample-by-sample pushes).
    """
    if not motors:
        return []
    envelope = predictor.model.envelope if envelope is None else envelope
    lanes = len(motors)
    n = np.array([len(m) for m in motors])
    lane = np.repeat(np.arange(lanes, dtype=np.int32), n)
    t = np.ascontiguousarray(np.concatenate([m.t for m in motors]))
    valid = [valid_mask(m, cfg) for m in motors]
    # the one-step stream restarts on an invalid reading; the free run also outside the
    # envelope, where the model's own predictions are extrapolations that must not carry on
    env = [valid[i] & envelope_mask(m, envelope, cfg.envelope_margin) for i, m in enumerate(motors)]
    out: list[NDArray[np.float32]] = []
    for closed, keep in (((), valid), (FREE_RUN_OUTPUTS, env)):
        values = np.ascontiguousarray(
            np.concatenate([_stream_values(m, k) for m, k in zip(motors, keep, strict=True)])
        )
        stream = predictor.stream(
            lanes,
            closed_loop=closed,
            anchor_throttle=cfg.idle_throttle,
            anchor_period=cfg.free_run_horizon if closed else 0,
        )
        y = np.empty((len(t), 4), np.float32)
        stream.push_many(lane, t, values, y)
        out.append(y)
    bounds = np.concatenate([[0], np.cumsum(n)])
    return [(out[0][a:b], out[1][a:b]) for a, b in itertools.pairwise(bounds)]


@dataclass(frozen=True, slots=True)
class MotorStats:
    """What the detector computes for one motor before any threshold.

    Attributes:
        valid, in_envelope, active: (N,) masks (``active``: defined and past the grace).
        raw: (C, N) smoothed signed or absolute errors per channel (NaN where undefined).
        errors: (N, 3) the one-step per-sample E_rpm, E_P, E_T with DESIGN.md's floors (the
            tables' errors).
    """

    valid: B
    in_envelope: B
    active: B
    raw: F64
    errors: F64


def _runs_start(mask: B) -> NDArray[np.int64]:
    """For each index, the index where its run of True began (-1 where False)."""
    idx = np.arange(len(mask))
    starts = np.where(mask & ~np.r_[False, mask[:-1]], idx, -1)
    first = np.maximum.accumulate(starts) if len(mask) else starts
    return np.where(mask, first, -1)


def _moving_mean(x: F64, mask: B, n: int) -> F64:
    """Mean of the last ``n`` values inside runs of ``mask``; NaN until a run has ``n``."""
    out = np.full(len(x), np.nan)
    if not len(x):
        return out
    start = _runs_start(mask)
    pos = np.arange(len(x)) - start
    cs = np.concatenate([[0.0], np.cumsum(np.where(mask, x, 0.0))])
    full = mask & (pos >= n - 1)
    i = np.flatnonzero(full)
    out[i] = (cs[i + 1] - cs[i + 1 - n]) / n
    return out


def motor_stats(
    m: MotorArrays,
    one_step: NDArray[np.floating],
    free_run: NDArray[np.floating],
    envelope: Mapping[str, tuple[float, float]],
    cfg: DetectorConfig,
) -> MotorStats:
    """Masks and smoothed channel errors of one motor (see the module docstring)."""
    valid = valid_mask(m, cfg)
    env = envelope_mask(m, envelope, cfg.envelope_margin)
    floors = {"rpm_floor": cfg.rpm_floor, "power_floor_w": cfg.power_floor_w}
    idle = cfg.idle_throttle
    e1 = signed_errors(one_step, m.measured, m.throttle, idle_throttle=idle, **floors)
    ef = signed_errors(free_run, m.measured, m.throttle, idle_throttle=idle, **floors)
    table = np.abs(signed_errors(one_step, m.measured, m.throttle, idle_throttle=idle))
    ready = np.all(np.isfinite(np.asarray(one_step)), axis=1)
    defined = valid & env & ready & (m.throttle >= cfg.idle_throttle)
    defined &= np.all(np.isfinite(e1), axis=1) & np.all(np.isfinite(ef[:, :2]), axis=1)
    start = _runs_start(defined)
    since = np.where(defined, m.t - m.t[np.maximum(start, 0)], -1.0)
    active = defined & (since >= cfg.spool_up_s)
    raw = np.full((len(cfg.channels), len(m)), np.nan)
    for c, ch in enumerate(cfg.channels):
        e = (ef if ch.source == "free_run" else e1)[:, SIGNAL_INDEX[ch.signal]]
        raw[c] = _moving_mean(e if ch.signed else np.abs(e), active, ch.n_filt)
    return MotorStats(valid, env, active, raw, table)


MIN_OTHERS = 2
"""Common-mode removal needs the smoothed errors of at least this many other motors."""


def remove_common_mode(
    times: Sequence[F64], stats: Sequence[MotorStats], channels: Sequence[Channel]
) -> list[MotorStats]:
    """The vehicle's motors with each common-mode channel's smoothed error replaced by its
    difference from the median of its own and the other motors' newest values (at or before
    each sample; NaN where fewer than :data:`MIN_OTHERS` others have one). Fewer than three
    motors: unchanged."""
    if len(stats) < 1 + MIN_OTHERS or not any(ch.common_mode for ch in channels):
        return list(stats)
    out = []
    for i, (t, s) in enumerate(zip(times, stats, strict=True)):
        raw = s.raw.copy()
        for c, ch in enumerate(channels):
            if not ch.common_mode:
                continue
            others = []
            for j, (tj, sj) in enumerate(zip(times, stats, strict=True)):
                if j == i:
                    continue
                k = np.searchsorted(tj, t, side="right") - 1
                others.append(np.where(k >= 0, sj.raw[c][np.maximum(k, 0)], np.nan))
            # the motor itself is one of the values: with two others, the median of three
            # stays a healthy motor's value when one of the others has failed (a median of
            # two would be their mean, half the failure)
            o = np.stack([*others, s.raw[c]])
            enough = np.sum(np.isfinite(o[:-1]), axis=0) >= MIN_OTHERS
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
                med = np.nanmedian(o, axis=0)
            raw[c] = np.where(enough, s.raw[c] - med, np.nan)
        out.append(MotorStats(s.valid, s.in_envelope, s.active, raw, s.errors))
    return out


def channel_stats(raw: F64, channels: Sequence[Channel], bias: Sequence[float]) -> F64:
    """What is compared with the thresholds: ``|raw - bias|`` (signed) or ``raw`` (absolute)."""
    out = raw.copy()
    for c, ch in enumerate(channels):
        if ch.signed:
            out[c] = np.abs(raw[c] - bias[c])
    return out


def run_lengths(x: B) -> NDArray[np.int64]:
    """Length of the run of True ending at each index (0 where False)."""
    idx = np.arange(len(x))
    last_false = np.maximum.accumulate(np.where(~x, idx, -1)) if len(x) else idx
    return np.where(x, idx - last_false, 0)


@dataclass(frozen=True, slots=True)
class Decision:
    """The detector's verdict on one motor.

    Attributes:
        state: (N,) state codes (indices into :data:`companion.detect.config.STATES`).
        fault_index: the sample where the fault was confirmed, or -1.
        fault_channel: the channel that confirmed it, or "".
        stats: (C, N) the statistics compared with the thresholds.
    """

    state: NDArray[np.int8]
    fault_index: int
    fault_channel: str
    stats: F64

    @property
    def fault(self) -> bool:
        return self.fault_index >= 0


def decide(
    s: MotorStats,
    channels: Sequence[Channel],
    bias: Sequence[float],
    thresholds: Sequence[float],
    confirm_samples: int,
) -> Decision:
    """Thresholds, confirmation and the per-sample states of one motor.

    A signed channel confirms on either side separately: ``raw - bias`` above the threshold
    for ``confirm_samples`` samples, or below minus the threshold for as long (a smoothed
    error does not jump from one side to the other between two samples; counting the sides
    apart makes the calibration's block statistics exact).
    """
    stats = channel_stats(s.raw, channels, bias)
    n = stats.shape[1]
    over_any = np.zeros(n, bool)
    fault_index, fault_channel = -1, ""
    with np.errstate(invalid="ignore"):
        for c, (ch, tau) in enumerate(zip(channels, thresholds, strict=True)):
            sides = (
                [s.raw[c] - bias[c] > tau, s.raw[c] - bias[c] < -tau]
                if ch.signed
                else [s.raw[c] > tau]
            )
            for over in sides:
                over_any |= over
                hits = np.flatnonzero(run_lengths(over) >= confirm_samples)
                if hits.size and (fault_index < 0 or hits[0] < fault_index):
                    fault_index, fault_channel = int(hits[0]), ch.name
    state = np.full(n, STATE_CODE["ok"], np.int8)
    state[over_any] = STATE_CODE["warning"]
    full = np.all(np.isfinite(stats), axis=0) if len(channels) else np.ones(n, bool)
    # a channel over its threshold is a warning even while a longer window is still filling
    state[~(s.active & full) & ~over_any] = STATE_CODE["starting"]
    state[~s.in_envelope] = STATE_CODE["out_of_envelope"]
    state[~s.valid] = STATE_CODE["sensor_invalid"]
    if fault_index >= 0:
        state[fault_index:] = STATE_CODE["fault"]
    return Decision(state, fault_index, fault_channel, stats)
