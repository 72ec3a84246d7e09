"""``companion safety``: how high must I fly, and how fast must I detect (thesis 5.3).

The falling-object and parachute models are :mod:`companion.respond.safety`; this module adds the
shipped detector's response time (eqs. 21 and 18 from its calibration and the benchmark's
fault statistics), the terminal report, ``--json`` and the plots.

``companion --help`` imports this module for its options, so it imports only
:mod:`companion.respond.safety` (NumPy) at the top: the calibration loader, the model and matplotlib
are imported when the command runs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

from companion.config import airframe
from companion.errors import CompanionError, InputError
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

DESCRIPTION = """\
How high must I fly, and how fast must I detect? The falling-object model of the thesis
(section 5.3, eqs. 22-26) for your aircraft: the impact speed and energy of a flight
termination (a free fall with quadratic drag) from a height, the parachute's outcome, and
the time available from the fault to the deploy command, against the injury thresholds of
the thesis (19.8 J: skull fractures begin; 99 J: fatal injuries possible). Then the shipped
detector's response time per fault class from its own smoothing and confirmation (eqs. 21
and 18), and the height each needs.

Defaults are the thesis' X500 v1 (1.9 kg, c_w 2.2, 0.058487 m^2, a 0.894 m^2 canopy that
opens 1.5 s after the command, unfolding in the last 0.1 s). Set your own with --params
(a TOML file's [safety] table, e.g. params/x500_v1.toml) or one option at a time; options
override the file. docs/safety.md explains every number."""

EPILOG = """\
what the answers mean:
  max termination height  the highest flight from which cutting the motors still hits
                          under the limit (inf: the terminal velocity never reaches it)
  parachute min height    the lowest flight from which the canopy, commanded after the
                          given response time, has slowed the fall under the limit and
                          to within 5 % of its terminal speed before the ground
  response budget         the longest fault-to-command time that still makes the
                          parachute safe from --height (none: no response is fast enough)
  In --json, "inf" is unbounded and null is impossible/not applicable.

examples:
  companion safety                          the X500 at 20 m, the shipped detector
  companion safety --height 50 --mass 2.4   a heavier aircraft, higher
  companion safety --params my.toml --json  your aircraft, machine-readable
  companion safety --plots docs/img         impact energy and time budget plots (matplotlib)"""


def _nonneg(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def _positive(text: str) -> float:
    value = _nonneg(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def _range(name: str) -> str:
    spec = airframe.AIRFRAME_FIELDS[name]
    default = getattr(airframe.X500_V1, name)
    return f"{spec.unit}, {spec.low:g}..{spec.high:g}; X500 default {default:g}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = DESCRIPTION
    parser.epilog = EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "--height",
        type=_nonneg,
        default=20.0,
        metavar="M",
        help="flight height above the people at risk, m (default 20, the thesis' example)",
    )
    parser.add_argument(
        "--response-time",
        type=_nonneg,
        default=None,
        metavar="S",
        help="fault-to-deploy-command time for the parachute outcome at --height, s "
        "(default: the shipped detector's slowest eq. 21 response to a fault that brings "
        "the aircraft down)",
    )
    parser.add_argument(
        "--limit",
        type=_positive,
        default=sf.SKULL_FRACTURE_J,
        metavar="J",
        help=f"impact energy judged safe, J (default {sf.SKULL_FRACTURE_J:g}: skull fractures "
        f"begin; {sf.FATAL_J:g} J: fatal)",
    )
    air = parser.add_argument_group("aircraft (override --params and the X500 defaults)")
    air.add_argument("--params", type=Path, metavar="FILE", help="a TOML file with [safety]")
    air.add_argument("--mass", type=float, metavar="KG", help=f"mass ({_range('mass_kg')})")
    air.add_argument(
        "--drag-coefficient",
        type=float,
        metavar="CW",
        help=f"drag coefficient c_w ({_range('drag_coefficient')})",
    )
    air.add_argument(
        "--area", type=float, metavar="M2", help=f"frontal area A_d ({_range('frontal_area_m2')})"
    )
    air.add_argument(
        "--canopy-area",
        type=float,
        metavar="M2",
        help=f"parachute area A_p, 0 = none ({_range('canopy_area_m2')})",
    )
    air.add_argument(
        "--deploy-time",
        type=float,
        metavar="S",
        help=f"deploy command to canopy open ({_range('deploy_time_s')})",
    )
    air.add_argument(
        "--unfold-time",
        type=float,
        metavar="S",
        help=f"last part of the deployment in which it unfolds ({_range('unfold_time_s')})",
    )
    air.add_argument(
        "--air-density",
        type=float,
        metavar="RHO",
        help=f"air density ({_range('air_density_kg_m3')})",
    )
    det = parser.add_argument_group("detector")
    det.add_argument(
        "--calibration",
        type=Path,
        metavar="FILE",
        help="the detector's calibration (default: the shipped model's)",
    )
    det.add_argument(
        "--sample-period",
        type=_positive,
        default=SAMPLE_PERIOD_S,
        metavar="S",
        help=f"telemetry sample period t^bm, s (default {SAMPLE_PERIOD_S:g}: 100 Hz)",
    )
    out = parser.add_argument_group("output")
    out.add_argument("--json", action="store_true", help="print the answers as JSON")
    out.add_argument(
        "--plots", type=Path, metavar="DIR", help="write safety_*.png here (needs matplotlib)"
    )


# --- the shipped detector's response time (eqs. 21, 18) ---------------------------------------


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


# --- plots (Figures 23-24 of the thesis, and the height answers) -----------------------------


class PlotError(CompanionError):
    """Plotting is not possible here (matplotlib missing) or the output cannot be written."""


def _pyplot() -> Any:
    try:
        import matplotlib  # noqa: PLC0415 (the optional `plot` extra, imported on demand)

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # noqa: PLC0415
    except ImportError as exc:
        raise PlotError(
            "--plots needs matplotlib: pip install 'companion[plot]' (or pip install matplotlib)"
        ) from exc
    return plt


def _limits(ax: Any, energy_j: float) -> None:
    ax.axhline(
        sf.SKULL_FRACTURE_J, color="tab:orange", ls="--", lw=1, label="19.8 J skull fracture"
    )
    ax.axhline(sf.FATAL_J, color="tab:red", ls="--", lw=1, label="99 J fatal")
    if energy_j not in (sf.SKULL_FRACTURE_J, sf.FATAL_J):
        ax.axhline(energy_j, color="k", ls=":", lw=1, label=f"{energy_j:g} J limit")


def write_plots(
    af: airframe.AirframeSafety,
    out_dir: Path,
    *,
    height: float,
    response_s: float,
    energy_j: float,
    detector: Mapping[str, Any],
) -> list[Path]:
    """Write safety_fall.png (Figures 23 and 24: velocity and energy over time, free fall and
    with the parachute), safety_energy_height.png (impact energy against flight height) and
    safety_budget.png (the response budget against flight height, with the detector's
    response times)."""
    import numpy as np  # noqa: PLC0415

    plt = _pyplot()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PlotError(f"{out_dir}: cannot create: {exc.strerror or exc}") from exc
    written: list[Path] = []

    def save(fig: Any, name: str) -> None:
        path = out_dir / name
        try:
            fig.savefig(path, dpi=110)
        except OSError as exc:
            raise PlotError(f"{path}: cannot write: {exc.strerror or exc}") from exc
        finally:
            plt.close(fig)
        written.append(path)

    # Figures 23-24: over time, from the fault (t0 = 0, v0 = 0 as in the thesis).
    t_end = max(4.0, response_s + af.deploy_time_s + 2.0)
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    commands = sorted({sf.THESIS_RESPONSE_S, response_s})
    panels: list[tuple[str, list[float | None]]] = [("free fall (Figure 23)", [None])]
    if af.has_parachute:
        panels.append(("with the parachute (Figure 24)", list(commands)))
    for col, (title, t_cmds) in enumerate(panels):
        ax_v, ax_e = axes[0][col], axes[1][col]
        for t_cmd, style in zip(t_cmds, ("-", "--"), strict=False):
            tr = sf.simulate(af, t_end, 0.002, t_cmd)
            label = "free fall" if t_cmd is None else f"command at {t_cmd:.2f} s"
            ax_v.plot(tr.t, tr.v, color="tab:blue", ls=style, label=label)
            ax_e.plot(tr.t, tr.energy, color="tab:purple", ls=style, label=label)
            if t_cmd is not None:
                t_open = t_cmd + af.deploy_time_s
                for ax in (ax_v, ax_e):
                    ax.axvspan(t_open - af.unfold_time_s, t_open, color="tab:green", alpha=0.2)
        ax_v.set_ylabel("falling velocity (m/s)")
        ax_v.set_title(title)
        ax_v.grid(alpha=0.3)
        ax_v.legend(loc="lower right", fontsize=8)
        _limits(ax_e, energy_j)
        ax_e.set_ylabel("impact energy (J)")
        ax_e.set_xlabel("time since the fault (s); green: canopy unfolding")
        ax_e.grid(alpha=0.3)
        ax_e.legend(loc="upper left", fontsize=8)
    if len(panels) == 1:
        axes[0][1].axis("off")
        axes[1][1].axis("off")
    fig.suptitle(f"Falling {af.mass_kg:g} kg aircraft (thesis eqs. 22-26)")
    fig.tight_layout()
    save(fig, "safety_fall.png")

    # Impact energy against flight height.
    h_max = max(40.0, 2 * height)
    hs = np.linspace(0.0, h_max, 401)
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.plot(hs, [sf.free_fall_impact_energy(af, float(h)) for h in hs], label="termination")
    if af.has_parachute:
        for t_cmd, style in ((0.0, ":"), (sf.THESIS_RESPONSE_S, "--"), (response_s, "-")):
            e = [sf.parachute_impact_energy(af, float(h), t_cmd) for h in hs]
            ax.plot(hs, e, ls=style, label=f"parachute, command at {t_cmd:.2f} s")
    _limits(ax, energy_j)
    ax.axvline(height, color="gray", lw=1, label=f"--height {height:g} m")
    ax.set_yscale("log")
    ax.set_ylim(1.0, None)
    ax.set_xlabel("flight height (m)")
    ax.set_ylabel("impact energy (J, log)")
    ax.set_title("Impact energy by flight height")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, "safety_energy_height.png")

    # The response budget against flight height.
    if af.has_parachute:
        hb = np.linspace(0.0, max(60.0, 2 * height), 61)
        budget = [sf.response_budget(af, float(h), energy_j) for h in hb]
        y = [np.nan if b is None or math.isinf(b) else b for b in budget]
        fig, ax = plt.subplots(figsize=(8, 5))
        ax.plot(hb, y, color="tab:blue", label="budget: longest fault-to-command time")
        h_term = sf.max_termination_height(af, energy_j)
        if math.isfinite(h_term):
            ax.axvspan(0, h_term, color="tab:green", alpha=0.2, label="termination safe")
        colors = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"][1:])
        for fault, c in detector.items():
            if c is None or fault not in (*FALLING_CLASSES, "magnet_weakening"):
                continue
            ax.axhline(
                c["response_s"], ls="--", lw=1, color=next(colors),
                label=f"detector, {fault}: {c['response_s']:.2f} s",
            )  # fmt: skip
        ax.axvline(height, color="gray", lw=1, label=f"--height {height:g} m")
        ax.set_xlabel("flight height (m)")
        ax.set_ylabel("response budget (s)")
        ax.set_ylim(0, None)
        ax.set_title(f"Time from fault to parachute command for <= {energy_j:g} J")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
        fig.tight_layout()
        save(fig, "safety_budget.png")
    return written


# --- the command ------------------------------------------------------------------------------


def _airframe(args: argparse.Namespace) -> tuple[airframe.AirframeSafety, str]:
    if args.params is not None:
        af = airframe.load_airframe_safety(args.params)
        source = str(args.params)
    else:
        af = airframe.X500_V1
        source = "X500 v1 defaults (thesis eqs. 22-26)"
    overrides = {
        "mass_kg": ("--mass", args.mass),
        "drag_coefficient": ("--drag-coefficient", args.drag_coefficient),
        "frontal_area_m2": ("--area", args.area),
        "canopy_area_m2": ("--canopy-area", args.canopy_area),
        "deploy_time_s": ("--deploy-time", args.deploy_time),
        "unfold_time_s": ("--unfold-time", args.unfold_time),
        "air_density_kg_m3": ("--air-density", args.air_density),
    }
    given = {k: v for k, (_, v) in overrides.items() if v is not None}
    for key, value in given.items():
        airframe.airframe_from_mapping({key: value}, overrides[key][0])  # names the option
    if given:
        af = airframe.airframe_from_mapping({**asdict(af), **given}, "the options")
        source += " with " + ", ".join(overrides[k][0] for k in given)
    return af, source


def _thesis_check(af: airframe.AirframeSafety) -> dict[str, Any]:
    """The thesis' own worked numbers, from the same functions (for the X500 only)."""
    return {
        "free_fall_s_to_19.8J": sf.time_to_energy(af, sf.SKULL_FRACTURE_J),
        "free_fall_s_to_99J": sf.time_to_energy(af, sf.FATAL_J),
        "parachute_safe_s": sf.parachute_safe_time(af, sf.THESIS_RESPONSE_S),
        "parachute_min_height_m": sf.parachute_min_height(af, sf.THESIS_RESPONSE_S),
        "budget_at_20m_s": sf.response_budget(af, 20.0),
        "d_filter_example": sf.d_filter(0.05, 0.1, 0.12, 10),
    }


def build_report(args: argparse.Namespace) -> dict[str, Any]:
    """Every answer of the command as one JSON-able dict (``inf`` kept as a float)."""
    af, af_source = _airframe(args)
    det = detector_response(args.calibration, args.sample_period)
    falling = {f: det.fastest.get(f) for f in FALLING_CLASSES}
    falling_times = {
        f: r.response_s for f, r in falling.items() if r is not None and r.response_s is not None
    }
    # a falling class eq. 21 does not find is not covered by the height answered: said, never
    # dropped silently from the slowest-of (the answer names it)
    uncovered = [f for f in FALLING_CLASSES if f not in falling_times]
    if args.response_time is not None:
        response, response_source = args.response_time, "--response-time"
        uncovered = []
    elif falling_times:
        response = max(falling_times.values())
        response_source = "the shipped detector's slowest eq. 21 response to " + ", ".join(
            falling_times
        )
    else:
        response, response_source = sf.THESIS_RESPONSE_S, "the thesis' 0.1 s (none detected)"
    limit = args.limit
    at = sf.assess_height(af, args.height, response, limit)
    classes: dict[str, Any] = {}
    for fault, best in det.fastest.items():
        if best is None or best.response_s is None:
            classes[fault] = None
            continue
        classes[fault] = {
            "channel": best.channel,
            "d_filter": best.d_filter,
            "response_s": best.response_s,
            "response_bound_s": best.response_bound_s,
            "parachute_min_height_m": (
                sf.parachute_min_height(af, best.response_s, limit) if af.has_parachute else None
            ),
            "within_budget": (
                at.response_budget_s is not None and best.response_s <= at.response_budget_s
            ),
        }
    return {
        "airframe": asdict(af),
        "airframe_source": af_source,
        "energy_limit_j": limit,
        "thresholds_j": {"skull_fracture": sf.SKULL_FRACTURE_J, "fatal": sf.FATAL_J},
        "free_fall": {
            "terminal_velocity": sf.terminal_velocity(af),
            "terminal_energy_j": sf.impact_energy(af, sf.terminal_velocity(af)),
            "s_to_limit": sf.time_to_energy(af, limit),
            "s_to_skull_fracture": sf.time_to_energy(af, sf.SKULL_FRACTURE_J),
            "s_to_fatal": sf.time_to_energy(af, sf.FATAL_J),
            "max_termination_height_m": sf.max_termination_height(af, limit),
            "max_height_under_fatal_m": sf.max_termination_height(af, sf.FATAL_J),
        },
        "parachute": (
            {
                "terminal_velocity": sf.terminal_velocity(af, parachute=True),
                "terminal_energy_j": sf.impact_energy(af, sf.terminal_velocity(af, True)),
                "min_height_instant_m": sf.parachute_min_height(af, 0.0, limit),
                "min_height_at_response_m": sf.parachute_min_height(af, response, limit),
                "settle_tolerance": sf.SETTLE_TOLERANCE,
            }
            if af.has_parachute
            else None
        ),
        "response_s": response,
        "response_source": response_source,
        "falling_classes_not_covered": uncovered,
        "at_height": asdict(at),
        "detector": {
            "calibration": det.calibration,
            "sample_period_s": det.sample_period_s,
            "confirm_samples": det.confirm_samples,
            "sources": dict(det.sources),
            "rule": "response = t_bm * (d_filter + confirm_samples - 1): eq. 18 with our "
            "confirmation, the first confirming sample being the crossing one",
            "channels": [asdict(r) for r in det.channels],
            "classes": classes,
        },
        "thesis_check": _thesis_check(airframe.X500_V1),
    }


def _jsonable(x: Any) -> Any:
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


def _m(x: float | None) -> str:
    if x is None:
        return "none"
    return "unbounded" if math.isinf(x) else f"{x:.1f} m"


def _s(x: float | None) -> str:
    if x is None:
        return "none"
    return "unbounded" if math.isinf(x) else f"{x:.2f} s"


def format_report(r: dict[str, Any]) -> str:
    af, ff, para, at, det = (
        r["airframe"],
        r["free_fall"],
        r["parachute"],
        r["at_height"],
        r["detector"],
    )
    lim = r["energy_limit_j"]
    h = at["height_m"]
    lines = [
        f"aircraft: {af['mass_kg']:g} kg, c_w {af['drag_coefficient']:g}, "
        f"A_d {af['frontal_area_m2']:g} m^2, canopy {af['canopy_area_m2']:g} m^2 open "
        f"{af['deploy_time_s']:g} s after the command (unfolds in the last "
        f"{af['unfold_time_s']:g} s), rho {af['air_density_kg_m3']:g} kg/m^3",
        f"  from: {r['airframe_source']}",
        f"limit: {lim:g} J (skull fracture {sf.SKULL_FRACTURE_J:g} J, fatal {sf.FATAL_J:g} J)",
        "",
        "flight termination (free fall):",
        f"  terminal velocity {ff['terminal_velocity']:.1f} m/s = "
        f"{ff['terminal_energy_j']:.0f} J; {lim:g} J after {_s(ff['s_to_limit'])} of fall, "
        f"{sf.FATAL_J:g} J after {_s(ff['s_to_fatal'])}",
        f"  safe (<= {lim:g} J) only from at most {_m(ff['max_termination_height_m'])}; "
        f"under {sf.FATAL_J:g} J from at most {_m(ff['max_height_under_fatal_m'])}",
    ]
    if para is None:
        lines += ["", "parachute: none (canopy area 0)"]
    else:
        lines += [
            "",
            "parachute:",
            f"  terminal velocity {para['terminal_velocity']:.2f} m/s = "
            f"{para['terminal_energy_j']:.1f} J under the open canopy",
            f"  minimum height: {_m(para['min_height_instant_m'])} with an instant command, "
            f"{_m(para['min_height_at_response_m'])} with the command "
            f"{r['response_s']:.2f} s after the fault",
        ]
    lines += [
        "",
        f"at {h:g} m (command {r['response_s']:.2f} s after the fault: {r['response_source']}):",
        f"  termination hits at {at['termination_speed']:.1f} m/s, "
        f"{at['termination_energy_j']:.1f} J: {'safe' if at['termination_safe'] else 'UNSAFE'}",
    ]
    if at["parachute_energy_j"] is not None:
        lines.append(
            f"  parachute lands at {at['parachute_speed']:.1f} m/s, "
            f"{at['parachute_energy_j']:.1f} J: {'safe' if at['parachute_safe'] else 'UNSAFE'}"
        )
    lines.append(f"  response budget (fault to deploy command): {_s(at['response_budget_s'])}")
    lines += [
        "",
        f"shipped detector ({det['calibration']}), eq. 21 per fault class, fastest channel; "
        f"response = {det['sample_period_s']:g} s x (d_filter + {det['confirm_samples']} - 1):",
        f"  {'fault':<17} {'channel':<19} {'d_filter':>8} {'response':>9} {'(E_s=0)':>8} "
        f"{'min height':>10}  within {_s(at['response_budget_s'])}",
    ]
    for fault, c in det["classes"].items():
        if c is None:
            lines.append(f"  {fault:<17} {'never: median below every threshold':<46}")
            continue
        lines.append(
            f"  {fault:<17} {c['channel']:<19} {c['d_filter']:>8} {c['response_s']:>8.2f}s "
            f"{c['response_bound_s']:>7.2f}s {_m(c['parachute_min_height_m']):>10}  "
            f"{'yes' if c['within_budget'] else 'NO'}"
        )
    lines += [
        "  (E_s: the calibration's typical healthy 10 s maximum; E_t: the median statistic of",
        "  the class 1 s after onset in simulated flight, docs/evaluation.md; a model, not a",
        "  measurement: docs/evaluation.md has the measured delays)",
        "",
        "answer:",
    ]
    if para is not None and math.isinf(para["min_height_at_response_m"]):
        lines.append(
            f"  the open canopy still lands with {para['terminal_energy_j']:.1f} J > {lim:g} J: "
            "no height is safe with this parachute; a larger canopy is needed "
            f"(termination is safe from at most {_m(ff['max_termination_height_m'])})"
        )
    elif para is not None:
        lines.append(
            f"  fly at least {_m(para['min_height_at_response_m'])} above people for the "
            f"parachute to help with this detector ({r['response_s']:.2f} s to the command), "
            f"or at most {_m(ff['max_termination_height_m'])} for termination to be safe"
        )
    else:
        lines.append(
            f"  without a parachute only {_m(ff['max_termination_height_m'])} or lower is safe"
        )
    if r.get("falling_classes_not_covered"):
        missing = ", ".join(r["falling_classes_not_covered"])
        lines.append(
            f"  WARNING: eq. 21 finds no channel of this detector for {missing}: the height "
            "above does not cover it; give --response-time from a measured delay "
            "(docs/evaluation.md) to include it"
        )
    budget = at["response_budget_s"]
    if budget is None:
        lines.append(f"  at {h:g} m no response time is fast enough for the parachute")
    elif math.isinf(budget):
        lines.append(f"  at {h:g} m even a free fall stays under {lim:g} J: any response will do")
    else:
        lines.append(f"  at {h:g} m, command the parachute within {budget:.2f} s of the fault")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    report = build_report(args)
    if args.plots is not None:
        af, _ = _airframe(args)
        paths = write_plots(
            af,
            args.plots,
            height=args.height,
            response_s=float(report["response_s"]),
            energy_j=args.limit,
            detector=report["detector"]["classes"],
        )
        report["plots"] = [str(p) for p in paths]
    if args.json:
        print(json.dumps(_jsonable(report), indent=2))
    else:
        print(format_report(report))
        for p in report.get("plots", []):
            print(f"wrote {p}", file=sys.stderr)
    return 0
