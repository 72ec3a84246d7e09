"""The full parity run (``companion evaluate parity``): the jobs (batches of the benchmark's
scenarios, the demo's flights, the live streams), spread over processes, each flight checked
(:func:`companion.analysis.parity.check_flight`), and the report per class: flights, readings
compared, mismatches (the engine one input at a time and at once, each against the oracle) and
ties.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final, Literal

from companion.analysis.detection_worker import map_jobs, worker_predictor
from companion.analysis.parity import Comparison, FlightResult, check_flight
from companion.analysis.parity_inputs import (
    BENCHMARK_CLASSES,
    DEMO_FAULTS,
    benchmark_scenarios,
    demo_flight,
    scenario_batches,
    scenario_flights,
)
from companion.analysis.parity_live import LIVE, live_flights
from companion.analysis.scenarios import Scenario
from companion.detect.calibration import Calibration, load_calibration

CLASSES: Final = (*BENCHMARK_CLASSES, "demo", "live")
"""Every class a parity run reports: the benchmark's, the demo's flights, the live streams."""
MAX_VEHICLES: Final = 8
"""Scenarios simulated together in one job."""


@dataclass(frozen=True, slots=True)
class Job:
    """One process's share: a batch of scenarios, one demo flight or the live streams."""

    kind: Literal["scenarios", "demo", "live"]
    scenarios: tuple[Scenario, ...] = ()
    fault: str = ""
    seed: int = 0
    names: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """What remakes the job's flights: a batch's scenarios in order (one simulation, seeded
        by the first: :func:`~companion.analysis.parity_inputs.scenario_flights`), a demo
        flight's fault and seed, the live streams' names."""
        if self.kind == "scenarios":
            return {"kind": self.kind, "scenarios": [asdict(s) for s in self.scenarios]}
        if self.kind == "demo":
            return {"kind": self.kind, "fault": self.fault, "seed": self.seed}
        return {"kind": self.kind, "names": list(self.names)}


def plan_jobs(
    seeds: int, classes: Sequence[str] = CLASSES, *, duration_s: float | None = None
) -> list[Job]:
    """The jobs of a run over ``classes``: ``seeds`` runs per cell of the benchmark's classes
    (:func:`~companion.analysis.parity_inputs.benchmark_scenarios`; ``duration_s`` shortens
    them), the demo's flights of seeds 0..seeds-1, and the live streams.

    Raises:
        ValueError: an unknown class, or fewer than one seed.
    """
    unknown = [c for c in classes if c not in CLASSES]
    if unknown:
        raise ValueError(f"unknown classes {unknown}; known: {', '.join(CLASSES)}")
    if seeds < 1:
        raise ValueError(f"at least one seed, got {seeds}")
    jobs: list[Job] = []
    bench = [c for c in classes if c in BENCHMARK_CLASSES]
    if bench:
        scenarios = benchmark_scenarios(seeds, bench, duration_s=duration_s)
        jobs += [Job("scenarios", tuple(b)) for b in scenario_batches(scenarios, MAX_VEHICLES)]
    if "demo" in classes:
        jobs += [Job("demo", fault=f, seed=s) for s in range(seeds) for f in DEMO_FAULTS]
    if "live" in classes:
        jobs.append(Job("live", names=LIVE))
    return jobs


_CALIBRATIONS: dict[str, Calibration] = {}


def run_job(job: Job, calibration_path: str) -> list[FlightResult]:
    """Every flight of ``job`` checked with this process's predictor and the calibration."""
    cal = _CALIBRATIONS.get(calibration_path)
    if cal is None:
        cal = _CALIBRATIONS[calibration_path] = load_calibration(calibration_path)
    predictor = worker_predictor()
    if job.kind == "scenarios":
        flights = list(scenario_flights(job.scenarios))
    elif job.kind == "demo":
        flights = [demo_flight(job.fault, seed=job.seed)]
    else:
        flights = live_flights(job.names)
    return [check_flight(f, predictor, cal) for f in flights]


def run_parity(
    jobs: Sequence[Job],
    model_path: Path,
    calibration_path: Path,
    *,
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> list[list[FlightResult]]:
    """Every job in ``workers`` processes (forked; this one when 1): each job's results, in
    job order."""
    parts: list[list[FlightResult]] = map_jobs(
        run_job, [(j, str(calibration_path)) for j in jobs], workers, str(model_path), progress
    )
    return parts


# -- the report ---------------------------------------------------------------------------------


@dataclass(slots=True)
class ClassRow:
    """One class's totals."""

    flights: int = 0
    readings: int = 0
    step_mismatches: int = 0
    run_mismatches: int = 0
    ties: int = 0
    mismatched_flights: list[str] = field(default_factory=list)


def by_class(results: Sequence[FlightResult]) -> dict[str, ClassRow]:
    """Each class's totals, in :data:`CLASSES` order."""
    rows: dict[str, ClassRow] = {}
    for r in sorted(results, key=lambda r: CLASSES.index(r.klass) if r.klass in CLASSES else 99):
        row = rows.setdefault(r.klass, ClassRow())
        row.flights += 1
        row.readings += r.readings
        row.step_mismatches += r.step.mismatches
        row.run_mismatches += r.run.mismatches
        row.ties += r.ties
        if r.mismatches:
            row.mismatched_flights.append(r.name)
    return rows


def report_text(
    results: Sequence[FlightResult], wall_s: float, *, details: int = 3, flights: int = 20
) -> str:
    """The table per class, and the first ``details`` differences of each of the first
    ``flights`` flights that have any."""
    rows = by_class(results)
    lines = [
        "| class | flights | readings compared | mismatches (one at a time) | "
        "mismatches (run) | ties |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    total = ClassRow()
    for name, row in rows.items():
        lines.append(
            f"| {name} | {row.flights} | {row.readings:,} | {row.step_mismatches:,} | "
            f"{row.run_mismatches:,} | {row.ties:,} |"
        )
        total.flights += row.flights
        total.readings += row.readings
        total.step_mismatches += row.step_mismatches
        total.run_mismatches += row.run_mismatches
        total.ties += row.ties
    lines.append(
        f"| **total** | {total.flights} | {total.readings:,} | {total.step_mismatches:,} | "
        f"{total.run_mismatches:,} | {total.ties:,} |"
    )
    different = [r for r in results if r.mismatches or r.ties]
    for r in different[:flights]:
        for path, c in (("one at a time", r.step), ("run", r.run)):
            for kind, n, ds in (
                ("mismatches", c.mismatches, c.mismatch_details),
                ("ties", c.ties, c.tie_details),
            ):
                if n:
                    lines += ["", f"{r.name}, {path}: {n:,} {kind}, the first:"]
                    lines += [f"  - {d}" for d in ds[:details]]
    if len(different) > flights:
        lines += ["", f"... and {len(different) - flights} more flights with differences"]
    bad = total.step_mismatches + total.run_mismatches
    verdict = "the engine equals the oracle" if not bad else f"{bad:,} mismatches"
    lines += [
        "",
        f"{verdict}; {total.ties:,} ties; {wall_s:.0f} s (every reading compared twice: the "
        "engine one input at a time and Pipeline.run, each against the oracle)",
    ]
    return "\n".join(lines)


def report_json(
    jobs: Sequence[Job], parts: Sequence[Sequence[FlightResult]], meta: dict[str, Any]
) -> dict[str, Any]:
    """Everything: the run's options, the totals per class, each job (what remakes its
    flights) and each flight's job, counts and described differences."""
    results = [r for part in parts for r in part]
    job_of = [k for k, part in enumerate(parts) for _ in part]

    def comparison(c: Comparison) -> dict[str, Any]:
        return {
            "mismatches": c.mismatches,
            "ties": c.ties,
            "mismatch_details": [str(d) for d in c.mismatch_details],
            "tie_details": [str(d) for d in c.tie_details],
        }

    return {
        **meta,
        "classes": {
            k: {
                "flights": v.flights,
                "readings": v.readings,
                "step_mismatches": v.step_mismatches,
                "run_mismatches": v.run_mismatches,
                "ties": v.ties,
                "mismatched_flights": v.mismatched_flights,
            }
            for k, v in by_class(results).items()
        },
        "jobs": [j.to_json() for j in jobs],
        "flights": [
            {
                "name": r.name,
                "class": r.klass,
                "job": k,
                "readings": r.readings,
                "step": comparison(r.step),
                "run": comparison(r.run),
            }
            for r, k in zip(results, job_of, strict=True)
        ],
    }
