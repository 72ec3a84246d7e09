"""The work of one process of the detection benchmark (:mod:`companion.analysis.detection`):
simulate a batch of scenarios, run every detector over them, and send back only what a phase
needs (the static model's sums, calibration data, per-motor verdicts).

Ours and the thesis' detector decide through the compiled engine, a vehicle's motors at once
(:func:`companion.detect.flights.run_vehicle`): the decisions the live service would make.
The static-model baseline swaps the network's free run for a static model's, which the engine
does not carry: it alone is decided by the array detector (:mod:`companion.detect.batch`).

:func:`map_jobs` spreads the batches over processes (forked, each with its own predictor);
the batch functions are module-level so the pool can send them by name.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from multiprocessing import get_context
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from companion.analysis.baselines import Px4Check, StaticModel, static_config, thesis_config
from companion.analysis.scenarios import MotorRun, Scenario, simulate_batch
from companion.detect.batch import (
    STATE_CODE,
    Decision,
    MotorStats,
    decide,
    motor_stats,
    predictions,
    remove_common_mode,
)
from companion.detect.calibration import Calibration, CalibrationData
from companion.detect.config import DetectorConfig
from companion.detect.flights import MotorTrace, measuring_pipeline, run_vehicle
from companion.detect.stream import Pipeline
from companion.model.predictor import Predictor
from companion.sim.vehicle_params import VehicleParams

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


def setup_of(s: Scenario) -> Setup:
    return "bench" if s.kind == "bench" else "vehicle"


def base_config(setup: Setup, template: DetectorConfig | None = None) -> DetectorConfig:
    """Our detector's config for a setup: the bench has one motor (nothing is common)."""
    base = template or DetectorConfig()
    return replace(base, n_motors=1 if setup == "bench" else 4)


def detector_configs(setup: Setup, ours: DetectorConfig | None = None) -> dict[str, DetectorConfig]:
    base = base_config(setup, ours)
    return {"companion": base, "thesis": thesis_config(base), "static": static_config(base)}


# -- one process's predictor and batches ----------------------------------------------------

_PREDICTOR: Predictor | None = None


def init_worker(model_path: str) -> None:
    """Load this process's predictor (the pool's initializer; in-process when one worker)."""
    global _PREDICTOR  # noqa: PLW0603 (one predictor per worker process)
    _PREDICTOR = Predictor.from_file(model_path)


def worker_predictor() -> Predictor:
    """The predictor :func:`init_worker` loaded in this process."""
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
    stats: dict[str, list[MotorStats | MotorTrace]]


def engine_traces(
    runs: Sequence[MotorRun], decide_with: DetectorConfig | Calibration
) -> list[MotorTrace]:
    """Each scenario's motors through the engine, one vehicle at a time: deciding with a
    calibration, or measuring (no bias, no threshold) for a config."""
    pred = worker_predictor()
    out: list[MotorTrace | None] = [None] * len(runs)
    for vehicle in _vehicles(runs):
        if isinstance(decide_with, Calibration):
            pipe = Pipeline(pred, decide_with, n_motors=max(len(vehicle), 1))
        else:
            pipe = measuring_pipeline(pred, replace(decide_with, n_motors=len(vehicle)))
        for i, tr in zip(
            vehicle, run_vehicle(pipe, [runs[i].arrays for i in vehicle]), strict=True
        ):
            out[i] = tr
    return [tr for tr in out if tr is not None]


def batch_stats(
    scenarios: Sequence[Scenario],
    params: VehicleParams,
    configs: Mapping[str, DetectorConfig],
    static: StaticModel | None,
) -> BatchStats:
    """Simulate ``scenarios`` and measure each config's per-motor statistics, common mode
    removed per vehicle: through the engine, but for the static baseline (the static model's
    free run in place of the network's: the array detector)."""
    runs = simulate_batch(scenarios, params, seed=scenarios[0].seed)
    out: dict[str, list[MotorStats | MotorTrace]] = {}
    for name, cfg in configs.items():
        if name == "static":
            if static is not None:
                out[name] = list(_static_stats(runs, cfg, static))
            continue
        out[name] = list(engine_traces(runs, cfg))
    return BatchStats(runs, out)


def _static_stats(
    runs: Sequence[MotorRun], cfg: DetectorConfig, static: StaticModel
) -> list[MotorStats]:
    pred = worker_predictor()
    arrays = [r.arrays for r in runs]
    preds = predictions(pred, arrays, cfg)
    env = pred.model.envelope
    per = [
        motor_stats(a, p1, static.predict(a), env, cfg)
        for a, (p1, _) in zip(arrays, preds, strict=True)
    ]
    for vehicle in _vehicles(runs):
        fixed = remove_common_mode(
            [arrays[i].t for i in vehicle],
            [per[i] for i in vehicle],
            cfg.channels,
            cfg.telemetry_timeout_s,
        )
        for i, st in zip(vehicle, fixed, strict=True):
            per[i] = st
    return per


def fit_batch(
    scenarios: Sequence[Scenario], params: VehicleParams
) -> tuple[StaticModel, list[float]]:
    setup = setup_of(scenarios[0])
    b = batch_stats(scenarios, params, {"companion": base_config(setup)}, None)
    static = StaticModel.empty()
    ratios: list[float] = []
    for r, s in zip(b.runs, b.stats["companion"], strict=True):
        static.add(r.arrays, s.active)
        use = s.active & (r.arrays.throttle > 0.2)
        if use.any():
            ratios.append(float(np.median(r.arrays.measured[use, 2] / r.arrays.throttle[use])))
    return static, ratios


def calibrate_batch(
    scenarios: Sequence[Scenario],
    params: VehicleParams,
    ours: DetectorConfig | None,
    static: StaticModel | None,
    only: tuple[str, ...] = MODEL_DETECTORS,
) -> dict[str, CalibrationData]:
    configs = {k: v for k, v in detector_configs(setup_of(scenarios[0]), ours).items() if k in only}
    b = batch_stats(scenarios, params, configs, static)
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


def evaluate_batch(
    scenarios: Sequence[Scenario],
    params: VehicleParams,
    calibrations: Mapping[str, Calibration],
    static: StaticModel | None,
    px4: Mapping[str, Px4Check],
) -> list[Verdict]:
    runs = simulate_batch(scenarios, params, seed=scenarios[0].seed)
    decided: dict[str, list[Decision | MotorTrace]] = {}
    for name, cal in calibrations.items():
        if name != "static":
            decided[name] = list(engine_traces(runs, cal))
        elif static is not None:
            decided[name] = [
                decide(
                    st,
                    cal.config.channels,
                    cal.bias,
                    cal.thresholds,
                    cal.config.confirm_samples,
                    not_monitoring_s=cal.config.not_monitoring_s,
                )
                for st in _static_stats(runs, cal.config, static)
            ]
    first = next(iter(decided.values()))
    out = []
    for i, r in enumerate(runs):
        a = r.arrays
        fault_t: dict[str, float | None] = {}
        channel: dict[str, str] = {}
        levels: dict[str, tuple[float | None, float | None]] = {}
        spinning_s = monitored_s = off_s = 0.0
        diagnosis, loss = "", None
        for k, (name, per) in enumerate(decided.items()):
            cal = calibrations[name]
            d = per[i]
            fault_t[name] = float(a.t[d.fault_index]) if d.fault else None
            channel[name] = d.fault_channel
            if k == 0:
                onset = r.onset_t if r.faulty else None
                levels = _levels(a.t, d.stats, [c.name for c in cal.config.channels], onset)
                spin = _spinning(d, first[i])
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
                float(np.sum(_active(first[i]))) * a.period_s,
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


def _spinning(d: Decision | MotorTrace, first: Decision | MotorTrace) -> NDArray[np.bool_]:
    """The samples the motor should be watched at (the engine says; the array detector's
    decision does not carry it, the first detector's trace does)."""
    if isinstance(d, MotorTrace):
        return d.spinning
    if isinstance(first, MotorTrace):
        return first.spinning
    raise TypeError("the first detector must decide through the engine")


def _active(d: Decision | MotorTrace) -> NDArray[np.bool_]:
    if isinstance(d, MotorTrace):
        return d.active
    raise TypeError("the first detector must decide through the engine")


def map_jobs(
    fn: Callable[..., Any],
    jobs: Sequence[tuple[Any, ...]],
    workers: int,
    model_path: str,
    progress: Callable[[int, int], None] | None,
) -> list[Any]:
    """``fn(*job)`` for every job, in ``workers`` forked processes (in this one when
    ``workers <= 1``), results in the jobs' order; ``progress(done, total)``."""
    results: list[Any] = [None] * len(jobs)
    if workers <= 1:
        init_worker(model_path)
        for k, job in enumerate(jobs):
            results[k] = fn(*job)
            if progress:
                progress(k + 1, len(jobs))
        return results
    ctx = get_context("fork")
    with ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=init_worker, initargs=(model_path,)
    ) as pool:
        futures = {pool.submit(fn, *job): k for k, job in enumerate(jobs)}
        for done, fut in enumerate(as_completed(list(futures)), start=1):
            results[futures[fut]] = fut.result()
            if progress:
                progress(done, len(jobs))
    return results
