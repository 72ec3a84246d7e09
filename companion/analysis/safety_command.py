"""``companion safety``: how high must I fly, and how fast must I detect (thesis 5.3).

The falling-object and parachute models are :mod:`companion.respond.safety`; this module adds the
terminal report and ``--json``, with the shipped detector's response time (eqs. 21 and 18 from
its calibration and the benchmark's fault statistics: :mod:`companion.analysis.detector_response`)
and the plots (:mod:`companion.analysis.safety_plots`).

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
from dataclasses import asdict
from pathlib import Path
from typing import Any

from companion.analysis.detector_response import (
    FALLING_CLASSES,
    SAMPLE_PERIOD_S,
    detector_response,
)
from companion.analysis.safety_plots import write_plots
from companion.config import airframe
from companion.respond import safety as sf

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
    return f"{spec.unit or '1'}, {spec.low:g}..{spec.high:g}; X500 default {spec.default:g}"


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


# --- the command ------------------------------------------------------------------------------


def _airframe(args: argparse.Namespace) -> tuple[airframe.AirframeSafety, str]:
    if args.params is not None:
        from companion.config.params import load_airframe_safety  # noqa: PLC0415 (see top)

        af = load_airframe_safety(args.params)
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
