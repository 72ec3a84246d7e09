"""The flight report of a replay: the terminal summary and the JSON (docs/replay.md has the
schema, docs/replay.schema.json the JSON Schema; DESIGN.md "Replay report" is its core).

NaN never appears in the JSON: an undefined number is ``null`` (strict parsers reject NaN).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any, Final

from companion.detect.assessment import Event
from companion.replay.engine import SIGNALS, ReplayResult
from companion.util.clock_text import EPOCH_AFTER, clock

SCHEMA: Final = "companion-replay/1"
MAX_EVENTS_SHOWN: Final = 8
RATE_HELP: Final = (
    "PX4 logs esc_status at a few Hz by default; docs/replay.md says how to log it at the "
    "ESC's rate (SDLOG_PROFILE, the logger's topic list)"
)


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def event_json(e: Event) -> dict[str, Any]:
    out: dict[str, Any] = {
        "t": _num(e.t),
        "motor": e.motor,
        "kind": e.kind,
        "signal": e.signal,
        "value": _num(e.value),
        "threshold": _num(e.threshold),
    }
    if e.reason:
        out["reason"] = e.reason
    if e.motors:
        out["motors"] = list(e.motors)
        out["signals"] = list(e.signals)
    if e.diagnosis:
        out["diagnosis"] = e.diagnosis
        out["thrust_loss_pct"] = _num(e.thrust_loss_pct)
    return out


def to_json(r: ReplayResult) -> dict[str, Any]:
    """The report as a JSON-ready dict (:data:`SCHEMA`)."""
    log = r.log
    action = r.action
    return {
        "schema": SCHEMA,
        "source": str(log.path),
        "format": log.format,
        "duration_s": _num(log.duration_s),
        "provided": list(log.provided),
        "warnings": list(log.warnings),
        "motors": [
            {
                "motor": m.motor,
                "samples": m.samples,
                "rate_hz": _num(m.rate_hz),
                "errors": {s: {k: _num(v) for k, v in m.errors[s].items()} for s in SIGNALS},
                "verdict": m.verdict,
                "why": m.why,
                "first_fault_t": _num(m.first_fault_t),
                "fault_signal": m.fault_signal,
                "monitored_fraction": _num(m.monitored_fraction),
                "judged_s": _num(m.judged_s),
                "states": dict(sorted(m.states.items())),
            }
            for m in r.motors
        ],
        "events": [event_json(e) for e in r.events],
        "action": None
        if action is None
        else {"t": _num(action.t), "kind": action.kind, "text": action.text},
        "stage": [
            {"t": _num(s.t), "kind": s.kind, "action": s.action, "text": s.text} for s in r.stage
        ],
        "px4_failure_detector": None
        if log.px4 is None
        else {
            "samples": log.px4.samples,
            "raised": [{"t": t, "flag": name} for t, name in log.px4.raised],
        },
        "replay": {
            "motor_samples": r.motor_samples,
            "wall_s": r.wall_s,
            "samples_per_s": _num(r.motor_samples / r.wall_s) if r.wall_s > 0 else None,
            "ignored": r.ignored,
        },
    }


def _f(x: float | None, spec: str = ".3f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def when(t: float | None, decimals: int = 2) -> str:
    """A recording's time as a person reads it: a live recording's (Unix seconds) as UTC clock
    time, a log's or the demo's own clock as seconds; ``-`` for none."""
    if t is None or not math.isfinite(t):
        return "-"
    return clock(t, decimals) + (" UTC" if t >= EPOCH_AFTER else "")


def summary(r: ReplayResult, *, stage_asked: bool = False) -> str:
    """The terminal summary: what the log provided, warnings, per motor the verdict, samples,
    rate, first fault and the max/mean/std of E_rpm, E_P and E_T, the events, PX4's own
    verdict, the response stage's, and the replay speed."""
    log = r.log
    lines = [f"{log.path} ({log.format}, {log.duration_s:.1f} s)"]
    lines += [f"  took: {p}" for p in log.provided] or ["  took: nothing"]
    lines += [f"  warning: {w}" for w in log.warnings]
    head = (
        f"{'motor':>5}  {'verdict':<12} {'samples':>8} {'rate Hz':>8} {'1st fault':>15}  "
        + "  ".join(f"{name + ' max/mean/std':>18}" for name in ("E_rpm", "E_P", "E_T"))
    )
    lines += ["", head]
    for m in r.motors:
        errs = "  ".join(
            f"{_f(m.errors[s]['max'])}/{_f(m.errors[s]['mean'])}/{_f(m.errors[s]['std'])}".rjust(18)
            for s in SIGNALS
        )
        lines.append(
            f"{m.motor:>5}  {m.verdict:<12} {m.samples:>8} {_f(m.rate_hz, '.1f'):>8} "
            f"{when(m.first_fault_t):>15}  {errs}"
        )
    whys = Counter(m.why for m in r.motors)
    for why, n in whys.items():
        who = (
            "all motors"
            if n == len(r.motors) and n > 1
            else ", ".join(str(m.motor) for m in r.motors if m.why == why)
        )
        lines.append(f"  {who}: {why}")
    if any(m.verdict == "rate_too_low" for m in r.motors):
        lines.append(f"  ({RATE_HELP})")
    kinds = Counter(e.kind for e in r.events)
    lines.append("")
    if r.events:
        lines.append(
            f"events: {len(r.events)} ("
            + ", ".join(f"{k} {n}" for k, n in kinds.most_common())
            + ")"
        )
        shown = [e for e in r.events if e.kind in ("fault", "common_cause", "time_step")]
        shown = (shown + [e for e in r.events if e not in shown])[:MAX_EVENTS_SHOWN]
        lines += [f"  {when(e.t, 3):>16}  {e.describe()}" for e in sorted(shown, key=lambda e: e.t)]
    else:
        lines.append("events: none")
    if log.px4 is not None:
        lines.append(log.px4.describe())
    if stage_asked:
        action = r.action
        if action is None:
            lines.append("response stage: no action would have fired")
        else:
            lines.append(f"response stage: {action.kind} at {when(action.t)} ({action.text})")
        shown_stage = [s for s in r.stage[:MAX_EVENTS_SHOWN] if not s.action]
        lines += [f"  {when(s.t, 3):>16}  {s.text}" for s in shown_stage]
    rate = r.motor_samples / r.wall_s if r.wall_s > 0 else math.inf
    lines.append(
        f"replayed {r.motor_samples:,} motor-samples in {r.wall_s:.2f} s ({rate:,.0f}/s)"
        + (f"; {r.ignored} records of motors the model lacks ignored" if r.ignored else "")
    )
    return "\n".join(lines)
