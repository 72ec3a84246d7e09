"""The shipped detector's response time (thesis eqs. 21 and 18), per channel and fault class,
from its calibration and the detection benchmark's fault statistics: what ``companion safety``
compares with the time the parachute allows.

Light to import (``companion safety --help`` imports it): the calibration loader and the model
come in when :func:`detector_response` runs.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from companion.errors import InputError
from companion.respond import safety as sf

# docs/evaluation-detection-closed.md (the closed-loop benchmark of the shipped detector),
# "Why: the statistics before the threshold", the `flight` rows: each fault class's median
# statistic from 1 s after a mid-run onset (median over runs), eq. 21's E_t. A stopped motor
# has none in closed-loop flight (the quadrotor falls and the crash disarms it about as soon
# as the medians start): its E_t are the `random` rows', the same vehicle with set-points
# that keep commanding the stopped motor. tests/test_safety.py checks both against that
# report, so a new benchmark that changes them fails the tests until they are copied here.
FLIGHT_CLASS_MEDIANS: Final[Mapping[str, Mapping[str, float]]] = {
    "free_run.power.50": {
        "D1": 0.006, "D2": 0.032, "D3": 0.029, "D4": 0.047, "bearing_wear": 0.076,
        "hot_esc": 0.010, "magnet_weakening": 0.241, "prop_loss": 0.253,
    },
    "free_run.rpm.50": {
        "D1": 0.001, "D2": 0.003, "D3": 0.003, "D4": 0.004, "bearing_wear": 0.010,
        "hot_esc": 0.002, "magnet_weakening": 0.055, "prop_loss": 0.033,
    },
    "one_step.power.50": {
        "D1": 0.015, "D2": 0.031, "D3": 0.017, "D4": 0.016, "bearing_wear": 0.020,
        "hot_esc": 0.015, "magnet_weakening": 0.348, "prop_loss": 0.168,
    },
    "one_step.power.150": {
        "D1": 0.015, "D2": 0.030, "D3": 0.017, "D4": 0.015, "bearing_wear": 0.020,
        "hot_esc": 0.014, "magnet_weakening": 0.348, "prop_loss": 0.168,
    },
    "one_step.rpm.5": {
        "D1": 0.002, "D2": 0.003, "D3": 0.002, "D4": 0.002, "bearing_wear": 0.002,
        "hot_esc": 0.002, "magnet_weakening": 0.023, "prop_loss": 0.068,
    },
    "load.torque.10": {
        "D1": 0.031, "D2": 0.163, "D3": 0.124, "D4": 0.180, "bearing_wear": 0.170,
        "hot_esc": 0.004, "magnet_weakening": 0.018, "prop_loss": 0.497,
    },
    "load.torque.25": {
        "D1": 0.033, "D2": 0.169, "D3": 0.126, "D4": 0.181, "bearing_wear": 0.172,
        "hot_esc": 0.003, "magnet_weakening": 0.019, "prop_loss": 0.496,
    },
    "load.torque.150": {
        "D1": 0.033, "D2": 0.172, "D3": 0.127, "D4": 0.181, "bearing_wear": 0.173,
        "hot_esc": 0.003, "magnet_weakening": 0.020, "prop_loss": 0.498,
    },
    "load.emf.50": {
        "D1": 0.000, "D2": 0.000, "D3": 0.000, "D4": 0.000, "bearing_wear": 0.000,
        "hot_esc": 0.000, "magnet_weakening": 0.091, "prop_loss": 0.004,
    },
    "thermal.temperature.50": {
        "D1": 0.003, "D2": 0.005, "D3": 0.003, "D4": 0.009, "bearing_wear": 0.004,
        "hot_esc": 0.138, "magnet_weakening": 0.011, "prop_loss": 0.003,
    },
}  # fmt: skip
STOPPED_MOTOR_MEDIANS: Final[Mapping[str, float]] = {
    "free_run.power.50": 0.858,
    "free_run.rpm.50": 0.991,
    "one_step.power.50": 1.000,
    "one_step.power.150": 1.000,
    "one_step.rpm.5": 1.000,
    "load.torque.10": 0.524,
    "load.torque.25": 0.523,
    "load.torque.150": 0.520,
    "load.emf.50": 0.000,
    "thermal.temperature.50": 0.021,
}  # fmt: skip
"""``motor_stop``'s E_t per channel, from the report's ``random`` rows (above)."""
CLASS_SOURCE: Final = (
    "docs/evaluation-detection-closed.md 'Why: the statistics before the threshold', flight "
    "rows (a stopped motor: random rows): the median statistic from 1 s after a mid-run onset"
)
FALLING_CLASSES: Final = ("motor_stop", "prop_loss")
"""The faults that bring a multirotor down (a quadrotor cannot fly on three propellers): the
response time that matters for the parachute is the slowest of these."""
SAMPLE_PERIOD_S: Final = 0.01
"""s: 100 Hz ESC telemetry (DESIGN.md), the thesis' t^bm."""


@dataclass(frozen=True, slots=True)
class ClassResponse:
    """Eq. 21 and 18 for one channel and fault class (statistic units as the channel's)."""

    channel: str
    fault: str
    e_s: float  # healthy level
    e_f: float  # threshold
    e_t: float  # the class's median statistic
    n_inpf: int
    d_filter: int | None  # samples; None: the average never crosses
    response_s: float | None  # d_filter + confirmation, s
    d_filter_bound: int | None  # with e_s = 0: the longest delay the healthy level allows
    response_bound_s: float | None


@dataclass(frozen=True, slots=True)
class DetectorResponse:
    """The shipped detector's eq. 21/18 response, per channel and class, and per class the
    fastest channel (a fault is any channel confirmed)."""

    calibration: str
    sample_period_s: float
    confirm_samples: int
    sources: Mapping[str, str]
    channels: tuple[ClassResponse, ...]
    fastest: Mapping[str, ClassResponse | None]


def detector_response(
    calibration_path: Path | None, sample_period_s: float = SAMPLE_PERIOD_S
) -> DetectorResponse:
    """Eq. 21 per channel and fault class from a calibration (default the shipped one).

    E_s is the calibration's GEV location of the healthy 10 s block maxima (the typical
    largest healthy value; the healthy mean is not stored and is lower), E_f the threshold,
    E_t the class's median statistic in simulated flight (:data:`FLIGHT_CLASS_MEDIANS`),
    n_inpf the channel's n_filt. A lower healthy level lengthens the delay, so the bound with
    E_s = 0 is given too.
    """
    from companion.detect.calibration import (  # noqa: PLC0415 (heavy: numpy, the model)
        calibration_path_for,
        load_calibration,
    )
    from companion.model.default import default_model_path  # noqa: PLC0415

    path = calibration_path or calibration_path_for(default_model_path())
    cal = load_calibration(path)
    confirm = cal.config.confirm_samples
    rows: list[ClassResponse] = []
    for chan, ch_cal in zip(cal.config.channels, cal.channels, strict=True):
        medians = FLIGHT_CLASS_MEDIANS.get(ch_cal.name)
        if medians is None:
            continue  # a calibration of other channels: no benchmark statistics for them
        medians = {**medians, "motor_stop": STOPPED_MOTOR_MEDIANS[ch_cal.name]}
        e_s = max(0.0, ch_cal.gev_location)
        e_f = ch_cal.threshold
        for fault, e_t in medians.items():
            d = sf.d_filter(e_s, e_f, e_t, chan.n_filt)
            d0 = sf.d_filter(0.0, e_f, e_t, chan.n_filt)
            rows.append(
                ClassResponse(
                    channel=ch_cal.name,
                    fault=fault,
                    e_s=e_s,
                    e_f=e_f,
                    e_t=e_t,
                    n_inpf=chan.n_filt,
                    d_filter=d,
                    response_s=None if d is None else sf.response_time(sample_period_s, d, confirm),
                    d_filter_bound=d0,
                    response_bound_s=(
                        None if d0 is None else sf.response_time(sample_period_s, d0, confirm)
                    ),
                )
            )
    if not rows:
        raise InputError(
            f"{path}: none of its channels ({', '.join(c.name for c in cal.channels)}) has "
            "benchmark statistics (known: " + ", ".join(FLIGHT_CLASS_MEDIANS) + ")"
        )
    faults = list(dict.fromkeys(r.fault for r in rows))
    fastest: dict[str, ClassResponse | None] = {}
    for fault in faults:
        hits = [r for r in rows if r.fault == fault and r.response_s is not None]
        fastest[fault] = min(hits, key=lambda r: r.response_s or 0.0) if hits else None
    return DetectorResponse(
        calibration=str(path),
        sample_period_s=sample_period_s,
        confirm_samples=confirm,
        sources={
            "E_s": f"{path}: each channel's gev_location (healthy 10 s block maxima)",
            "E_f": f"{path}: each channel's threshold",
            "E_t": CLASS_SOURCE,
            "n_inpf": f"{path}: config.channels[].n_filt",
            "confirm_samples": f"{path}: config.confirm_samples",
            "t_bm": f"--sample-period ({sample_period_s:g} s)",
        },
        channels=tuple(rows),
        fastest=fastest,
    )
