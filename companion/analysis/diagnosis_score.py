"""How right the detector's diagnoses are: a confusion matrix of the simulated condition
against the diagnosis of each detected fault, and the severity's error for the blade classes
(against the simulator's own loss of thrust coefficient, ``1 - Effect.thrust_factor``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Final, Protocol

from companion.kinds import DIAGNOSES
from companion.sim.conditions import BLADE_CUTS, effect, parse_condition
from companion.sim.vehicle_params import X500, VehicleParams

EXPECTED: Final[Mapping[str, str]] = {
    **dict.fromkeys(BLADE_CUTS, "blade_damage"),
    "prop_loss": "lost_blade",
    "motor_stop": "stopped_motor",
    "bearing_wear": "bearing_wear",
    "magnet_weakening": "weakened_magnets",
    "hot_esc": "esc_over_temperature",
}
"""The right diagnosis of each simulated condition."""
ROTOR: Final = (*BLADE_CUTS, "prop_loss", "motor_stop")
"""Conditions whose severity (loss of thrust) the simulator knows."""


class _Verdict(Protocol):  # detection.Verdict (read-only: a frozen dataclass)
    @property
    def condition(self) -> str: ...
    @property
    def faulty(self) -> bool: ...
    @property
    def onset_t(self) -> float | None: ...
    @property
    def fault_t(self) -> Mapping[str, float | None]: ...
    @property
    def diagnosis(self) -> str: ...
    @property
    def thrust_loss_pct(self) -> float | None: ...


def true_thrust_loss(condition: str, params: VehicleParams = X500) -> float:
    """The simulated loss of thrust (per cent) of a rotor condition."""
    if condition == "motor_stop":
        return 100.0
    e = effect(condition, params.propeller, params.arm_blockage)
    return 100.0 * (1.0 - e.thrust_factor)


def diagnosis_score(verdicts: Sequence[_Verdict], det: str = "companion") -> dict[str, Any]:
    """Over the faulty motors ``det`` detected after onset: per condition, the count of each
    diagnosis, the share diagnosed right, and for the rotor conditions the severity's median
    and largest absolute error against the simulated loss."""
    rows: dict[str, Any] = {}
    right = total = 0
    for cond in sorted({v.condition for v in verdicts if v.faulty}):
        found = [
            v
            for v in verdicts
            if v.condition == cond
            and v.faulty
            and (t := v.fault_t.get(det)) is not None
            and (v.onset_t is None or t >= v.onset_t)
        ]
        counts: dict[str, int] = {d: sum(1 for v in found if v.diagnosis == d) for d in DIAGNOSES}
        base = parse_condition(cond)[0]  # D2*4 (the sensitivity study's) is still D2
        ok = counts.get(EXPECTED.get(base, ""), 0)
        right += ok
        total += len(found)
        row: dict[str, Any] = {
            "detected": len(found),
            "counts": counts,
            "correct": ok / len(found) if found else None,
        }
        if base in ROTOR:
            truth = true_thrust_loss(cond)
            errs = sorted(
                abs(v.thrust_loss_pct - truth) for v in found if v.thrust_loss_pct is not None
            )
            row["true_thrust_loss_pct"] = truth
            row["severity_estimated"] = len(errs)
            row["severity_error_median"] = errs[len(errs) // 2] if errs else None
            row["severity_error_max"] = errs[-1] if errs else None
        rows[cond] = row
    return {"conditions": rows, "correct": right / total if total else None, "detected": total}


def diagnosis_table(score: Mapping[str, Any]) -> str:
    """The confusion matrix as Markdown (rows: simulated condition; columns: diagnosis)."""
    cols = list(DIAGNOSES)
    head = "| condition | detected | " + " | ".join(c.replace("_", " ") for c in cols)
    head += " | correct | severity: true / median error / largest error (points) |"
    lines = [head, "| --- | ---: | " + " | ".join("---:" for _ in cols) + " | ---: | --- |"]
    for cond, row in score["conditions"].items():
        cells = [str(row["counts"][c]) if row["counts"][c] else "" for c in cols]
        correct = "" if row["correct"] is None else f"{100 * row['correct']:.0f} %"
        sev = ""
        if "true_thrust_loss_pct" in row and row["severity_estimated"]:
            sev = (
                f"{row['true_thrust_loss_pct']:.0f} % / {row['severity_error_median']:.1f} / "
                f"{row['severity_error_max']:.1f}"
            )
        elif "true_thrust_loss_pct" in row:
            sev = f"{row['true_thrust_loss_pct']:.0f} % / not estimated"
        lines.append(
            f"| {cond} | {row['detected']} | " + " | ".join(cells) + f" | {correct} | {sev} |"
        )
    total = score["correct"]
    lines.append("")
    lines.append(
        f"Diagnosed right: {'-' if total is None else f'{100 * total:.0f} %'} of "
        f"{score['detected']} detected faults."
    )
    return "\n".join(lines)
