"""The detection benchmark's two extra studies, judged with the thresholds it fitted.

- **Louder damage** (the issue's sensitivity study): the simulator's D2 raises the free-running
  power error in flight to 1.7 times a healthy propeller's, the thesis' real one to 9.6 times.
  Each of D1-D4 made 2 and 4 times as loud (:func:`companion.sim.conditions.louder`: every
  departure from a healthy propeller scaled) goes through the benchmark's fault suite: how
  the detectors' results would change if real damage were as loud as the thesis measured.
- **The thesis' bench sweep** (4.3): D1-D4 appearing 40 % into each of its constant, ramp and
  step profiles on the test stand, and healthy runs of each, reported per profile.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.analysis.detection import Fitted, Plan, evaluate_scenarios
from companion.analysis.detection_score import fault_delay, percentile, score, verdicts_json
from companion.analysis.detection_worker import MODEL_DETECTORS, Verdict
from companion.analysis.scenarios import Scenario, bench_sweep_suite, fault_suite
from companion.sim.conditions import DAMAGED, louder
from companion.sim.vehicle_params import X500, VehicleParams

THESIS_LOUDNESS = 4.0
"""How much louder than the simulator's a damage must be for D2's mean free-running power
error in flight to be the thesis' 9.6 times T's: ``companion evaluate accuracy --seeds 0
--flight-seeds 0,1,2 --propellers 'T,D2,D2*2,D2*3,D2*4'`` gives D2 1.7 times T's, D2*2 3.2,
D2*3 5.5, D2*4 10.1 (docs/evaluation.md, "Louder damage"). Measured on those flights before
any detection run of a louder damage; nothing here is tuned to the detector."""


SENSITIVITY_SEEDS = 5
"""Runs per cell of the two extra studies in the benchmark's plan."""


@dataclass(frozen=True, slots=True)
class SensitivityPlan:
    """The benchmark's two extra studies (both judged with the thresholds already fitted).

    Attributes:
        loudness: the sensitivity study's factors (:func:`companion.sim.conditions.louder`):
            each D1-D4 made this many times as loud, through the plan's fault suite.
        fault_seeds: runs per louder condition, kind and onset.
        seed0: the sensitivity study's first seed (a range of its own).
        sweep_seeds: the bench sweep's runs per profile and condition.
        sweep_seed0: its first seed.
        conditions: the blade damages both studies run (D1-D4).
    """

    loudness: tuple[float, ...] = (2.0, THESIS_LOUDNESS)
    fault_seeds: int = SENSITIVITY_SEEDS
    seed0: int = 4_500_000
    sweep_seeds: int = SENSITIVITY_SEEDS
    sweep_seed0: int = 4_600_000
    conditions: tuple[str, ...] = DAMAGED

    def louder_suite(self, plan: Plan) -> list[Scenario]:
        conditions = [louder(c, k) for k in self.loudness for c in self.conditions]
        return fault_suite(
            conditions,
            self.fault_seeds,
            seed0=self.seed0,
            duration_s=plan.fault_duration_s,
            loop=plan.loop,
        )

    def sweep_suite(self) -> list[Scenario]:
        return bench_sweep_suite(self.conditions, self.sweep_seeds, seed0=self.sweep_seed0)


def extra_studies(
    model_path: Path,
    plan: Plan,
    fitted: Fitted,
    splan: SensitivityPlan,
    *,
    params: VehicleParams = X500,
    workers: int = 2,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """The sensitivity study (D1-D4 louder) and the thesis' bench sweep (D1-D4 on each of
    its constant, ramp and step profiles), every detector at the thresholds of phase 2."""
    sweep = splan.sweep_suite()
    verdicts = evaluate_scenarios(
        model_path,
        splan.louder_suite(plan) + sweep,
        plan,
        fitted,
        params=params,
        workers=workers,
        progress=progress,
        phase="louder damage, bench sweep",
    )
    profile = {s.name: s.profile for s in sweep}
    swept = [v for v in verdicts if v.scenario in profile]
    return {
        "loudness": list(splan.loudness),
        "sensitivity": score([v for v in verdicts if v.scenario not in profile]),
        "bench_sweep": bench_sweep_score(swept, profile),
        "verdicts": verdicts_json(verdicts),
    }


def bench_sweep_score(
    verdicts: Sequence[Verdict],
    profile_of: Mapping[str, str],
    detectors: Sequence[str] = MODEL_DETECTORS,
) -> dict[str, Any]:
    """Per profile and condition: runs, detected after onset, the median delay, and faults
    on the healthy runs (false), for each detector."""
    out: dict[str, Any] = {}
    for v in verdicts:
        prof = profile_of[v.scenario]
        cell = out.setdefault(prof, {}).setdefault(v.condition, {})
        for det in detectors:
            row = cell.setdefault(det, {"runs": 0, "detected": 0, "delays": []})
            row["runs"] += 1
            if v.condition == "healthy":
                row["detected"] += v.fault_t.get(det) is not None
            elif (d := fault_delay(v, det)) is not None:
                row["detected"] += 1
                row["delays"].append(d)
    for cells in out.values():
        for rows in cells.values():
            for row in rows.values():
                row["delay_median_s"] = percentile(row.pop("delays"), 50)
    return out
