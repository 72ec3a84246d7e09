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
   fault even so is a problem.

A recording of a single motor (a bench run) cannot be checked across motors: the result
carries a warning and only checks 3 and 4 apply. A problem raises :class:`AdaptRefused`
(naming the motor, the statistic, its value and the limit) unless ``force``, which records
the problems in the new calibration's ``data["overridden"]``.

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

**The recalibration.** Biases and thresholds are fitted on the recording exactly as
:class:`~companion.detect.calibration.CalibrationData` fits them, on the statistics the
detector thresholds (common mode removed within each recording of three motors or more; so
the recording needs :data:`~companion.detect.calibration.MIN_BLOCKS` blocks: 1,000 s of
active motor time, e.g. 4 motors x 4.5 min of flight inside the envelope; the shipped model's
narrow voltage envelope leaves about half of a simulated flight active). Each adapted
threshold is ``max(fit on the recording, base threshold)``: a few minutes of data cannot
justify a tighter threshold than the hours behind the base did (its tail estimate is far
less certain), while a looser one is what the new airframe's data says. The biases are the
recording's: that is the point of adapting.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.detect.batch import (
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
    model_fingerprint,
)
from companion.errors import CompanionError

ADAPT_FORMAT: Final = "companion-adapt/1"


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
            a signed channel's smoothed error.
        vibration_ratio: the largest allowed ratio of an absolute channel's mean to the
            median of the other motors' means.
        sanity: per signal, the largest allowed |common shift - base bias|.
        min_active_s: a motor with less active time is not checked (warning).
    """

    deviation: Mapping[str, float] = field(
        # measured with an unbounded free run (healthy up to 0.047 / 0.006, the mildest D3
        # 0.076 / 0.010), then scaled by 0.57, the ratio of the D2-D4 offsets with the
        # default 0.3 s free-run horizon to those without (docs/evaluation.md)
        default_factory=lambda: {"power": 0.040, "rpm": 0.005, "temperature": 0.02}
    )
    vibration_ratio: float = 1.4
    sanity: Mapping[str, float] = field(
        default_factory=lambda: {"power": 0.35, "rpm": 0.08, "temperature": 0.05}
    )
    min_active_s: float = 30.0


DEFAULT_LIMITS: Final = AdaptLimits()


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
    """

    model_sha256: str
    motors: tuple[MotorCheck, ...]
    common: Mapping[str, Mapping[str, float]]
    problems: tuple[str, ...]
    warnings: tuple[str, ...]
    stats: tuple[MotorStats, ...] = field(repr=False, default=())

    @property
    def ok(self) -> bool:
        return not self.problems


@dataclass(frozen=True)
class AdaptResult:
    """An adapted calibration and how it came about.

    Attributes:
        calibration: the new calibration (base's config, the recording's biases, thresholds
            ``max(fit, base)``).
        base: the calibration adapted from.
        check: the healthy check (made with the model the base belongs to).
        threshold_fit: per channel, the threshold the recording alone gives.
        motor_minutes: active motor-minutes used.
        overridden: the problems ``force`` overrode (empty without).
    """

    calibration: Calibration
    base: Calibration
    check: HealthCheck
    threshold_fit: Mapping[str, float]
    motor_minutes: float
    overridden: tuple[str, ...]

    @property
    def warnings(self) -> tuple[str, ...]:
        return self.check.warnings


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _stats(predictor: Any, motors: Sequence[AdaptMotor], base: Calibration) -> list[MotorStats]:
    """Per motor the statistics the detector thresholds: common-mode removed within each
    recording (a vehicle of three motors or more), as the pipeline does."""
    cfg = base.config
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
    both = _stats(predictor, motors, base)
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
            )
        for i in checked if len(checked) > 1 else []:
            others = [j for j in checked if j != i]
            for ch in cfg.channels:
                ref = float(np.median([levels[j][ch.name] for j in others]))
                if ch.signed:
                    d = levels[i][ch.name] - ref
                    deviations[i][ch.name] = d
                    lim = limits.deviation.get(ch.signal, math.inf)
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
            lim = limits.sanity.get(ch.signal, math.inf)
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
        decisions = {
            i: decide(
                detected[i],
                cfg.channels,
                bias,
                base.thresholds,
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
                "against the base thresholds, with the common shift removed"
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


def adapt(
    model_predictor: Any,
    motors: Sequence[AdaptMotor],
    base: Calibration,
    *,
    force: bool = False,
    base_file: str = "",
    limits: AdaptLimits = DEFAULT_LIMITS,
    check: HealthCheck | None = None,
) -> AdaptResult:
    """Recalibrate ``base`` for the airframe of ``motors`` (module docstring).

    Args:
        model_predictor: a Predictor of the model to calibrate for.
        motors: the known-healthy recording's motors.
        base: the calibration adapted from (its config is kept; its thresholds are floors).
        force: adapt even when the healthy check finds problems (they are recorded).
        base_file: where ``base`` came from (recorded in the new calibration's data).
        limits: the healthy check's limits.
        check: a healthy check already made (with the model ``base`` belongs to: the
            fine-tuning path checks before training and recalibrates the trained model).
            None: check now, with ``model_predictor``.

    Raises:
        AdaptRefused: the check found problems and ``force`` is not set.
        CalibrationError: ``base`` is for another model (when checking now), or too little
            data (how much there was, how much is needed).
    """
    if check is None:
        check = healthy_check(model_predictor, motors, base, limits=limits)
    if check.problems and not force:
        raise AdaptRefused(refusal_message(check), check)
    cfg = base.config
    model = model_predictor.model
    same = check.model_sha256 == model_fingerprint(model) and len(check.stats) == len(motors)
    stats = list(check.stats) if same else _stats(model_predictor, motors, base)[len(motors) :]
    data = CalibrationData(cfg)
    for m, s in zip(motors, stats, strict=True):
        data.add(m.arrays, s)
    recordings = sorted({m.recording for m in motors})
    try:
        fitted = data.fit(model)
    except CalibrationError as exc:
        raise CalibrationError(
            f"too little healthy data to adapt from {', '.join(recordings)}: {exc}"
        ) from exc
    channels = []
    fit_tau: dict[str, float] = {}
    floored: list[str] = []
    for new, old in zip(fitted.channels, base.channels, strict=True):
        fit_tau[new.name] = new.threshold
        if old.threshold > new.threshold:
            floored.append(new.name)
        channels.append(replace(new, threshold=max(new.threshold, old.threshold)))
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
        },
        "recordings": recordings,
        "motor_minutes_active": round(motor_minutes, 2),
        "threshold_fit": fit_tau,
        "threshold_floored_by_base": floored,
        "overridden": list(overridden),
        "warnings": list(check.warnings),
        "healthy_check": [c.to_json() for c in check.motors],
    }
    calibration = Calibration(fitted.model_sha256, cfg, tuple(channels), description)
    return AdaptResult(calibration, base, check, fit_tau, motor_minutes, tuple(overridden))
