"""The terminal view (rich): one function of a fleet snapshot, so the demo's live view and
``companion monitor`` draw the same thing from :meth:`FleetState.snapshot`.

Per vehicle: link (online / stale / offline / unknown), armed, mode, height, policy, each
motor's state, throttle, measured and predicted rpm and power, each watched statistic against
its threshold as a bar, the last events; a red banner above everything while any motor is in
``fault`` or an action is latched, and the broker's state and the count of rejected payloads
at the bottom. Bigger fleets (more than ``detail_limit`` vehicles) get one line per vehicle.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Final

from rich.console import Console, ConsoleOptions, Group, RenderableType, RenderResult
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from companion.util.clock_text import clock

STATE_STYLE: Final[Mapping[str, str]] = {
    "ok": "bold green",
    "starting": "cyan",
    "warning": "bold yellow",
    "fault": "bold white on red",
    "telemetry_lost": "magenta",
    "sensor_invalid": "magenta",
    "out_of_envelope": "blue",
    "command_lost": "magenta",
    "not_monitoring": "magenta",
}
LINK_STYLE: Final[Mapping[str, str]] = {
    "online": "bold green",
    "stale": "bold yellow",
    "offline": "bold red",
    "unknown": "dim",
}
BAR_WIDTH: Final = 16


def _num(x: Any, fmt: str = "{:.0f}") -> str:
    return "-" if x is None else fmt.format(x)


def bar(value: float | None, threshold: float | None, width: int = BAR_WIDTH) -> Text:
    """``value`` against ``threshold``: full width is twice the threshold, the mark ``|`` is
    the threshold; red past it."""
    if value is None or threshold is None or threshold <= 0:
        return Text("·" * width, style="dim")
    frac = max(0.0, min(1.0, value / (2.0 * threshold)))
    filled = round(frac * width)
    mark = width // 2
    over = value > threshold
    style = "red" if over else ("yellow" if value > 0.8 * threshold else "green")
    t = Text()
    for i in range(width):
        if i == mark:
            t.append("|", style="bold")
        elif i < filled:
            t.append("█", style=style)
        else:
            t.append("·", style="dim")
    t.append(f" {value / threshold:4.2f}", style=style)
    return t


def banner(snapshot: Mapping[str, Any]) -> RenderableType | None:
    """The red banner: every vehicle in fault or with a latched action, and the last alert."""
    lines = []
    for v in snapshot["vehicles"]:
        faults = [m["motor"] for m in v["motors"] if m["state"] == "fault"]
        latched = v.get("latched_action")
        if faults or latched:
            what = f"FAULT motor {', '.join(map(str, faults))}" if faults else ""
            if latched:
                ack = "acknowledged" if latched.get("acknowledged") else "not acknowledged"
                what += f"{'; ' if what else ''}ACTION {latched['kind']} ({ack})"
            lines.append(f"{v['vehicle']}: {what}")
    if not lines:
        return None
    alerts = snapshot.get("alerts") or []
    if alerts:
        lines.append(f"last: {alerts[-1]['vehicle']}: {alerts[-1]['message']}")
    return Panel(
        Text("\n".join(lines), style="bold white on red"), title="ALERT", border_style="bold red"
    )


def _header(v: Mapping[str, Any]) -> Text:
    t = Text()
    t.append(f"{v['vehicle']}  ", style="bold")
    t.append(v["link"].upper(), style=LINK_STYLE.get(v["link"], ""))
    armed = v.get("armed")
    t.append("  armed " if armed else ("  disarmed " if armed is False else "  armed ? "))
    t.append(f"{v.get('mode') or '-'}  {_num(v.get('height_m'), '{:.1f} m')}  ")
    t.append(f"policy {v.get('policy') or '-'}{' (dry run)' if v.get('dry_run') else ''}")
    if v.get("status_age_s") is not None:
        t.append(f"  status of {str(v['status_time'])[11:19]} UTC", style="dim")
    if v.get("rejected"):
        t.append(f"  {v['rejected']} bad payloads", style="bold yellow")
    if v.get("not_monitoring"):
        spell = str(v["not_monitoring"]).replace("_", " ")
        t.append(f"  NOT MONITORING: {spell}", style="bold magenta")
    return t


SOURCE_LABEL: Final[Mapping[str, str]] = {
    "free_run": "free",
    "one_step": "step",
    "load": "load",
    "thermal": "ESC",
}
SIGNAL_LABEL: Final[Mapping[str, str]] = {
    "power": "P",
    "rpm": "rpm",
    "torque": "Q",
    "emf": "Ke",
    "temperature": "T",
}
READINGS_PER_S: Final = 100.0
"""The ESC telemetry rate a channel's window (in readings) is shown in seconds at."""
MIN_BAR: Final = 4
"""Narrower than this, the bars give way to one column: each motor's closest statistic."""


def channel_label(name: str, sep: str = "\n") -> str:
    """A channel's name as a two-line column header: ``one_step.power.150`` -> ``step P`` over
    ``1.5s`` (the window at 100 readings per second; ``sep`` between them); other names as
    they are."""
    parts = name.split(".")
    if len(parts) != 3 or not parts[2].isdigit():
        return name
    src, sig, n = parts
    what = f"{SOURCE_LABEL.get(src, src)} {SIGNAL_LABEL.get(sig, sig)}"
    return f"{what}{sep}{int(n) / READINGS_PER_S:g}s"


def _state_text(m: Mapping[str, Any]) -> str:
    """The motor's state, or the vehicle's ``disarmed``/``landed`` for a stopped motor once
    the vehicle is down (:func:`companion.monitor.state.FleetState` sets ``shown``)."""
    shown = str(m.get("shown") or m["state"])
    if shown != m["state"]:
        return shown
    return shown + (f" ({m['reason']})" if m.get("reason") else "")


def _state_style(m: Mapping[str, Any]) -> str:
    """The state's colour; dim for a stopped motor on a vehicle that is down."""
    return "dim" if m.get("shown", m["state"]) != m["state"] else STATE_STYLE.get(m["state"], "")


def _peak(s: Mapping[str, Any]) -> Any:
    """A statistic's interval maximum where the payload has it (docs/mqtt.md), else its
    value: a bar must reach the threshold when the statistic crossed it between payloads."""
    return s["max"] if "max" in s else s.get("value")


def motor_table(v: Mapping[str, Any], width: int | None = None) -> Table:
    """One row per motor: state, throttle, rpm and power (measured / predicted), then each
    statistic against its threshold as a bar. Within ``width`` columns (a terminal's): the
    bars narrow to fit, and below :data:`MIN_BAR` one column shows each motor's statistic
    closest to (or furthest past) its threshold, named."""
    table = Table(box=None, pad_edge=False, show_edge=False, header_style="bold dim")
    for col in ("motor", "state", "thr", "rpm", "pred", "P W", "pred"):
        table.add_column(col, justify="right" if col not in ("state",) else "left")
    channels: list[str] = []
    for m in v["motors"]:
        for s in m.get("stats") or []:
            if s["channel"] not in channels:
                channels.append(s["channel"])
    bar_w = BAR_WIDTH
    compact = False
    if width is not None and channels:
        state_w = max((len(_state_text(m)) for m in v["motors"]), default=5)
        # motor, thr, rpm, pred, P W, pred, each column's padding of 2, the panel's edges
        free = width - (state_w + 25 + 7 * 2 + 4)
        bar_w = min(BAR_WIDTH, free // len(channels) - 7)  # " 1.23" and the padding
        if bar_w < MIN_BAR:
            compact = True
            bar_w = max(MIN_BAR, min(BAR_WIDTH, free - 8 - 14))  # a label of up to 14
    if compact:
        table.add_column("closest statistic", no_wrap=True)
    else:
        for c in channels:
            table.add_column(channel_label(c), no_wrap=True)
    for m in v["motors"]:
        stats = {s["channel"]: s for s in m.get("stats") or []}
        row: list[RenderableType] = [
            str(m["motor"]),
            Text(_state_text(m), style=_state_style(m)),
            _num(m.get("throttle"), "{:.2f}"),
            _num(m.get("rpm")),
            _num(m.get("rpm_predicted")),
            _num(m.get("power_w")),
            _num(m.get("power_predicted_w")),
        ]
        if compact:
            row.append(_closest(list(stats.values()), bar_w))
        else:
            row += [
                bar(_peak(stats[c]), stats[c]["threshold"], bar_w) if c in stats else Text("")
                for c in channels
            ]
        table.add_row(*row)
    return table


def _closest(stats: Sequence[Mapping[str, Any]], width: int) -> Text:
    """The statistic with the largest interval maximum against its threshold, named, as a
    bar."""
    rated = [
        (_peak(s) / s["threshold"], s)
        for s in stats
        if isinstance(_peak(s), int | float) and (s.get("threshold") or 0) > 0
    ]
    if not rated:
        return Text("·" * width, style="dim")
    _, s = max(rated, key=lambda r: r[0])
    t = Text(f"{channel_label(s['channel'], sep=' '):<14} ")
    t.append_text(bar(_peak(s), s["threshold"], width))
    return t


class MotorTable:
    """:func:`motor_table` sized to where it is drawn (the terminal's width, at each refresh)."""

    def __init__(self, vehicle: Mapping[str, Any]) -> None:
        self.vehicle = vehicle

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        yield motor_table(self.vehicle, options.max_width)


def _events(v: Mapping[str, Any], n: int) -> Text:
    t = Text()
    for e in list(v.get("events") or [])[-n:]:
        style = {"critical": "bold red", "warning": "yellow"}.get(e.get("severity", ""), "dim")
        t.append(f"  {clock(e.get('t'))}  {e.get('message', '')}\n", style=style)
    return t


def vehicle_panel(v: Mapping[str, Any], events: int = 4) -> Panel:
    """One vehicle in full."""
    parts: list[RenderableType] = [_header(v), MotorTable(v)]
    if v.get("events"):
        parts.append(_events(v, events))
    border = "red" if v.get("alarm") else LINK_STYLE.get(v["link"], "")
    return Panel(Group(*parts), border_style=border)


def fleet_table(vehicles: Sequence[Mapping[str, Any]]) -> Table:
    """One line per vehicle (big fleets)."""
    table = Table(header_style="bold dim", expand=False)
    for col in ("vehicle", "link", "armed", "policy", "motors", "last event", "bad"):
        table.add_column(col)
    for v in vehicles:
        motors = Text()
        for m in v["motors"]:
            motors.append(f"{m['motor']}:{m['state']} ", style=STATE_STYLE.get(m["state"], ""))
        last = (v.get("events") or [{}])[-1].get("message", "")
        table.add_row(
            v["vehicle"],
            Text(v["link"], style=LINK_STYLE.get(v["link"], "")),
            "?" if v.get("armed") is None else ("yes" if v["armed"] else "no"),
            v.get("policy") or "-",
            motors,
            last[:60],
            str(v.get("rejected", 0)),
        )
    return table


def footer(snapshot: Mapping[str, Any]) -> Text:
    b = snapshot["broker"]
    t = Text()
    if b["connected"]:
        t.append(f"broker {b['url']} connected", style="green")
    else:
        t.append(f"broker {b['url'] or '?'} UNREACHABLE: {b['error']}", style="bold red")
    t.append(f"   {len(snapshot['vehicles'])} vehicles, {snapshot['accepted']} messages")
    if snapshot["rejected"]:
        t.append(f", {snapshot['rejected']} rejected {snapshot['rejections']}", style="bold yellow")
        if snapshot.get("last_rejections"):
            t.append(f"\n  last rejected: {snapshot['last_rejections'][-1]}", style="yellow")
    return t


def render(snapshot: Mapping[str, Any], *, detail_limit: int = 3) -> RenderableType:
    """The whole view of a :meth:`FleetState.snapshot`."""
    parts: list[RenderableType] = []
    top = banner(snapshot)
    if top is not None:
        parts.append(top)
    vehicles = snapshot["vehicles"]
    if not vehicles:
        parts.append(Text("no vehicle seen yet (waiting for companion/+/status)", style="dim"))
    elif len(vehicles) <= detail_limit:
        parts += [vehicle_panel(v) for v in vehicles]
    else:
        parts.append(fleet_table(vehicles))
    parts.append(footer(snapshot))
    return Group(*parts)
