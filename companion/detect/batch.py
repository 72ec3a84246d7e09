"""The detector over one motor's whole recording at once: calibration and bulk evaluation.

It decides exactly what :class:`companion.detect.stream.Pipeline` decides sample by sample (the
tests hold the two together); arrays instead of a loop make hundreds of simulated flight
hours affordable. Predictions come from the same compiled streams the pipeline runs
(:func:`predictions`), so the only difference is where the loop is.

Per sample, in order of precedence (the state the pipeline reports):
1. ``fault`` once confirmed (latched);
2. ``not_monitoring``: a spinning motor (throttle at or above idle; without a fresh set-point,
   rpm at least ``rpm_floor``) that has not been in a deciding state (ok, warning, fault) for
   ``not_monitoring_s``, with the reason (:data:`companion.kinds.REASONS`): never
   silently off;
3. ``command_lost``: the set-point paired with the reading is older than
   ``setpoint_timeout_s`` or missing: the reading is never assessed against a stale command
   (the streams get NaN for it, which restarts their history);
4. ``sensor_invalid``: a NaN or physically impossible reading, or a jumping error counter
   (the streams get NaN for it too); and, before 3, a reading whose ESC index more than one
   source claims (``conflict``; reason ``conflicting_sources`` from its first sample): none of
   its values is taken, since which source is the motor cannot be told;
5. ``out_of_envelope``: throttle or voltage outside the model's training envelope (plus a
   margin). Measured rpm and temperature are not checked against the envelope: they are the
   model's outputs, and leaving their training range is evidence of a fault, not a reason to
   abstain;
6. ``warning`` when a statistic is above its threshold (even while another channel's longer
   window is still filling);
7. ``starting``: below idle throttle, too little history, the spool-up grace after a motor
   (re)enters the defined region, or a smoothing window not yet full; else ``ok``.
A channel's fault is confirmed when its statistic stays above its threshold for
``confirm_samples`` consecutive samples.

What each sample does to a motor's smoothing windows and confirmation counts:
- *clear* (an invalid reading, a lost command, below idle, the one-step stream restarting):
  the windows empty and the counts reset, as after a restart;
- *hold* (out of the envelope, and the grace and free-run restart after coming back into
  it): nothing changes. A failing motor's command rises towards saturation, which is where
  the shipped envelope ends; clearing there would make the detector forget what it had seen
  at exactly the wrong moment;
- *active*: the sample enters the windows and the counts go on.
Common-mode removal only takes other motors' values assigned within the telemetry timeout: a
motor that fell silent, or is held, stops voting.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.detect import rules
from companion.detect.arrays import FREE_RUN_OUTPUTS, MIN_OTHERS, MotorArrays
from companion.detect.config import SIGNAL_INDEX, STALL, Channel, DetectorConfig
from companion.detect.diagnosis import UNDIAGNOSED, Diagnosis, diagnose
from companion.detect.load import emf_errors, load_errors
from companion.detect.residuals import signed_errors
from companion.detect.thermal import thermal_errors
from companion.kinds import DECIDING_STATES, REASONS, STATES

F64 = NDArray[np.float64]
B = NDArray[np.bool_]
STATE_CODE: Mapping[str, int] = {name: i for i, name in enumerate(STATES)}
REASON_CODE: Mapping[str, int] = {name: i for i, name in enumerate(REASONS)}
DEFAULT_MAX_GAP_S = 0.03
"""The compiled streams' gap limit for a 100 Hz model (3 sample periods): a reading further
from the previous one restarts the motor's history."""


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
    if m.conflict is not None:
        ok &= ~m.conflict
    return np.asarray(ok, bool)


def command_lost_mask(m: MotorArrays, cfg: DetectorConfig) -> B:
    """:func:`companion.detect.rules.command_lost` over a recording (``setpoint_timeout_s``)."""
    return rules.command_lost(m.throttle, m.setpoint_age, cfg.setpoint_timeout_s)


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
    # neither stream ever sees a reading paired with a stale command: it restarts instead
    valid = [valid_mask(m, cfg) & ~command_lost_mask(m, cfg) for m in motors]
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
        raw: (C, N) smoothed signed or absolute errors per channel (NaN where undefined, and
            on held samples).
        errors: (N, 3) the one-step per-sample E_rpm, E_P, E_T with DESIGN.md's floors (the
            tables' errors).
        command_lost: (N,) no fresh set-point (:func:`command_lost_mask`).
        touched: (N,) samples that change the windows and counts (active or clearing); the
            others hold them (module docstring).
        spinning: (N,) :func:`companion.detect.rules.spinning`.
        gap: (N,) the reading came more than the streams' gap limit after the previous one.
        abstained: (N,) a common-mode channel had too few fresh other motors (set by
            :func:`remove_common_mode`).
        t: (N,) the sample times (for :func:`decide`'s not-monitoring timer).
        stalled: (N,) the stall rule holds at the sample (:func:`stall_mask`).
        conflict: (N,) :attr:`MotorArrays.conflict` (all False when it is None).
    """

    valid: B
    in_envelope: B
    active: B
    raw: F64
    errors: F64
    command_lost: B
    touched: B
    spinning: B
    gap: B
    abstained: B
    t: F64
    stalled: B
    conflict: B | None = None


def stall_mask(m: MotorArrays, cfg: DetectorConfig, valid: B, command_lost: B) -> B:
    """Readings of a stopped motor (``DetectorConfig.stall_rpm``): valid, paired with a fresh
    set-point at or above ``stall_throttle``, ``spool_up_s`` or longer into a run of such
    readings at or above idle, and an rpm below ``stall_rpm``. No model and no envelope: a
    stopped rotor is told from the readings alone, also where the channels abstain."""
    if cfg.stall_rpm <= 0.0 or not len(m):
        return np.zeros(len(m), bool)
    with np.errstate(invalid="ignore"):
        driven = valid & ~command_lost & (m.throttle >= cfg.idle_throttle)
        start = _runs_start(driven)
        since = np.where(driven, m.t - m.t[np.maximum(start, 0)], -1.0)
        return (
            driven
            & (since >= cfg.spool_up_s)
            & (m.throttle >= cfg.stall_throttle)
            & (m.measured[:, 0] < cfg.stall_rpm)
        )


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


def _trailing_mean(x: F64, mask: B, m: int) -> F64:
    """Mean of each value and the ones before it inside its run of ``mask``, ``m`` in all (fewer
    at a run's start: a window's fill time stays its own); NaN outside the runs."""
    out = np.full(len(x), np.nan)
    if not len(x):
        return out
    start = _runs_start(mask)
    i = np.flatnonzero(mask)
    lo = np.maximum(start[i], i + 1 - m)
    cs = np.concatenate([[0.0], np.cumsum(np.where(mask, x, 0.0))])
    out[i] = (cs[i + 1] - cs[lo]) / (i + 1 - lo)
    return out


def _last_set(setter: NDArray[np.int8]) -> B:
    """For each index, the value (1 or 0) of the last non-negative ``setter`` strictly before
    it (0 before any): a sequential flag, vectorised."""
    idx = np.arange(len(setter))
    where = np.maximum.accumulate(np.where(setter >= 0, idx, -1)) if len(setter) else idx
    prev = np.r_[-1, where[:-1]] if len(setter) else where
    return np.where(prev >= 0, setter[np.maximum(prev, 0)] == 1, False)


def motor_stats(
    m: MotorArrays,
    one_step: NDArray[np.floating],
    free_run: NDArray[np.floating],
    envelope: Mapping[str, tuple[float, float]],
    cfg: DetectorConfig,
    *,
    max_gap_s: float = DEFAULT_MAX_GAP_S,
) -> MotorStats:
    """Masks and smoothed channel errors of one motor (see the module docstring).

    Args:
        max_gap_s: the streams' gap limit (:meth:`companion.model.predictor.Predictor.stream`),
            to name ``rate_too_low`` as the reason a motor is not monitored.
    """
    valid = valid_mask(m, cfg)
    env = envelope_mask(m, envelope, cfg.envelope_margin)
    lost = command_lost_mask(m, cfg)
    floors = {"rpm_floor": cfg.rpm_floor, "power_floor_w": cfg.power_floor_w}
    idle = cfg.idle_throttle
    e1 = signed_errors(one_step, m.measured, m.throttle, idle_throttle=idle, **floors)
    ef = signed_errors(free_run, m.measured, m.throttle, idle_throttle=idle, **floors)
    table = np.abs(signed_errors(one_step, m.measured, m.throttle, idle_throttle=idle))
    ready = np.all(np.isfinite(np.asarray(one_step)), axis=1)
    with np.errstate(invalid="ignore"):
        usable = valid & ~lost & ready & (m.throttle >= cfg.idle_throttle)
    usable &= np.all(np.isfinite(e1), axis=1)
    clear = ~usable
    out_env = usable & ~env
    free_ok = np.all(np.isfinite(ef[:, :2]), axis=1)
    defined = usable & env & free_ok
    start = _runs_start(defined)
    since = np.where(defined, m.t - m.t[np.maximum(start, 0)], -1.0)
    active = defined & (since >= cfg.spool_up_s)
    # waiting (the free run restarting, the grace) holds after an excursion, else clears
    waiting = usable & env & ~active
    setter = np.full(len(m), -1, np.int8)
    setter[out_env] = 1
    setter[clear | active] = 0
    frozen = _last_set(setter)
    touched = active | clear | (waiting & ~frozen)
    raw = np.full((len(cfg.channels), len(m)), np.nan)
    idx = np.flatnonzero(touched)
    loads: dict[str, F64] = {}
    rpm, volt, amp = m.measured[:, 0], m.measured[:, 1], m.measured[:, 2]
    if any(ch.signal == "torque" for ch in cfg.channels):
        loads["torque"] = load_errors(m.t, rpm, volt, amp, m.throttle, cfg.load, idle_throttle=idle)
    if any(ch.signal == "emf" for ch in cfg.channels):
        loads["emf"] = emf_errors(rpm, volt, amp, m.throttle, cfg.load, idle_throttle=idle)
    # A load window restarts at the first active reading after a held one. Held, a motor's
    # windows stop while the other motors' go on; the model channels' errors barely move
    # with the flight, but the load's common part does (a climb's inflow lowers every
    # rotor's torque coefficient by tenths), so a 1.5 s window held over an excursion and
    # compared with windows that moved on reads the flight's change as this motor's:
    # measured, a healthy motor whose voltage reading dipped below the envelope on a
    # quarter-charged battery confirmed load.torque.150 at +0.087 (40 closed-loop hours).
    held = ~touched
    load_active = active & ~np.r_[False, held[:-1]] if len(m) else active
    if any(ch.source == "thermal" for ch in cfg.channels):
        # the thermal state takes every valid reading, whatever the detector's (module docstring
        # of companion.detect.thermal): the temperature does not restart when the windows do
        loads["thermal"] = thermal_errors(
            m.t, volt, amp, m.measured[:, 3], valid, cfg.thermal, m.conflict
        )
    for c, ch in enumerate(cfg.channels):
        if ch.source == "thermal":
            raw[c, idx] = _moving_mean(loads["thermal"][idx], active[idx], ch.n_filt)
            continue
        if ch.source == "load":
            el = loads[ch.signal]
            # undefined at an active reading only after a reading not later than the one
            # before: no evidence, as the pipeline counts it (never a poisoned window)
            e = np.where(np.isfinite(el[idx]), el[idx], 0.0)
            if ch.signal == "torque" and cfg.torque_smoothing > 1:  # load.py, "A shaking rotor"
                e = _trailing_mean(e, load_active[idx], cfg.torque_smoothing)
            raw[c, idx] = _moving_mean(e, load_active[idx], ch.n_filt)
            continue
        e = (ef if ch.source == "free_run" else e1)[idx, SIGNAL_INDEX[ch.signal]]
        raw[c, idx] = _moving_mean(e if ch.signed else np.abs(e), active[idx], ch.n_filt)
    gap = np.r_[False, np.diff(m.t) > max_gap_s] if len(m) else np.zeros(0, bool)
    return MotorStats(
        valid,
        env,
        active,
        raw,
        table,
        lost,
        touched,
        rules.spinning(m.throttle, m.measured[:, 0], lost, cfg.idle_throttle, cfg.rpm_floor),
        gap,
        np.zeros(len(m), bool),
        m.t,
        stall_mask(m, cfg, valid, lost),
        np.zeros(len(m), bool) if m.conflict is None else np.asarray(m.conflict, bool),
    )


def remove_common_mode(
    times: Sequence[F64],
    stats: Sequence[MotorStats],
    channels: Sequence[Channel],
    timeout_s: float = 0.1,
) -> list[MotorStats]:
    """The vehicle's motors with each common-mode channel's smoothed error replaced by its
    difference from the median of its own and the other motors' newest values: each other
    motor's value last assigned at or before the sample, and no older than ``timeout_s`` (the
    telemetry timeout: a silent or held motor does not vote). NaN, and counted in
    ``abstained``, where fewer than :data:`MIN_OTHERS` others have such a value. Fewer than
    three motors: unchanged."""
    if len(stats) < 1 + MIN_OTHERS or not any(ch.common_mode for ch in channels):
        return list(stats)
    # each motor's assignments (touched samples) and their times
    assigned = [(t[s.touched], s.raw[:, s.touched]) for t, s in zip(times, stats, strict=True)]
    out = []
    for i, (t, s) in enumerate(zip(times, stats, strict=True)):
        raw = s.raw.copy()
        abstained = s.abstained.copy()
        for c, ch in enumerate(channels):
            if not ch.common_mode:
                continue
            others = []
            for j, (tj, rj) in enumerate(assigned):
                if j == i:
                    continue
                k = np.searchsorted(tj, t, side="right") - 1
                kk = np.maximum(k, 0)
                fresh = (k >= 0) & (t - tj[kk] <= timeout_s) if len(tj) else np.zeros(len(t), bool)
                others.append(np.where(fresh, rj[c][kk] if len(tj) else np.nan, np.nan))
            # the motor itself is one of the values: with two others, the median of three
            # stays a healthy motor's value when one of the others has failed (a median of
            # two would be their mean, half the failure)
            o = np.stack([*others, s.raw[c]])
            enough = np.sum(np.isfinite(o[:-1]), axis=0) >= MIN_OTHERS
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
                med = np.nanmedian(o, axis=0)
            raw[c] = np.where(enough, s.raw[c] - med, np.nan)
            abstained |= np.isfinite(s.raw[c]) & ~enough
        out.append(replace(s, raw=raw, abstained=abstained))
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
        state: (N,) state codes (indices into :data:`companion.kinds.STATES`).
        fault_index: the sample where the fault was confirmed, or -1.
        fault_channel: the channel that confirmed it, or "".
        stats: (C, N) the statistics compared with the thresholds.
        reason: (N,) why the motor is ``not_monitoring`` (indices into
            :data:`companion.kinds.REASONS`; 0 = "" elsewhere).
    """

    state: NDArray[np.int8]
    fault_index: int
    fault_channel: str
    stats: F64
    reason: NDArray[np.int8]
    fault_side: int = 0
    """+1: the confirming statistic was above (measured more than predicted, or an absolute
    channel); -1: below (a signed channel's lower side, or the stall rule); 0: no fault."""
    diagnosis: Diagnosis = UNDIAGNOSED
    """Which fault and how bad (:mod:`companion.detect.diagnosis`)."""

    @property
    def fault(self) -> bool:
        return self.fault_index >= 0

    def monitored(self, spinning: B) -> float:
        """The fraction of spinning samples in a deciding state (NaN if none spun)."""
        n = int(np.sum(spinning))
        if not n:
            return float("nan")
        deciding = np.isin(self.state, [STATE_CODE[x] for x in DECIDING_STATES])
        return float(np.sum(deciding & spinning)) / n


def decide(
    s: MotorStats,
    channels: Sequence[Channel],
    bias: Sequence[float],
    thresholds: Sequence[float],
    confirm_samples: int,
    *,
    not_monitoring_s: float = DetectorConfig().not_monitoring_s,
) -> Decision:
    """Thresholds, confirmation and the per-sample states of one motor.

    A signed channel confirms on either side separately: ``raw - bias`` above the threshold
    for ``confirm_samples`` samples, or below minus the threshold for as long (a smoothed
    error does not jump from one side to the other between two samples; counting the sides
    apart makes the calibration's block statistics exact). Only touched samples count: a held
    sample neither adds to a run nor breaks it.
    """
    stats = channel_stats(s.raw, channels, bias)
    n = stats.shape[1]
    over_any = np.zeros(n, bool)
    fault_index, fault_channel, fault_side = -1, "", 0
    idx = np.flatnonzero(s.touched)
    with np.errstate(invalid="ignore"):
        for c, (ch, tau) in enumerate(zip(channels, thresholds, strict=True)):
            sides = (
                [s.raw[c] - bias[c] > tau, s.raw[c] - bias[c] < -tau]
                if ch.signed
                else [s.raw[c] > tau]
            )
            for side, over in zip((1, -1), sides, strict=False):
                over_any |= over
                hits = idx[np.flatnonzero(rules.confirmed(run_lengths(over[idx]), confirm_samples))]
                if hits.size and (fault_index < 0 or hits[0] < fault_index):
                    fault_index, fault_channel, fault_side = int(hits[0]), ch.name, side
    # the stall rule counts every reading (a held or invalid one breaks its run: stall_mask)
    over_any |= s.stalled
    hits = np.flatnonzero(rules.confirmed(run_lengths(s.stalled), confirm_samples))
    if hits.size and (fault_index < 0 or hits[0] < fault_index):
        fault_index, fault_channel, fault_side = int(hits[0]), STALL, -1
    state = np.full(n, STATE_CODE["ok"], np.int8)
    state[over_any] = STATE_CODE["warning"]
    full = np.all(np.isfinite(stats), axis=0) if len(channels) else np.ones(n, bool)
    # a channel over its threshold is a warning even while a longer window is still filling
    state[~(s.active & full) & ~over_any] = STATE_CODE["starting"]
    state[~s.in_envelope] = STATE_CODE["out_of_envelope"]
    state[~s.valid] = STATE_CODE["sensor_invalid"]
    state[s.command_lost] = STATE_CODE["command_lost"]
    conflict = np.zeros(n, bool) if s.conflict is None else s.conflict
    state[conflict] = STATE_CODE["sensor_invalid"]
    reason = np.zeros(n, np.int8)
    # never silently off: a spinning motor undecided for too long is an alarm with a reason
    deciding = np.isin(state, [STATE_CODE[x] for x in DECIDING_STATES])
    undecided = s.spinning & ~deciding
    start = _runs_start(undecided)
    since = np.where(undecided, s.t - s.t[np.maximum(start, 0)], -1.0)
    off = undecided & (since >= not_monitoring_s)
    if off.any():
        why = np.full(n, REASON_CODE["starting"], np.int8)
        why[s.abstained] = REASON_CODE["too_few_motors"]
        why[s.gap] = REASON_CODE["rate_too_low"]
        why[state == STATE_CODE["out_of_envelope"]] = REASON_CODE["out_of_envelope"]
        why[state == STATE_CODE["sensor_invalid"]] = REASON_CODE["invalid_readings"]
        why[state == STATE_CODE["command_lost"]] = REASON_CODE["no_setpoints"]
        reason[off] = why[off]
        state[off] = STATE_CODE["not_monitoring"]
    reason[conflict] = REASON_CODE["conflicting_sources"]
    found = UNDIAGNOSED
    if fault_index >= 0:
        state[fault_index:] = STATE_CODE["fault"]
        reason[fault_index:] = 0
        at = s.raw[:, fault_index]
        dev = [
            float(v - b) if ch.signed else float(v)
            for ch, v, b in zip(channels, at, bias, strict=True)
        ]
        found = diagnose(channels, fault_channel, fault_side, dev, thresholds)
    return Decision(state, fault_index, fault_channel, stats, reason, fault_side, found)


def common_cause(
    fault_t: Sequence[float | None], window_s: float
) -> tuple[float, tuple[int, ...]] | None:
    """The first time at which :func:`~companion.detect.rules.common_cause_quorum` of the
    vehicle's motors have confirmed faults within ``window_s`` of each other, and those motors;
    None if never.

    Args:
        fault_t: per motor, the time its fault was confirmed (None: never).
    """
    need = rules.common_cause_quorum(len(fault_t))
    confirmed = sorted((t, i) for i, t in enumerate(fault_t) if t is not None)
    for k in range(need - 1, len(confirmed)):
        t = confirmed[k][0]
        group = [i for ti, i in confirmed[: k + 1] if t - ti <= window_s]
        if len(group) >= need:
            return t, tuple(sorted(group))
    return None
