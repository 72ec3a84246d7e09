"""The SITL demo's end-to-end targets (issue 13), in virtual time.

``python -m companion.bench.speed.demo_speed [--runs 100] [--healthy 100] [--jobs 2] [--json F]``

Per fault class (D2, D3, D4, prop loss, motor stop, weakened magnets) ``--runs`` flights of
the demo's mission (:func:`companion.sitl.mock_vehicle.demo_mission`, 20 m) with the fault on a
random motor at a random time in the cruise (12-30 s), each through the whole stack the demo
runs except the sockets: the closed-loop vehicle, its four simulated DroneCAN ESC nodes and its
RawCommand on a python-can virtual bus, the real DroneCAN decoder, the service's core
(Pipeline and response stage, the shipped model, calibration and params, policy parachute) on
a discrete-event clock (:mod:`companion.demo.virtual`). Plus ``--healthy`` flights of the same
length with no fault.

Reported per class: detection rate (a confirmed fault on the faulty motor before the impact
or the run's end), commands sent, fault-onset-to-command delay p50 and p95 (s, the response
stage's decision, which the live service hands to MAVSDK within its own path, docs/
performance.md), and the outcomes. Targets: prop loss and motor stop 100 % with p95 <= 0.3 s;
healthy: zero commands. Nothing here lowers a target: a miss is printed as a miss.

``--realtime N`` runs, after the virtual flights (or alone, with ``--runs 0 --healthy 0``), N
full-stack real-time demos per class, one at a time: ``companion demo --json`` in a process of
its own (the onboard service, MAVSDK over loopback UDP to the mock PX4, the ESC nodes on a
python-can bus), the fault on a random motor at a random time of the cruise; their delay is
the timeline's fault onset to the command received by the vehicle, beside the same flight
(seed, motor, onset, 30 m) in virtual time, held against issue 29's target: within 0.1 s of
it, every run. Each row keeps the run's speed check (``speed``: a machine too busy for real
time lowers it and says so, companion/demo/speed_check.py) and ``vehicle_lag_max_s``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from companion.demo.scenario import NO_ACTION_S, WIND_AFTER_END_S
from companion.demo.speed_check import LAG_BOUND_S
from companion.demo.virtual import fly_virtual, onset_to_action

CLASSES = ("D2", "D3", "D4", "prop_loss", "motor_stop", "magnet_weakening")
"""The classes, in the order their seeds were drawn in (a class added goes last: the others'
flights stay the same)."""
TARGET_P95_S = 0.3
TARGET_CLASSES = ("prop_loss", "motor_stop")
CRUISE_S = (12.0, 30.0)
AFTER_ONSET_S = 10.0


def one(job: tuple[str, int]) -> dict[str, Any]:
    """One flight: class ``fault`` ("none" healthy) with seed ``seed``."""
    logging.disable(logging.CRITICAL)  # the core logs every event; the table is the output
    fault, seed = job
    rng = np.random.default_rng([seed, CLASSES.index(fault) if fault in CLASSES else 9])
    conditions = ["T"] * 4
    onset: list[float | None] = [None] * 4
    at = float(rng.uniform(*CRUISE_S))
    motor = int(rng.integers(0, 4))
    if fault != "none":
        conditions[motor], onset[motor] = fault, at
    t = time.process_time()
    r = fly_virtual(conditions, onset, end_s=at + AFTER_ONSET_S, seed=seed)
    detected = fault != "none" and motor in r.fault_motors
    return {
        "fault": fault,
        "seed": seed,
        "motor": motor,
        "at": at,
        "detected": detected,
        "commands": len(r.actions),
        "delay": onset_to_action(r, at) if fault != "none" else math.nan,
        "outcome": r.outcome.kind,
        "energy": r.outcome.impact_energy_j,
        "cpu_s": time.process_time() - t,
    }


def summarize(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for fault in (*CLASSES, "none"):
        rs = [r for r in rows if r["fault"] == fault]
        if not rs:
            continue
        delays = np.array([r["delay"] for r in rs if r["commands"] and r["detected"]])
        entry: dict[str, Any] = {
            "runs": len(rs),
            "detected": sum(r["detected"] for r in rs),
            "with_command": sum(r["commands"] > 0 for r in rs),
            "p50_s": float(np.percentile(delays, 50)) if delays.size else None,
            "p95_s": float(np.percentile(delays, 95)) if delays.size else None,
            "outcomes": {k: sum(r["outcome"] == k for r in rs) for k in {r["outcome"] for r in rs}},
            "cpu_s_per_run": float(np.mean([r["cpu_s"] for r in rs])),
        }
        if fault in TARGET_CLASSES:
            entry["target_met"] = bool(
                entry["detected"] == len(rs)
                and entry["p95_s"] is not None
                and entry["p95_s"] <= TARGET_P95_S
            )
        if fault == "none":
            entry["target_met"] = entry["with_command"] == 0
        out[fault] = entry
    return out


def table(summary: dict[str, Any]) -> str:
    lines = [
        "| class | runs | detected | commanded | onset to command p50 / p95 (s) | "
        "outcomes | target |",
        "|---|---|---|---|---|---|---|",
    ]
    for fault, e in summary.items():
        p = "-" if e["p50_s"] is None else f"{e['p50_s']:.2f} / {e['p95_s']:.2f}"
        met = {True: "met", False: "**missed**"}.get(e.get("target_met"), "")
        outcomes = ", ".join(f"{k} {v}" for k, v in sorted(e["outcomes"].items()))
        lines.append(
            f"| {fault} | {e['runs']} | {e['detected']} | {e['with_command']} | {p} | "
            f"{outcomes} | {met} |"
        )
    return "\n".join(lines)


REALTIME_CRUISE_S = (15.0, 25.0)
"""Onsets of the real-time runs (s after power-on): the demo's mission cruises from about 12 s."""
REALTIME_ALTITUDE_M = 30.0
"""``companion demo``'s default cruise height, which the real-time runs fly."""
REALTIME_TOLERANCE_S = 0.1
"""Target (issue 29): a real-time run's onset to command within this of the same flight (seed,
motor, onset, height) in virtual time."""


def virtual_twin(fault: str, seed: int, motor: int, at: float) -> float | None:
    """Onset to the command received by the vehicle, in virtual time, of the flight
    :func:`realtime` flies (None: no command)."""
    logging.disable(logging.CRITICAL)
    conditions = ["T"] * 4
    onset: list[float | None] = [None] * 4
    conditions[motor], onset[motor] = fault, at
    end_s = at + NO_ACTION_S  # the demo's run, and its wind (the same flight)
    r = fly_virtual(
        conditions,
        onset,
        end_s=end_s,
        altitude_m=REALTIME_ALTITUDE_M,
        seed=seed,
        vehicle_duration_s=end_s + WIND_AFTER_END_S,
    )
    return r.received[0][0] - at if r.received else None


def realtime(fault: str, seed: int) -> dict[str, Any]:
    """One full-stack real-time ``companion demo --json`` (a process of its own)."""
    rng = np.random.default_rng([seed, CLASSES.index(fault), 77])
    motor, at = int(rng.integers(0, 4)), round(float(rng.uniform(*REALTIME_CRUISE_S)), 2)
    cmd = [sys.executable, "-m", "companion", "demo", "--json", "--fault", fault]
    cmd += ["--motor", str(motor), "--at", f"{at:.2f}", "--seed", str(seed)]
    cmd += ["--altitude", f"{REALTIME_ALTITUDE_M:g}"]
    t = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    row: dict[str, Any] = {"fault": fault, "seed": seed, "motor": motor, "at": at}
    row["wall_s"] = time.monotonic() - t
    try:
        summary = json.loads(done.stdout)
    except json.JSONDecodeError:
        row.update(error=(done.stderr or done.stdout)[-500:], detected=False, commands=0)
        return row
    delays = summary["delays_s"]
    row.update(
        detected=delays["onset_to_confirmation"] is not None,
        commands=summary["commands"],
        delay=delays["onset_to_command_received"],
        confirmation=delays["onset_to_confirmation"],
        outcome=summary["outcome"]["kind"],
        energy=summary["outcome"].get("impact_energy_j"),
        in_order=summary["in_order"],
        vehicle_lag_max_s=summary.get("vehicle_lag_max_s"),
        onset_lag_s=summary.get("simulator_lag_after_onset_s"),
        speed=summary.get("speed"),
        timeline=summary,  # the whole run, to read a slow one afterwards
    )
    row["virtual"] = virtual_twin(fault, seed, motor, at)
    return row


def _delay(r: dict[str, Any]) -> str:
    """A run's delay; starred when the simulator ran more than the speed check's bound
    behind its clock after the onset (the delay then includes the simulator's lag)."""
    if r.get("delay") is None:
        return "-"
    late = (r.get("onset_lag_s") or 0.0) > LAG_BOUND_S
    return f"{r['delay']:.2f}" + ("*" if late else "")


def realtime_table(rows: Sequence[dict[str, Any]]) -> str:
    lines = [
        "| class | runs | confirmed | commanded | onset to command received, each (s) | "
        "the same flights in virtual time (s) | within 0.1 s | outcomes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for fault in CLASSES:
        rs = [r for r in rows if r["fault"] == fault]
        if not rs:
            continue
        delays = ", ".join(_delay(r) for r in rs)
        twins = ", ".join("-" if r.get("virtual") is None else f"{r['virtual']:.2f}" for r in rs)
        within = sum(
            r.get("delay") is not None
            and r.get("virtual") is not None
            and abs(r["delay"] - r["virtual"]) <= REALTIME_TOLERANCE_S
            for r in rs
        )
        outcomes: dict[str, int] = {}
        for r in rs:
            k = str(r.get("outcome", "error"))
            outcomes[k] = outcomes.get(k, 0) + 1
        lines.append(
            f"| {fault} | {len(rs)} | {sum(r['detected'] for r in rs)} | "
            f"{sum(r['commands'] > 0 for r in rs)} | {delays} | {twins} | "
            f"{within} of {len(rs)} | "
            + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items()))
            + " |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=100, help="flights per fault class")
    parser.add_argument("--healthy", type=int, default=100, help="healthy flights")
    parser.add_argument("--classes", default=",".join(CLASSES), help="comma-separated classes")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--json", help="write the rows and the summary here")
    parser.add_argument(
        "--realtime", type=int, default=0, metavar="N", help="full-stack real-time runs per class"
    )
    args = parser.parse_args(argv)
    classes = [c for c in args.classes.split(",") if c]
    bad = [c for c in classes if c not in CLASSES]
    if bad:
        parser.error(f"--classes: unknown {bad}; known: {', '.join(CLASSES)}")
    jobs = [(c, s) for c in classes for s in range(args.runs)]
    jobs += [("none", s) for s in range(args.healthy)]
    t = time.monotonic()
    rows: list[dict[str, Any]] = []
    if jobs:
        with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            rows = list(pool.map(one, jobs))
        print(table(summarize(rows)))
        print(f"{len(rows)} flights in {time.monotonic() - t:.0f} s wall", file=sys.stderr)
    live = []
    for c in classes:
        for s in range(args.realtime):
            live.append(realtime(c, s))
            r = live[-1]
            print(
                f"real time {c} {s}: {r.get('delay')} s (virtual {r.get('virtual')}), "
                f"{r.get('outcome')}, simulator lag max {r.get('vehicle_lag_max_s')} s, "
                f"load {os.getloadavg()[0]:.2f}",
                file=sys.stderr,
            )
    if live:
        print(realtime_table(live))
    if args.json:
        with open(args.json, "w") as f:
            out = {"summary": summarize(rows), "rows": rows, "realtime": live}
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
