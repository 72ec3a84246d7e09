"""A PX4-like MAVLink 2 peer on loopback UDP, for the tests and the SITL demo.

It plays the flight controller (component 1) and, optionally, a MAVLink parachute
(component 161) of one system: it streams HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE,
GLOBAL_POSITION_INT, ALTITUDE, ATTITUDE and, once requested, ACTUATOR_OUTPUT_STATUS; it answers
COMMAND_LONG / COMMAND_INT with COMMAND_ACK, PARAM_REQUEST_READ / _LIST with PARAM_VALUE, and it
records STATUSTEXT. docs/mavlink.md lists what is and is not like PX4.

It uses pymavlink's generated MAVLink 2 ``common`` dialect directly over its own socket rather
than ``mavutil``: mavutil's dialect is a process-wide global chosen by the ``MAVLINK20``
environment variable, which other code in the same process (replay, tests) may set otherwise.

The vehicle state is plain settable attributes (``armed``, ``landed_state`` / ``in_air``,
``relative_alt_m``, ``climb_m_s``, ``mode``), or a ``state_source`` callback that the
closed-loop vehicle can supply; everything runs in one bounded background thread.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from types import TracebackType
from typing import Any

from pymavlink.dialects.v20 import common as mav2

from companion.io.mavlink.state import PX4_MODES

#: PX4's defaults of the parameters the companion reads (PX4 v1.14-v1.16 parameter reference).
#: Python ints are sent as MAV_PARAM_TYPE_INT32 (PX4's byte-wise encoding), floats as REAL32.
PX4_DEFAULT_PARAMS: dict[str, float] = {
    "CBRK_FLIGHTTERM": 121212,
    "COM_PARACHUTE": 0,
    "FD_FAIL_P": 60,
    "FD_FAIL_R": 60,
    "FD_EXT_ATS_EN": 0,
    "MAV_SYS_ID": 1,
    "NAV_DLL_ACT": 0,
}

#: Messages this mock can send when asked by MAV_CMD_REQUEST_MESSAGE.
_REQUESTABLE = (
    mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    mav2.MAVLINK_MSG_ID_HOME_POSITION,
    mav2.MAVLINK_MSG_ID_HEARTBEAT,
)

_AUTOPILOT = 1  # MAV_COMP_ID_AUTOPILOT1
_PARACHUTE = mav2.MAV_COMP_ID_PARACHUTE  # 161
_HOME_LAT_E7 = 473977420  # PX4 SITL's default home (Zurich)
_HOME_LON_E7 = 85455940
_HOME_AMSL_MM = 488_000


@dataclass(frozen=True, slots=True)
class MockVehicleState:
    """What the mock reports; the closed-loop vehicle can return one per tick.

    Attributes:
        armed: HEARTBEAT base_mode SAFETY_ARMED.
        landed_state: MAV_LANDED_STATE (1 on ground, 2 in air, 3 taking off, 4 landing).
        relative_alt_m: m above home (GLOBAL_POSITION_INT relative_alt).
        climb_m_s: m/s, positive up (sent as NED vz = -climb).
        commanded_climb_m_s: m/s, positive up: the vertical speed set-point, sent as
            POSITION_TARGET_LOCAL_NED (NaN: not sent, as when no velocity is controlled).
        mode: a MAVSDK flight-mode name, a key of :data:`PX4_MODES`.
    """

    armed: bool = False
    landed_state: int = mav2.MAV_LANDED_STATE_ON_GROUND
    relative_alt_m: float = 0.0
    climb_m_s: float = 0.0
    mode: str = "POSCTL"
    commanded_climb_m_s: float = math.nan


class MockPx4:
    """A PX4-like MAVLink 2 peer sending to ``host:port`` (where MAVSDK listens, ``udpin``).

    Args:
        port: UDP port of the companion (MAVSDK's ``udpin://host:port``).
        host: loopback address (tests use 127.0.0.1 only).
        system_id: the vehicle's MAVLink system id.
        params: PARAM_VALUE answers, merged over :data:`PX4_DEFAULT_PARAMS` (ints are INT32).
        command_results: MAV_CMD id -> MAV_RESULT sent in the COMMAND_ACK (default accepted;
            DO_FLIGHTTERMINATION while disarmed is denied first, as PX4's Commander does).
        throttle: t (s since start) -> the raw ACTUATOR_OUTPUT_STATUS values (default 4 x 0).
        rate_hz: state stream rate (GLOBAL_POSITION_INT, ALTITUDE, ATTITUDE).
        parachute: also play a MAVLink parachute (component 161: its HEARTBEAT and the acks of
            commands addressed to it). Without it nothing answers DO_PARACHUTE to 161.
        state_source: t -> :class:`MockVehicleState`, called every tick when given; the
            attribute setters are then overridden by it.
        clock: the monotonic clock its stamps count from (a virtual one drives :meth:`step`
            and :meth:`receive` itself, with no thread and no socket of its own).
    """

    def __init__(
        self,
        port: int,
        *,
        host: str = "127.0.0.1",
        system_id: int = 1,
        params: Mapping[str, float] | None = None,
        command_results: Mapping[int, int] | None = None,
        throttle: Callable[[float], Sequence[float]] | None = None,
        rate_hz: float = 50.0,
        parachute: bool = True,
        state_source: Callable[[float], MockVehicleState] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0 < port < 65536:
            raise ValueError(f"mock PX4: port {port} is not a UDP port")
        if not 0.5 <= rate_hz <= 1000.0:
            raise ValueError(f"mock PX4: rate_hz {rate_hz} is outside [0.5, 1000]")
        self._target = (host, port)
        self._system_id = system_id
        self._params: dict[str, float] = {**PX4_DEFAULT_PARAMS, **(params or {})}
        self._command_results = dict(command_results or {})
        self._throttle = throttle
        self._period = 1.0 / rate_hz
        self._parachute = parachute
        self._state_source = state_source
        self._state = MockVehicleState()
        self._lock = threading.Lock()
        self._paused = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._out: Callable[[bytes], None] | None = None
        self._mav = mav2.MAVLink(None, srcSystem=system_id, srcComponent=_AUTOPILOT)
        self._chute = mav2.MAVLink(None, srcSystem=system_id, srcComponent=_PARACHUTE)
        self._mav_in = mav2.MAVLink(None)
        self._mav_in.robust_parsing = True  # garbage is skipped, never raised
        self._clock = clock
        self._t0 = clock()
        self._due: dict[str, float] = {"hb": 0.0, "state": 0.0, "ext": 0.0, "out": 0.0}
        #: (t, command, params, result sent), t in s since start.
        self.commands: list[tuple[float, int, tuple[float, ...], int]] = []
        #: (severity, text) as received (one entry per STATUSTEXT chunk).
        self.statustexts: list[tuple[int, str]] = []
        #: message id -> interval in s requested by SET_MESSAGE_INTERVAL (0: PX4's default).
        self.message_intervals: dict[int, float] = {}
        #: ACTUATOR_OUTPUT_STATUS messages sent, and datagrams received that held no message.
        self.outputs_sent = 0
        self.rx_garbage = 0

    # -- state, settable from any thread -------------------------------------------------
    @property
    def state(self) -> MockVehicleState:
        with self._lock:
            return self._state

    def set_state(self, **changes: Any) -> None:
        """Change several fields of the reported state at once (names of MockVehicleState)."""
        with self._lock:
            self._state = replace(self._state, **changes)

    @property
    def armed(self) -> bool:
        return self.state.armed

    @armed.setter
    def armed(self, value: bool) -> None:
        self.set_state(armed=value)

    @property
    def in_air(self) -> bool:
        return self.state.landed_state in (
            mav2.MAV_LANDED_STATE_IN_AIR,
            mav2.MAV_LANDED_STATE_TAKEOFF,
            mav2.MAV_LANDED_STATE_LANDING,
        )

    @in_air.setter
    def in_air(self, value: bool) -> None:
        self.set_state(
            landed_state=mav2.MAV_LANDED_STATE_IN_AIR if value else mav2.MAV_LANDED_STATE_ON_GROUND
        )

    @property
    def relative_alt_m(self) -> float:
        return self.state.relative_alt_m

    @relative_alt_m.setter
    def relative_alt_m(self, value: float) -> None:
        self.set_state(relative_alt_m=value)

    @property
    def climb_m_s(self) -> float:
        return self.state.climb_m_s

    @climb_m_s.setter
    def climb_m_s(self, value: float) -> None:
        self.set_state(climb_m_s=value)

    @property
    def mode(self) -> str:
        return self.state.mode

    @mode.setter
    def mode(self, value: str) -> None:
        if value not in PX4_MODES:
            raise ValueError(f"mock PX4: unknown mode {value!r}; known: {sorted(PX4_MODES)}")
        self.set_state(mode=value)

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            self._params[name] = value

    def set_command_result(self, command: int, result: int) -> None:
        with self._lock:
            self._command_results[command] = result

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        """Open the socket (an ephemeral loopback port) and start the thread."""
        if self._thread is not None:
            raise RuntimeError("mock PX4 already started")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((self._target[0], 0))
        sock.setblocking(False)
        self._sock = sock
        self._t0 = self._clock()
        self._thread = threading.Thread(target=self._run, name="mock-px4", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (within one tick) and close the socket. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def pause(self) -> None:
        """Go silent: send nothing, answer nothing, drop what arrives (the peer is gone)."""
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()

    def __enter__(self) -> MockPx4:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def now(self) -> float:
        """Seconds since start, the stamp of :attr:`commands`."""
        return self._clock() - self._t0

    # -- the thread ----------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            now = self.now()
            self._receive(timeout=max(0.0, min(self._period, min(self._due.values()) - now)))
            if not self._paused.is_set():
                self.step(self.now())

    def step(self, now: float) -> None:
        """Send what is due at ``now`` (s since start): the thread's work, and the whole of it
        when the clock is virtual (:class:`~companion.sitl.virtual_link.VirtualLink`)."""
        due = self._due
        if self._state_source is not None:
            new_state = self._state_source(now)
            with self._lock:
                self._state = new_state
        if now >= due["hb"]:
            self._send_heartbeat_and_status()
            due["hb"] = now + 1.0
        if now >= due["ext"]:
            self._send(self._mav.extended_sys_state_encode(0, self.state.landed_state))
            due["ext"] = now + 0.2
        if now >= due["state"]:
            self._send_position(now)
            due["state"] = now + self._period
        interval = self.message_intervals.get(mav2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS)
        if interval is not None and now >= due["out"]:
            self._send_outputs(now)
            due["out"] = now + (interval if interval > 0 else 0.1)

    def receive(self, data: bytes) -> None:
        """One datagram from the companion: its commands answered, its STATUSTEXT kept."""
        msgs = self._mav_in.parse_buffer(data) or []
        if not msgs:
            self.rx_garbage += 1
        for msg in msgs:
            self._handle(msg)

    def wire(self, out: Callable[[bytes], None]) -> None:
        """Hand every datagram to ``out`` instead of a socket (virtual time: the caller
        drives :meth:`step` and :meth:`receive`; :meth:`start` is not called)."""
        self._out = out

    def _send(self, msg: Any, mav: Any = None) -> None:
        out = self._out
        if out is not None:
            out(msg.pack(mav or self._mav))
            return
        sock = self._sock
        if sock is None:
            return
        data = msg.pack(mav or self._mav)
        # OSError: nobody listens yet (ICMP port unreachable), which a UDP peer ignores.
        with contextlib.suppress(OSError):
            sock.sendto(data, self._target)

    def _send_heartbeat_and_status(self) -> None:
        st = self.state
        base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if st.armed:
            base |= mav2.MAV_MODE_FLAG_SAFETY_ARMED
        status = mav2.MAV_STATE_ACTIVE if st.armed else mav2.MAV_STATE_STANDBY
        self._send(
            self._mav.heartbeat_encode(
                mav2.MAV_TYPE_QUADROTOR,
                mav2.MAV_AUTOPILOT_PX4,
                base,
                PX4_MODES.get(st.mode, 0),
                status,
            )
        )
        sensors = 0x3FFFFFFF
        self._send(
            self._mav.sys_status_encode(
                sensors, sensors, sensors, 100, 16000, 1000, 80, 0, 0, 0, 0, 0, 0
            )
        )
        if self._parachute:
            self._send(
                self._chute.heartbeat_encode(
                    mav2.MAV_TYPE_PARACHUTE, mav2.MAV_AUTOPILOT_INVALID, 0, 0, mav2.MAV_STATE_ACTIVE
                ),
                self._chute,
            )

    def _send_position(self, now: float) -> None:
        st = self.state
        boot_ms = int(now * 1000) & 0xFFFFFFFF
        rel_mm = round(st.relative_alt_m * 1000)
        vz_cm = round(-st.climb_m_s * 100)  # NED: positive down
        self._send(
            self._mav.global_position_int_encode(
                boot_ms,
                _HOME_LAT_E7,
                _HOME_LON_E7,
                _HOME_AMSL_MM + rel_mm,
                rel_mm,
                0,
                0,
                max(-32768, min(32767, vz_cm)),
                0,
            )
        )
        if math.isfinite(st.commanded_climb_m_s):
            # PX4's position controller set-point: only vz is meant (the other fields are
            # flagged ignored; 0xFDF: all but bit 5, vz)
            nan = math.nan
            self._send(
                self._mav.position_target_local_ned_encode(
                    boot_ms, mav2.MAV_FRAME_LOCAL_NED, 0xFDF, nan, nan, nan, nan, nan,
                    -st.commanded_climb_m_s, nan, nan, nan, nan, nan,
                )
            )  # fmt: skip
        amsl = _HOME_AMSL_MM / 1000 + st.relative_alt_m
        self._send(
            self._mav.altitude_encode(
                int(now * 1e6), amsl, amsl, 0.0, st.relative_alt_m, st.relative_alt_m, math.nan
            )
        )
        self._send(self._mav.attitude_encode(boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def _send_outputs(self, now: float) -> None:
        values = list(self._throttle(now)) if self._throttle is not None else [0.0] * 4
        active = min(len(values), 32)
        padded = [float(v) for v in values[:32]] + [0.0] * (32 - active)
        self._send(self._mav.actuator_output_status_encode(int(now * 1e6), active, padded))
        self.outputs_sent += 1

    # -- receiving ------------------------------------------------------------------------
    def _receive(self, timeout: float) -> None:
        sock = self._sock
        if sock is None:
            return
        try:
            ready, _, _ = select.select([sock], [], [], timeout)
        except (OSError, ValueError):
            return
        if not ready:
            return
        for _ in range(256):  # bounded: a flood cannot starve the stream
            try:
                data = sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ICMP port unreachable surfaced as ECONNREFUSED
            if self._paused.is_set():
                continue
            self.receive(data)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                      msg.param7)  # fmt: skip
            self._command(msg.command, params, msg.target_component, msg.get_srcSystem(),
                          msg.get_srcComponent())  # fmt: skip
        elif kind == "COMMAND_INT":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                      msg.z)  # fmt: skip
            self._command(msg.command, params, msg.target_component, msg.get_srcSystem(),
                          msg.get_srcComponent())  # fmt: skip
        elif kind == "PARAM_REQUEST_READ":
            self._param_read(msg.param_id, msg.param_index)
        elif kind == "PARAM_REQUEST_LIST":
            with self._lock:
                names = list(self._params)
            for name in names:
                self._param_read(name, -1)
        elif kind == "PARAM_SET":
            self.set_param(msg.param_id, _decode_param(msg.param_value, msg.param_type))
            self._param_read(msg.param_id, -1)
        elif kind == "STATUSTEXT":
            self.statustexts.append((msg.severity, msg.text))

    def _command(
        self, command: int, params: tuple[float, ...], target_comp: int, src_sys: int, src_comp: int
    ) -> None:
        to_chute = target_comp == _PARACHUTE
        if to_chute and not self._parachute:
            return  # no such component: nobody answers, as on a vehicle without one
        if target_comp not in (0, _AUTOPILOT, _PARACHUTE):
            return
        result = self._result_for(command, params)
        self.commands.append((self.now(), command, params, result))
        mav = self._chute if to_chute else self._mav
        self._send(mav.command_ack_encode(command, result, 0, 0, src_sys, src_comp), mav)
        if result != mav2.MAV_RESULT_ACCEPTED:
            return
        if command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(params[0]), params[1]
            if interval_us < 0:
                self.message_intervals.pop(msg_id, None)
            else:
                self.message_intervals[msg_id] = interval_us / 1e6
        elif command == mav2.MAV_CMD_REQUEST_MESSAGE:
            self._send_requested(int(params[0]))
        elif command == mav2.MAV_CMD_NAV_LAND:
            self.set_state(mode="LAND")

    def _result_for(self, command: int, params: tuple[float, ...]) -> int:
        if command == mav2.MAV_CMD_DO_FLIGHTTERMINATION and params[0] > 0.5 and not self.armed:
            return int(mav2.MAV_RESULT_DENIED)  # PX4: "termination denied while disarmed"
        if command == mav2.MAV_CMD_REQUEST_MESSAGE and int(params[0]) not in _REQUESTABLE:
            return int(mav2.MAV_RESULT_UNSUPPORTED)
        with self._lock:
            return self._command_results.get(command, int(mav2.MAV_RESULT_ACCEPTED))

    def _send_requested(self, msg_id: int) -> None:
        if msg_id == mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                mav2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mav2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mav2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            )
            # flight_sw_version 1.15.0 release (0xFF type byte), as PX4 encodes it
            version = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF
            self._send(
                self._mav.autopilot_version_encode(
                    caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0032, 1
                )
            )
        elif msg_id == mav2.MAVLINK_MSG_ID_HOME_POSITION:
            self._send(
                self._mav.home_position_encode(
                    _HOME_LAT_E7,
                    _HOME_LON_E7,
                    _HOME_AMSL_MM,
                    0.0,
                    0.0,
                    0.0,
                    [1.0, 0.0, 0.0, 0.0],
                    0.0,
                    0.0,
                    0.0,
                )
            )
        elif msg_id == mav2.MAVLINK_MSG_ID_HEARTBEAT:
            self._send_heartbeat_and_status()

    def _param_read(self, name: str, index: int) -> None:
        with self._lock:
            names = list(self._params)
            if index >= 0:
                if index >= len(names):
                    return
                name = names[index]
            if name not in self._params:
                return  # PX4 sends nothing for an unknown name; the requester times out
            value = self._params[name]
        ptype, wire = _encode_param(value)
        self._send(
            self._mav.param_value_encode(
                name.encode("ascii"), wire, ptype, len(names), names.index(name)
            )
        )


def _encode_param(value: float) -> tuple[int, float]:
    """(MAV_PARAM_TYPE, param_value) with PX4's byte-wise encoding of integers."""
    if isinstance(value, int) and not isinstance(value, bool):
        wire = struct.unpack("<f", struct.pack("<i", value))[0]
        return int(mav2.MAV_PARAM_TYPE_INT32), float(wire)
    return int(mav2.MAV_PARAM_TYPE_REAL32), float(value)


def _decode_param(wire: float, ptype: int) -> float:
    if ptype == mav2.MAV_PARAM_TYPE_INT32:
        return int(struct.unpack("<i", struct.pack("<f", wire))[0])
    return wire
