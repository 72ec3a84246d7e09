"""The demo's live terminal view: the ground-station monitor's renderer
(:func:`companion.monitor.render.render`, one renderer for both) fed with the service's own
payloads, plus the vehicle's line and the timeline so far.

Every payload goes through :meth:`companion.monitor.state.FleetState.handle`, which validates
it against its schema exactly as the monitor does with what arrives over MQTT: the view shows
what a ground station would, with or without a broker.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.panel import Panel
from rich.text import Text

from companion.demo.timeline import impact_text
from companion.monitor.render import render
from companion.monitor.state import FleetState

if TYPE_CHECKING:
    from companion.demo.scenario import DemoRun


class LiveView:
    """Feeds a :class:`FleetState` from a running demo and redraws it.

    Args:
        console: where to draw (a terminal).
        vehicle: the MQTT vehicle id the payloads carry.
    """

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console()
        self.fleet = FleetState()
        self._seen = 0
        self._run: DemoRun | None = None
        self._reset()
        self._live: Live | None = None
        self.rejected = 0

    def _reset(self) -> None:
        """A fresh view: the first run, or one flown again at a lower speed (its payloads
        start over; the run before was discarded)."""
        self.fleet = FleetState()
        self.fleet.broker = {
            "url": "in-process (the demo's service)",
            "connected": True,
            "error": "",
            "since": 0.0,
        }
        self._seen = 0

    def _feed(self, topic: str, payload: Mapping[str, Any]) -> None:
        if not self.fleet.handle(topic, json.dumps(payload, allow_nan=False).encode()):
            self.rejected += 1

    def update(self, run: DemoRun) -> None:
        """Take the run's newest payloads and redraw."""
        if run is not self._run:
            self._run = run
            self._reset()
        service = run.service
        vid = service.vehicle_id
        prefix = f"companion/{vid}"
        now = run.clock.now()
        new = run.timeline.payloads[self._seen :]
        self._seen += len(new)
        for p in new:
            self._feed(f"{prefix}/event", {k: v for k, v in p.items() if not k.startswith("_")})
        for i, p in service.core.motor_payloads(service.watched, vehicle=vid, reader="live_view"):
            self._feed(f"{prefix}/motor/{i}", p)
        self._feed(f"{prefix}/status", service.status_payload(now))
        view = self.renderable(run)
        if self._live is None:
            self._live = Live(view, console=self.console, refresh_per_second=4, transient=False)
            self._live.start()
        else:
            self._live.update(view)

    def renderable(self, run: DemoRun) -> RenderableType:
        return Group(render(self.fleet.snapshot()), vehicle_line(run), timeline_panel(run))

    def close(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None


def vehicle_line(run: DemoRun) -> Text:
    s = run.vehicle.state()
    o = run.vehicle.outcome
    t = run.vehicle_time()
    opts = run.options
    fault = f"{opts.fault} on motor {opts.motor} at {opts.at_s:g} s" if opts.faulty else "none"
    line = Text(f"SITL vehicle  t {t:6.2f} s  ", style="bold")
    line.append(f"height {s.relative_alt_m:5.1f} m  climb {s.climb_m_s:+5.1f} m/s  ")
    line.append(f"{'ARMED' if s.armed else 'disarmed'}  {s.mode}  ")
    line.append(f"fault: {fault}  policy: {opts.policy}  ")
    style = {"flying": "green", "landing": "yellow", "landed": "green"}.get(o.kind, "bold red")
    line.append(impact_text(o), style=style)
    return line


TIMELINE_LINES = 10
MILESTONES = frozenset(
    {
        "fault_onset",
        "first_warning",
        "confirmation",
        "command_decided",
        "fallback_decided",
        "command_received",
        "ack",
        "vehicle_obeys",
        "impact",
    }
)
"""Timeline lines the panel always shows: the story from onset to impact. Other events (a
motor's ``command_lost`` once the vehicle disarms, ``telemetry_lost``...) fill what is left
with the newest, so that a burst of them cannot push the confirmation off the panel."""


def timeline_panel(run: DemoRun) -> Panel:
    events = run.timeline.events(run.vehicle.outcome)
    kept = [e for e in events if e["event"] in MILESTONES][-TIMELINE_LINES:]
    others = [e for e in events if e["event"] not in MILESTONES]
    room = TIMELINE_LINES - len(kept)
    shown = {id(e) for e in kept + (others[-room:] if room > 0 else [])}
    body = Text()
    for e in (e for e in events if id(e) in shown):
        t = "   ?   " if e["t"] is None else f"{e['t']:7.2f}"
        body.append(f"{t}  {e['event']:<18} {e['detail']}\n")
    return Panel(body or Text("waiting for the fault", style="dim"), title="timeline")


__all__ = ["MILESTONES", "LiveView", "timeline_panel", "vehicle_line"]
