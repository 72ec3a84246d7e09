"""The detection benchmark's adaptation study: on another airframe, the shipped thresholds
against ones adapted (``companion train adapt``) from a few minutes of its healthy flight."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from companion.analysis.detection_score import score
from companion.analysis.detection_worker import (
    evaluate_batch,
    init_worker,
    map_jobs,
    worker_predictor,
)
from companion.analysis.scenarios import (
    Scenario,
    batches,
    fault_suite,
    healthy_suite,
    simulate_batch,
)
from companion.detect.calibration import Calibration
from companion.detect.load import LoadModel
from companion.sim.vehicle_params import X500, VehicleParams

OTHER_AIRFRAME = replace(
    X500,
    motor=replace(X500.motor, kv_rpm_per_v=920.0, resistance_ohm=0.095),
    propeller=replace(X500.propeller, ct_static=0.118, cp_static=0.050),
)
"""Another airframe for the adaptation study: 920 KV motors and propellers of 7 % more thrust
and 11 % more power coefficient (a different 10-inch make) on the X500 frame."""


@dataclass(frozen=True, slots=True)
class AdaptationPlan:
    adapt_flights: int = 2
    adapt_duration_s: float = 300.0
    healthy_hours: float = 10.0
    fault_seeds: int = 5
    conditions: tuple[str, ...] = ("D2", "D4", "prop_loss", "motor_stop", "magnet_weakening")


def _adapt_suite(plan: AdaptationPlan) -> list[Scenario]:
    return [
        Scenario("flight", "healthy", 5_000_000 + i, plan.adapt_duration_s, None, 1.0)
        for i in range(plan.adapt_flights)
    ]


def _other_eval_suite(plan: AdaptationPlan) -> list[Scenario]:
    healthy = [
        s for s in healthy_suite(plan.healthy_hours * 1.5, seed0=6_000_000) if s.kind != "bench"
    ][: round(plan.healthy_hours * 3600 / 300.0)]
    faults = [
        s
        for s in fault_suite(plan.conditions, plan.fault_seeds, seed0=7_000_000)
        if s.kind != "bench" and s.onset_s is not None
    ]
    return healthy + faults


ADAPTED = ("unadapted", "adapted", "adapted_load_model")
"""The adaptation study's detectors: the shipped thresholds; adapted from the recording with
the base's load model (the motors' KV measured on it); adapted with the airframe's datasheet
constants as well (``companion train adapt --load-model``)."""


def datasheet_load(base: LoadModel, params: VehicleParams) -> LoadModel:
    """The load model a user would write from ``params``' datasheets (``--load-model``)."""
    m, p = params.motor, params.propeller
    return replace(
        base,
        kv_rpm_per_v=m.kv_rpm_per_v,
        resistance_ohm=m.resistance_ohm,
        no_load_current_a=m.no_load_current_a,
        viscous_friction_nm_s=m.viscous_friction_nm_s,
        esc_efficiency=params.esc.efficiency,
        inertia_kg_m2=m.rotor_inertia_kg_m2 + p.inertia_kg_m2,
        cp_static=p.cp_static,
        diameter_m=p.diameter_m,
    )


def adaptation_study(
    model_path: Path,
    shipped: Calibration,
    plan: AdaptationPlan,
    *,
    params: VehicleParams = OTHER_AIRFRAME,
    workers: int = 2,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """The shipped thresholds against ones adapted (``companion train adapt``'s
    :func:`companion.detect.adapt.adapt`) from a few minutes of healthy flight, both on
    another airframe's healthy and faulty runs."""
    from companion.detect.adapt import adapt  # noqa: PLC0415
    from companion.detect.adapt_check import AdaptMotor  # noqa: PLC0415

    init_worker(str(model_path))
    pred = worker_predictor()
    runs = simulate_batch(_adapt_suite(plan), params, seed=5_000_000)
    motors = [AdaptMotor(r.scenario.name, r.motor, r.arrays) for r in runs]
    result = adapt(pred, motors, shipped, base_file="shipped")
    own = replace(shipped.config, load=datasheet_load(shipped.config.load, params))
    with_load = adapt(pred, motors, shipped, base_file="shipped", config=own)
    cals = dict(zip(ADAPTED, (shipped, result.calibration, with_load.calibration), strict=True))
    jobs: list[tuple[Any, ...]] = [
        (b, params, cals, None, {}) for b in batches(_other_eval_suite(plan), 32)
    ]
    prog = (lambda d, n: progress("adaptation", d, n)) if progress else None
    parts = map_jobs(evaluate_batch, jobs, workers, str(model_path), prog)
    verdicts = [v for part in parts for v in part]
    return {
        "airframe": "X500 frame, 920 KV motors (0.095 ohm), propellers C_T 0.118, C_P 0.050",
        "adapt_motor_minutes": result.motor_minutes,
        "adapt_warnings": list(result.warnings),
        "adapt_warnings_load_model": list(with_load.warnings),
        "calibrations": {k: c.to_json() for k, c in cals.items()},
        "scored": score(verdicts, ADAPTED),
    }
