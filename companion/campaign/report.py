"""The campaign's judgement: each run against the targets of issue 27, and the table of
docs/evaluation.md.

A run is judged from what it did after the onset (:class:`~companion.campaign.world.Outcome`):

- **false action**: any action in a healthy run; in a run with a real fault, an action before
  the fault or about other motors only;
- **false fault**: a fault event in a healthy run, or on another motor than the faulty one;
- **detected**: a fault event on the faulty motor after its onset (delay from the onset, on the
  records' own stamps: when the evidence was there); required wherever the mode leaves the
  fault observable (``Mode.blind`` empty);
- **acted**: an action about the faulty motor (delay from the onset on the loop's clock: when
  the command went out, a stall's wait included); required where the mode lets a command
  through (``Mode.acts``) and the fault was detected, unless an interlock of the response
  stage refused it and said why (below a parachute's safe height in the last metres);
- **named**: every piece of the mode's evidence reported (never silence);
- **pilot's screen**: at most one state STATUSTEXT per kind in any second;
- **ground**: no kept MQTT event (fault, action, ack, not monitoring) dropped, and every event
  delivered in publishing order;
- **crash**: the run raised, or counted an internal error.
"""

from __future__ import annotations

import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from companion.campaign.modes import FAULT_MOTOR, MODES
from companion.campaign.runner import Run
from companion.campaign.world import FAULT_DELAY_S
from companion.kinds import KEPT_EVENTS


@dataclass
class Verdict:
    """One run judged; ``problems`` names every target it missed (empty: all met)."""

    false_action: bool = False
    false_fault: bool = False
    detected: bool | None = None
    detect_delay: float | None = None
    acted: bool | None = None
    act_delay: float | None = None
    blocked: str = ""
    """Why the response stage would not act on the detected fault (an interlock), if so."""
    named: bool = True
    problems: list[str] = field(default_factory=list)


def judge(run: Run) -> Verdict:
    sc, out = run.scenario, run.outcome
    mode = MODES[sc.mode]
    v = Verdict()
    onset = FAULT_DELAY_S
    if sc.fault is None:
        v.false_action = bool(out.actions)
        v.false_fault = bool(out.faults)
    else:
        v.false_action = any(
            t < onset or FAULT_MOTOR not in motors for _, _, motors, t in out.actions
        )
        v.false_fault = any(m != FAULT_MOTOR for m, _ in out.faults)
        mine = [t for m, t in out.faults if m == FAULT_MOTOR and t >= onset]
        v.detected = bool(mine)
        v.detect_delay = min(mine) - onset if mine else None
        acts = [t for _, _, motors, t in out.actions if FAULT_MOTOR in motors and t >= onset]
        v.acted = bool(acts)
        v.act_delay = min(acts) - onset if acts else None
        v.blocked = next((why for motors, why in out.blocked if FAULT_MOTOR in motors), "")
    missing = [e for e in mode.evidence if not out.kinds.get(e)]
    v.named = not missing
    p = v.problems
    if out.error:
        p.append(f"crashed: {out.error}")
    if out.internal_errors:
        p.append(f"{out.internal_errors} internal errors")
    if v.false_action:
        p.append(f"false action: {out.actions}")
    if v.false_fault:
        p.append(f"false fault: {out.faults}")
    if sc.fault is not None and not mode.blind and not v.detected:
        p.append(f"{sc.fault} on motor {FAULT_MOTOR} not detected")
    if (
        sc.fault is not None
        and not mode.blind
        and mode.acts
        and v.detected
        and not v.acted
        and not v.blocked
    ):
        p.append(f"{sc.fault} detected but no action and no interlock named")
    if missing:
        p.append(f"not named: {', '.join(missing)} not reported")
    peak = max(out.statustext_peak.values(), default=0)
    if peak > 1:
        p.append(f"{peak} state STATUSTEXTs of one kind within a second: {out.statustext_peak}")
    kept_dropped = {k: n for k, n in out.mqtt_dropped.items() if k in KEPT_EVENTS or k == "action"}
    if kept_dropped:
        p.append(f"MQTT dropped kept events: {kept_dropped}")
    if not out.mqtt_order_ok:
        p.append("MQTT events delivered out of order")
    return v


@dataclass
class Row:
    """One failure mode over every phase and seed."""

    mode: str
    healthy_runs: int = 0
    false_actions: int = 0
    false_faults: int = 0
    fault_runs: int = 0
    detected: int = 0
    acted: int = 0
    blocked: dict[str, int] = field(default_factory=dict)
    named: int = 0
    runs: int = 0
    delays: list[float] = field(default_factory=list)
    act_delays: list[float] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


def summarise(runs: Iterable[Run]) -> dict[str, Row]:
    rows: dict[str, Row] = {}
    for run in runs:
        v = judge(run)
        r = rows.setdefault(run.scenario.mode, Row(run.scenario.mode))
        r.runs += 1
        r.named += v.named
        r.false_actions += v.false_action
        r.false_faults += v.false_fault
        if run.scenario.fault is None:
            r.healthy_runs += 1
        else:
            r.fault_runs += 1
            r.detected += bool(v.detected)
            r.acted += bool(v.acted)
            if v.detected and not v.acted and v.blocked:
                r.blocked[v.blocked] = r.blocked.get(v.blocked, 0) + 1
            if v.detect_delay is not None:
                r.delays.append(v.detect_delay)
            if v.act_delay is not None:
                r.act_delays.append(v.act_delay)
        r.problems += [f"{run.scenario.label} seed {run.seed}: {x}" for x in v.problems]
    return rows


def _delay(values: Sequence[float]) -> str:
    if not values:
        return "-"
    return f"{statistics.median(values):.2f} / {max(values):.2f}"


def table(rows: dict[str, Row], seeds: int) -> str:
    """The Markdown table of docs/evaluation.md, a row per failure mode."""
    head = (
        "| failure mode | seeds | healthy runs | false actions | false faults | runs with a "
        "fault | detected | detected after, s (median / max) | acted | acted after, s "
        "(median / max) | not acted: interlock | observable | named |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for name, mode in MODES.items():
        r = rows.get(name)
        if r is None:
            continue
        seen = "yes" if not mode.blind else f"no: {mode.blind}"
        blocked = ", ".join(f"{n} ({why})" for why, n in sorted(r.blocked.items())) or "-"
        named = f"{r.named}/{r.runs}" + (f" ({', '.join(mode.evidence)})" if mode.evidence else "")
        lines.append(
            f"| {name} | {seeds} | {r.healthy_runs} | {r.false_actions} | {r.false_faults} | "
            f"{r.fault_runs} | {r.detected} | {_delay(r.delays)} | {r.acted} | "
            f"{_delay(r.act_delays)} | {blocked} | {seen} | {named} |"
        )
    return head + "\n".join(lines) + "\n"


def as_json(rows: dict[str, Row], runs: Sequence[Run], seconds: float) -> dict[str, Any]:
    return {
        "seconds": seconds,
        "runs": len(runs),
        "modes": {
            name: {
                "healthy_runs": r.healthy_runs,
                "false_actions": r.false_actions,
                "false_faults": r.false_faults,
                "fault_runs": r.fault_runs,
                "detected": r.detected,
                "acted": r.acted,
                "named": r.named,
                "runs": r.runs,
                "detect_delay_s": r.delays,
                "act_delay_s": r.act_delays,
                "problems": r.problems,
            }
            for name, r in rows.items()
        },
    }
