"""The SITL demo's vehicle: the closed-loop X500 behind a mock PX4 and simulated DroneCAN ESCs.

Three parts, each usable alone:

- :class:`MockVehicle`: one :class:`~companion.sim.closed_loop.ClosedLoop` vehicle flying a
  mission, and what it does when commanded (no I/O, no clock: time is the loop's own):

  * terminate (MAV_CMD_DO_FLIGHTTERMINATION): the motors are cut (the loop's phase goes to
    disarmed, so its allocation outputs 0 and the rotors spin down on their own physics) and
    the airframe falls on the thesis' model, eq. 22 with the drag constant of eq. 23
    (:func:`companion.respond.safety.drag_constant`), from its height and vertical speed at that
    instant;
  * parachute (MAV_CMD_DO_PARACHUTE release): the motors are cut as for termination (PX4's
    parachute failsafe terminates; a canopy among spinning rotors is no option) and the canopy
    opens on eq. 26 (:func:`companion.respond.safety.parachute_area`) from the command on;
  * land (MAV_CMD_NAV_LAND): the loop's own land phase: it descends at MPC_LAND_SPEED on its
    motors, whatever state they are in, and disarms after touchdown.

  Its :class:`Outcome` gives the impact speed and energy (eq. 25), held against 19.8 J and 99 J
  by the demo's timeline.
- :class:`VehicleBus`: the vehicle's four ESC nodes (:class:`~companion.sitl.esc_nodes.
  SimEscNode` reporting the loop's motors, esc.Status at 100 Hz) and its flight controller's
  esc.RawCommand (the loop's throttles, 100 Hz) on a python-can virtual channel, on any node
  clock (virtual, wall, or :class:`ScaledWallClock`).
- :class:`VehiclePx4`: :class:`~companion.sitl.mock_px4.MockPx4` reporting the vehicle's state
  (armed, landed state, height, climb, attitude, local position) and handing every accepted
  action command over to it.
"""

from __future__ import annotations

import asyncio
import collections
import itertools
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final

import can
import numpy as np

from companion.config.airframe import X500_V1, AirframeSafety
from companion.io.dronecan import CMD_MAX, RawCommand, encode_raw_command, frame_to_message
from companion.io.dronecan.can_bus import open_bus
from companion.kinds import (
    ACTION_KINDS,
    MAV_CMD_DO_FLIGHTTERMINATION,
    MAV_CMD_DO_PARACHUTE,
    MAV_CMD_NAV_LAND,
    MAV_RESULT_ACCEPTED,
    PARACHUTE_ACTION_RELEASE,
)
from companion.respond.safety import GRAVITY, drag_constant, impact_energy, parachute_area
from companion.sim.closed_loop import ClosedLoop
from companion.sim.mission import Leg, Mission
from companion.sim.physics import Sample
from companion.sim.trajectory import DISARMED, LAND, LANDED, TAKEOFF
from companion.sim.vehicle_motors import _column
from companion.sitl.esc_nodes import (
    Clock,
    EscNodeConfig,
    NodeHub,
    SimEscNode,
    WallClock,
    start_nodes,
)
from companion.sitl.mock_px4 import MockPx4, MockVehicleState

FC_NODE_ID: Final = 1
"""PX4's usual DroneCAN node id: the sender of RawCommand."""
ESC_NODE_BASE: Final = 20
MAV_LANDED_STATE_ON_GROUND: Final = 1
MAV_LANDED_STATE_IN_AIR: Final = 2
MAV_LANDED_STATE_TAKEOFF: Final = 3
MAV_LANDED_STATE_LANDING: Final = 4
_channels = itertools.count()


def demo_mission(altitude_m: float = 30.0) -> Mission:
    """Take off, climb to ``altitude_m`` at 3 m/s, hover, fly forward, turn, hover, land."""
    climb_s = max(1.0, (altitude_m - 2.5) / 3.0 + 1.0)
    return Mission(
        name="demo",
        ground_s=1.0,
        takeoff_hold_s=0.5,
        legs=(
            Leg("climb", climb_s, altitude_m, 3.0),
            Leg("hover", 3.0, altitude_m),
            Leg("forward", 10.0, altitude_m, 1.0, 4.0),
            Leg("turn", 6.0, altitude_m, 1.0, 0.0, 0.5),
            Leg("hover", 10.0, altitude_m),
        ),
        trims=False,
    )


@dataclass(frozen=True, slots=True)
class Outcome:
    """How the flight ended (or where it is).

    Attributes:
        kind: ``flying``, ``terminated`` (a free fall), ``parachute`` (under canopy),
            ``landing``, ``landed``, ``crashed`` (touched down faster than 2 m/s or tilted).
        command_t: vehicle time (s) of the command that set ``kind`` (None: none).
        command_height_m: the height then (m).
        ground_t: vehicle time (s) of the impact or touchdown (None: still in the air).
        impact_speed_m_s: vertical speed at the impact (m/s), None before it.
        impact_energy_j: eq. 25 at that speed (J), None before it.
    """

    kind: str = "flying"
    command_t: float | None = None
    command_height_m: float | None = None
    ground_t: float | None = None
    impact_speed_m_s: float | None = None
    impact_energy_j: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__slots__}


class MockVehicle:
    """One closed-loop vehicle and what it does when commanded (module docstring).

    Args:
        mission: what it flies.
        conditions: one propeller/fault condition per motor (``companion.sim.conditions``).
        onset_s: per motor, when its condition appears (vehicle time, s; None: from the start).
        airframe: the falling-object model (the params' ``[safety]``: mass, drag, canopy).
        duration_s: the longest flight (s): the loop draws its wind for it.
        seed: wind, noise and the rotors' phases.

    Raises:
        ValueError: conditions that do not match the vehicle's four rotors.
    """

    def __init__(
        self,
        mission: Mission,
        conditions: Sequence[str],
        *,
        onset_s: Sequence[float | None] | None = None,
        airframe: AirframeSafety = X500_V1,
        duration_s: float = 120.0,
        seed: int = 0,
    ) -> None:
        onset = None
        if onset_s is not None:
            onset = np.array([[math.nan if o is None else o for o in onset_s]], np.float64)
        self.loop = ClosedLoop(
            [mission],
            [list(conditions)],
            duration_s=duration_s,
            onset_s=onset,
            seeds=[seed],
            motor_seed=seed,
        )
        self.airframe = airframe
        self.dt = self.loop.dt
        self._lock = threading.Lock()
        self._pending: list[str] = []
        self.outcome = Outcome()
        self.commands: list[tuple[float, str]] = []
        """(vehicle time, kind) of every command applied."""
        self._fall: tuple[float, float] | None = None  # (height m, speed m/s down) in a fall
        self._chute_t: float | None = None
        self._last: Sample | None = None
        self._state = MockVehicleState()
        self._attitude = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._position = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    # -- commands (any thread) -------------------------------------------------------------

    def command(self, kind: str) -> None:
        """Carry out ``kind`` (one of :data:`companion.kinds.ACTION_KINDS`) at the next control
        period.

        Raises:
            ValueError: an unknown kind.
        """
        if kind not in ACTION_KINDS:
            raise ValueError(f"mock vehicle: unknown command {kind!r} (known: {ACTION_KINDS})")
        with self._lock:
            self._pending.append(kind)

    def _apply(self, kind: str) -> None:
        loop, t = self.loop, self.loop.t
        if self.outcome.kind not in ("flying", "landing"):
            return  # already falling or on the ground: nothing more to do
        h, climb = float(-loop.pos[0, 2]), float(-loop.vel[0, 2])
        self.commands.append((t, kind))
        if kind == "land":
            if int(loop.traj.phase[0]) < LAND:
                loop.traj.phase[0] = LAND
                loop.traj.t_phase[0] = t
            self.outcome = Outcome("landing", t, h)
            return
        # terminate and parachute: the motors stop (the loop's allocation gives 0 when
        # disarmed) and the thesis' fall model takes over from here
        loop.traj.phase[0] = DISARMED
        self._fall = (h, -climb)
        if kind == "parachute":
            self._chute_t = t
        self.outcome = Outcome("parachute" if kind == "parachute" else "terminated", t, h)

    # -- stepping ----------------------------------------------------------------------------

    def step(self) -> Sample:
        """One control period (10 ms): pending commands, the loop, the fall, the state."""
        with self._lock:
            pending, self._pending = self._pending, []
        for kind in pending:
            self._apply(kind)
        loop = self.loop
        airborne = not bool(loop.on_ground[0])
        descent = float(loop.vel[0, 2])  # m/s down, before the step that may touch down
        sample = loop.step()
        self._last = sample
        o = self.outcome
        if self._fall is not None:
            self._fall_step()
        elif o.kind in ("flying", "landing") and not math.isnan(loop.crashed_at[0]):
            speed = max(0.0, descent)
            self.outcome = Outcome(
                "crashed",
                o.command_t,
                o.command_height_m,
                float(loop.crashed_at[0]),
                speed,
                impact_energy(self.airframe, speed),
            )
        elif (
            o.kind in ("flying", "landing")
            and airborne
            and bool(loop.on_ground[0])
            and int(loop.traj.phase[0]) >= LAND
        ):
            # a touchdown in the land phase (commanded, or the mission's end)
            speed = max(0.0, descent)
            self.outcome = Outcome(
                "landed",
                o.command_t,
                o.command_height_m,
                loop.t,
                speed,
                impact_energy(self.airframe, speed),
            )
        self._publish_state()
        return sample

    def _fall_step(self) -> None:
        """RK4 of eq. 22 (drag of eq. 23, canopy of eq. 26) over one control period."""
        assert self._fall is not None
        h, v = self._fall
        if h <= 0.0:
            return
        af, dt, t0 = self.airframe, self.dt, self.loop.t - self.dt
        chute = self._chute_t

        def acc(t: float, vv: float) -> float:
            area = 0.0 if chute is None else parachute_area(af, t, chute)
            return GRAVITY - drag_constant(af, area) * vv * abs(vv) / af.mass_kg

        n = 4
        step = dt / n
        for i in range(n):
            ti = t0 + i * step
            k1 = acc(ti, v)
            k2 = acc(ti + step / 2, v + step / 2 * k1)
            k3 = acc(ti + step / 2, v + step / 2 * k2)
            k4 = acc(ti + step, v + step * k3)
            h_new = h - step / 6 * (
                v + 2 * (v + step / 2 * k1) + 2 * (v + step / 2 * k2) + (v + step * k3)
            )
            v_new = v + step / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            if h_new <= 0.0:
                # the ground: interpolate the speed at h = 0 within the sub-step
                frac = h / (h - h_new) if h > h_new else 1.0
                v_hit = v + frac * (v_new - v)
                o = self.outcome
                self.outcome = Outcome(
                    o.kind,
                    o.command_t,
                    o.command_height_m,
                    ti + frac * step,
                    v_hit,
                    impact_energy(af, v_hit),
                )
                self._fall = (0.0, 0.0)
                return
            h, v = h_new, v_new
        self._fall = (h, v)

    def _publish_state(self) -> None:
        loop = self.loop
        phase = int(loop.traj.phase[0])
        pos, vel, att, rates = loop.pos[0], loop.vel[0], loop.att[0], loop.rates[0]
        if self._fall is not None:
            h, v = self._fall
            on_ground = h <= 0.0
            climb = -v
            armed = False
        else:
            h, climb = float(-pos[2]), float(-vel[2])
            on_ground = bool(loop.on_ground[0])
            armed = TAKEOFF <= phase <= LANDED
        if on_ground:
            landed = MAV_LANDED_STATE_ON_GROUND
        elif phase == TAKEOFF:
            landed = MAV_LANDED_STATE_TAKEOFF
        elif phase == LAND:
            landed = MAV_LANDED_STATE_LANDING
        else:
            landed = MAV_LANDED_STATE_IN_AIR
        mode = {TAKEOFF: "TAKEOFF", LAND: "LAND", LANDED: "LAND"}.get(phase, "MISSION")
        if phase < TAKEOFF:
            mode = "READY"
        # the position controller's vertical speed set-point, as PX4 reports it; none once
        # the aircraft falls (terminated, or under its parachute) or is disarmed
        cmd = float(loop.cmd_vu[0]) if armed and self._fall is None else math.nan
        state = MockVehicleState(armed, landed, max(0.0, h), climb, mode, cmd)
        attitude = tuple(float(x) for x in (*att, *rates))
        down = -h if self._fall is not None else float(pos[2])
        position = (float(pos[0]), float(pos[1]), down, float(vel[0]), float(vel[1]), -climb)
        with self._lock:
            self._state = state
            self._attitude = attitude  # type: ignore[assignment]
            self._position = position

    # -- what the MAVLink side reads (any thread) ------------------------------------------

    def state(self, t: float = 0.0) -> MockVehicleState:
        """The state to report (a :class:`MockPx4` ``state_source``; ``t`` is unused)."""
        del t
        with self._lock:
            return self._state

    def attitude(self) -> tuple[float, ...]:
        """(roll, pitch, yaw rad, p, q, r rad/s)."""
        with self._lock:
            return self._attitude

    def local_position(self) -> tuple[float, ...]:
        """(x, y, z m NED, vx, vy, vz m/s NED)."""
        with self._lock:
            return self._position

    def throttles(self) -> list[float]:
        """The flight controller's motor commands now, [0, 1]."""
        return [float(u) for u in self.loop.u[0]]

    @property
    def t(self) -> float:
        """Vehicle time (s) of the next step."""
        return self.loop.t

    # -- the ESC nodes' motor source --------------------------------------------------------

    def advance(self, k: int) -> None:
        """Fly control periods up to and including period ``k`` (0-based)."""
        while self.loop.step_i <= k:
            self.step()

    def sample(self, motor: int, throttle: float, k: int) -> tuple[Sample, float]:
        """:class:`~companion.sim.vehicle_motors.MotorSource`: the loop's motors (the
        throttle the node heard is ignored: the loop's controller commands them)."""
        del throttle
        self.advance(k)
        assert self._last is not None
        return _column(self._last, 0, motor), float(self.loop.u[0, motor])


class VehicleBus:
    """The vehicle's ESC nodes and its flight controller's RawCommand on a virtual channel.

    Args:
        vehicle: whose motors the nodes report and whose throttles the commander sends.
        clock: the nodes' clock (shared with the service when it reads this bus).
        seed: the nodes' timing and sensors.
        preserve_timestamps: keep the senders' stamps (virtual time); False in real time.
    """

    def __init__(
        self,
        vehicle: MockVehicle,
        clock: Clock,
        *,
        seed: int = 0,
        preserve_timestamps: bool = False,
    ) -> None:
        self.vehicle = vehicle
        self.clock = clock
        self.channel = f"mock-vehicle-{next(_channels)}"
        self._preserve = preserve_timestamps
        self._buses: list[can.BusABC] = []
        n = vehicle.loop.M
        configs = [EscNodeConfig(ESC_NODE_BASE + i, i) for i in range(n)]
        # the nodes' bus has no acceptance filter: a filtered virtual bus reads a stray
        # frame as "nothing waiting", which stalls VirtualClock.deliver (sitl/virtual_aircraft.py).
        # All the nodes share one end of it (NodeHub): python-can's virtual bus deep-copies
        # every frame once per other end, and with an end per node that copying was a fifth
        # of the demo's CPU (cProfile), enough to make the real-time demo fall seconds behind.
        shared = self.bus()
        self._hub = NodeHub(clock, shared)
        self.nodes: list[SimEscNode] = start_nodes(
            configs, lambda: shared, self._hub, seed=seed, motors=vehicle
        )
        self.t0 = self.nodes[0].boot_t
        # the flight controller sends on the nodes' end, which does not hear its own frames:
        # the nodes report the loop's motors, which its allocation drives directly, so they
        # had nothing to do with RawCommand but decode it four times over; and an end of its
        # own, never read, queued a copy of every frame of the bus (1,200 a second) for ever
        self._fc = shared
        self._tid = 0
        self._k = 0
        self.commands_enabled = True
        self.lags: collections.deque[tuple[float, float]] = collections.deque(maxlen=1000)
        """(vehicle time, s late) of the newest control periods: how far behind its clock the
        simulator runs (companion/demo/speed_check.py; always 0 on a virtual clock)."""
        self._running = True
        clock.call_at(self.t0, self._command)

    def bus(self) -> can.BusABC:
        """A new end of the vehicle's bus (the service's, a logger's)."""
        b = open_bus(f"virtual:{self.channel}", preserve_timestamps=self._preserve)
        self._buses.append(b)
        return b

    def vehicle_time(self, t: float) -> float:
        """Clock time -> vehicle time (s since the nodes booted)."""
        return t - self.t0

    def _command(self) -> None:
        if not self._running:
            return
        # stamped when the flight controller sends it, on its own clock, whenever this
        # callback runs (a stalled process delays the frame, not its stamp: esc_nodes.py)
        due = self.t0 + self._k * self.vehicle.dt
        self.lags.append((due - self.t0, self.clock.now() - due))
        # the flight controller computes period k's command at the period's start and sends
        # it; the ESCs' readings of period k follow within the period (each node's phase), so
        # a reading pairs with the command it ran on, as on the aircraft
        self.vehicle.advance(self._k)
        self._k += 1
        if self.commands_enabled:
            cmd = tuple(round(min(1.0, max(0.0, u)) * CMD_MAX) for u in self.vehicle.throttles())
            for frame in encode_raw_command(
                RawCommand(cmd), node_id=FC_NODE_ID, transfer_id=self._tid
            ):
                self._fc.send(frame_to_message(frame, timestamp=due))
            self._tid = (self._tid + 1) % 32
        self.clock.call_at(self.t0 + self._k * self.vehicle.dt, self._command)

    def close(self) -> None:
        """Stop the nodes and the commander and close every bus end (idempotent)."""
        self._running = False
        for node in self.nodes:
            node.stop()
        for b in self._buses:
            b.shutdown()
        self._buses.clear()


class VehiclePx4(MockPx4):
    """:class:`MockPx4` reporting a :class:`MockVehicle` and obeying its action commands.

    Args:
        port: the companion's MAVLink port (MAVSDK ``udpin``).
        vehicle: what it reports and commands.
        deliver: runs a callable on the vehicle's thread (``loop.call_soon_threadsafe`` in
            asyncio; None: at once, on the mock's thread, which :meth:`MockVehicle.command`
            allows).
        clock: stamps :attr:`received` (the node clock's ``now``).
        **kw: as :class:`MockPx4` (``command_results`` to deny a command, ...).
    """

    def __init__(
        self,
        port: int,
        vehicle: MockVehicle,
        *,
        deliver: Callable[[Callable[[], None]], object] | None = None,
        clock: Callable[[], float] | None = None,
        **kw: Any,
    ) -> None:
        super().__init__(
            port,
            state_source=vehicle.state,
            throttle=lambda t: [u * CMD_MAX for u in vehicle.throttles()],
            **kw,
        )
        self.vehicle = vehicle
        self._deliver = deliver
        self._clock = clock or self.now
        self.received: list[tuple[float, str, int]] = []
        """(clock time, action kind, MAV_RESULT sent) of every action command received."""

    def _command(
        self, command: int, params: tuple[float, ...], target_comp: int, src_sys: int, src_comp: int
    ) -> None:
        before = len(self.commands)
        super()._command(command, params, target_comp, src_sys, src_comp)
        if len(self.commands) == before:
            return  # not answered (no such component)
        result = self.commands[-1][3]
        kind = _action_kind(command, params)
        if kind is None:
            return
        self.received.append((self._clock(), kind, result))
        if result != MAV_RESULT_ACCEPTED:
            return
        if self._deliver is None:
            self.vehicle.command(kind)
        else:
            self._deliver(lambda: self.vehicle.command(kind))

    def _send_position(self, now: float) -> None:
        super()._send_position(now)
        boot_ms = int(now * 1000) & 0xFFFFFFFF
        roll, pitch, yaw, p, q, r = self.vehicle.attitude()
        self._send(self._mav.attitude_encode(boot_ms, roll, pitch, yaw, p, q, r))
        x, y, z, vx, vy, vz = self.vehicle.local_position()
        self._send(self._mav.local_position_ned_encode(boot_ms, x, y, z, vx, vy, vz))


def _action_kind(command: int, params: tuple[float, ...]) -> str | None:
    if command == MAV_CMD_DO_FLIGHTTERMINATION and params[0] > 0.5:
        return "terminate"
    if command == MAV_CMD_DO_PARACHUTE and round(params[0]) == PARACHUTE_ACTION_RELEASE:
        return "parachute"
    if command == MAV_CMD_NAV_LAND:
        return "land"
    return None


class ScaledWallClock(WallClock):
    """:class:`~companion.sitl.esc_nodes.WallClock` running ``speed`` times faster than real
    time (the nodes, the commander and the service's clock share it; MAVLink stays real).

    Raises:
        ValueError: a speed that is not positive.
    """

    def __init__(self, speed: float, *, poll_s: float = 0.01) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        super().__init__(poll_s=poll_s)
        self.speed = float(speed)
        self._base = self.loop.time()
        self._origin = self._base + self.offset

    def now(self) -> float:
        return self._origin + (self.loop.time() - self._base) * self.speed

    def _loop_time(self, when: float) -> float:
        return self._base + (when - self._origin) / self.speed

    async def sleep_until(self, when: float) -> None:
        await asyncio.sleep(max(0.0, (when - self.now()) / self.speed))

    async def sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` of this clock (the service's injected ``sleep``)."""
        await asyncio.sleep(max(0.0, seconds) / self.speed)


__all__ = [
    "MockVehicle",
    "Outcome",
    "ScaledWallClock",
    "VehicleBus",
    "VehiclePx4",
    "demo_mission",
]
