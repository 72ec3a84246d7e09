"""The detection benchmark: every detector over one scenario suite, in one run.

Three phases, each over its own seeds (so no detector is judged on the data it was set on):
1. fit: the static model and the tuned PX4 current slope, on a few healthy hours;
2. calibrate: thresholds of every detector at the same target false-fault rate, on healthy
   hours (ours uses the shipped calibration when it belongs to the model; it is also re-made
   here from the same data, as a check that the shipped file is what the committed code makes);
3. evaluate: healthy hours for false faults, and the fault suite for detection and delay.

The work is spread over processes by batch of scenarios; each process simulates, predicts
and decides, and sends back only per-motor verdicts (:mod:`companion.analysis.detection_worker`).
The scores are :mod:`companion.analysis.detection_score`'s; the adaptation study is
:mod:`companion.analysis.detection_adaptation`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.analysis.baselines import Px4Check, StaticModel, tuned_c2t
from companion.analysis.detection_worker import (
    Setup,
    Verdict,
    calibrate_batch,
    engine_traces,
    evaluate_batch,
    fit_batch,
    init_worker,
    map_jobs,
    setup_of,
)
from companion.analysis.scenarios import (
    Loop,
    Scenario,
    batches,
    fault_suite,
    healthy_suite,
    simulate_batch,
)
from companion.detect.calibration import OBSERVED_CAP_RATIO, Calibration, CalibrationData
from companion.detect.config import DetectorConfig
from companion.model.predictor import Predictor
from companion.sim.vehicle_params import X500, VehicleParams

FAULT_CONDITIONS = (
    "D1", "D2", "D3", "D4", "prop_loss", "motor_stop", "bearing_wear", "magnet_weakening",
    "hot_esc",
)  # fmt: skip


CALIBRATION_SEEDS: Mapping[Loop, int] = {"open": 1_000_000, "closed": 1_500_000}
"""First seed of a calibration suite added in a second loop (``calibrate_ours``'s
``extra_loops``): other missions than the first loop's, and than every evaluated suite's."""


@dataclass(frozen=True, slots=True)
class Plan:
    """How much of everything (defaults: the committed evaluation)."""

    healthy_hours: float = 100.0
    bench_hours: float = 10.0
    fault_seeds: int = 20
    calibration_hours: float = 20.0
    fit_hours: float = 3.0
    healthy_duration_s: float = 300.0
    fault_duration_s: float = 60.0
    fault_seed0: int = 4_000_000
    """First seed of the fault runs: the evaluation's own range by default (the diagnosis
    rules were last corrected on it); another (``--fault-seed0``) gives a check on
    held-apart seeds."""
    max_vehicles: int = 32
    loop: Loop = "closed"
    """How the flights are flown (``open``: set-points for ideal rotors; ``closed``: the
    controller answers the damaged motor); the other kinds have no controller."""

    def calibration_suite(self, seed0: int = 1_000_000) -> list[Scenario]:
        return healthy_suite(
            self.calibration_hours,
            seed0=seed0,
            duration_s=self.healthy_duration_s,
            loop=self.loop,
        )

    def fit_suite(self) -> list[Scenario]:
        return healthy_suite(
            self.fit_hours, seed0=2_000_000, duration_s=self.healthy_duration_s, loop=self.loop
        )

    def healthy_eval_suite(self) -> list[Scenario]:
        vehicle = [
            s
            for s in healthy_suite(
                self.healthy_hours * 1.5,
                seed0=0,
                duration_s=self.healthy_duration_s,
                loop=self.loop,
            )
            if s.kind != "bench"
        ]
        n_vehicle = round(self.healthy_hours * 3600 / self.healthy_duration_s)
        bench = healthy_suite(
            self.bench_hours * 3,
            seed0=3_000_000,
            duration_s=self.healthy_duration_s,
            loop=self.loop,
        )
        n_bench = round(self.bench_hours * 3600 / self.healthy_duration_s)
        return vehicle[:n_vehicle] + [s for s in bench if s.kind == "bench"][:n_bench]

    def fault_eval_suite(self) -> list[Scenario]:
        return fault_suite(
            FAULT_CONDITIONS,
            self.fault_seeds,
            seed0=self.fault_seed0,
            duration_s=self.fault_duration_s,
            loop=self.loop,
        )


@dataclass(slots=True)
class Fitted:
    """What phases 1 and 2 produce."""

    static: StaticModel
    c2t: float
    calibrations: dict[Setup, dict[str, Calibration]]
    ours_recalibrated: dict[Setup, Calibration] = field(default_factory=dict)


def fit_and_calibrate(
    model_path: Path,
    plan: Plan,
    *,
    shipped: Calibration | None,
    ours: DetectorConfig | None = None,
    params: VehicleParams = X500,
    workers: int = 2,
    progress: Callable[[str, int, int], None] | None = None,
) -> Fitted:
    """Phases 1 and 2 (module docstring)."""
    model = Predictor.from_file(model_path).model
    prog = (lambda phase: lambda d, n: progress(phase, d, n)) if progress else (lambda _p: None)
    fit_jobs = [(b, params) for b in batches(plan.fit_suite(), plan.max_vehicles)]
    fits = map_jobs(fit_batch, fit_jobs, workers, str(model_path), prog("fit"))
    static = StaticModel.empty()
    ratios: list[float] = []
    for s, r in fits:
        static.merge(s)
        ratios += r
    static.solve()
    c2t = tuned_c2t(np.array(ratios))
    cal_jobs = [
        (b, params, ours, static) for b in batches(plan.calibration_suite(), plan.max_vehicles)
    ]
    parts = map_jobs(calibrate_batch, cal_jobs, workers, str(model_path), prog("calibrate"))
    merged: dict[Setup, dict[str, CalibrationData]] = {}
    for (batch, *_), part in zip(cal_jobs, parts, strict=True):
        setup = setup_of(batch[0])
        into = merged.setdefault(setup, {})
        for name, data in part.items():
            if name in into:
                into[name].merge(data)
            else:
                into[name] = data
    calibrations: dict[Setup, dict[str, Calibration]] = {}
    recal: dict[Setup, Calibration] = {}
    for setup, datas in merged.items():
        calibrations[setup] = {}
        for name, data in datas.items():
            cal = data.fit(
                model,
                {"source": f"companion evaluate detection, {setup} calibration"},
                cap_ratio=OBSERVED_CAP_RATIO,
            )
            calibrations[setup][name] = cal
        recal[setup] = calibrations[setup]["companion"]
        if setup == "vehicle" and shipped is not None:
            calibrations[setup]["companion"] = shipped
    return Fitted(static, c2t, calibrations, recal)


def evaluate(
    model_path: Path,
    plan: Plan,
    fitted: Fitted,
    *,
    params: VehicleParams = X500,
    workers: int = 2,
    progress: Callable[[str, int, int], None] | None = None,
) -> list[Verdict]:
    """Phase 3 over the healthy and fault suites."""
    scenarios = plan.healthy_eval_suite() + plan.fault_eval_suite()
    return evaluate_scenarios(
        model_path, scenarios, plan, fitted, params=params, workers=workers, progress=progress
    )


def evaluate_scenarios(
    model_path: Path,
    scenarios: Sequence[Scenario],
    plan: Plan,
    fitted: Fitted,
    *,
    params: VehicleParams = X500,
    workers: int = 2,
    progress: Callable[[str, int, int], None] | None = None,
    phase: str = "evaluate",
) -> list[Verdict]:
    """Every detector over ``scenarios``, at the thresholds of phase 2 (each setup's own),
    in batches of the plan's size; ``progress(phase, done, total)``."""
    px4 = {"px4": Px4Check(), "px4_tuned": Px4Check(c2t=fitted.c2t)}
    jobs = [
        (b, params, fitted.calibrations[setup_of(b[0])], fitted.static, px4)
        for b in batches(scenarios, plan.max_vehicles)
    ]
    prog = (lambda d, n: progress(phase, d, n)) if progress else None
    parts = map_jobs(evaluate_batch, jobs, workers, str(model_path), prog)
    return [v for part in parts for v in part]


def calibrate_ours(
    model_path: Path,
    plan: Plan,
    *,
    ours: DetectorConfig | None = None,
    params: VehicleParams = X500,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
    extra_loops: Sequence[Loop] = (),
) -> Calibration:
    """Our detector's vehicle calibration from the plan's healthy calibration suite (the
    shipped calibration file is this, for the shipped model: ``companion train calibrate``),
    and as many hours again flown in each of ``extra_loops`` (their own seeds:
    :data:`CALIBRATION_SEEDS`)."""
    model = Predictor.from_file(model_path).model
    suite = [s for s in plan.calibration_suite() if setup_of(s) == "vehicle"]
    for loop in extra_loops:
        more = replace(plan, loop=loop).calibration_suite(seed0=CALIBRATION_SEEDS[loop])
        suite += [s for s in more if setup_of(s) == "vehicle"]
    jobs = [(b, params, ours, None, ("companion",)) for b in batches(suite, plan.max_vehicles)]
    parts = map_jobs(calibrate_batch, jobs, workers, str(model_path), progress)
    data: CalibrationData = parts[0]["companion"]
    for part in parts[1:]:
        data.merge(part["companion"])
    return data.fit(
        model,
        {
            "source": "companion train calibrate: simulated healthy flights (analysis/scenarios)",
            "cap_ratio": OBSERVED_CAP_RATIO,
            "vehicle_hours": sum(s.duration_s for s in suite) / 3600.0,
            "scenarios": len(suite),
            "seeds_from": suite[0].seed if suite else None,
            "kinds": sorted({s.kind for s in suite}),
            "loops": sorted({s.loop for s in suite if s.kind == "flight"}),
        },
        cap_ratio=OBSERVED_CAP_RATIO,
    )


EXAMPLES = (
    Scenario("flight", "healthy", 9_000_001, 60.0, None, 0.7),
    Scenario("flight", "D2", 9_000_002, 60.0, 30.0, 0.7, 1),
    Scenario("flight", "D4", 9_000_003, 60.0, 30.0, 0.45, 2),
    Scenario("flight", "prop_loss", 9_000_004, 60.0, 30.0, 1.0, 3),
)
"""The runs :func:`examples` shows (seeds outside every suite)."""


def examples(
    model_path: Path, fitted: Fitted, params: VehicleParams = X500
) -> list[dict[str, Any]]:
    """Our detector's statistics over time for :data:`EXAMPLES` (the faulty motor's, or motor
    0's in the healthy run), with thresholds, onset and the confirmed fault, for plotting."""
    init_worker(str(model_path))
    cal = fitted.calibrations["vehicle"]["companion"]
    out = []
    for sc in EXAMPLES:
        runs = simulate_batch([sc], params, seed=sc.seed)
        motor = sc.faulty_motor if not sc.healthy else 0
        r, d = runs[motor], engine_traces(runs, cal)[motor]
        out.append(
            {
                "title": f"{sc.kind} {sc.condition} on motor {motor}"
                + (f", onset {sc.onset_s:g} s" if sc.onset_s is not None else ""),
                "channels": [c.name for c in cal.config.channels],
                "t": r.arrays.t,
                "stats": d.stats,
                "thresholds": cal.thresholds,
                "onset_t": r.onset_t if sc.onset_s is not None else None,
                "fault_t": float(r.arrays.t[d.fault_index]) if d.fault else None,
            }
        )
    return out


def default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))
