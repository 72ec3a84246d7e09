"""The detection benchmark's scores from per-motor verdicts: false faults per hour (with a
Poisson upper bound) on healthy runs, detection rate and delays per condition, how far apart
the classes' statistics are, and the diagnosis score."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from companion.analysis.detection_worker import DETECTORS, Verdict
from companion.analysis.diagnosis_score import diagnosis_score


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


def percentile(x: Sequence[float], q: float) -> float | None:
    """The ``q``-th percentile of ``x``; None for no values (a table shows "-")."""
    return float(np.percentile(np.asarray(x), q)) if len(x) else None


def fault_delay(v: Verdict, det: str) -> float | None:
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
    d_mid = [d for v in mid if (d := fault_delay(v, det)) is not None]
    n_start = sum(1 for v in start if fault_delay(v, det) is not None)
    detected = len(d_mid) + n_start
    others = [v for v in verdicts if v.condition == cond and not v.faulty]
    by_kind = {
        kind: (
            sum(1 for v in faulty if v.kind == kind and fault_delay(v, det) is not None),
            sum(1 for v in faulty if v.kind == kind),
        )
        for kind in ("bench", "random", "flight")
    }
    # the delay targets are for flight missions: each kind's own delays beside the pool
    delays_by_kind = {
        kind: [d for v in mid if v.kind == kind and (d := fault_delay(v, det)) is not None]
        for kind in ("bench", "random", "flight")
    }
    return {
        "runs": len(faulty),
        "detected": detected,
        "rate": detected / len(faulty) if faulty else None,
        "rate_mid_run": len(d_mid) / len(mid) if mid else None,
        "rate_from_start": n_start / len(start) if start else None,
        "delay_median_s": percentile(d_mid, 50),
        "delay_p95_s": percentile(d_mid, 95),
        "before_onset": sum(1 for v in mid if _early(v, det)),
        "healthy_motors_flagged": sum(1 for v in others if v.fault_t.get(det) is not None),
        "by_kind": by_kind,
        "delay_by_kind": {
            kind: {
                "n": len(d),
                "median_s": percentile(d, 50),
                "p95_s": percentile(d, 95),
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
                "healthy_max_median": percentile(hmax, 50),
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
                row[cond] = percentile(post, 50)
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
