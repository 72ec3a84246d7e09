"""The detection benchmark: every detector over one scenario suite, in one run.

Three phases, each over its own seeds (so no detector is judged on the data it was set on):
1. fit: the static model and the tuned PX4 current slope, on a few healthy hours;
2. calibrate: thresholds of every detector at the same target false-fault rate, on healthy
   hours (ours uses the shipped calibration when it belongs to the model; it is also re-made
   here from the same data, as a check that the shipped file is what the committed code makes);
3. evaluate: healthy hours for false faults, and the fault suite for detection and delay.

The work is spread over processes by batch of scenarios; each process simulates, predicts
and decides, and sends back only per-motor verdicts.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from companion.analysis.baselines import (
    Px4Check,
    StaticModel,
    static_config,
    thesis_config,
    tuned_c2t,
)
from companion.analysis.diagnosis_score import diagnosis_score
from companion.analysis.scenarios import (
    Loop,
    MotorRun,
    Scenario,
    batches,
    fault_suite,
    healthy_suite,
    simulate_batch,
)
from companion.detect.batch import (
    STATE_CODE,
    MotorStats,
    decide,
    motor_stats,
    predictions,
    remove_common_mode,
)
from companion.detect.calibration import OBSERVED_CAP_RATIO, Calibration, CalibrationData
from companion.detect.config import DetectorConfig
from companion.detect.load import LoadModel
from companion.model.predictor import Predictor
from companion.sim.vehicle_params import X500, VehicleParams

Setup = Literal["vehicle", "bench"]
MODEL_DETECTORS = ("companion", "thesis", "static")
DETECTORS = (*MODEL_DETECTORS, "px4", "px4_tuned")
LABELS = {
    "companion": "companion (load, free-run and one-step, smoothed, confirmed)",
    "thesis": "thesis: plain threshold on unsmoothed E_P",
    "static": "static model f(throttle, V) + our detector",
    "px4": "PX4 motor-failure check, defaults",
    "px4_tuned": "PX4 motor-failure check, C2T tuned",
}
FAULT_CONDITIONS = (
    "D1", "D2", "D3", "D4", "prop_loss", "motor_stop", "bearing_wear", "magnet_weakening",
    "hot_esc",
)  # fmt: skip


def setup_of(s: Scenario) -> Setup:
    return "bench" if s.kind == "bench" else "vehicle"


def base_config(setup: Setup, template: DetectorConfig | None = None) -> DetectorConfig:
    """Our detector's config for a setup: the bench has one motor (nothing is common)."""
    base = template or DetectorConfig()
    return replace(base, n_motors=1 if setup == "bench" else 4)


def detector_configs(setup: Setup, ours: DetectorConfig | None = None) -> dict[str, DetectorConfig]:
    base = base_config(setup, ours)
    return {"companion": base, "thesis": thesis_config(base), "static": static_config(base)}


# -- the work of one process --------------------------------------------------------------------

_PREDICTOR: Predictor | None = None


def _init_worker(model_path: str) -> None:
    global _PREDICTOR  # noqa: PLW0603 (one predictor per worker process)
    _PREDICTOR = Predictor.from_file(model_path)


def _predictor() -> Predictor:
    if _PREDICTOR is None:
        raise RuntimeError("worker not initialized")
    return _PREDICTOR


def _vehicles(runs: Sequence[MotorRun]) -> list[list[int]]:
    """Indices of each scenario's motors, in order."""
    groups: dict[str, list[int]] = {}
    for i, r in enumerate(runs):
        groups.setdefault(r.scenario.name, []).append(i)
    return list(groups.values())


@dataclass(slots=True)
class BatchStats:
    runs: list[MotorRun]
    stats: dict[str, list[MotorStats]]


def _batch_stats(
    scenarios: Sequence[Scenario],
    params: VehicleParams,
    configs: Mapping[str, DetectorConfig],
    static: StaticModel | None,
) -> BatchStats:
    pred = _predictor()
    runs = simulate_batch(scenarios, params, seed=scenarios[0].seed)
    arrays = [r.arrays for r in runs]
    base = next(iter(configs.values()))  # the streams' settings: every config shares them
    preds = predictions(pred, arrays, base)
    env = pred.model.envelope
    out: dict[str, list[MotorStats]] = {}
    for name, cfg in configs.items():
        if name == "static" and static is None:
            continue
        per = []
        for a, (p1, pf) in zip(arrays, preds, strict=True):
            free = static.predict(a) if name == "static" and static is not None else pf
            per.append(motor_stats(a, p1, free, env, cfg))
        for vehicle in _vehicles(runs):
            fixed = remove_common_mode(
                [arrays[i].t for i in vehicle],
                [per[i] for i in vehicle],
                cfg.channels,
                cfg.telemetry_timeout_s,
            )
            for i, s in zip(vehicle, fixed, strict=True):
                per[i] = s
        out[name] = per
    return BatchStats(runs, out)


def _fit_batch(
    scenarios: Sequence[Scenario], params: VehicleParams
) -> tuple[StaticModel, list[float]]:
    setup = setup_of(scenarios[0])
    b = _batch_stats(scenarios, params, {"companion": base_config(setup)}, None)
    static = StaticModel.empty()
    ratios: list[float] = []
    for r, s in zip(b.runs, b.stats["companion"], strict=True):
        static.add(r.arrays, s.active)
        use = s.active & (r.arrays.throttle > 0.2)
        if use.any():
            ratios.append(float(np.median(r.arrays.measured[use, 2] / r.arrays.throttle[use])))
    return static, ratios


def _calibrate_batch(
    scenarios: Sequence[Scenario],
    params: VehicleParams,
    ours: DetectorConfig | None,
    static: StaticModel | None,
    only: tuple[str, ...] = MODEL_DETECTORS,
) -> dict[str, CalibrationData]:
    configs = {k: v for k, v in detector_configs(setup_of(scenarios[0]), ours).items() if k in only}
    b = _batch_stats(scenarios, params, configs, static)
    data = {name: CalibrationData(configs[name]) for name in b.stats}
    for name, per in b.stats.items():
        for r, s in zip(b.runs, per, strict=True):
            data[name].add(r.arrays, s, stratum=stratum_of(r.scenario))
    return data


def stratum_of(s: Scenario) -> str:
    """The calibration stratum of a scenario (``CalibrationData.add``): its kind, and for a
    flight its loop. Random set-points keep the model's errors higher all along than a
    mission does, and a controller answering the rotors differs from set-points for ideal
    ones: three populations of block maxima, fitted apart."""
    return f"{s.kind}-{s.loop}" if s.kind == "flight" else s.kind


@dataclass(frozen=True, slots=True)
class Verdict:
    """One motor of one evaluated scenario."""

    scenario: str
    kind: str
    condition: str
    mid_run: bool
    motor: int
    faulty: bool
    label: str
    onset_t: float | None
    t0: float
    duration_s: float
    active_s: float
    fault_t: Mapping[str, float | None]
    channel: Mapping[str, str]
    levels: Mapping[str, tuple[float | None, float | None]] = field(default_factory=dict)
    """Our first detector's channels: (largest statistic before the onset, or over the whole
    run when healthy; median statistic from 1 s after the onset), None where undefined."""
    spinning_s: float = 0.0
    """Time the motor spun (throttle at or above idle): when it should be watched."""
    monitored_s: float = 0.0
    """Of that, the time our first detector was deciding (ok, warning, fault)."""
    not_monitoring_s: float = 0.0
    """Time our first detector reported ``not_monitoring`` (the alarm for being off)."""
    diagnosis: str = ""
    """Our first detector's diagnosis of its confirmed fault ("" without one)."""
    thrust_loss_pct: float | None = None
    """Its estimated loss of thrust (per cent), None where not estimated."""


def _levels(
    t: NDArray[np.float64], stats: NDArray[np.float64], names: Sequence[str], onset: float | None
) -> dict[str, tuple[float | None, float | None]]:
    out: dict[str, tuple[float | None, float | None]] = {}
    before = np.ones(len(t), bool) if onset is None else t < onset
    after = np.zeros(len(t), bool) if onset is None else t >= onset + 1.0
    for c, name in enumerate(names):
        x = stats[c]
        pre, post = x[before & np.isfinite(x)], x[after & np.isfinite(x)]
        out[name] = (
            float(pre.max()) if pre.size else None,
            float(np.median(post)) if post.size else None,
        )
    return out


def _evaluate_batch(
    scenarios: Sequence[Scenario],
    params: VehicleParams,
    calibrations: Mapping[str, Calibration],
    static: StaticModel | None,
    px4: Mapping[str, Px4Check],
) -> list[Verdict]:
    configs = {name: cal.config for name, cal in calibrations.items()}
    b = _batch_stats(scenarios, params, configs, static)
    out = []
    for i, r in enumerate(b.runs):
        a = r.arrays
        fault_t: dict[str, float | None] = {}
        channel: dict[str, str] = {}
        levels: dict[str, tuple[float | None, float | None]] = {}
        spinning_s = monitored_s = off_s = 0.0
        diagnosis, loss = "", None
        for k, (name, per) in enumerate(b.stats.items()):
            cal = calibrations[name]
            d = decide(
                per[i],
                cal.config.channels,
                cal.bias,
                cal.thresholds,
                cal.config.confirm_samples,
                not_monitoring_s=cal.config.not_monitoring_s,
            )
            fault_t[name] = float(a.t[d.fault_index]) if d.fault else None
            channel[name] = d.fault_channel
            if k == 0:
                onset = r.onset_t if r.faulty else None
                levels = _levels(a.t, d.stats, [c.name for c in cal.config.channels], onset)
                spin = per[i].spinning
                spinning_s = float(np.sum(spin)) * a.period_s
                frac = d.monitored(spin)
                monitored_s = 0.0 if math.isnan(frac) else spinning_s * frac
                off_s = float(np.sum(d.state == STATE_CODE["not_monitoring"])) * a.period_s
                if d.fault:
                    diagnosis = d.diagnosis.kind
                    sev = d.diagnosis.thrust_loss_pct
                    loss = None if math.isnan(sev) else sev
        for name, check in px4.items():
            k = check.fault_index(a)
            fault_t[name] = float(a.t[k]) if k >= 0 else None
            channel[name] = "under-current" if k >= 0 else ""
        out.append(
            Verdict(
                r.scenario.name,
                r.scenario.kind,
                r.scenario.condition,
                r.scenario.onset_s is not None,
                r.motor,
                r.faulty,
                r.label,
                r.onset_t,
                float(a.t[0]),
                float(a.t[-1] - a.t[0]),
                float(np.sum(next(iter(b.stats.values()))[i].active)) * a.period_s,
                fault_t,
                channel,
                levels,
                spinning_s,
                monitored_s,
                off_s,
                diagnosis,
                loss,
            )
        )
    return out


# -- orchestration ------------------------------------------------------------------------------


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


def _map(
    fn: Callable[..., Any],
    jobs: Sequence[tuple[Any, ...]],
    workers: int,
    model_path: str,
    progress: Callable[[int, int], None] | None,
) -> list[Any]:
    results: list[Any] = [None] * len(jobs)
    if workers <= 1:
        _init_worker(model_path)
        for k, job in enumerate(jobs):
            results[k] = fn(*job)
            if progress:
                progress(k + 1, len(jobs))
        return results
    ctx = get_context("fork")
    with ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_worker, initargs=(model_path,)
    ) as pool:
        futures = {pool.submit(fn, *job): k for k, job in enumerate(jobs)}
        for done, fut in enumerate(as_completed(list(futures)), start=1):
            results[futures[fut]] = fut.result()
            if progress:
                progress(done, len(jobs))
    return results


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
    fits = _map(_fit_batch, fit_jobs, workers, str(model_path), prog("fit"))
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
    parts = _map(_calibrate_batch, cal_jobs, workers, str(model_path), prog("calibrate"))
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
    parts = _map(_evaluate_batch, jobs, workers, str(model_path), prog)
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
    parts = _map(_calibrate_batch, jobs, workers, str(model_path), progress)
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
    _init_worker(str(model_path))
    cal = fitted.calibrations["vehicle"]["companion"]
    out = []
    for sc in EXAMPLES:
        b = _batch_stats([sc], params, {"companion": cal.config}, None)
        motor = sc.faulty_motor if not sc.healthy else 0
        r, s = b.runs[motor], b.stats["companion"][motor]
        d = decide(
            s,
            cal.config.channels,
            cal.bias,
            cal.thresholds,
            cal.config.confirm_samples,
            not_monitoring_s=cal.config.not_monitoring_s,
        )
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


# -- adaptation to another airframe -----------------------------------------------------------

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
    from companion.detect.adapt import AdaptMotor, adapt  # noqa: PLC0415

    _init_worker(str(model_path))
    pred = _predictor()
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
    parts = _map(_evaluate_batch, jobs, workers, str(model_path), prog)
    verdicts = [v for part in parts for v in part]
    return {
        "airframe": "X500 frame, 920 KV motors (0.095 ohm), propellers C_T 0.118, C_P 0.050",
        "adapt_motor_minutes": result.motor_minutes,
        "adapt_warnings": list(result.warnings),
        "adapt_warnings_load_model": list(with_load.warnings),
        "calibrations": {k: c.to_json() for k, c in cals.items()},
        "scored": score(verdicts, ADAPTED),
    }


# -- scoring --------------------------------------------------------------------------------------


def poisson_upper(k: int, exposure: float, confidence: float = 0.95) -> float:
    """One-sided upper confidence bound of a Poisson rate with ``k`` events in ``exposure``
    (the exact chi-square bound, found by bisection so that NumPy suffices)."""
    if exposure <= 0:
        return math.inf

    def cdf(lam: float) -> float:
        term = total = math.exp(-lam)
        for i in range(1, k + 1):
            term *= lam / i
            total += term
        return total

    lo, hi = 0.0, max(10.0, 10.0 * (k + 1))
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) > 1 - confidence:
            lo = mid
        else:
            hi = mid
    return hi / exposure


def _percentile(x: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(x), q)) if len(x) else None


def _delay(v: Verdict, det: str) -> float | None:
    """Seconds from onset to the confirmed fault, or None (no fault, or one before onset)."""
    t = v.fault_t.get(det)
    if t is None or v.onset_t is None or t < v.onset_t:
        return None
    return t - v.onset_t


def _early(v: Verdict, det: str) -> bool:
    t = v.fault_t.get(det)
    return t is not None and v.onset_t is not None and t < v.onset_t


def _false_faults(
    verdicts: Sequence[Verdict], setup: str, detectors: Sequence[str] = DETECTORS
) -> dict[str, Any]:
    healthy = [
        v
        for v in verdicts
        if v.condition == "healthy" and (v.kind == "bench") == (setup == "bench")
    ]
    runs = {v.scenario: v.duration_s for v in healthy}
    hours = sum(runs.values()) / 3600.0
    rows = {}
    for det in detectors:
        k = sum(1 for v in healthy if v.fault_t.get(det) is not None)
        rows[det] = {
            "false_faults": k,
            "per_hour": k / hours if hours else None,
            "upper95_per_hour": poisson_upper(k, hours) if hours else None,
        }
    return {
        "hours": hours,
        "motor_hours": sum(v.duration_s for v in healthy) / 3600.0,
        "active_motor_hours": sum(v.active_s for v in healthy) / 3600.0,
        "spinning_motor_hours": sum(v.spinning_s for v in healthy) / 3600.0,
        "monitored_motor_hours": sum(v.monitored_s for v in healthy) / 3600.0,
        "not_monitoring_motor_hours": sum(v.not_monitoring_s for v in healthy) / 3600.0,
        "monitored_fraction_min": min(
            (v.monitored_s / v.spinning_s for v in healthy if v.spinning_s > 0), default=None
        ),
        "runs": len(runs),
        "detectors": rows,
    }


def _detection_row(verdicts: Sequence[Verdict], cond: str, det: str) -> dict[str, Any]:
    faulty = [v for v in verdicts if v.condition == cond and v.faulty]
    mid = [v for v in faulty if v.mid_run]
    start = [v for v in faulty if not v.mid_run]
    d_mid = [d for v in mid if (d := _delay(v, det)) is not None]
    n_start = sum(1 for v in start if _delay(v, det) is not None)
    detected = len(d_mid) + n_start
    others = [v for v in verdicts if v.condition == cond and not v.faulty]
    by_kind = {
        kind: (
            sum(1 for v in faulty if v.kind == kind and _delay(v, det) is not None),
            sum(1 for v in faulty if v.kind == kind),
        )
        for kind in ("bench", "random", "flight")
    }
    # the delay targets are for flight missions: each kind's own delays beside the pool
    delays_by_kind = {
        kind: [d for v in mid if v.kind == kind and (d := _delay(v, det)) is not None]
        for kind in ("bench", "random", "flight")
    }
    return {
        "runs": len(faulty),
        "detected": detected,
        "rate": detected / len(faulty) if faulty else None,
        "rate_mid_run": len(d_mid) / len(mid) if mid else None,
        "rate_from_start": n_start / len(start) if start else None,
        "delay_median_s": _percentile(d_mid, 50),
        "delay_p95_s": _percentile(d_mid, 95),
        "before_onset": sum(1 for v in mid if _early(v, det)),
        "healthy_motors_flagged": sum(1 for v in others if v.fault_t.get(det) is not None),
        "by_kind": by_kind,
        "delay_by_kind": {
            kind: {
                "n": len(d),
                "median_s": _percentile(d, 50),
                "p95_s": _percentile(d, 95),
                "max_s": max(d, default=None),
            }
            for kind, d in delays_by_kind.items()
        },
    }


def separability(verdicts: Sequence[Verdict]) -> dict[str, Any]:
    """Per profile kind and channel of our detector: the healthy runs' largest statistics
    (median and largest over runs) against each condition's median statistic after onset
    (median over its faulty runs): how far apart the classes are before any threshold."""
    out: dict[str, Any] = {}
    for kind in ("bench", "random", "flight"):
        mine = [v for v in verdicts if v.kind == kind and v.levels]
        if not mine:
            continue
        names = list(mine[0].levels)
        healthy = [v for v in mine if v.condition == "healthy"]
        rows: dict[str, Any] = {}
        for name in names:
            hmax = [m for v in healthy if (m := v.levels[name][0]) is not None]
            row: dict[str, Any] = {
                "healthy_max_median": _percentile(hmax, 50),
                "healthy_max_max": max(hmax) if hmax else None,
            }
            for cond in sorted({v.condition for v in mine} - {"healthy"}):
                post = [
                    p
                    for v in mine
                    if v.condition == cond
                    and v.faulty
                    and v.mid_run
                    and (p := v.levels[name][1]) is not None
                ]
                row[cond] = _percentile(post, 50)
            rows[name] = row
        out[kind] = rows
    return out


def score(verdicts: Sequence[Verdict], detectors: Sequence[str] = DETECTORS) -> dict[str, Any]:
    """False faults per hour on healthy runs, detection rate and delays per class."""
    conditions = sorted({v.condition for v in verdicts} - {"healthy"})
    return {
        "diagnosis": diagnosis_score(verdicts),
        "separability": separability(verdicts),
        "false_faults": {s: _false_faults(verdicts, s, detectors) for s in ("vehicle", "bench")},
        "detection": {
            c: {det: _detection_row(verdicts, c, det) for det in detectors} for c in conditions
        },
    }


def verdicts_json(verdicts: Sequence[Verdict]) -> list[dict[str, Any]]:
    return [asdict(v) for v in verdicts]


def default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))
