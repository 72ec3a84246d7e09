"""Bring a calibration to a new airframe from a few minutes of a known-healthy recording.

``companion train adapt`` (:mod:`companion.train.adapt_command`) runs this; it is pure (no
I/O): recordings come in as :class:`~companion.detect.adapt_check.AdaptMotor` arrays, a
:class:`~companion.detect.calibration.Calibration` goes out.

The two steps before it have modules of their own: :mod:`companion.detect.adapt_check`, **the
healthy check** (a damaged propeller must not become the new normal: :func:`healthy_check`,
:class:`AdaptRefused`), and :mod:`companion.detect.adapt_kv`, **the motors' KV measured** on the
recording (:func:`measured_kv`: the load model's KV is the datasheet's, which may not be this
airframe's).

**The recalibration.** Biases and thresholds are fitted on the recording as
:class:`~companion.detect.calibration.CalibrationData` fits them, on the statistics the
detector thresholds (common mode removed within each recording of three motors or more),
so the recording needs :data:`~companion.detect.calibration.MIN_BLOCKS` blocks: 1,000 s of
active motor time, e.g. 4 motors x 4.5 min of flight inside the envelope (the shipped model's
narrow voltage envelope leaves about half of a simulated flight active). The biases are the
recording's: that is the point of adapting. The thresholds borrow from the base:

1. **The shape is the base's.** A threshold is the extreme-value law's quantile at a block
   exceedance of about 1e-7; from 100-200 blocks the GEV shape (the tail's heaviness) is the
   least certain parameter, and the quantile that far out depends on it almost alone: a
   user's three healthy 7-minute flights gave ``free_run.power.50`` a threshold of 7.35
   against an observed maximum of 0.187, which switches the channel off. As in regional
   frequency analysis (Hosking and Wallis 1997), the shape comes from the large sample, the
   base calibration's fit of the same channel (thousands of blocks: ``gev_shape``), and only
   location and scale from the airframe's block maxima, by probability-weighted moments
   (:func:`~companion.detect.calibration.fit_gev_shape_fixed`): the airframe sets the level
   and spread of its residuals, the model and its smoothing set the tail. A channel the base
   does not have, or whose base fit cannot lend its shape (a shape outside (-1, 1); a fit on
   fewer than :data:`BASE_MIN_BLOCKS` blocks or on no more than the recording's, whose shape
   is no better known than the recording's: a test base fitted on 152 blocks of two simulated
   flights came out with shapes of -0.27 to -0.35 and a threshold of 5.7), gets today's
   full fit, and the report says so. The full fit's threshold is recorded beside, for
   comparison.
2. **Bounded above by** :data:`MAX_RATIO` (5) **times the observed maximum** of the airframe's
   own statistic. Why 5: the ratio of the target quantile to the largest of ``n`` blocks is
   ``(1 - y_p^k) / (1 - y_n^k)`` for a law of location 0 (the largest it gets for a
   non-negative statistic; y = -ln F), with ``y_p`` the target (2.3e-7 signed, 1.2e-7
   absolute) and ``y_n`` ~ 1/n: at n = 100 it is 3.3-3.5 for the Gumbel law (k = 0: three
   of the shipped channels) and 3.9 for k = -0.03 (the shipped ``free_run.power.50``); one
   time in ten the maximum of 100 blocks falls low enough to make these 4.1-4.2 and 4.9. So 5
   bounds what a shipped shape can honestly extrapolate from 100 blocks (more blocks, or a
   stand's larger per-motor share of the rate, give less), and beyond it the fit's tail is
   not the data's. A base of a heavier tail (the benchmark's bench ``free_run.power.50``,
   k = -0.32, implies about 39) is capped by it: its false-fault rate then rests on the cap,
   not on the fit, and the report says ``capped``.
3. **Bounded below by the base threshold** (``max(bounded fit, base)``, as before): a few
   minutes of data cannot justify a tighter threshold than the hours behind the base did.
   This bound wins over 2 when both apply.

**Reported per channel** (the command's report, the calibration's ``data["adapt"]``, the
result's ``channel_report``): the method (base shape or full fit), the fitted, the full-fit,
the capped and the final threshold, the observed maximum and the final threshold's ratio to
it. A channel is **effectively off**, with a warning in :attr:`AdaptResult.warnings`, when

- its threshold is at least :data:`OFF_LEVEL` (1.0): the statistics are errors relative to
  the prediction, and a stopped motor, the largest deviation any simulated fault produces on
  any channel (docs/evaluation.md, "Why: the statistics before the threshold": motor_stop's
  median 0.97-1.00 on every channel, every other condition below 0.37), is -1: nothing the
  benchmark knows can confirm above it; or
- its ratio to the observed maximum is above :data:`OFF_RATIO` (10): a fault would have to
  exceed ten times the largest healthy excursion of the airframe (the shipped thresholds sit
  at 1.3-1.8 times their own observed maxima; with bound 2 only the base floor can get here,
  on an airframe much quieter than the base's).

**A single-motor recording** (every recording of fewer than three motors: a stand, one ESC)
gives a calibration for that stand: its config records ``n_motors`` 1 (the most motors in a
recording), and the common-mode channels are fitted without the common-mode step (the
detector skips the step below three motors, :class:`~companion.detect.config.Channel`, so
this is the statistic it will threshold). They are kept rather than dropped because the free
run is what sees a steady offset (a stopped motor, weakened magnets) and a stand has no
inflow or gust to remove; their shape is still borrowed from the base's fit of the channel
(the same model and smoothing; there with the common mode removed, which on a stand is
nothing), and the record says so. Such a calibration is refused on a vehicle of three motors
or more, and the shipped one on fewer, by
:func:`~companion.detect.calibration.check_motor_count`. Recordings of both kinds in one
adaptation are refused (different statistics).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Final

from companion.detect.adapt_check import (
    DEFAULT_LIMITS,
    AdaptLimits,
    AdaptMotor,
    AdaptRefused,
    HealthCheck,
    by_recording,
    detector_stats,
    healthy_check,
    refusal_message,
)
from companion.detect.adapt_kv import measured_kv
from companion.detect.arrays import MIN_OTHERS
from companion.detect.calibration import (
    Calibration,
    CalibrationData,
    CalibrationError,
    ChannelCalibration,
    channel_floor,
    model_fingerprint,
)
from companion.detect.config import DetectorConfig

ADAPT_FORMAT: Final = "companion-adapt/1"
MAX_RATIO: Final = 5.0
"""An adapted threshold is at most this many times the airframe's own observed maximum
(module docstring, "The recalibration" 2: why 5)."""
OFF_RATIO: Final = 10.0
"""A threshold more than this many times the observed maximum: the channel is effectively
off."""
OFF_LEVEL: Final = 1.0
"""A threshold at or above this relative error: the channel is effectively off (a stopped
motor's error is -1, the largest any simulated fault produces)."""
BASE_MIN_BLOCKS: Final = 1000
"""A base fit lends its GEV shape only when it rests on at least this many blocks (2.8
motor-hours at 10 s) and on more than the recording's: otherwise its shape is no better
known than the recording's own (a base fitted on 150 blocks can be as far off)."""


@dataclass(frozen=True)
class AdaptResult:
    """An adapted calibration and how it came about.

    Attributes:
        calibration: the new calibration (base's config, or with ``n_motors`` of a stand; the
            recording's biases; thresholds ``max(min(fit, MAX_RATIO x observed max), base)``).
        base: the calibration adapted from.
        check: the healthy check (made with the model the base belongs to).
        threshold_fit: per channel, the threshold the recording gives with the base's shape
            (or the full fit where the base has none), before the bounds.
        motor_minutes: active motor-minutes used.
        overridden: the problems ``force`` overrode (empty without).
        channel_report: per channel, how its threshold came about (:func:`adapt`: method,
            fits, bounds, ratio to the observed maximum, effectively off); JSON-serialisable,
            also in the calibration's ``data["adapt"]["channels"]``.
        notes: the adaptation's own warnings (full fits, caps, channels effectively off,
            a stand's calibration).
    """

    calibration: Calibration
    base: Calibration
    check: HealthCheck
    threshold_fit: Mapping[str, float]
    motor_minutes: float
    overridden: tuple[str, ...]
    channel_report: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def warnings(self) -> tuple[str, ...]:
        """The healthy check's warnings, then the adaptation's."""
        return (*self.check.warnings, *self.notes)

    @property
    def effectively_off(self) -> tuple[str, ...]:
        """The channels whose adapted threshold switches them off (module docstring)."""
        return tuple(k for k, v in self.channel_report.items() if v.get("effectively_off"))


def stand_config(cfg: DetectorConfig, motors: Sequence[AdaptMotor]) -> DetectorConfig:
    """The config to calibrate: ``cfg`` for recordings of vehicles (three motors or more);
    for recordings of fewer (a stand, one ESC), ``cfg`` with ``n_motors`` the most motors in
    a recording (module docstring: the common-mode channels are then fitted without it).

    Raises:
        CalibrationError: recordings of both kinds (their common-mode channels are different
            statistics).
    """
    need = 1 + MIN_OTHERS
    counts = {rec: len(idx) for rec, idx in by_recording(motors).items()}
    small = sorted(r for r, n in counts.items() if n < need)
    if not small:
        return cfg
    if len(small) < len(counts):
        big = sorted(r for r in counts if r not in small)
        raise CalibrationError(
            f"adapt: {', '.join(small)} hold fewer than {need} motors (a stand: no common mode) "
            f"and {', '.join(big)} {need} or more (a vehicle: common mode removed); their "
            "statistics differ: adapt a stand and a vehicle separately"
        )
    return replace(cfg, n_motors=max(counts.values()))


def _usable(old: ChannelCalibration | None, n_blocks: int) -> str:
    """Why the base's fit of a channel cannot lend its shape to a fit on ``n_blocks`` ("" when
    it can)."""
    if old is None:
        return "the base calibration has no such channel"
    if not (math.isfinite(old.gev_shape) and -1.0 < old.gev_shape < 1.0):
        return f"the base's GEV shape {old.gev_shape} is unusable"
    if old.n_blocks < max(BASE_MIN_BLOCKS, n_blocks + 1):
        return (
            f"the base's fit rests on {old.n_blocks} blocks (lends its shape from "
            f"{BASE_MIN_BLOCKS:,} and more than the recording's {n_blocks})"
        )
    return ""


def _bound(
    new: ChannelCalibration,
    full: ChannelCalibration,
    old: ChannelCalibration | None,
    why_full: str,
    common_mode: bool,
    tolerance: float = 0.0,
) -> tuple[float, dict[str, Any], list[str]]:
    """The bounded threshold of one channel, its record and its warnings (module docstring).

    Args:
        tolerance: the channel's own floor (:func:`~companion.detect.calibration.channel_floor`:
            the airframe's KV tolerance for a back-EMF channel), below which no bound takes it.
    """
    fit = new.threshold
    obs = new.observed_max
    cap = MAX_RATIO * obs if obs > 0 else math.inf
    bounded = min(fit, cap)
    floor = old.threshold if old is not None else 0.0
    final = max(bounded, floor, tolerance)
    ratio = final / obs if obs > 0 else math.inf
    capped = fit > cap
    floored = floor > bounded
    name = new.name
    notes: list[str] = []
    if why_full:
        notes.append(
            f"{name}: {why_full}: full extreme-value fit on {new.n_blocks} blocks (shape "
            f"{new.gev_shape:+.2f}), bounded by {MAX_RATIO:g} x the observed maximum"
        )
    if capped:
        notes.append(
            f"{name}: the fit's threshold {fit:.4g} is {fit / obs:.1f} x the observed maximum "
            f"{obs:.4g}; capped at {MAX_RATIO:g} x ({cap:.4g}): the tail beyond the data is "
            "the cap's, not the fit's"
        )
    off: list[str] = []
    if final >= OFF_LEVEL:
        off.append(
            f"threshold {final:.4g} >= {OFF_LEVEL:g}: no simulated fault (a stopped motor is "
            "-1) confirms above it"
        )
    if ratio > OFF_RATIO and final <= tolerance:
        notes.append(
            f"{name}: threshold {final:.4g} is the airframe's KV tolerance ({ratio:.1f} x the "
            f"largest healthy value {obs:.4g}): motors differing by less read as healthy"
        )
    elif ratio > OFF_RATIO:
        off.append(
            f"threshold {final:.4g} is {ratio:.1f} x the largest healthy value {obs:.4g} (limit "
            f"{OFF_RATIO:g} x)" + (": the base threshold floors it" if floored else "")
        )
    if off:
        notes.append(f"{name}: effectively OFF: {'; '.join(off)}")
    record: dict[str, Any] = {
        "method": "full_fit" if why_full else "base_shape",
        "full_fit_reason": why_full,
        "common_mode": common_mode,
        "gev_shape": new.gev_shape,
        "gev_scale": new.gev_scale,
        "gev_location": new.gev_location,
        "base_gev_shape": old.gev_shape if old is not None else None,
        "base_n_blocks": old.n_blocks if old is not None else None,
        "n_blocks": new.n_blocks,
        "observed_max": obs,
        "threshold_fit": fit,
        "threshold_full_fit": full.threshold,
        "full_fit_gev_shape": full.gev_shape,
        "cap": cap if math.isfinite(cap) else None,
        "capped": capped,
        "base_threshold": old.threshold if old is not None else None,
        "floored_by_base": floored,
        "threshold": final,
        "ratio_to_observed_max": ratio if math.isfinite(ratio) else None,
        "effectively_off": bool(off),
        "off_reasons": off,
    }
    return final, record, notes


def adapt(
    model_predictor: Any,
    motors: Sequence[AdaptMotor],
    base: Calibration,
    *,
    force: bool = False,
    base_file: str = "",
    limits: AdaptLimits = DEFAULT_LIMITS,
    check: HealthCheck | None = None,
    config: DetectorConfig | None = None,
) -> AdaptResult:
    """Recalibrate ``base`` for the airframe of ``motors`` (module docstring).

    Args:
        model_predictor: a Predictor of the model to calibrate for.
        motors: the known-healthy recording's motors.
        base: the calibration adapted from (its config is kept unless ``config``; its GEV
            shapes are kept, its thresholds are floors).
        force: adapt even when the healthy check finds problems (they are recorded).
        base_file: where ``base`` came from (recorded in the new calibration's data).
        limits: the healthy check's limits.
        check: a healthy check already made (with the model ``base`` belongs to: the
            fine-tuning path checks before training and recalibrates the trained model).
            None: check now, with ``model_predictor``.
        config: the detector config to calibrate (default: the base's); a channel the base
            lacks gets the full fit and no floor.

    Raises:
        AdaptRefused: the check found problems and ``force`` is not set.
        CalibrationError: ``base`` is for another model (when checking now), too little
            data (how much there was, how much is needed), or stand and vehicle recordings
            mixed.
    """
    cfg = stand_config(config if config is not None else base.config, motors)
    if check is None:
        check = healthy_check(model_predictor, motors, base, limits=limits)
    if check.problems and not force:
        raise AdaptRefused(refusal_message(check), check)
    cfg, kv_note = measured_kv(cfg, motors)
    data, full, fitted, why_full = _fits(model_predictor, motors, base, cfg, check)
    old_of = {c.name: c for c in base.channels}
    stand = cfg.n_motors < 1 + MIN_OTHERS
    notes: list[str] = [kv_note] if kv_note else []
    if stand and any(ch.common_mode for ch in cfg.channels):
        cm = ", ".join(ch.name for ch in cfg.channels if ch.common_mode)
        notes.append(
            f"recordings of fewer than {1 + MIN_OTHERS} motors (a stand): this calibration is "
            f"for n_motors {cfg.n_motors}; {cm} fitted without the common-mode step (the "
            "detector skips it below 3 motors), with the base's shape (fitted there with it); "
            "check_motor_count refuses this calibration on a vehicle of 3 motors or more"
        )
    channels = []
    fit_tau: dict[str, float] = {}
    records: dict[str, dict[str, Any]] = {}
    for ch, new, whole in zip(cfg.channels, fitted.channels, full.channels, strict=True):
        tau, records[ch.name], more = _bound(
            new,
            whole,
            old_of.get(ch.name),
            why_full[ch.name],
            ch.common_mode and not stand,
            channel_floor(cfg, ch.signal),
        )
        fit_tau[ch.name] = new.threshold
        notes += more
        channels.append(replace(new, threshold=tau))
    motor_minutes = data.active_s / 60.0
    overridden = check.problems if force else ()
    recordings = sorted({m.recording for m in motors})
    description = {
        **dict(fitted.data),
        **_adapt_record(base, base_file, recordings, motor_minutes, fit_tau, records, cfg),
        "overridden": list(overridden),
        "warnings": [*check.warnings, *notes],
        "healthy_check": [c.to_json() for c in check.motors],
    }
    if check.stand_shift:
        description["stand_check_shift"] = {k: dict(v) for k, v in check.stand_shift.items()}
    calibration = Calibration(fitted.model_sha256, cfg, tuple(channels), description)
    return AdaptResult(
        calibration,
        base,
        check,
        fit_tau,
        motor_minutes,
        tuple(overridden),
        records,
        tuple(notes),
    )


def _fits(
    model_predictor: Any,
    motors: Sequence[AdaptMotor],
    base: Calibration,
    cfg: DetectorConfig,
    check: HealthCheck,
) -> tuple[CalibrationData, Calibration, Calibration, dict[str, str]]:
    """The recording's data and its two fits: today's full fit (recorded for comparison) and
    the fit with the shapes the base lends (module docstring, "The recalibration" 1), and per
    channel why the base lends none ("" where it does). The check's statistics are reused
    where they are the same model's and config's."""
    model = model_predictor.model
    same = (
        check.model_sha256 == model_fingerprint(model)
        and len(check.stats) == len(motors)
        and replace(cfg, n_motors=base.config.n_motors) == base.config
    )
    stats = (
        list(check.stats) if same else detector_stats(model_predictor, motors, cfg)[len(motors) :]
    )
    data = CalibrationData(cfg)
    for m, s in zip(motors, stats, strict=True):
        data.add(m.arrays, s)
    old_of = {c.name: c for c in base.channels}
    try:
        full = data.fit(model)  # today's fit, shape and all: recorded for comparison
        why_full = {c.name: _usable(old_of.get(c.name), c.n_blocks) for c in full.channels}
        shapes = {n: old_of[n].gev_shape for n, why in why_full.items() if not why}
        fitted = data.fit(model, shapes=shapes)
    except CalibrationError as exc:
        recordings = sorted({m.recording for m in motors})
        raise CalibrationError(
            f"too little healthy data to adapt from {', '.join(recordings)}: {exc}"
        ) from exc
    return data, full, fitted, why_full


def _adapt_record(
    base: Calibration,
    base_file: str,
    recordings: list[str],
    motor_minutes: float,
    fit_tau: dict[str, float],
    records: dict[str, dict[str, Any]],
    cfg: DetectorConfig,
) -> dict[str, Any]:
    """What the adapted calibration's data records of its adaptation: where from, on what,
    and how each channel's threshold came about."""
    return {
        "adapted": ADAPT_FORMAT,
        "adapted_from": {
            "model_sha256": base.model_sha256,
            "file": base_file,
            "created_utc": base.data.get("created_utc", ""),
            "bias": base.bias,
            "thresholds": base.thresholds,
            "n_motors": base.config.n_motors,
        },
        "recordings": recordings,
        "motor_minutes_active": round(motor_minutes, 2),
        "threshold_fit": fit_tau,
        "threshold_floored_by_base": [n for n, r in records.items() if r["floored_by_base"]],
        "adapt": {
            "method": "GEV shape from the base's fit of the channel, location and scale by "
            "PWM on the recording; threshold max(min(fit, max_ratio x observed max), base)",
            "max_ratio": MAX_RATIO,
            "off_ratio": OFF_RATIO,
            "off_level": OFF_LEVEL,
            "n_motors": cfg.n_motors,
            "channels": records,
            "effectively_off": [n for n, r in records.items() if r["effectively_off"]],
        },
    }
