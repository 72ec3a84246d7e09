"""Only the configured flight controller is the vehicle (issue 27, finding 3).

The real MAVSDK (through VehicleLink and its source gate) connected to the mock PX4 over
loopback UDP, and a rogue pymavlink sender on another loopback UDP port with the vehicle's
system and component id; plus the gate's pure rules (:class:`SourceGuard`, the frame
splitter) on their own, deterministic and on an injected clock, so a fault-injection campaign
can reuse them. Every network wait is a poll with a deadline under a hard asyncio timeout.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mav2
from test_mavlink import Recorder, flying, free_port, make_link, mock_px4, run, running, wait_for

from companion.config.airframe import X500_V1
from companion.config.response import ResponseSettings
from companion.core.assemble import build_stage
from companion.detect.assessment import Event
from companion.io.mavlink.gate import GateEvent, SourceGuard, gate_addresses, split_frames
from companion.respond.stage import Action

FALL_CM_S = 1500  # GLOBAL_POSITION_INT vz, NED: 15 m/s down


def _heartbeat(mav: mav2.MAVLink, *, armed: bool = False, autopilot: int = 12) -> bytes:
    base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
        mav2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    )
    msg = mav.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, autopilot, base, 3 << 16, 3)
    return bytes(msg.pack(mav))


def _falling(mav: mav2.MAVLink) -> bytes:
    msg = mav.global_position_int_encode(0, 0, 0, 0, 12500, 0, 0, FALL_CM_S, 0)
    return bytes(msg.pack(mav))


def _on_ground(mav: mav2.MAVLink) -> bytes:
    return bytes(mav.extended_sys_state_encode(0, mav2.MAV_LANDED_STATE_ON_GROUND).pack(mav))


class Rogue:
    """A second sender with the vehicle's ids (system 1, component 1) on its own UDP port,
    sending "disarmed, on the ground" and/or "descending at 15 m/s" at 50 Hz until stopped."""

    def __init__(
        self, port: int, *, disarmed: bool, falling: bool, system_id: int = 1, max_s: float = 20.0
    ) -> None:
        self.port, self.disarmed, self.falling, self.max_s = port, disarmed, falling, max_s
        self.mav = mav2.MAVLink(None, srcSystem=system_id, srcComponent=1)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rogue", daemon=True)

    def _run(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            deadline = time.monotonic() + self.max_s  # bounded even if never stopped
            while not self._stop.is_set() and time.monotonic() < deadline:
                if self.disarmed:
                    s.sendto(_heartbeat(self.mav), ("127.0.0.1", self.port))
                    s.sendto(_on_ground(self.mav), ("127.0.0.1", self.port))
                if self.falling:
                    s.sendto(_falling(self.mav), ("127.0.0.1", self.port))
                self.sent += 1
                self._stop.wait(0.02)

    def __enter__(self) -> Rogue:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def _fault(t: float) -> Event:
    return Event(t, 2, "fault", signal="residuals.rpm.50", value=2.0, threshold=1.0)


# -- against the real MAVSDK ---------------------------------------------------------------
def test_rogue_disarmed_neither_changes_the_state_nor_blocks_a_response() -> None:
    """Finding 3: a sender on another UDP port with system id 1 saying "disarmed, on the
    ground" was merged into the vehicle state, and the response stage's `disarmed` and
    `landed` interlocks then blocked a needed termination. Now it is ignored and counted."""
    port = free_port()
    rec = Recorder()
    stage = build_stage(ResponseSettings(policy="terminate", spool_up_grace_s=0.0), X500_V1, 4)

    async def body() -> None:
        with mock_px4(port) as mock:
            flying(mock)
            link = make_link(port, rec)
            async with running(link):
                await wait_for(lambda: bool(rec.states) and rec.states[-1].armed, 10.0, "armed")
                n0 = len(rec.states)
                with Rogue(port, disarmed=True, falling=False) as rogue:
                    await wait_for(lambda: rogue.sent >= 50, 10.0, "the rogue's 1 s")
                    during = rec.states[n0:]
                    for s in rec.states:
                        stage.vehicle(s)
                    now = rec.states[-1].t
                    out = stage.events(now, [_fault(now)])
                actions = [o for o in out if isinstance(o, Action)]
                assert [a.kind for a in actions] == ["terminate"], out
                assert during, "no state while the rogue spoke"
                assert all(s.armed and s.in_air for s in during), "the rogue changed the state"
                stats = link.stats
                assert int(stats["rx_other_source"]) >= 50
                assert link.vehicle_source != ""

    run(body)


def test_rogue_descending_at_15_m_s_is_ignored_and_counted() -> None:
    """Finding 3: "descending at 15 m/s" from a second sender with the vehicle's ids became
    the vehicle's vertical speed (and armed the silent-motor-fall rule of finding 1)."""
    port = free_port()
    rec = Recorder()

    async def body() -> None:
        with mock_px4(port) as mock:
            flying(mock)  # climb -1.5 m/s: descending slowly
            link = make_link(port, rec)
            async with running(link):
                await wait_for(lambda: bool(rec.states) and rec.states[-1].armed, 10.0, "armed")
                n0 = len(rec.states)
                with Rogue(port, disarmed=False, falling=True) as rogue:
                    await wait_for(lambda: rogue.sent >= 50, 10.0, "the rogue's 1 s")
                during = rec.states[n0:]
                assert during
                speeds = [s.vertical_speed_m_s for s in during]
                speeds = [v for v in speeds if math.isfinite(v)]
                assert speeds
                assert min(speeds) > -2.0, min(speeds)
                assert int(link.stats["rx_other_source"]) >= 50

    run(body)


def test_garbage_datagrams_and_foreign_systems_are_counted() -> None:
    """Finding 3: random bytes and other system ids were ignored but not counted."""
    port = free_port()
    rec = Recorder()

    async def body() -> None:
        with mock_px4(port) as mock:
            flying(mock)
            link = make_link(port, rec)
            async with running(link):
                await wait_for(lambda: bool(rec.states) and rec.states[-1].armed, 10.0, "armed")
                n0 = len(rec.states)
                other = mav2.MAVLink(None, srcSystem=42, srcComponent=1)
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    for i in range(200):
                        s.sendto(os.urandom(1 + i % 200), ("127.0.0.1", port))
                    for _ in range(30):
                        s.sendto(_heartbeat(other, armed=False), ("127.0.0.1", port))
                await wait_for(
                    lambda: (
                        int(link.stats["rx_foreign_system"]) >= 30
                        and int(link.stats["rx_garbage"]) >= 190
                    ),
                    5.0,
                    "the counts",
                )
                await wait_for(lambda: len(rec.states) > n0 + 3, 5.0, "states after")
                assert all(s.armed for s in rec.states[n0:])
                assert (await link.command("terminate", timeout_s=2.0))[0] == "accepted"

    run(body)


def test_a_source_change_mid_flight_is_an_event_and_the_state_goes_stale() -> None:
    """Finding 3 (its remedy): the flight controller's messages start coming from another
    address (mavlink-router restarted, or someone else) while the old source is silent: an
    event, no state from the new source until it has spoken for source_confirm_s, then an
    event and fresh state."""
    port = free_port()
    rec = Recorder()
    events: list[GateEvent] = []

    async def body() -> None:
        link = make_link(port, rec, source_confirm_s=1.0, on_event=events.append)
        async with running(link):
            with mock_px4(port) as first:
                flying(first)
                await wait_for(lambda: link.connected and bool(rec.states), 10.0, "connection")
                old = link.vehicle_source
            with mock_px4(port) as second:  # a new socket: a new source port
                flying(second)
                second.set_state(relative_alt_m=20.0)
                await wait_for(lambda: len(events) >= 1, 10.0, "the change event")
                changed = events[0]
                assert (changed.kind, changed.previous) == ("vehicle_source_changed", old)
                assert changed.source != old
                # nothing of the new source reached the state while unconfirmed
                held = [s for s in rec.states if s.t > changed.t]
                assert all(abs(s.height_m - 20.0) > 0.5 for s in held)
                await wait_for(lambda: len(events) >= 2, 10.0, "the confirmation")
                confirmed = events[1]
                assert confirmed.kind == "vehicle_source_confirmed"
                assert confirmed.source == changed.source
                assert confirmed.t - changed.t >= 1.0
                stale_before = [s for s in rec.states if changed.t < s.t <= confirmed.t]
                assert stale_before == [], "a state stamped while the source was unconfirmed"
                await wait_for(
                    lambda: abs(rec.states[-1].height_m - 20.0) < 0.01, 10.0, "the new state"
                )
                assert link.vehicle_source == changed.source
                assert int(link.stats["source_changes"]) == 1

    run(body)


# -- the gate's rules, deterministic ----------------------------------------------------------
A = ("127.0.0.1", 40000)
B = ("127.0.0.1", 40001)


@pytest.fixture
def px4() -> mav2.MAVLink:
    mav: mav2.MAVLink = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav


def test_frames_split_and_garbage_flagged(px4: mav2.MAVLink) -> None:
    one, two = _heartbeat(px4, armed=True), _falling(px4)
    frames, garbage = split_frames(one + two)
    assert not garbage
    assert [(f.sysid, f.compid, f.msgid) for f in frames] == [(1, 1, 0), (1, 1, 33)]
    assert frames[0].autopilot == 12
    bad = bytearray(two)
    bad[-1] ^= 0xFF  # CRC broken
    frames, garbage = split_frames(one + bytes(bad))
    assert len(frames) == 1
    assert garbage
    assert split_frames(b"\xfd\xff" + os.urandom(8)) == ([], True)
    assert split_frames(b"") == ([], False)


def test_guard_learns_the_one_address_that_speaks_as_the_vehicle(px4: mav2.MAVLink) -> None:
    guard = SourceGuard(system_id=1, component_id=0, confirm_s=2.0)
    assert guard.datagram(0.0, A, _falling(px4)) == b""  # which component: not known yet
    gcs = mav2.MAVLink(None, srcSystem=1, srcComponent=190)
    assert guard.datagram(0.1, A, _heartbeat(gcs, autopilot=8)) == b""  # no autopilot
    hb = _heartbeat(px4)
    assert guard.datagram(0.2, A, hb) == b""  # the component now; the address not yet
    assert guard.component_id == 1
    assert guard.source is None
    assert guard.datagram(1.2, A, hb) == b""
    assert guard.datagram(2.2, A, hb) == hb  # alone for confirm_s, a HEARTBEAT among it
    assert guard.source == A
    assert guard.datagram(2.3, A, _heartbeat(gcs, autopilot=8)) == b""
    assert guard.stats["rx_foreign_component"] == 1
    assert guard.stats["rx_unconfirmed"] == 4  # 0.0, 0.1 (component unknown), 0.2, 1.2 s


def test_guard_two_addresses_from_the_start_neither_is_the_vehicle(px4: mav2.MAVLink) -> None:
    """A rogue that speaks before the flight controller must not become the vehicle by
    being first: while two addresses speak as the vehicle nothing is learned."""
    guard = SourceGuard(system_id=1, component_id=1, confirm_s=2.0)
    t = 0.0
    for _ in range(100):
        assert guard.datagram(t, B, _heartbeat(px4)) == b""  # the rogue, first
        assert guard.datagram(t + 0.05, A, _heartbeat(px4, armed=True)) == b""
        t += 0.1
    assert guard.source is None
    assert guard.stats["rx_other_source"] >= 190
    assert {A, B} <= guard.rogues
    for i in range(25):  # the rogue stops: A alone for 2 s is the vehicle
        guard.datagram(t + i * 0.1, A, _heartbeat(px4, armed=True))
    assert guard.source == A


def test_guard_pinned_source_never_changes(px4: mav2.MAVLink) -> None:
    events: list[GateEvent] = []
    guard = SourceGuard(system_id=1, component_id=1, source=A, on_event=events.append)
    for i in range(100):
        assert guard.datagram(10.0 + i, B, _heartbeat(px4)) == b""
    assert guard.stats["rx_other_source"] == 100
    assert events == []
    assert guard.source == A


def test_guard_a_new_source_while_the_old_speaks_is_refused(px4: mav2.MAVLink) -> None:
    events: list[GateEvent] = []
    guard = SourceGuard(system_id=1, component_id=1, confirm_s=2.0, on_event=events.append)
    _learned(guard, A, px4)
    t = 0.0
    for _ in range(100):  # both at 10 Hz for 10 s
        guard.datagram(t, A, _heartbeat(px4, armed=True))
        assert guard.datagram(t + 0.05, B, _heartbeat(px4)) == b""
        t += 0.1
    assert guard.source == A
    assert events == []
    assert guard.stats["rx_other_source"] == 100
    assert B in guard.rogues


def _learned(guard: SourceGuard, addr: tuple[str, int], px4: mav2.MAVLink) -> None:
    """``addr`` speaks alone from t = -2 s to 0 s: the vehicle from t = 0."""
    for i in range(21):
        guard.datagram(-2.0 + i / 10, addr, _heartbeat(px4))
    assert guard.source == addr


def test_guard_a_change_is_confirmed_only_after_confirm_s(px4: mav2.MAVLink) -> None:
    events: list[GateEvent] = []
    guard = SourceGuard(system_id=1, component_id=1, confirm_s=2.0, on_event=events.append)
    _learned(guard, A, px4)
    assert guard.datagram(1.0, B, _heartbeat(px4)) == b""  # A silent 1 s only: a rogue
    assert events == []
    forwarded = []
    for i in range(40):  # A silent from 0 s; B at 10 Hz from 2.5 s
        forwarded.append(guard.datagram(2.5 + i / 10, B, _heartbeat(px4)) != b"")
    assert [e.kind for e in events] == ["vehicle_source_changed", "vehicle_source_confirmed"]
    assert events[0].t == 2.5
    assert events[1].t == pytest.approx(4.5)
    assert forwarded.index(True) == 20
    assert all(forwarded[20:])
    assert guard.source == B
    assert guard.stats["source_changes"] == 1
    assert guard.datagram(7.0, A, _heartbeat(px4)) == b""  # the old one is now the stranger


def test_guard_a_rogue_that_spoke_all_along_waits_confirm_s_after_the_silence(
    px4: mav2.MAVLink,
) -> None:
    """Refused frames before the change do not count towards the newcomer's confirm_s."""
    events: list[GateEvent] = []
    guard = SourceGuard(system_id=1, component_id=1, confirm_s=2.0, on_event=events.append)
    _learned(guard, A, px4)
    for i in range(45):  # A at 10 Hz for 1 s, B throughout; then A is silent
        t = i / 10
        if t < 1.0:
            guard.datagram(t, A, _heartbeat(px4))
        guard.datagram(t + 0.05, B, _heartbeat(px4))
    (changed,) = events  # at 2.95 s (A silent 2 s); not confirmed by 4.45 s
    assert changed.kind == "vehicle_source_changed"
    assert guard.source == A
    assert guard.datagram(4.9, B, _heartbeat(px4)) == b""
    assert guard.datagram(5.0, B, _heartbeat(px4)) != b""
    assert [e.kind for e in events][-1] == "vehicle_source_confirmed"


def test_guard_the_old_source_back_cancels_the_change(px4: mav2.MAVLink) -> None:
    events: list[GateEvent] = []
    guard = SourceGuard(system_id=1, component_id=1, confirm_s=2.0, on_event=events.append)
    _learned(guard, A, px4)
    assert guard.datagram(3.0, B, _heartbeat(px4)) == b""
    assert guard.datagram(3.5, A, _heartbeat(px4)) != b""  # back: still the vehicle
    assert guard.datagram(5.0, B, _heartbeat(px4)) == b""  # A silent 1.5 s only
    assert guard.source == A
    assert [e.kind for e in events] == ["vehicle_source_changed"]


def test_gate_addresses_by_scheme() -> None:
    assert gate_addresses("udpin://127.0.0.1:14540", "") == (("127.0.0.1", 14540), None)
    assert gate_addresses("udpin://0.0.0.0:14540", "127.0.0.1:5000") == (
        ("0.0.0.0", 14540),
        ("127.0.0.1", 5000),
    )
    assert gate_addresses("udpout://127.0.0.1:14580", "") == (None, ("127.0.0.1", 14580))
    assert gate_addresses("serial:///dev/ttyAMA0:921600", "") == (None, None)
    with pytest.raises(ValueError, match="numeric"):
        gate_addresses("udpin://127.0.0.1:14540", "px4.local:5000")


def test_a_source_event_reaches_the_log_mqtt_and_the_pilot() -> None:
    """The session carries the gate's event like a detector event: an MQTT event payload
    (severity warning) and a STATUSTEXT; it is no trigger, so the stage acts on nothing."""
    from companion.core import payloads  # noqa: PLC0415 (only this test needs them)
    from companion.core.session import Session  # noqa: PLC0415
    from companion.detect.stream import Pipeline  # noqa: PLC0415

    published: list[dict[str, object]] = []
    texts: list[tuple[str, str]] = []
    stage = build_stage(ResponseSettings(policy="terminate"), X500_V1, 4)
    core = Session(
        Pipeline.from_files(),
        stage,
        publish_event=published.append,
        statustext=lambda text, sev: texts.append((text, sev)),
        event_payload=lambda e: payloads.event(e, vehicle="x500-01"),
        logger=None,
    )
    core.link_event(
        Event(3.0, -1, "vehicle_source_changed", signal="127.0.0.1:2 (was 127.0.0.1:1)")
    )
    (p,) = published
    assert (p["kind"], p["severity"], p["motor"]) == ("vehicle_source_changed", "warning", None)
    assert texts == [(str(p["message"]), "warning")]
    assert "127.0.0.1:2 (was 127.0.0.1:1)" in str(p["message"])
    assert core.tick(3.1) == []
