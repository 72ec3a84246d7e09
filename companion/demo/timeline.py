"""The demo's timeline: fault onset, first warning, confirmation, command decided, command
received by the vehicle, acknowledgement, outcome (impact speed and energy against 19.8 J and
99 J), all in vehicle time (s since the simulated ESCs powered on).

Built from what the service published (its event and action payloads, the same ones the
ground station receives over MQTT) and from what the mock vehicle saw, so it shows the run as
the real protocols carried it.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

from companion.demo.speed_check import LAG_BOUND_S
from companion.kinds import RESULTS
from companion.respond.safety import FATAL_J, SKULL_FRACTURE_J
from companion.sitl.mock_vehicle import Outcome

SCHEMA: Final = "companion.demo-timeline/1"
ORDER: Final = (
    "fault_onset",
    "first_warning",
    "confirmation",
    "command_decided",
    "command_received",
    "ack",
    "impact",
)
"""The milestones of a fault that is acted on, in the order they must happen."""
LAG_WARN_S: Final = 0.2


@dataclass
class Timeline:
    """What happened, as it arrives (:meth:`payload` is the service's publish tap).

    Args:
        t0: the clock time (s) of vehicle time 0 (the ESC nodes' power-on).
        motor: the motor with the injected fault (None: a healthy run).
        onset_s: vehicle time of the fault (s), None for a healthy run.
    """

    t0: float
    motor: int | None
    onset_s: float | None
    payloads: list[dict[str, Any]] = field(default_factory=list)
    received: list[tuple[float, str, int]] = field(default_factory=list)

    def payload(self, p: Mapping[str, Any], arrived: float) -> None:
        """One event, action or judgement payload the service published, at clock time
        ``arrived`` (an action's payload carries its decision's time; its result comes
        later)."""
        self.payloads.append({**p, "_arrived": arrived})

    def _vt(self, t: float | None) -> float | None:
        return None if t is None else t - self.t0

    def kind(self, schema: str) -> list[dict[str, Any]]:
        return [p for p in self.payloads if p.get("schema", "").startswith(f"companion.{schema}/")]

    def events(self, outcome: Outcome) -> list[dict[str, Any]]:
        """Every milestone and every alarm, in time order: ``{"t", "event", "detail"}``."""
        out: list[dict[str, Any]] = []
        if self.onset_s is not None:
            out.append({"t": self.onset_s, "event": "fault_onset", "detail": f"motor {self.motor}"})
        warned = confirmed = False
        for p in self.kind("event"):
            t = self._vt(p["t"])
            if p["kind"] == "warning" and not warned and self._after_onset(t, p):
                warned = True
                out.append({"t": t, "event": "first_warning", "detail": p["message"]})
            elif p["kind"] == "fault" and not confirmed:
                confirmed = True
                out.append({"t": t, "event": "confirmation", "detail": p["message"]})
            elif p["kind"] not in ("warning", "recovered", "ok") and self._after_onset(t, {}):
                out.append({"t": t, "event": p["kind"], "detail": p["message"]})
        decided = False
        for p in self.kind("action"):
            t = self._vt(p["_arrived"])  # the order they were published in
            what = f"{'fallback ' if 'fallback' in p.get('reason', '') else ''}{p['kind']}"
            if p["result"] == "decided":
                name = "command_decided" if not decided else "fallback_decided"
                decided = True
                out.append({"t": t, "event": name, "detail": f"{what}: {p['reason']}"})
        for t_clock, kind, result in self.received:
            out.append(
                {
                    "t": self._vt(t_clock),
                    "event": "command_received",
                    "detail": f"{kind}, MAV_RESULT {result}",
                }
            )
        for p in self.kind("action"):
            if p["result"] in RESULTS:
                t = self._vt(p["_arrived"])
                name = "ack" if p["result"] == "accepted" else f"command_{p['result']}"
                out.append({"t": t, "event": name, "detail": f"{p['kind']} {p['result']}"})
        if outcome.command_t is not None and outcome.kind in ("terminated", "parachute"):
            out.append(
                {
                    "t": outcome.command_t,
                    "event": "vehicle_obeys",
                    "detail": f"{outcome.kind} at {outcome.command_height_m:.1f} m",
                }
            )
        if outcome.ground_t is not None:
            out.append({"t": outcome.ground_t, "event": "impact", "detail": impact_text(outcome)})
        out.sort(key=lambda e: math.inf if e["t"] is None else e["t"])
        return out

    def _after_onset(self, t: float | None, p: Mapping[str, Any]) -> bool:
        if self.onset_s is None or t is None:
            return True
        motor = p.get("motor", self.motor)
        return t >= self.onset_s and (self.motor is None or motor == self.motor)

    def summary(self, outcome: Outcome) -> dict[str, Any]:
        """The timeline as JSON (:data:`SCHEMA`)."""
        events = self.events(outcome)
        first = {e["event"]: e["t"] for e in reversed(events)}
        onset = self.onset_s

        def since(name: str) -> float | None:
            t = first.get(name)
            return None if onset is None or t is None else round(t - onset, 4)

        commands = [p for p in self.kind("action") if p["result"] == "decided"]
        return {
            "schema": SCHEMA,
            "events": [{**e, "t": None if e["t"] is None else round(e["t"], 4)} for e in events],
            "delays_s": {
                "onset_to_warning": since("first_warning"),
                "onset_to_confirmation": since("confirmation"),
                "onset_to_command_decided": since("command_decided"),
                "onset_to_command_received": since("command_received"),
                "onset_to_ack": since("ack"),
            },
            "commands": len(commands),
            "outcome": {
                **outcome.to_json(),
                "skull_fracture_j": SKULL_FRACTURE_J,
                "fatal_j": FATAL_J,
                "verdict": verdict(outcome),
            },
            "in_order": in_order(events),
        }


def in_order(events: Sequence[Mapping[str, Any]]) -> bool:
    """The milestones present happen in :data:`ORDER` (each at or after the one before)."""
    times = {}
    for e in events:
        if e["event"] in ORDER and e["event"] not in times:
            times[e["event"]] = e["t"]
    seen = [times[k] for k in ORDER if k in times and times[k] is not None]
    return all(a <= b + 1e-9 for a, b in itertools_pairwise(seen))


def itertools_pairwise(xs: Sequence[float]) -> list[tuple[float, float]]:
    return list(itertools.pairwise(xs))


def impact_text(o: Outcome) -> str:
    if o.impact_speed_m_s is None or o.impact_energy_j is None:
        return o.kind
    return f"{o.kind}: {o.impact_speed_m_s:.1f} m/s, {o.impact_energy_j:.1f} J ({verdict(o)})"


def verdict(o: Outcome) -> str:
    """The impact energy against the thesis' limits (19.8 J skull fracture, 99 J fatal)."""
    e = o.impact_energy_j
    if e is None:
        return "no impact" if o.ground_t is None else "on the ground"
    if e <= SKULL_FRACTURE_J:
        return f"below {SKULL_FRACTURE_J:g} J (skull fracture)"
    if e <= FATAL_J:
        return f"above {SKULL_FRACTURE_J:g} J, below {FATAL_J:g} J (fatal)"
    return f"above {FATAL_J:g} J (fatal)"


def text(summary: Mapping[str, Any]) -> str:
    """The timeline for a terminal, one line per event."""
    lines = ["timeline (vehicle time, s since power-on):"]
    for e in summary["events"]:
        t = "   ?   " if e["t"] is None else f"{e['t']:7.3f}"
        lines.append(f"  {t}  {e['event']:<18} {e['detail']}")
    d = summary["delays_s"]
    if d["onset_to_command_received"] is not None:
        lines.append(
            f"onset to confirmation {d['onset_to_confirmation']:.3f} s, to the command on the "
            f"vehicle {d['onset_to_command_received']:.3f} s"
        )
    o = summary["outcome"]
    lines.append(f"outcome: {o['kind']}; {o['verdict']}")
    speed = summary.get("speed") or {}
    for check in speed.get("checks", []):
        if not check["held"]:
            lines.append(f"speed: {check['message']}")
    onset_lag = summary.get("simulator_lag_after_onset_s") or 0.0
    if onset_lag > LAG_BOUND_S:
        lines.append(
            f"warning: after the fault's onset the simulated aircraft ran up to {onset_lag:.2f} s "
            "behind the clock (another job took the CPU?): the delays above include it"
        )
    lag = summary.get("vehicle_lag_max_s", 0.0)
    if lag > LAG_WARN_S:
        lines.append(
            f"warning: this machine could not keep up: the simulated vehicle ran up to {lag:.2f} s "
            "behind the clock, so the times above mix two clocks (try a lower --speed)"
        )
    return "\n".join(lines)


def dumps(summary: Mapping[str, Any]) -> str:
    return json.dumps(summary, indent=2, allow_nan=False)


__all__ = ["ORDER", "SCHEMA", "Timeline", "dumps", "in_order", "text", "verdict"]
