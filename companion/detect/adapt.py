"""Bring a calibration to a new airframe from a few minutes of a known-healthy recording.

``companion train adapt`` (:mod:`companion.train.adapt_command`) runs this; it is pure (no
I/O): recordings come in as :class:`AdaptMotor` arrays, a :class:`~companion.detect.
calibration.Calibration` goes out.

**The healthy check.** A recording said to be healthy may not be: a chipped blade or a
failing motor adapted into the biases would never be detected afterwards. The principle:
*a different airframe shifts all motors alike; a damaged propeller or a failing motor
shifts one.* So, within each recording (the motors of one flight share its profile, battery
and air; biases differ between profiles by ~0.03 and must not be compared across flights):

1. **cross-motor deviation** (signed channels): each motor's median smoothed error against
   the median of the *other* motors' medians (leave-one-out, so the suspect does not pull its
   own reference). More than :attr:`AdaptLimits.deviation` of the channel's signal away is a
   problem;
2. **vibration** (absolute channels, the one-step E_P): each motor's mean against the median
   of the other motors' means; more than :attr:`AdaptLimits.vibration_ratio` times is a
   problem (only the upper side: a motor smoother than its neighbours is no danger);
3. **sanity** (signed channels): the common shift (median over the motors) away from the
   base bias by more than :attr:`AdaptLimits.sanity` means the model does not describe this
   airframe: recalibrating would hide that; it needs retraining (``companion train``);
4. **confirmed fault**: :func:`companion.detect.batch.decide` on what the detector sees
   (common-mode channels with the other motors' median removed,
   :func:`~companion.detect.batch.remove_common_mode`), with the *base* thresholds and the
   remaining common shift (median over the motors) as the bias; a motor that confirms a
   fault even so is a problem (on a single-motor recording the thresholds are raised by the
   stand's level: "Check 4 on a stand" below).

A recording of a single motor (a bench run, a test stand) cannot be checked across motors:
the result carries a warning and only checks 3 and 4 apply, and check 4 is judged as a
stand's (below). A problem raises :class:`AdaptRefused` (naming the motor, the statistic, its
value and the limit) unless ``force``, which records the problems in the new calibration's
``data["overridden"]``.

**Check 4 on a stand.** The base thresholds were fitted on vehicle flights; a stand has
another supply (a bench supply's ripple, another battery) and another load (no inflow, a
mount), which move the level of the residuals over the whole recording: a healthy stand
recording confirmed ``one_step.power.150`` against the vehicle's threshold 9 s in. A fault is
a *rise above the motor's own level*, so on a single-motor recording each base threshold is
raised by how far the recording's typical statistic lies above the base's typical statistic:
``tau_c + max(0, m_c - M_c)``, where ``m_c`` is the median over the recording's 10 s blocks of
the confirmation statistic (the quantity the thresholds are fitted on) and ``M_c`` the base
fit's median block maximum (its GEV at probability 1/2). The allowance above the level,
``tau_c - M_c``, stays the base's (fitted on hours of flight); the shift is additive, not a
scale, so a noisier stand is not granted a wider allowance, and it is never negative, so no
stand is judged more strictly than the base. The median of the blocks is the level of the
recording's healthy majority: a fault in less than half of the recording still confirms
above it (tested: a propeller lost at 70 s of 120 s on a stand with a bench supply's ripple is
refused, the same recording without the loss accepted). A fault present from the start of a
single-motor recording moves the level itself: only the sanity limits (3) see it, as before
(nothing to compare a single motor with). The load channels (:mod:`companion.detect.load`) are
not checked on a stand at all (a warning says so): they read the current as torque, so a bench
supply's current ripple reads as a torque ripple, and the steps of a stand profile as
accelerations against the airframe's constants; the adapted stand calibration fits them on the
stand's own data. Fewer than :data:`STAND_MIN_BLOCKS` blocks: no
shift (a warning). Recordings of two motors or more keep the base thresholds unchanged.

**The limits** (measured with the shipped model on the simulator: 4 seeds x {flight, random}
x {X500, a different airframe: kv 920 rpm/V, ct 0.118, cp 0.050} x {healthy, D1-D4,
prop_loss on one motor}, 180 s each, 96 vehicles). Healthy propellers (T, S1, S2 differ by 1-2 %)
deviate from the other motors by at most 0.047 in free-run power and 0.006 in free-run rpm;
their one-step E_P is at most 1.08 times the others'. D3 deviates by 0.076-0.144 in power, D2
by 0.106-0.175, D4 by 0.118-0.196, a lost propeller by 0.37-0.50 (rpm: 0.010-0.064). Hence
0.07 in power (and 0.010 in rpm, 1.4x in E_P as second opinions): all 64 D2/D3/D4/prop_loss
vehicles refused, all 16 healthy ones accepted (the margin to D3 is thin: 0.047 < 0.07 <
0.076). D1, the mildest damage (0.009-0.067), is never refused: it lies within the healthy
spread and no cross-motor rule tells it from a healthy propeller. The different airframe
shifts all motors by +0.18 to +0.27 in power (X500: -0.04 to +0.02), inside the sanity limit
0.35; a lost propeller on a single-motor bench (0.37-0.50 below the model) is outside it.

**The motors' KV is measured** before the recalibration (:func:`measured_kv`): the back-EMF
channel's common level on the recording is ``Ke_hat / Ke - 1`` of a load model whose KV is
not this airframe's, and a wrong KV is not hidden by the common-mode step (its error moves
with the load, and the motors' loads differ). The adapted calibration's load model takes
``KV / (1 + level)`` and the report says so.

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

import numpy as np
from numpy.typing import NDArray

from companion.detect.batch import (
    MIN_OTHERS,
    MotorArrays,
    MotorStats,
    decide,
    motor_stats,
    predictions,
    remove_common_mode,
)
from companion.detect.calibration import (
    Calibration,
    CalibrationData,
    CalibrationError,
    ChannelCalibration,
    block_maxima,
    channel_floor,
    gev_quantile,
    model_fingerprint,
    rolling_max,
    rolling_min,
)
from companion.detect.config import Channel, DetectorConfig
from companion.detect.load import emf_errors
from companion.errors import CompanionError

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
STAND_MIN_BLOCKS: Final = 6
"""A single-motor recording needs this many blocks (60 s) to measure its level for check 4."""
KV_MIN_READINGS: Final = 3000
"""A motor's back-EMF level counts toward the airframe's KV with at least this many readings
of evidence (30 s at 100 Hz)."""
KV_KEEP: Final = 0.005
"""A measured back-EMF level within this of the load model's: its KV is kept (the level of a
simulated airframe with the right constants is 0.000-0.001)."""


class AdaptRefused(CompanionError):  # noqa: N818 (the brief's name: a refusal, not a bug)
    """The 'healthy' recording looks anomalous against the model; the message says where."""

    def __init__(self, message: str, check: HealthCheck) -> None:
        super().__init__(message)
        self.check = check


@dataclass(frozen=True, slots=True)
class AdaptMotor:
    """One motor of one recording.

    Attributes:
        recording: the recording's name (motors are compared within a recording).
        motor: the motor's index in the recording.
        arrays: its samples.
    """

    recording: str
    motor: int
    arrays: MotorArrays

    @property
    def label(self) -> str:
        return f"{self.recording} motor {self.motor}"


@dataclass(frozen=True, slots=True)
class AdaptLimits:
    """The healthy check's limits (module docstring: what they are and why these values).

    Attributes:
        deviation: per signal, the largest allowed |motor median - median of the others| of
            a signed channel's smoothed error (the thermal channels' under ``thermal``, in K:
            the model's ``temperature`` limit is a relative error).
        vibration_ratio: the largest allowed ratio of an absolute channel's mean to the
            median of the other motors' means.
        sanity: per signal, the largest allowed |common shift - base bias|.
        min_active_s: a motor with less active time is not checked (warning).
    """

    deviation: Mapping[str, float] = field(
        # measured with an unbounded free run (healthy up to 0.047 / 0.006, the mildest D3
        # 0.076 / 0.010), then scaled by 0.57, the ratio of the D2-D4 offsets with the
        # default 0.3 s free-run horizon to those without (docs/evaluation.md)
        # thermal: an ESC 0.5 K warmer than its losses explain, against the others, over a
        # whole recording (healthy simulated ESCs: 0.14 K at most at any moment; a hot one
        # several K within minutes: companion.detect.thermal)
        default_factory=lambda: {
            "power": 0.040,
            "rpm": 0.005,
            "temperature": 0.02,
            "thermal": 0.5,
        }
    )
    vibration_ratio: float = 1.4
    sanity: Mapping[str, float] = field(
        default_factory=lambda: {"power": 0.35, "rpm": 0.08, "temperature": 0.05}
    )
    min_active_s: float = 30.0


DEFAULT_LIMITS: Final = AdaptLimits()


def _limit_key(ch: Channel) -> str:
    """Where a channel's limits are: by signal, the thermal source's apart (kelvin, not a
    relative error; a common thermal shift is the constants', not a reason to refuse)."""
    return "thermal" if ch.source == "thermal" else ch.signal


@dataclass(frozen=True, slots=True)
class MotorCheck:
    """The healthy check of one motor.

    Attributes:
        recording, motor: which. active_s: active (checked) time, s.
        level: per channel name, the median smoothed error (signed) or the mean (absolute).
        deviation: per channel, the distance from the other motors: ``level - reference``
            (signed) or ``level / reference`` (absolute); absent without other motors.
        fault_channel: the channel that confirmed a fault against the base thresholds
            after removing the common shift, or "".
        problems: what refuses this motor (empty: healthy).
    """

    recording: str
    motor: int
    active_s: float
    level: Mapping[str, float]
    deviation: Mapping[str, float]
    fault_channel: str
    problems: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_json(self) -> dict[str, Any]:
        return {
            "recording": self.recording,
            "motor": self.motor,
            "active_s": round(self.active_s, 1),
            "level": {k: _finite(v) for k, v in self.level.items()},
            "deviation": {k: _finite(v) for k, v in self.deviation.items()},
            "fault_channel": self.fault_channel,
            "problems": list(self.problems),
        }


@dataclass(frozen=True)
class HealthCheck:
    """The healthy check of a recording against a model and a base calibration.

    Attributes:
        model_sha256: the model the statistics were computed with.
        motors: one check per motor, in input order.
        common: per recording, per channel name, the common level (median over motors).
        problems: every motor's problems and the recordings' (sanity), one line each.
        warnings: what could not be checked (single motor, too little active time).
        stats: per motor, the statistics the detector thresholds (for the recalibration).
        stand_shift: per single-motor recording, per channel name, what check 4 added to the
            base threshold (module docstring, "Check 4 on a stand").
    """

    model_sha256: str
    motors: tuple[MotorCheck, ...]
    common: Mapping[str, Mapping[str, float]]
    problems: tuple[str, ...]
    warnings: tuple[str, ...]
    stats: tuple[MotorStats, ...] = field(repr=False, default=())
    stand_shift: Mapping[str, Mapping[str, float]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems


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


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _stats(predictor: Any, motors: Sequence[AdaptMotor], cfg: DetectorConfig) -> list[MotorStats]:
    """Per motor the raw statistics, then per motor the statistics the detector thresholds:
    common-mode removed within each recording (a vehicle of three motors or more), as the
    pipeline does."""
    env = dict(predictor.model.envelope)
    preds = predictions(predictor, [m.arrays for m in motors], cfg, env)
    stats = [
        motor_stats(m.arrays, one, free, env, cfg)
        for m, (one, free) in zip(motors, preds, strict=True)
    ]
    out = list(stats)
    for idx in _by_recording(motors).values():
        removed = remove_common_mode(
            [motors[i].arrays.t for i in idx],
            [stats[i] for i in idx],
            cfg.channels,
            cfg.telemetry_timeout_s,
        )
        for i, s in zip(idx, removed, strict=True):
            out[i] = s
    return [*stats, *out]


def _by_recording(motors: Sequence[AdaptMotor]) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for i, m in enumerate(motors):
        out.setdefault(m.recording, []).append(i)
    return out


def _fmt(x: float) -> str:
    return f"{x:+.4f}"


def healthy_check(
    predictor: Any,
    motors: Sequence[AdaptMotor],
    base: Calibration,
    *,
    limits: AdaptLimits = DEFAULT_LIMITS,
) -> HealthCheck:
    """The healthy check of the module docstring (never raises on what it finds).

    Args:
        predictor: a :class:`companion.model.predictor.Predictor` of the model ``base``
            belongs to.
        motors: the recording's motors.
        base: the calibration to adapt.
        limits: the check's limits.

    Raises:
        CalibrationError: ``base`` was made for another model, or no motors.
    """
    if not motors:
        raise CalibrationError("adapt: no motors to adapt from")
    base.check_model(predictor.model, "the base calibration")
    cfg = base.config
    both = _stats(predictor, motors, cfg)
    stats, detected = both[: len(motors)], both[len(motors) :]
    names = [ch.name for ch in cfg.channels]
    levels: list[dict[str, float]] = []
    active: list[float] = []
    for m, s in zip(motors, stats, strict=True):
        active.append(float(np.sum(s.active)) * m.arrays.period_s)
        lv: dict[str, float] = {}
        for c, ch in enumerate(cfg.channels):
            x = s.raw[c][np.isfinite(s.raw[c])]
            lv[ch.name] = (
                float("nan") if not x.size else float(np.median(x) if ch.signed else x.mean())
            )
        levels.append(lv)
    warnings: list[str] = []
    problems_of: list[list[str]] = [[] for _ in motors]
    deviations: list[dict[str, float]] = [{} for _ in motors]
    faults = [""] * len(motors)
    common: dict[str, dict[str, float]] = {}
    recordings = _by_recording(motors)
    recording_problems: list[str] = []
    stand_shift: dict[str, dict[str, float]] = {}
    for rec, idx in recordings.items():
        checked = [i for i in idx if active[i] >= limits.min_active_s]
        for i in idx:
            if i not in checked:
                warnings.append(
                    f"{motors[i].label}: {active[i]:.0f} s of active data, fewer than "
                    f"{limits.min_active_s:g} s: not checked"
                )
        common[rec] = {
            n: float(np.median([levels[i][n] for i in checked])) if checked else float("nan")
            for n in names
        }
        if len(checked) == 1:
            warnings.append(
                f"{rec}: a single motor: the cross-motor check (a damaged propeller shifts one "
                "motor, an airframe all) is impossible; only the sanity limits and the base "
                "thresholds are checked"
                + (", the latter raised by the stand's level" if len(idx) == 1 else "")
            )
        for i in checked if len(checked) > 1 else []:
            others = [j for j in checked if j != i]
            for ch in cfg.channels:
                ref = float(np.median([levels[j][ch.name] for j in others]))
                if ch.signed:
                    d = levels[i][ch.name] - ref
                    deviations[i][ch.name] = d
                    lim = limits.deviation.get(_limit_key(ch), math.inf)
                    if abs(d) > lim:
                        problems_of[i].append(
                            f"{motors[i].label}: {ch.name} median error {_fmt(levels[i][ch.name])}"
                            f" is {_fmt(d)} from the other motors' {_fmt(ref)} (limit "
                            f"+-{lim:g}): one motor off, as a damaged propeller or a failing "
                            "motor makes it"
                        )
                else:
                    r = levels[i][ch.name] / ref if ref > 0 else float("inf")
                    deviations[i][ch.name] = r
                    if r > limits.vibration_ratio:
                        problems_of[i].append(
                            f"{motors[i].label}: {ch.name} mean {levels[i][ch.name]:.4f} is "
                            f"{r:.2f} times the other motors' {ref:.4f} (limit "
                            f"{limits.vibration_ratio:g}x): vibration or a damaged propeller"
                        )
        for c, ch in enumerate(cfg.channels):
            # a common-mode channel's base bias is that of motor minus the others, not the
            # model's own offset: the model's offset on the airframe it was trained on is ~0
            shift = common[rec][ch.name] - (0.0 if ch.common_mode else base.channels[c].bias)
            lim = limits.sanity.get(_limit_key(ch), math.inf)
            if ch.signed and checked and abs(shift) > lim:
                recording_problems.append(
                    f"{rec}: every motor is off: {ch.name} common error "
                    f"{_fmt(common[rec][ch.name])} is {_fmt(shift)} from the base bias "
                    f"{_fmt(base.channels[c].bias)} (limit +-{lim:g}): the model does not "
                    "describe this airframe; recalibrating would hide it: it needs retraining "
                    "(companion train) on this airframe's data"
                )
        # the common shift removed: the median over the motors of what the detector sees
        bias = [
            float(np.median([_median(detected[i].raw[c]) for i in checked]))
            if ch.signed and checked
            else 0.0
            for c, ch in enumerate(cfg.channels)
        ]
        thresholds = dict.fromkeys(checked, base.thresholds)
        if len(idx) == 1 and checked:
            # a stand: its supply and load move the level (module docstring)
            i = checked[0]
            raised, note = _stand_shift(motors[i].arrays, detected[i], bias, base)
            stand_shift[rec] = raised
            thresholds[i] = [
                math.inf if ch.source == "load" else t + raised[ch.name]
                for t, ch in zip(base.thresholds, cfg.channels, strict=True)
            ]
            warnings.append(f"{rec}: {note}")
            if any(ch.source == "load" for ch in cfg.channels):
                warnings.append(
                    f"{rec}: the load channels are not checked on a single motor: with no other "
                    "motor to compare with, its torque against the airframe's constants moves "
                    "with the stand's supply, mount and steps (a supply's current ripple alone "
                    "reads as a torque ripple); the adapted calibration fits them on the stand"
                )
        decisions = {
            i: decide(
                detected[i],
                cfg.channels,
                bias,
                thresholds[i],
                cfg.confirm_samples,
                not_monitoring_s=cfg.not_monitoring_s,
            )
            for i in checked
        }
        per_channel: dict[str, int] = {}
        for dec in decisions.values():
            if dec.fault:
                per_channel[dec.fault_channel] = per_channel.get(dec.fault_channel, 0) + 1
        for i, dec in decisions.items():
            if not dec.fault:
                continue
            faults[i] = dec.fault_channel
            t = float(motors[i].arrays.t[dec.fault_index])
            what = (
                f"{motors[i].label}: confirms a fault on {dec.fault_channel} at t = {t:.2f} s "
                "against the base thresholds"
                + (" raised by the stand's level" if rec in stand_shift else "")
                + ", with the common shift removed"
            )
            if len(checked) > 2 and 2 * per_channel[dec.fault_channel] > len(checked):
                # most motors at once: the airframe differs (what adapting is for), not a motor
                warnings.append(f"{what}; so do most motors: taken as the airframe's, adapted")
            else:
                problems_of[i].append(what)
    checks = tuple(
        MotorCheck(
            m.recording,
            m.motor,
            active[i],
            levels[i],
            deviations[i],
            faults[i],
            tuple(problems_of[i]),
        )
        for i, m in enumerate(motors)
    )
    problems = tuple(p for c in checks for p in c.problems) + tuple(recording_problems)
    return HealthCheck(
        model_fingerprint(predictor.model),
        checks,
        common,
        problems,
        tuple(warnings),
        tuple(detected),
        stand_shift,
    )


def _stand_shift(
    arrays: MotorArrays, s: MotorStats, bias: Sequence[float], base: Calibration
) -> tuple[dict[str, float], str]:
    """Per channel, how far the recording's median block maximum of the confirmation
    statistic lies above the base fit's median block maximum (never below 0), and a note."""
    cfg = base.config
    shift: dict[str, float] = {}
    parts: list[str] = []
    short = False
    for c, (ch, old) in enumerate(zip(cfg.channels, base.channels, strict=True)):
        raw = s.raw[c] - bias[c]
        maxima = block_maxima(arrays.t, rolling_min(raw, cfg.confirm_samples), cfg.block_s)
        if ch.signed:
            low = block_maxima(arrays.t, -rolling_max(raw, cfg.confirm_samples), cfg.block_s)
            maxima = np.maximum(maxima, low) if len(low) == len(maxima) else maxima
        if len(maxima) < STAND_MIN_BLOCKS:
            shift[ch.name] = 0.0
            short = True
            continue
        level = float(np.median(maxima))
        base_level = gev_quantile(old.gev_shape, old.gev_scale, old.gev_location, 0.5)
        shift[ch.name] = max(0.0, level - base_level) if math.isfinite(base_level) else 0.0
        parts.append(f"{ch.name} +{shift[ch.name]:.4f} (level {level:.4f}, base {base_level:.4f})")
    if short:
        return shift, (
            f"a single motor with fewer than {STAND_MIN_BLOCKS} blocks of {cfg.block_s:g} s: "
            "its level is not measured, the fault check uses the base thresholds as they are"
        )
    return shift, (
        "a single motor (a test stand): the base thresholds were fitted on vehicle flights, "
        "and a stand's supply and load move the residuals' level; the fault check raises each "
        "by how far the recording's median 10 s maximum lies above the base's: " + "; ".join(parts)
    )


def _median(x: NDArray[np.float64]) -> float:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def refusal_message(check: HealthCheck) -> str:
    """What :class:`AdaptRefused` says: every problem, and how to override."""
    lines = "\n  ".join(check.problems)
    return (
        f"the 'healthy' recording looks anomalous against the model, so it is not adapted "
        f"to (a damaged propeller must not become the new normal):\n  {lines}\n"
        "inspect the motor(s) and propeller(s); --force adapts anyway (recorded in the "
        "calibration)"
    )


def stand_config(cfg: DetectorConfig, motors: Sequence[AdaptMotor]) -> DetectorConfig:
    """The config to calibrate: ``cfg`` for recordings of vehicles (three motors or more);
    for recordings of fewer (a stand, one ESC), ``cfg`` with ``n_motors`` the most motors in
    a recording (module docstring: the common-mode channels are then fitted without it).

    Raises:
        CalibrationError: recordings of both kinds (their common-mode channels are different
            statistics).
    """
    need = 1 + MIN_OTHERS
    counts = {rec: len(idx) for rec, idx in _by_recording(motors).items()}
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


def measured_kv(cfg: DetectorConfig, motors: Sequence[AdaptMotor]) -> tuple[DetectorConfig, str]:
    """``cfg`` with the load model's KV measured on the recording, and a note saying so.

    The back-EMF channel compares each motor with the others, so a datasheet KV that is not
    this airframe's moves every motor alike and the common-mode step hides the level; what it
    does not hide is that the error of a wrong ``Ke`` changes with the operating point
    (the winding's ``R I_m`` against ``Ke w``), and motors in different load states then read
    differently. Measured in the benchmark's adaptation study (docs/evaluation.md: 920 KV
    motors read with the X500's 880): a common level of -0.058 and 10.8 false faults per hour
    on ``load.emf.50``, adapted or not; with the airframe's constants none. The level is
    ``Ke_hat / Ke - 1`` (:func:`companion.detect.load.emf_errors`), so the airframe's KV is
    ``KV / (1 + level)``: the median over the motors of each motor's median over its readings
    of evidence. The per-motor spread of KV stays the channel's threshold (the KV tolerance).
    Without a back-EMF channel, or with too few readings, ``cfg`` is returned unchanged.
    """
    if not any(ch.source == "load" and ch.signal == "emf" for ch in cfg.channels):
        return cfg, ""
    levels = []
    for m in motors:
        a = m.arrays
        rpm, volt, amp = a.measured[:, 0], a.measured[:, 1], a.measured[:, 2]
        e = emf_errors(rpm, volt, amp, a.throttle, cfg.load, idle_throttle=cfg.idle_throttle)
        x = e[np.isfinite(e) & (e != 0.0)]
        if x.size >= KV_MIN_READINGS:
            levels.append(float(np.median(x)))
    kv = cfg.load.kv_rpm_per_v
    if not levels:
        return cfg, (
            f"the motors' KV could not be measured (fewer than {KV_MIN_READINGS} readings of "
            f"back-EMF evidence per motor): the load model's {kv:.0f} rpm/V is kept"
        )
    level = float(np.median(levels))
    if abs(level) < KV_KEEP:
        return cfg, ""
    new = kv / (1.0 + level)
    note = (
        f"load model: the motors' back-EMF constant reads {level * 100:+.1f} % against the load "
        f"model's KV {kv:.0f} rpm/V (median of {len(levels)} motors): the adapted calibration "
        f"uses the measured KV, {new:.0f} rpm/V (a wrong KV reads differently on motors in "
        "different load states: false faults on load.emf); give --load-model with your "
        "motors' constants to check it"
    )
    return replace(cfg, load=replace(cfg.load, kv_rpm_per_v=new)), note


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
    model = model_predictor.model
    same = (
        check.model_sha256 == model_fingerprint(model)
        and len(check.stats) == len(motors)
        and replace(cfg, n_motors=base.config.n_motors) == base.config
    )
    stats = list(check.stats) if same else _stats(model_predictor, motors, cfg)[len(motors) :]
    data = CalibrationData(cfg)
    for m, s in zip(motors, stats, strict=True):
        data.add(m.arrays, s)
    recordings = sorted({m.recording for m in motors})
    old_of = {c.name: c for c in base.channels}
    try:
        full = data.fit(model)  # today's fit, shape and all: recorded for comparison
        why_full = {c.name: _usable(old_of.get(c.name), c.n_blocks) for c in full.channels}
        shapes = {n: old_of[n].gev_shape for n, why in why_full.items() if not why}
        fitted = data.fit(model, shapes=shapes)
    except CalibrationError as exc:
        raise CalibrationError(
            f"too little healthy data to adapt from {', '.join(recordings)}: {exc}"
        ) from exc
    stand = cfg.n_motors < 1 + MIN_OTHERS
    channels = []
    fit_tau: dict[str, float] = {}
    floored: list[str] = []
    records: dict[str, dict[str, Any]] = {}
    notes: list[str] = [kv_note] if kv_note else []
    if stand and any(ch.common_mode for ch in cfg.channels):
        cm = ", ".join(ch.name for ch in cfg.channels if ch.common_mode)
        notes.append(
            f"recordings of fewer than {1 + MIN_OTHERS} motors (a stand): this calibration is "
            f"for n_motors {cfg.n_motors}; {cm} fitted without the common-mode step (the "
            "detector skips it below 3 motors), with the base's shape (fitted there with it); "
            "check_motor_count refuses this calibration on a vehicle of 3 motors or more"
        )
    for ch, new, whole in zip(cfg.channels, fitted.channels, full.channels, strict=True):
        old = old_of.get(ch.name)
        tau, record, more = _bound(
            new,
            whole,
            old,
            why_full[ch.name],
            ch.common_mode and not stand,
            channel_floor(cfg, ch.signal),
        )
        fit_tau[ch.name] = new.threshold
        if record["floored_by_base"]:
            floored.append(ch.name)
        records[ch.name] = record
        notes += more
        channels.append(replace(new, threshold=tau))
    motor_minutes = data.active_s / 60.0
    overridden = check.problems if force else ()
    description = {
        **dict(fitted.data),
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
        "threshold_floored_by_base": floored,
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
