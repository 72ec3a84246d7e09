"""The healthy check of an adaptation (:mod:`companion.detect.adapt`): before a recording said to
be healthy becomes a calibration's normal, is it?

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
4. **confirmed fault**: the compiled engine (:func:`companion.detect.flights.run_vehicle`, the
   live service's decisions) on the recording's motors (common-mode channels with the other
   motors' median removed), with the *base* thresholds and the remaining common shift (median
   over the motors) as the bias; a motor that confirms a fault even so is a problem (on a
   single-motor recording the thresholds are raised by the stand's level: "Check 4 on a stand"
   below).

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
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.detect.arrays import MotorArrays
from companion.detect.calibration import (
    Calibration,
    CalibrationError,
    ChannelCalibration,
    Measured,
    block_maxima,
    gev_quantile,
    model_fingerprint,
    rolling_max,
    rolling_min,
)
from companion.detect.config import Channel, DetectorConfig
from companion.detect.flights import MotorTrace, measuring_pipeline, run_vehicle
from companion.detect.stream import Pipeline
from companion.errors import CompanionError

STAND_MIN_BLOCKS: Final = 6
"""A single-motor recording needs this many blocks (60 s) to measure its level for check 4."""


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
    stats: tuple[MotorTrace, ...] = field(repr=False, default=())
    stand_shift: Mapping[str, Mapping[str, float]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def detector_stats(
    predictor: Any, motors: Sequence[AdaptMotor], cfg: DetectorConfig
) -> list[MotorTrace]:
    """Per motor the raw statistics (each motor's own smoothed errors), then per motor the
    statistics the detector thresholds (common mode removed within each recording, a vehicle of
    three motors or more): measured by the compiled engine, one recording at a time."""
    n = len(motors)
    plain: list[MotorTrace | None] = [None] * n
    seen: list[MotorTrace | None] = [None] * n
    alone = tuple(replace(c, common_mode=False) for c in cfg.channels)
    for idx in by_recording(motors).values():
        arrays = [motors[i].arrays for i in idx]
        own = replace(cfg, n_motors=len(idx), channels=alone)
        vehicle = replace(cfg, n_motors=len(idx))
        for into, config in ((plain, own), (seen, vehicle)):
            for i, tr in zip(
                idx, run_vehicle(measuring_pipeline(predictor, config), arrays), strict=True
            ):
                into[i] = tr
    return [tr for tr in (*plain, *seen) if tr is not None]


def by_recording(motors: Sequence[AdaptMotor]) -> dict[str, list[int]]:
    """The motors' indices by recording, in input order (motors are compared within one)."""
    out: dict[str, list[int]] = {}
    for i, m in enumerate(motors):
        out.setdefault(m.recording, []).append(i)
    return out


def _fmt(x: float) -> str:
    return f"{x:+.4f}"


@dataclass
class _Findings:
    """What the check finds, filled recording by recording (in the order it reports it)."""

    problems_of: list[list[str]]
    """Per motor, what refuses it."""
    deviations: list[dict[str, float]]
    faults: list[str]
    """Per motor, the channel that confirmed a fault ("" none)."""
    warnings: list[str] = field(default_factory=list)
    recording_problems: list[str] = field(default_factory=list)
    common: dict[str, dict[str, float]] = field(default_factory=dict)
    stand_shift: dict[str, dict[str, float]] = field(default_factory=dict)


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
    both = detector_stats(predictor, motors, cfg)
    stats, detected = both[: len(motors)], both[len(motors) :]
    names = [ch.name for ch in cfg.channels]
    levels, active = _levels(motors, stats, cfg)
    found = _Findings([[] for _ in motors], [{} for _ in motors], [""] * len(motors))
    for rec, idx in by_recording(motors).items():
        checked = [i for i in idx if active[i] >= limits.min_active_s]
        for i in idx:
            if i not in checked:
                found.warnings.append(
                    f"{motors[i].label}: {active[i]:.0f} s of active data, fewer than "
                    f"{limits.min_active_s:g} s: not checked"
                )
        found.common[rec] = {
            n: float(np.median([levels[i][n] for i in checked])) if checked else float("nan")
            for n in names
        }
        if len(checked) == 1:
            found.warnings.append(
                f"{rec}: a single motor: the cross-motor check (a damaged propeller shifts one "
                "motor, an airframe all) is impossible; only the sanity limits and the base "
                "thresholds are checked"
                + (", the latter raised by the stand's level" if len(idx) == 1 else "")
            )
        if len(checked) > 1:
            _cross_motor(motors, checked, levels, cfg, limits, found)
        found.recording_problems += _sanity(rec, found.common[rec], bool(checked), base, limits)
        _confirmed_faults(predictor, rec, motors, idx, checked, detected, base, found)
    checks = tuple(
        MotorCheck(
            m.recording,
            m.motor,
            active[i],
            levels[i],
            found.deviations[i],
            found.faults[i],
            tuple(found.problems_of[i]),
        )
        for i, m in enumerate(motors)
    )
    problems = tuple(p for c in checks for p in c.problems) + tuple(found.recording_problems)
    return HealthCheck(
        model_fingerprint(predictor.model),
        checks,
        found.common,
        problems,
        tuple(found.warnings),
        tuple(detected),
        found.stand_shift,
    )


def _levels(
    motors: Sequence[AdaptMotor], stats: Sequence[Measured], cfg: DetectorConfig
) -> tuple[list[dict[str, float]], list[float]]:
    """Per motor, each channel's level (the median smoothed error of a signed channel, the mean
    of an absolute one) and the motor's active time (s)."""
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
    return levels, active


def _cross_motor(
    motors: Sequence[AdaptMotor],
    checked: Sequence[int],
    levels: Sequence[Mapping[str, float]],
    cfg: DetectorConfig,
    limits: AdaptLimits,
    found: _Findings,
) -> None:
    """Checks 1 and 2 (module docstring) of one recording's checked motors, two or more: each
    motor against the median of the others."""
    for i in checked:
        others = [j for j in checked if j != i]
        for ch in cfg.channels:
            ref = float(np.median([levels[j][ch.name] for j in others]))
            if ch.signed:
                d = levels[i][ch.name] - ref
                found.deviations[i][ch.name] = d
                lim = limits.deviation.get(_limit_key(ch), math.inf)
                if abs(d) > lim:
                    found.problems_of[i].append(
                        f"{motors[i].label}: {ch.name} median error {_fmt(levels[i][ch.name])}"
                        f" is {_fmt(d)} from the other motors' {_fmt(ref)} (limit "
                        f"+-{lim:g}): one motor off, as a damaged propeller or a failing "
                        "motor makes it"
                    )
            else:
                r = levels[i][ch.name] / ref if ref > 0 else float("inf")
                found.deviations[i][ch.name] = r
                if r > limits.vibration_ratio:
                    found.problems_of[i].append(
                        f"{motors[i].label}: {ch.name} mean {levels[i][ch.name]:.4f} is "
                        f"{r:.2f} times the other motors' {ref:.4f} (limit "
                        f"{limits.vibration_ratio:g}x): vibration or a damaged propeller"
                    )


def _sanity(
    rec: str, common: Mapping[str, float], checked: bool, base: Calibration, limits: AdaptLimits
) -> list[str]:
    """Check 3 (module docstring) of one recording: its common level against the base bias
    (``checked``: the recording has a checked motor)."""
    out = []
    for c, ch in enumerate(base.config.channels):
        # a common-mode channel's base bias is that of motor minus the others, not the
        # model's own offset: the model's offset on the airframe it was trained on is ~0
        shift = common[ch.name] - (0.0 if ch.common_mode else base.channels[c].bias)
        lim = limits.sanity.get(_limit_key(ch), math.inf)
        if ch.signed and checked and abs(shift) > lim:
            out.append(
                f"{rec}: every motor is off: {ch.name} common error "
                f"{_fmt(common[ch.name])} is {_fmt(shift)} from the base bias "
                f"{_fmt(base.channels[c].bias)} (limit +-{lim:g}): the model does not "
                "describe this airframe; recalibrating would hide it: it needs retraining "
                "(companion train) on this airframe's data"
            )
    return out


def _confirmed_faults(
    predictor: Any,
    rec: str,
    motors: Sequence[AdaptMotor],
    idx: Sequence[int],
    checked: Sequence[int],
    detected: Sequence[Measured],
    base: Calibration,
    found: _Findings,
) -> None:
    """Check 4 (module docstring) of one recording (``idx``: its motors; ``checked``: those
    with enough active time): the detector with the base thresholds, on a stand raised by its
    level, and the common shift as the bias."""
    cfg = base.config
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
        found.stand_shift[rec] = raised
        thresholds[i] = [
            math.inf if ch.source == "load" else t + raised[ch.name]
            for t, ch in zip(base.thresholds, cfg.channels, strict=True)
        ]
        found.warnings.append(f"{rec}: {note}")
        if any(ch.source == "load" for ch in cfg.channels):
            found.warnings.append(
                f"{rec}: the load channels are not checked on a single motor: with no other "
                "motor to compare with, its torque against the airframe's constants moves "
                "with the stand's supply, mount and steps (a supply's current ripple alone "
                "reads as a torque ripple); the adapted calibration fits them on the stand"
            )
    decisions: dict[int, MotorTrace] = {}
    if checked:
        # the recording's motors through the engine at once (the common mode is theirs), with
        # the shift as the bias and the thresholds (one motor's, raised, on a stand)
        taus = thresholds[checked[0]]
        chans = tuple(
            ChannelCalibration(ch.name, b, tau, 0.0, 1.0, 0.0, 0, tau, 0.0)
            for ch, b, tau in zip(cfg.channels, bias, taus, strict=True)
        )
        cal = Calibration(
            model_fingerprint(predictor.model), replace(cfg, n_motors=len(idx)), chans
        )
        traces = run_vehicle(
            Pipeline(predictor, cal, n_motors=len(idx)), [motors[i].arrays for i in idx]
        )
        decisions = {i: traces[k] for k, i in enumerate(idx) if i in checked}
    per_channel: dict[str, int] = {}
    for dec in decisions.values():
        if dec.fault:
            per_channel[dec.fault_channel] = per_channel.get(dec.fault_channel, 0) + 1
    for i, dec in decisions.items():
        if not dec.fault:
            continue
        found.faults[i] = dec.fault_channel
        t = float(motors[i].arrays.t[dec.fault_index])
        what = (
            f"{motors[i].label}: confirms a fault on {dec.fault_channel} at t = {t:.2f} s "
            "against the base thresholds"
            + (" raised by the stand's level" if rec in found.stand_shift else "")
            + ", with the common shift removed"
        )
        if len(checked) > 2 and 2 * per_channel[dec.fault_channel] > len(checked):
            # most motors at once: the airframe differs (what adapting is for), not a motor
            found.warnings.append(f"{what}; so do most motors: taken as the airframe's, adapted")
        else:
            found.problems_of[i].append(what)


def _stand_shift(
    arrays: MotorArrays, s: Measured, bias: Sequence[float], base: Calibration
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
