"""The monitor's fleet model, payload checks and terminal view, without a broker: payloads
built by the service's own builders (companion.sitl.fleet), time advanced by hand."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import require

require("rich", "the monitor extra: pip install -e '.[monitor]'")
require("fastjsonschema", "the monitor extra: pip install -e '.[monitor]'")

from rich.console import Console  # noqa: E402 (after the extra's check)

from companion.monitor.render import channel_label, render  # noqa: E402
from companion.monitor.state import FleetState  # noqa: E402
from companion.monitor.validate import (  # noqa: E402
    KINDS,
    Message,
    MonitorError,
    Rejection,
    check,
)
from companion.monitor.web import WebServer, is_loopback, parse_address  # noqa: E402
from companion.sitl.fleet import SyntheticVehicle, default_watched  # noqa: E402
from companion.util.clock_text import clock as event_clock  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def body(p: Any) -> bytes:
    return json.dumps(p).encode()


def feed_vehicle(
    state: FleetState, v: SyntheticVehicle, clock: Clock, t0: float, t1: float
) -> None:
    """Everything ``v`` publishes from t0 to t1 at 10 Hz, the status at 2 Hz."""
    state.handle(f"companion/{v.vehicle}/online", b"true")
    steps = round((t1 - t0) * 10)
    for k in range(steps + 1):
        t = t0 + k / 10
        clock.now = 1000.0 + t
        for i, p in v.motor_payloads(t):
            assert state.handle(f"companion/{v.vehicle}/motor/{i}", body(p))
        for e in v.pending_events:
            assert state.handle(f"companion/{v.vehicle}/event", body(e))
        v.pending_events.clear()
        if k % 5 == 0:
            assert state.handle(f"companion/{v.vehicle}/status", body(v.status_payload(t)))


def test_shipped_schemas_are_the_documented_ones() -> None:
    for kind in KINDS:
        shipped = ROOT / "companion" / "monitor" / "schemas" / f"{kind}.schema.json"
        assert (
            shipped.read_bytes() == (ROOT / "docs" / "schemas" / f"{kind}.schema.json").read_bytes()
        )


def test_fast_validator_agrees_with_jsonschema() -> None:
    """fastjsonschema (the monitor's, for speed) and jsonschema (the reference) give the same
    verdict on good payloads and on each kind of damage."""
    jsonschema = require("jsonschema", "the tests' reference validator")
    v = SyntheticVehicle("x500-01", fault_motor=1, fault_at_s=0.0)
    good: list[tuple[str, str, dict[str, Any]]] = []
    for t in (0.0, 0.3, 0.6, 0.9, 1.2, 1.5):
        good += [("motor", f"companion/x500-01/motor/{i}", p) for i, p in v.motor_payloads(t)]
    good += [("status", "companion/x500-01/status", v.status_payload(1.0))]
    good += [
        (e["schema"].split(".")[1].split("/")[0], "companion/x500-01/event", e)
        for e in v.pending_events
    ]
    assert {k for k, _, _ in good} >= {"motor", "status", "event", "action", "judgement"}
    damage: list[Callable[[dict[str, Any]], object]] = [
        lambda p: p.pop("t"),
        lambda p: p.update(t="soon"),
        lambda p: p.update(time="yesterday"),
        lambda p: p.update(schema=p["schema"].replace("/1", "/9")),
        lambda p: p.update(vehicle="no/slashes"),
    ]
    for kind, topic, p in good:
        ref = jsonschema.Draft202012Validator(
            json.loads((ROOT / f"docs/schemas/{kind}.schema.json").read_text())
        )
        assert ref.is_valid(p)
        assert isinstance(check(topic, body(p)), Message)
        for hurt in damage:
            bad = json.loads(json.dumps(p))
            hurt(bad)
            assert not ref.is_valid(bad)
            assert isinstance(check(topic, body(bad)), Rejection), (kind, bad)


@pytest.mark.parametrize(
    ("topic", "payload", "reason"),
    [
        ("companion/x500-01/status", b"{not json", "json"),
        ("companion/x500-01/status", b'{"t": NaN}', "json"),
        ("companion/x500-01/online", b'"yes"', "schema"),
        ("companion/x500-01/status", b"[1, 2]", "schema"),
        ("companion/x500-01/telemetry", b"{}", "topic"),
        ("companion/x500-01/motor/x", b"{}", "topic"),
        ("other/x500-01/status", b"{}", "topic"),
        ("companion/x500-01/status", b" " * 300_000, "size"),
        ("companion/x500-01/status", b"\xff\xfe", "json"),
        ("companion/x500-01/event", b'{"schema": "companion.status/1"}', "schema"),
    ],
)
def test_bad_messages_are_counted_never_raised(topic: str, payload: bytes, reason: str) -> None:
    state = FleetState()
    state.handle("companion/x500-01/online", b"true")
    assert not state.handle(topic, payload)
    snap = state.snapshot()
    assert snap["rejections"] == {reason: 1}
    assert snap["last_rejections"]
    assert topic.rsplit("/", maxsplit=1)[-1] in snap["last_rejections"][0]
    json.dumps(snap, allow_nan=False)


def test_payload_on_another_vehicles_or_motors_topic_is_rejected() -> None:
    v = SyntheticVehicle("x500-01")
    (_, p0), (_, p1) = v.motor_payloads(0.0)[:2]
    state = FleetState()
    assert not state.handle("companion/x500-02/motor/0", body(p0))
    assert not state.handle("companion/x500-01/motor/0", body(p1))
    assert not state.handle("companion/x500-02/status", body(v.status_payload(0.0)))
    assert state.rejections == {"mismatch": 3}
    assert state.handle("companion/x500-01/motor/1", body(p1))


def test_online_stale_offline_and_the_last_known_status() -> None:
    clock = Clock()
    state = FleetState(clock=clock, stale_after_s=3.0)
    v = SyntheticVehicle("x500-01")
    feed_vehicle(state, v, clock, 0.0, 2.0)
    (s,) = state.snapshot()["vehicles"]
    assert s["link"] == "online"
    assert s["armed"] is True
    assert s["policy"] == "parachute"
    assert [m["state"] for m in s["motors"]] == ["ok"] * 4
    assert s["motors"][0]["rpm"] is not None
    assert s["motors"][0]["power_w"] > 0
    clock.now += 3.5  # no status for longer than stale_after_s
    assert state.snapshot()["vehicles"][0]["link"] == "stale"
    state.handle("companion/x500-01/online", b"false")  # the last will
    (s,) = state.snapshot()["vehicles"]
    assert s["link"] == "offline"
    assert s["status_time"] is not None, "the last known status stays"
    assert s["motors"]


def test_fault_alerts_once_and_duplicate_events_are_dropped() -> None:
    clock = Clock()
    state = FleetState(clock=clock)
    v = SyntheticVehicle("x500-01", fault_motor=2, fault_at_s=1.0)
    feed_vehicle(state, v, clock, 0.0, 0.9)
    assert state.alert_seq == 0
    feed_vehicle(state, v, clock, 1.0, 3.0)
    (s,) = state.snapshot()["vehicles"]
    assert [m["state"] for m in s["motors"]] == ["ok", "ok", "fault", "ok"]
    assert s["alarm"]
    assert s["latched_action"] == {"kind": "parachute", "acknowledged": True}
    detail = state.vehicle_detail("x500-01")
    assert detail is not None
    kinds = [(e["schema"], e.get("kind"), e.get("result")) for e in detail["events"]]
    assert ("companion.event/1", "warning", None) in kinds
    assert ("companion.event/1", "fault", None) in kinds
    assert ("companion.action/1", "parachute", "accepted") in kinds
    # fault + decided + accepted are critical; the warning and the judgement are not
    assert state.alert_seq == 3
    n = len(detail["events"])
    for e in detail["events"]:  # at-least-once delivery: the broker sends them again
        state.handle("companion/x500-01/event", body(e))
    assert len(state.vehicles["x500-01"].events) == n
    assert state.alert_seq == 3


def test_history_keeps_a_minute_and_restarts_with_the_vehicles_clock() -> None:
    clock = Clock()
    state = FleetState(clock=clock, history_s=60.0)
    v = SyntheticVehicle("x500-01")
    feed_vehicle(state, v, clock, 0.0, 75.0)
    detail = state.vehicle_detail("x500-01")
    assert detail is not None
    h = detail["history"]["0"]
    assert h["channels"] == [w.channel for w in default_watched()]
    ts = [t for t, _ in h["samples"]]
    assert ts[-1] == pytest.approx(75.0)
    assert ts[0] >= 15.0 - 1e-9
    assert len(ts) == 601
    later = state.vehicle_detail("x500-01", after_seq=detail["seq"])
    assert later is not None
    assert later["history"]["0"]["samples"] == []
    feed_vehicle(state, SyntheticVehicle("x500-01", seed=5), clock, 0.0, 1.0)  # restarted
    again = state.vehicle_detail("x500-01")
    assert again is not None
    assert again["history"]["0"]["samples"][0][0] == 0.0


def test_terminal_view_shows_fault_banner_bars_and_rejections() -> None:
    clock = Clock()
    state = FleetState(clock=clock)
    v = SyntheticVehicle("x500-01", fault_motor=2, fault_at_s=0.5)
    feed_vehicle(state, v, clock, 0.0, 2.0)
    state.handle("companion/x500-01/status", b"garbage")
    state.set_broker("mqtt://127.0.0.1:1", True)
    console = Console(record=True, width=200, color_system=None)
    console.print(render(state.snapshot()))
    text = console.export_text()
    assert "ALERT" in text
    assert "x500-01: FAULT motor 2; ACTION parachute (acknowledged)" in text
    assert "step P" in text  # one_step.power.50's header
    assert "|" in text
    assert "█" in text
    assert "1 rejected" in text
    assert "json" in text
    assert "ONLINE" in text
    assert "fault" in text
    state.set_broker("mqtt://127.0.0.1:1", False, "ConnectionRefusedError")
    console = Console(record=True, width=200, color_system=None)
    console.print(render(state.snapshot()))
    assert "UNREACHABLE: ConnectionRefusedError" in console.export_text()


def test_a_fault_between_payloads_reaches_its_line_and_the_landed_motors_say_so() -> None:
    """Issue 27, deliverable 5: the plots' history kept each 10 Hz payload's ``value`` (a
    sample of the interval), so a statistic that crossed its threshold only between payloads
    (the synthetic D2, confirmed at 1.03x) never reached the line; and after the parachute
    the stopped motors read ``starting``. The history now keeps the payload's ``max``, the
    terminal's bars too, and a stopped motor of a disarmed vehicle shows ``disarmed``."""
    from companion.sitl.fleet import FAULT_CHANNEL, FAULT_PEAK  # noqa: PLC0415

    clock = Clock()
    state = FleetState(clock=clock)
    v = SyntheticVehicle("x500-01", fault_motor=2, fault_at_s=1.0)
    feed_vehicle(state, v, clock, 0.0, 4.0)  # confirmed at about 1.8 s, still in the air
    detail = state.vehicle_detail("x500-01")
    assert detail is not None
    h = detail["history"]["2"]
    k = h["channels"].index(FAULT_CHANNEL)
    thr = h["thresholds"][k]
    sent = detail["motor_payloads"]["2"]["stats"][k]
    assert sent["value"] < thr < sent["max"]  # the sample under the line, the interval over
    top = max(values[k] for _, values in h["samples"] if values[k] is not None)
    assert top == pytest.approx(FAULT_PEAK * thr)
    (s,) = state.snapshot()["vehicles"]
    assert [m["shown"] for m in s["motors"]] == ["ok", "ok", "fault", "ok"]  # flying
    console = Console(record=True, width=240, color_system=None)
    console.print(render(state.snapshot()))
    assert f"{FAULT_PEAK:4.2f}" in console.export_text()  # motor 2's bar reads 1.03
    feed_vehicle(state, v, clock, 4.1, 7.0)  # under the parachute, then on the ground
    (s,) = state.snapshot()["vehicles"]
    assert s["armed"] is False
    assert [m["state"] for m in s["motors"]] == ["starting", "starting", "fault", "starting"]
    assert [m["shown"] for m in s["motors"]] == ["disarmed", "disarmed", "fault", "disarmed"]
    console = Console(record=True, width=240, color_system=None)
    console.print(render(state.snapshot()))
    text = console.export_text()
    rows = [ln for ln in text.splitlines() if re.match(r"│ +\d  ", ln)]
    assert [r.split()[2] for r in rows] == ["disarmed", "disarmed", "fault", "disarmed"], text
    # a stale vehicle state says nothing about the ground: the motors' own states show
    stale = json.loads(json.dumps(v.status_payload(7.0)))
    stale["vehicle_state"]["stale"] = True
    assert state.handle("companion/x500-01/status", body(stale))
    (s,) = state.snapshot()["vehicles"]
    assert [m["shown"] for m in s["motors"]] == ["starting", "starting", "fault", "starting"]


def test_event_times_read_as_a_clock_or_as_flight_seconds() -> None:
    # A live vehicle stamps events with Unix time, the demo and a replay with the flight's own
    # seconds: each is shown the way a person reads it, never as 1797517928.89.
    assert event_clock(1_797_517_928.894) == "14:32:08.89"
    assert event_clock(15.127) == "15.13 s"
    assert event_clock(None) == "-"
    assert event_clock("soon") == "-"
    assert event_clock(True) == "-"


def test_the_motor_table_fits_the_terminal() -> None:
    # eight statistics as 16-wide bars need about 230 columns: narrower, the bars narrow, and
    # in a small terminal one column names each motor's closest statistic; nothing is cut
    assert channel_label("one_step.power.150") == "step P\n1.5s"
    assert channel_label("load.torque.10") == "load Q\n0.1s"
    assert channel_label("thermal.temperature.50") == "ESC T\n0.5s"
    assert channel_label("custom") == "custom"
    clock = Clock()
    state = FleetState(clock=clock)
    feed_vehicle(
        state, SyntheticVehicle("x500-01", fault_motor=2, fault_at_s=5.0), clock, 0.0, 0.45
    )
    for width in (80, 120, 170, 240):
        console = Console(record=True, width=width, color_system=None)
        console.print(render(state.snapshot()))
        text = console.export_text()
        assert "…" not in text, (width, text)
        rows = [ln for ln in text.splitlines() if ln.startswith("│     2  ok")]
        assert len(rows) == 1, (width, text)
        assert "|" in rows[0]
        assert "0." in rows[0]
        assert ("closest statistic" in text) == (width < 140), width


def test_big_fleet_gets_one_line_per_vehicle() -> None:
    clock = Clock()
    state = FleetState(clock=clock)
    for i in range(5):
        feed_vehicle(state, SyntheticVehicle(f"x500-{i:02d}", seed=i), clock, 0.0, 0.5)
    console = Console(record=True, width=200, color_system=None)
    console.print(render(state.snapshot()))
    text = console.export_text()
    assert all(f"x500-{i:02d}" in text for i in range(5))
    assert "0:ok 1:ok 2:ok 3:ok" in text


def test_web_addresses_and_the_password_rule() -> None:
    assert parse_address("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_address(":9000") == ("127.0.0.1", 9000)
    assert parse_address("[::1]:80") == ("::1", 80)
    for bad in ("8080", "host:", "host:99999", "host:x"):
        with pytest.raises(MonitorError, match="--web"):
            parse_address(bad)
    assert is_loopback("localhost")
    assert is_loopback("127.0.0.2")
    assert is_loopback("::1")
    assert not is_loopback("0.0.0.0")
    assert not is_loopback("192.0.2.1")
    assert not is_loopback("gs")
    with pytest.raises(MonitorError, match="refuses to start without"):
        WebServer(FleetState(), host="0.0.0.0", port=8080, password=None)
    WebServer(FleetState(), host="0.0.0.0", port=8080, password="pw")  # allowed, not started


def test_an_overloaded_service_shows_as_not_monitoring_and_clears() -> None:
    """Issue 29: the service behind its bus reports ``not_monitoring: overloaded`` in its
    status; the ground station shows the blind spell on the vehicle, and no longer once the
    status says it is over."""
    clock = Clock()
    state = FleetState(clock=clock)
    v = SyntheticVehicle("x500-02")
    feed_vehicle(state, v, clock, 0.0, 1.0)
    status = {**v.status_payload(1.0), "not_monitoring": "overloaded"}
    assert state.handle("companion/x500-02/status", body(status))
    summary = state.snapshot()["vehicles"][0]
    assert summary["not_monitoring"] == "overloaded"
    console = Console(record=True, width=200, color_system=None)
    console.print(render(state.snapshot()))
    assert "NOT MONITORING: overloaded" in console.export_text()
    assert state.handle("companion/x500-02/status", body(v.status_payload(1.5)))
    assert state.snapshot()["vehicles"][0]["not_monitoring"] is None
