"""Tables and plots of the detection benchmark (``companion evaluate detection``)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from companion.analysis.detection_worker import DETECTORS, LABELS
from companion.analysis.diagnosis_score import diagnosis_table

TARGETS = {
    "D2": 1.0, "D3": 1.0, "prop_loss": 1.0, "motor_stop": 1.0, "D1": 0.95, "D4": 0.95,
}  # fmt: skip
"""The issue's detection targets per class (others: reported, no target)."""


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f} %"


def _s(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def _rate(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def false_fault_table(scored: Mapping[str, Any], setup: str) -> str:
    ff = scored["false_faults"].get(setup)
    if not ff or not ff["runs"]:
        return ""
    where = "vehicle" if setup == "vehicle" else "test-stand"
    monitored = ""
    if ff.get("spinning_motor_hours"):
        frac = ff["monitored_motor_hours"] / ff["spinning_motor_hours"]
        worst = ff.get("monitored_fraction_min")
        monitored = (
            f" Our detector was deciding for {100 * frac:.1f} % of the "
            f"{ff['spinning_motor_hours']:.0f} motor-hours the motors spun (the worst motor of a "
            f"run {_pct(worst)}), and reported `not_monitoring` for "
            f"{ff['not_monitoring_motor_hours'] * 60:.1f} motor-minutes."
        )
    lines = [
        f"{ff['hours']:.1f} {where} hours ({ff['runs']} runs, {ff['motor_hours']:.0f} motor-hours, "
        f"{ff['active_motor_hours']:.0f} of them where our detector was deciding):{monitored}",
        "",
        "| detector | confirmed false faults | per hour | 95 % upper bound per hour |",
        "| --- | ---: | ---: | ---: |",
    ]
    for det in DETECTORS:
        r = ff["detectors"][det]
        lines.append(
            f"| {LABELS[det]} | {r['false_faults']} | {_rate(r['per_hour'])} | "
            f"{_rate(r['upper95_per_hour'])} |"
        )
    return "\n".join(lines)


def detection_table(scored: Mapping[str, Any]) -> str:
    head = "| condition | target | " + " | ".join(DETECTORS) + " |"
    lines = [
        "Detection rate over all runs (from the start and mid-run), then the median / p95 delay "
        "from a mid-run onset in seconds:",
        "",
        head,
        "| --- | ---: | " + " | ".join("---:" for _ in DETECTORS) + " |",
    ]
    for cond, rows in scored["detection"].items():
        target = TARGETS.get(cond)
        cells = []
        for det in DETECTORS:
            r = rows[det]
            cells.append(
                f"{_pct(r['rate'])} ({r['detected']}/{r['runs']}); "
                f"{_s(r['delay_median_s'])} / {_s(r['delay_p95_s'])}"
            )
        lines.append(f"| {cond} | {_pct(target) if target else '-'} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _kind_cell(row: Mapping[str, Any], kind: str) -> str:
    n, runs = row["by_kind"][kind]
    d = row.get("delay_by_kind", {}).get(kind)
    if not d or not d["n"]:
        return f"{n}/{runs}"
    return f"{n}/{runs}; {_s(d['median_s'])} / {_s(d['p95_s'])} / {_s(d['max_s'])}"


def kind_table(scored: Mapping[str, Any], det: str = "companion") -> str:
    lines = [
        f"Detected / runs by profile kind ({det}), and the median / p95 / largest delay from a "
        "mid-run onset in seconds (the issue's delay targets are for the flight missions):",
        "",
        "| condition | bench | random | flight | before onset | healthy motors flagged |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for cond, rows in scored["detection"].items():
        r = rows[det]
        cells = " | ".join(_kind_cell(r, kind) for kind in ("bench", "random", "flight"))
        lines.append(f"| {cond} | {cells} | {r['before_onset']} | {r['healthy_motors_flagged']} |")
    return "\n".join(lines)


def separability_table(
    scored: Mapping[str, Any], thresholds: Mapping[str, Mapping[str, float]]
) -> str:
    sep = scored.get("separability") or {}
    if not sep:
        return ""
    conds = [
        c for c in next(iter(next(iter(sep.values())).values())) if not c.startswith("healthy")
    ]
    lines = [
        "Our detector's statistics before any threshold: per kind and channel, the largest value "
        "a healthy run reached (median over runs / largest of all), against the median "
        "statistic of each condition from 1 s after a mid-run onset (median over runs):",
        "",
        "| kind | channel | threshold | healthy max (median / largest) | "
        + " | ".join(conds)
        + " |",
        "| --- | --- | ---: | ---: | " + " | ".join("---:" for _ in conds) + " |",
    ]
    for kind, rows in sep.items():
        for name, row in rows.items():
            cells = [_s3(row.get(c)) for c in conds]
            setup = "bench" if kind == "bench" else "vehicle"
            lines.append(
                f"| {kind} | {name} | {_s3(thresholds.get(setup, {}).get(name))} | "
                f"{_s3(row['healthy_max_median'])} / {_s3(row['healthy_max_max'])} | "
                + " | ".join(cells)
                + " |"
            )
    return "\n".join(lines)


def _s3(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def calibration_table(calibrations: Mapping[str, Mapping[str, Any]]) -> str:
    lines = [
        "| setup | detector | channel | bias | threshold | GEV shape | blocks | observed max |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for setup, cals in calibrations.items():
        for det, cal in cals.items():
            for c in cal["channels"]:
                lines.append(
                    f"| {setup} | {det} | {c['name']} | {c['bias']:+.4f} | {c['threshold']:.4f} | "
                    f"{c['gev_shape']:+.2f} | {c['n_blocks']} | {c['observed_max']:.4f} |"
                )
    return "\n".join(lines)


def _rate_delay(d: Mapping[str, Any]) -> str:
    """A detection rate, then the median / p95 delay from a mid-run onset where there is one."""
    med, p95 = d.get("delay_median_s"), d.get("delay_p95_s")
    return _pct(d["rate"]) + (
        f"; {med:.2f} / {p95:.2f} s" if med is not None and p95 is not None else ""
    )


def adaptation_table(study: Mapping[str, Any]) -> str:
    sc = study["scored"]
    ff = sc["false_faults"]["vehicle"]
    lines = [
        f"Airframe: {study['airframe']}. Adapted from {study['adapt_motor_minutes']:.0f} active "
        f"motor-minutes of healthy flight; evaluated on {ff['hours']:.1f} healthy hours and "
        f"{sum(r['unadapted']['runs'] for r in sc['detection'].values())} faulty runs of it "
        "(detected, then the median / p95 delay from a mid-run onset).",
        "",
        "| thresholds | false faults (healthy) | per hour | 95 % upper bound | "
        + " | ".join(sc["detection"])
        + " |",
        "| --- | ---: | ---: | ---: | " + " | ".join("---:" for _ in sc["detection"]) + " |",
    ]
    names = {
        "unadapted": "unadapted",
        "adapted": "adapted (KV measured on the recording)",
        "adapted_load_model": "adapted with the airframe's constants (--load-model)",
    }
    for det in (d for d in names if d in ff["detectors"]):
        r = ff["detectors"][det]
        cells = [_rate_delay(sc["detection"][c][det]) for c in sc["detection"]]
        lines.append(
            f"| {names[det]} | {r['false_faults']} | {_rate(r['per_hour'])} | "
            f"{_rate(r['upper95_per_hour'])} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def sensitivity_table(sens: Mapping[str, Any], base: Mapping[str, Any]) -> str:
    """Per blade damage: each detector's rate and delays at the simulator's loudness (the
    benchmark's own rows) and louder (``D2*4``: D2 four times as loud)."""
    rows = {c: r for c, r in base["detection"].items() if c[:1] == "D"}
    rows.update(sens["detection"])
    order = sorted(rows, key=lambda c: (c.split("*")[0], float(c.split("*")[1]) if "*" in c else 1))
    lines = [
        "Each blade damage as the simulator makes it, then with every departure from a healthy "
        "propeller (thrust and torque lost, ripple, imbalance) scaled: `D2*4` is D2 four "
        "times as loud, as loud in the free-running power error as the thesis' real D2. "
        "Detected (all runs), median / p95 delay from a mid-run onset (s):",
        "",
        "| condition | " + " | ".join(DETECTORS) + " |",
        "| --- | " + " | ".join("---:" for _ in DETECTORS) + " |",
    ]
    for cond in order:
        cells = []
        for det in DETECTORS:
            r = rows[cond][det]
            cells.append(
                f"{_pct(r['rate'])} ({r['detected']}/{r['runs']}); "
                f"{_s(r['delay_median_s'])} / {_s(r['delay_p95_s'])}"
            )
        lines.append(f"| {cond} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bench_sweep_table(sweep: Mapping[str, Any]) -> str:
    """Per stand profile: each condition's detected / runs and median delay for our detector
    and the thesis' plain threshold; healthy runs' faults are false ones."""
    conds = sorted({c for cells in sweep.values() for c in cells} - {"healthy"})
    dets = ("companion", "thesis")
    lines = [
        "Each condition appears 40 % into the profile; detected / runs and the median delay "
        "(s), ours then the thesis' plain threshold on E_P; `healthy`: runs with a (false) "
        "confirmed fault:",
        "",
        "| profile | healthy (false) | " + " | ".join(conds) + " |",
        "| --- | ---: | " + " | ".join("---:" for _ in conds) + " |",
    ]
    for prof, cells in sweep.items():
        h = cells.get("healthy", {})
        healthy = " ; ".join(f"{h[d]['detected']}/{h[d]['runs']}" if d in h else "-" for d in dets)
        row = []
        for c in conds:
            parts = []
            for d in dets:
                r = cells.get(c, {}).get(d)
                if r is None:
                    parts.append("-")
                    continue
                delay = r["delay_median_s"]
                parts.append(
                    f"{r['detected']}/{r['runs']}" + ("" if delay is None else f" {delay:.2f}")
                )
            row.append(" ; ".join(parts))
        lines.append(f"| {prof} | {healthy} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def _plan_line(plan: Mapping[str, Any] | None) -> list[str]:
    """The plan in one line (what was run, on which seeds), if the report has one."""
    if not plan:
        return []
    seed0 = plan.get("fault_seed0", 4_000_000)
    held = "" if seed0 == 4_000_000 else " (held apart from the evaluation's own, 4000000)"
    return [
        "",
        f"Plan: {plan['healthy_hours']:g} healthy vehicle hours, {plan['bench_hours']:g} stand "
        f"hours, {plan['fault_seeds']} runs per condition, kind and onset from seed "
        f"{seed0}{held}, flown {plan['loop']} loop.",
    ]


def markdown(report: Mapping[str, Any]) -> str:
    scored = report["scored"]
    parts = [
        f"Model `{report['model']}` (sha256 `{report['model_sha256'][:16]}...`); "
        f"calibration: {report['calibration_source']}. Run: {report['wall_s']:.0f} s on "
        f"{report['workers']} processes, {report['machine']}.",
        *_plan_line(report.get("plan")),
        "",
        "### False faults on healthy runs",
        "",
        false_fault_table(scored, "vehicle"),
        "",
        false_fault_table(scored, "bench"),
        "",
        "### Detection",
        "",
        detection_table(scored),
        "",
        kind_table(scored),
        "",
        "### Which fault: the diagnosis of each detected fault",
        "",
        diagnosis_table(scored["diagnosis"]) if "diagnosis" in scored else "(not scored)",
        "",
        "### Why: the statistics before the threshold",
        "",
        separability_table(
            scored,
            {
                setup: {c["name"]: c["threshold"] for c in cals["companion"]["channels"]}
                for setup, cals in report["calibrations"].items()
            },
        ),
        "",
        "### Thresholds used",
        "",
        calibration_table(report["calibrations"]),
        "",
        f"PX4 tuned: FD_ACT_MOT_C2T = {report['c2t_tuned']:.2f} A per unit thrust (defaults 2.0).",
    ]
    if report.get("sensitivity"):
        extra = report["sensitivity"]
        parts += [
            "",
            "### Louder damage: the sensitivity study",
            "",
            sensitivity_table(extra["sensitivity"], scored),
            "",
            "The diagnosis of the louder damage (right: `blade_damage`; the rules call a rotor "
            "fault without ripple a lost blade from an estimated 35 % loss of thrust, and any "
            "shaking rotor one, and a louder damage shakes more):",
            "",
            diagnosis_table(extra["sensitivity"]["diagnosis"]),
            "",
            "### The thesis' bench sweep: D1-D4 on each of its stand profiles",
            "",
            bench_sweep_table(extra["bench_sweep"]),
        ]
    if report.get("adaptation"):
        parts += [
            "",
            "### Adaptation to another airframe",
            "",
            adaptation_table(report["adaptation"]),
        ]
    return "\n".join(parts) + "\n"


def plot_examples(examples: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Our detector's statistics over time against their thresholds, one panel per example
    (the thesis' Figures 25-26 for the detector: what it watches, and where it decides)."""
    import matplotlib  # noqa: PLC0415 (the plot extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    channels = examples[0]["channels"]
    fig, axes = plt.subplots(
        len(channels),
        len(examples),
        figsize=(4.2 * len(examples), 2.4 * len(channels)),
        squeeze=False,
        sharex="col",
    )
    for col, ex in enumerate(examples):
        for row, ch in enumerate(channels):
            ax = axes[row][col]
            ax.plot(ex["t"], ex["stats"][row], lw=0.7, color="tab:blue")
            ax.axhline(ex["thresholds"][row], color="tab:red", ls="--", lw=1, label="threshold")
            if ex.get("onset_t") is not None:
                ax.axvline(ex["onset_t"], color="k", ls=":", lw=1, label="onset")
            if ex.get("fault_t") is not None:
                ax.axvline(ex["fault_t"], color="tab:red", lw=1.5, label="confirmed fault")
            ax.set_yscale("log")
            ax.set_ylim(1e-4, max(1.0, 2 * ex["thresholds"][row]))
            if row == 0:
                ax.set_title(ex["title"], fontsize=9)
            if col == 0:
                ax.set_ylabel(ch, fontsize=8)
            if row == len(channels) - 1:
                ax.set_xlabel("t (s)")
    axes[0][0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
