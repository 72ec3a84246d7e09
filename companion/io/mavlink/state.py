"""The vehicle state assembled field by field from MAVSDK's telemetry streams (no I/O).

Each stream (HEARTBEAT's armed flag and mode, EXTENDED_SYS_STATE, GLOBAL_POSITION_INT,
POSITION_TARGET_LOCAL_NED's vertical speed set-point) arrives
on its own; :class:`StateTracker` keeps the newest of each with when it came, and makes the
:class:`~companion.telemetry.VehicleState` the response stage sees: stamped with the newest
arrival, height and vertical speed NaN once older than :data:`POSITION_STALE_S`.
"""

from __future__ import annotations

import json
import math
from typing import Any

from companion.telemetry import VehicleState

#: MAVSDK LandedState names that mean "in the air" (taking off and landing included).
IN_AIR_STATES = ("IN_AIR", "TAKING_OFF", "LANDING")
#: MAVLink's MAV_LANDED_STATE by value (0..4: UNDEFINED, ON_GROUND, IN_AIR, TAKEOFF,
#: LANDING), under MAVSDK's LandedState names.
LANDED_STATE_NAMES = ("UNKNOWN", "ON_GROUND", "IN_AIR", "TAKING_OFF", "LANDING")
#: Height and vertical speed older than this (s) are reported as NaN (unknown).
POSITION_STALE_S = 1.0
#: The link hands the state over at least this often (s), changed or not, so that its stamp
#: says the link is alive (the response stage judges a state older than ``stale_state_s``).
EMIT_EVERY_S = 0.2

#: MAVSDK's flight-mode names -> PX4 custom_mode (main mode << 16 | sub mode << 24).
PX4_MODES: dict[str, int] = {
    "MANUAL": 1 << 16,
    "ALTCTL": 2 << 16,
    "POSCTL": 3 << 16,
    "READY": (4 << 16) | (1 << 24),
    "TAKEOFF": (4 << 16) | (2 << 24),
    "HOLD": (4 << 16) | (3 << 24),
    "MISSION": (4 << 16) | (4 << 24),
    "RETURN_TO_LAUNCH": (4 << 16) | (5 << 24),
    "LAND": (4 << 16) | (6 << 24),
    "ACRO": 5 << 16,
    "OFFBOARD": 6 << 16,
    "STABILIZED": 7 << 16,
}
_MODE_NAMES = {v: k for k, v in PX4_MODES.items()}
_ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED
_AUTOPILOT_INVALID = 8  # MAV_AUTOPILOT_INVALID: a component that is no flight controller


def landed_in_air(landed: str | int) -> bool:
    """Whether the flight controller's landed state says the vehicle is in the air: in air,
    taking off or landing, as a MAVSDK LandedState name or a MAVLink MAV_LANDED_STATE value
    (EXTENDED_SYS_STATE's). Unknown (``UNKNOWN``, MAVLink's 0, anything else) is not in the
    air: the response stage's ``landed`` interlock then holds, as it must for a vehicle that
    may be on the ground.

    The one rule for the service's vehicle state, a tlog's and the virtual-time demo's.
    """
    if isinstance(landed, int):
        n = len(LANDED_STATE_NAMES)
        landed = LANDED_STATE_NAMES[landed] if 0 <= landed < n else "UNKNOWN"
    return landed in IN_AIR_STATES


class StateTracker:
    """The newest value of every field; all times on the caller's monotonic clock (s)."""

    def __init__(self, *, use_distance_sensor: bool = False) -> None:
        self._use_distance = use_distance_sensor
        self.rx_t = -math.inf  # newest message of any stream
        self._armed = False
        self._landed = ""
        self._mode = ""
        self._height = math.nan
        self._height_t = -math.inf
        self._vz_up = math.nan
        self._vz_t = -math.inf
        self._distance = math.nan
        self._distance_t = -math.inf
        self._vz_cmd_up = math.nan
        self._vz_cmd_t = -math.inf
        self._last: VehicleState | None = None

    def touch(self, now: float) -> None:
        self.rx_t = now

    def armed(self, now: float, armed: bool) -> None:
        self.rx_t, self._armed = now, armed

    def landed(self, now: float, name: str) -> None:
        self.rx_t, self._landed = now, name

    def mode(self, now: float, name: str) -> None:
        self.rx_t, self._mode = now, ("" if name == "UNKNOWN" else name)

    def position(self, now: float, relative_altitude_m: float) -> None:
        self.rx_t = self._height_t = now
        self._height = relative_altitude_m

    def velocity(self, now: float, down_m_s: float) -> None:
        self.rx_t = self._vz_t = now
        self._vz_up = -down_m_s

    def commanded(self, now: float, down_m_s: float) -> None:
        """The flight controller's vertical speed set-point (NED down, m/s; NaN: it sets no
        velocity). A silent ESC acts only on a descent beyond it (docs/response.md)."""
        self.rx_t = self._vz_cmd_t = now
        self._vz_cmd_up = -down_m_s if math.isfinite(down_m_s) else math.nan

    def distance(self, now: float, current_m: float, min_m: float, max_m: float) -> None:
        """A DISTANCE_SENSOR reading; used only within the sensor's own range."""
        self.rx_t = now
        if math.isfinite(current_m) and min_m <= current_m <= max_m:
            self._distance, self._distance_t = current_m, now

    def snapshot(self, now: float, *, force: bool = False) -> VehicleState | None:
        """The state now; None when it equals the last one returned (unless ``force``)."""
        height, source = math.nan, ""
        if self._use_distance and now - self._distance_t <= POSITION_STALE_S:
            height, source = self._distance, "distance_sensor"
        elif now - self._height_t <= POSITION_STALE_S:
            height, source = self._height, "home"
        vz = self._vz_up if now - self._vz_t <= POSITION_STALE_S else math.nan
        vz_cmd = self._vz_cmd_up if now - self._vz_cmd_t <= POSITION_STALE_S else math.nan
        state = VehicleState(
            t=self.rx_t,
            armed=self._armed,
            in_air=landed_in_air(self._landed),
            height_m=height,
            vertical_speed_m_s=vz,
            mode=self._mode,
            height_source=source,
            commanded_vertical_speed_m_s=vz_cmd,
        )
        if not force and self._last is not None and same_state(self._last, state):
            return None
        self._last = state
        return state


POSITION_TARGET_VZ_IGNORED = 0x20
"""POSITION_TARGET_TYPEMASK bit 5 (VZ_IGNORE): the set-point's vz is not meant."""


def target_vz_down(message: Any) -> float:
    """The vertical speed set-point (NED down, m/s) of a POSITION_TARGET_LOCAL_NED as MAVSDK's
    mavlink_direct hands it over (``fields_json``); NaN when the set-point ignores vz, or the
    message cannot be read (counted by nobody: the state then says "command unknown", which
    blocks the silent-ESC rule, the safe side)."""
    try:
        fields = json.loads(getattr(message, "fields_json", "") or "{}")
        if int(fields.get("type_mask", 0)) & POSITION_TARGET_VZ_IGNORED:
            return math.nan
        vz = float(fields["vz"])
    except (ValueError, TypeError, KeyError, AttributeError):
        return math.nan
    return vz if math.isfinite(vz) else math.nan


def same_state(a: VehicleState, b: VehicleState) -> bool:
    """Equal apart from the stamp (NaN equal to NaN)."""

    def eq(x: float, y: float) -> bool:
        return x == y or (math.isnan(x) and math.isnan(y))

    return (
        a.armed == b.armed
        and a.in_air == b.in_air
        and a.mode == b.mode
        and a.height_source == b.height_source
        and eq(a.height_m, b.height_m)
        and eq(a.vertical_speed_m_s, b.vertical_speed_m_s)
        and eq(a.commanded_vertical_speed_m_s, b.commanded_vertical_speed_m_s)
    )


def track_message(tracker: StateTracker, now: float, msg: Any) -> None:
    """Feed one raw MAVLink message of the vehicle (a pymavlink message object, already
    through the source gate) to ``tracker``: what MAVSDK's telemetry streams hand the live
    link, here for the virtual-time link of the fault-injection campaign. Other messages
    (and other components' heartbeats) are ignored."""
    kind = msg.get_type()
    if kind == "HEARTBEAT":
        if msg.autopilot == _AUTOPILOT_INVALID:
            return
        tracker.armed(now, bool(msg.base_mode & _ARMED_FLAG))
        tracker.mode(now, _MODE_NAMES.get(msg.custom_mode, "UNKNOWN"))
    elif kind == "EXTENDED_SYS_STATE":
        n = len(LANDED_STATE_NAMES)
        tracker.landed(now, LANDED_STATE_NAMES[msg.landed_state] if msg.landed_state < n else "")
    elif kind == "GLOBAL_POSITION_INT":
        tracker.position(now, msg.relative_alt / 1000.0)
        tracker.velocity(now, msg.vz / 100.0)
    elif kind == "POSITION_TARGET_LOCAL_NED":
        vz = float(msg.vz)
        ignored = msg.type_mask & POSITION_TARGET_VZ_IGNORED or not math.isfinite(vz)
        tracker.commanded(now, math.nan if ignored else vz)
