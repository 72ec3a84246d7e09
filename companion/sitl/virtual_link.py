"""The MAVLink side of a virtual-time flight: the mock PX4 and the companion's end of the link,
byte for byte, with no socket and no thread (the fault-injection campaign,
:mod:`companion.campaign`).

    MockPx4 (its encoders, its Commander) --datagrams--> SourceGuard (the service's gate)
        --the vehicle's frames--> pymavlink parser --> StateTracker --> VehicleState
    Action --COMMAND_LONG--> MockPx4.receive --COMMAND_ACK--> (the same way back) --> result

What the live link does through MAVSDK (:class:`~companion.io.mavlink.link.VehicleLink`) is
done here with the same parts below MAVSDK: the gate that decides which sender is the vehicle
(:class:`~companion.io.mavlink.gate.SourceGuard`), the tracker that makes the vehicle state
(:func:`~companion.io.mavlink.state.track_message`), the MAV_CMD of each action
(:data:`companion.kinds.ACTION_COMMANDS`) and the MAV_RESULT's meaning
(:func:`~companion.io.mavlink.commands.mav_result`). MAVSDK itself (its reconnects, its
timeouts) is tested against the mock PX4 over loopback UDP in tests/test_mavlink.py.

Failure modes: :meth:`down` (the link is gone both ways: the vehicle state goes stale, a
command gets no answer), :meth:`inject` (a datagram from anyone: a spoofer, garbage).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mav2

from companion.io.mavlink.commands import mav_result
from companion.io.mavlink.gate import Address, GateEvent, SourceGuard
from companion.io.mavlink.state import EMIT_EVERY_S, StateTracker, track_message
from companion.kinds import ACTION_COMMANDS, PARACHUTE_ACTION_RELEASE
from companion.sitl.mock_px4 import MockPx4, MockVehicleState
from companion.telemetry import VehicleState

VEHICLE_ADDRESS: Address = ("127.0.0.1", 14550)
"""Where the vehicle's datagrams come from (mavlink-router's port on the Pi)."""
COMPANION_ID = (1, 191)
"""The companion's MAVLink system and component id (MAV_COMP_ID_ONBOARD_COMPUTER)."""
_TERMINATE = 1.0


@dataclass
class LinkCounts:
    """What crossed the virtual link."""

    datagrams: int = 0
    commands: int = 0
    acks: int = 0
    lost: int = 0
    """Datagrams lost while the link was down (both ways)."""
    events: list[GateEvent] = field(default_factory=list)


class VirtualLink:
    """The mock PX4 and the companion's gate and tracker on one virtual clock.

    Args:
        state: t -> what the flight controller reports (its :class:`MockVehicleState`).
        clock: the virtual clock (s), also the mock PX4's.
        system_id: the vehicle's MAVLink system id.
        rate_hz: the mock's position stream rate.
    """

    def __init__(
        self,
        state: Callable[[float], MockVehicleState],
        clock: Callable[[], float],
        *,
        system_id: int = 1,
        rate_hz: float = 10.0,
    ) -> None:
        self.clock = clock
        self.counts = LinkCounts()
        self.guard = SourceGuard(system_id=system_id, on_event=self.counts.events.append)
        self.tracker = StateTracker()
        self._parser = mav2.MAVLink(None)
        self._parser.robust_parsing = True
        self._out = mav2.MAVLink(None, srcSystem=COMPANION_ID[0], srcComponent=COMPANION_ID[1])
        self.px4 = MockPx4(1, system_id=system_id, rate_hz=rate_hz, state_source=state,
                           clock=clock)  # fmt: skip
        self.px4.wire(self._from_px4)
        self._down: list[tuple[float, float]] = []
        self._emitted = -math.inf
        self._acks: list[tuple[int, int]] = []

    # -- the vehicle's side ----------------------------------------------------------------

    def _from_px4(self, data: bytes) -> None:
        self.inject(VEHICLE_ADDRESS, data)

    def inject(self, addr: Address, data: bytes) -> None:
        """One datagram reaching the companion's MAVLink port from ``addr``."""
        now = self.clock()
        if self.is_down(now):
            self.counts.lost += 1
            return
        self.counts.datagrams += 1
        for msg in self._parser.parse_buffer(self.guard.datagram(now, addr, data)) or []:
            if msg.get_type() == "COMMAND_ACK":
                self._acks.append((msg.command, msg.result))
            else:
                track_message(self.tracker, now, msg)

    def down(self, at: float, until: float = math.inf) -> None:
        """The link is gone during ``[at, until)``: nothing arrives, nothing is answered."""
        self._down.append((at, until))

    def is_down(self, t: float) -> bool:
        return any(a <= t < b for a, b in self._down)

    def poll(self) -> VehicleState | None:
        """The flight controller's periodic messages due now, through the gate; the vehicle
        state when it changed (None otherwise), as the live link's ``on_state``."""
        now = self.clock()
        if not self.is_down(now):
            self.px4.step(self.px4.now())
        force = now - self._emitted >= EMIT_EVERY_S - 1e-9 and now - self.tracker.rx_t < 3.0
        state = self.tracker.snapshot(now, force=force)
        if state is not None:
            self._emitted = now
        return state

    # -- the companion's side --------------------------------------------------------------

    def command(self, kind: str) -> tuple[str, str] | None:
        """Send one attempt of ``kind`` as the live link does (land and terminate to the
        autopilot, the parachute to its component); the (result, detail) of the ack that
        came back, None when none did (the link is down: the stage's ack timeout decides)."""
        self.counts.commands += 1
        if self.is_down(self.clock()):
            self.counts.lost += 1
            return None
        command = ACTION_COMMANDS[kind]
        param1 = {"terminate": _TERMINATE, "parachute": float(PARACHUTE_ACTION_RELEASE)}.get(
            kind, 0.0
        )
        component = self.guard.parachute_component_id if kind == "parachute" else 1
        msg = self._out.command_long_encode(
            self.guard.system_id, component, command, 0, param1, 0, 0, 0, 0, 0, 0
        )
        self._acks.clear()
        self.px4.receive(msg.pack(self._out))
        for cmd, result in self._acks:
            if cmd == command:
                self.counts.acks += 1
                return mav_result(result)
        return None
