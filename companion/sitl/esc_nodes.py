"""Simulated DroneCAN ESC nodes on a python-can bus, each driving one motor on a test stand.

A node behaves as a Myxa-like ESC does:

- it sends ``uavcan.protocol.NodeStatus`` once at start and then at 1 Hz (uptime, health OK,
  or WARNING while its temperature is above ``warn_temperature_c``; mode OPERATIONAL);
- it listens to ``uavcan.equipment.esc.RawCommand`` (decoded by the DroneCAN
  :class:`~companion.io.dronecan.Decoder`) and obeys element ``command_index`` of it, with
  ``cmd / 8191`` clipped to [0, 1] as the throttle (no reverse);
- keep-alive: a node that has heard no command for ``keepalive_s`` (0.5 s) stops its motor
  (throttle 0), as it does before the first command;
- it sends ``uavcan.equipment.esc.Status`` at 100 Hz, reporting ``esc_index``, computed from the
  simulator's physics one sample period at a time (:class:`~companion.sim.physics.MotorBank`)
  and its sensors (:class:`~companion.sim.sensors.SensorBank`), on its own clock: a random
  phase in the period plus timing jitter, and lost frames, as ``EscParams`` says;
- transfer ids count modulo 32 per message type;
- every frame is stamped with the instant the node was due to send it (its own hardware
  clock), not with the instant the callback got round to it: a real ESC keeps sending while the
  companion's process stalls, and the kernel stamps its frames on arrival, so a stall delays
  their reading, never their stamps. A simulated node shares the process (and its garbage
  collector's pauses) with the service; stamped late, a 0.15 s stall put a 0.15 s hole in the
  telemetry and aged every set-point the next readings paired with, which the service rightly
  took for ``telemetry_lost`` and ``command_lost`` (docs/performance.md, "SITL demo"). The bus
  end must then keep the senders' stamps (``preserve_timestamps``).

Two clocks run the same node code. A node only ever asks its clock for the time
(:meth:`Clock.now`), for a callback at a time (:meth:`Clock.call_at`), and to be handed the
messages of its bus (:meth:`Clock.attach`):

- :class:`VirtualClock` (the default of the bench rig): a discrete-event loop in one thread,
  events in time order, no sleeping. python-can's virtual bus delivers a sent message into the
  other ends' queues at once, so after each event the clock drains every attached bus and
  hands the messages over at the same virtual instant: deterministic, and much faster than
  real time. Buses are opened with ``preserve_timestamps`` so a message keeps the virtual time
  the sender stamped on it.
- :class:`WallClock`: asyncio's loop and python-can ``Notifier`` s, for a real-time demo.
"""

from __future__ import annotations

import collections
import heapq
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Final, Protocol

import can
import numpy as np

from companion.io.dronecan import (
    CMD_MAX,
    RAW_COMMAND_ID,
    Decoder,
    DroneCanError,
    EscStatus,
    Frame,
    NodeStatus,
    RawCommand,
    encode_esc_status,
    encode_node_status,
    feed_message,
    frame_to_message,
)
from companion.sim.physics import MotorBank
from companion.sim.scenario import BENCH_SUPPLY_V
from companion.sim.sensors import KELVIN, SensorBank
from companion.sim.vehicle_motors import MotorSource
from companion.sim.vehicle_params import X500, VehicleParams
from companion.sitl.wall_clock import WallClock

DEFAULT_NODE_IDS: Final = (20, 21, 22, 23)
HEALTH_OK: Final = 0
HEALTH_WARNING: Final = 1
MODE_OPERATIONAL: Final = 0
SENSOR_SEED_OFFSET: Final = 1_000_003
"""Added to a node's seed for its sensor noise, as :func:`~companion.sim.scenario.
simulate_recordings` does, so a node's physics and noise draw from separate streams."""

Handler = Callable[[can.Message], None]


class Clock(Protocol):
    """What a node needs of time: all it may do with it."""

    def now(self) -> float:
        """The current time in seconds."""
        ...

    def call_at(self, when: float, callback: Callable[[], None]) -> None:
        """Run ``callback`` at time ``when`` (seconds, on :meth:`now`'s scale)."""
        ...

    def attach(self, bus: can.BusABC, handler: Handler) -> None:
        """Hand every message received on ``bus`` to ``handler`` (at the time it arrives)."""
        ...


class VirtualClock:
    """A discrete-event clock: the simulation advances time itself, nothing sleeps.

    Events run in time order (ties in the order they were scheduled); after each, every
    attached bus is drained until quiet, so a message is handled at the instant it was sent.

    Args:
        start: the time at the start, seconds.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._events: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._buses: list[tuple[can.BusABC, Handler]] = []
        self.events_run = 0

    def now(self) -> float:
        return self._now

    def call_at(self, when: float, callback: Callable[[], None]) -> None:
        """Schedule ``callback``; a time in the past runs it now (never backwards).

        Raises:
            ValueError: ``when`` is NaN.
        """
        if math.isnan(when):
            raise ValueError("cannot schedule an event at NaN")
        heapq.heappush(self._events, (max(when, self._now), next(self._seq), callback))

    def attach(self, bus: can.BusABC, handler: Handler) -> None:
        self._buses.append((bus, handler))

    def detach(self, bus: can.BusABC) -> None:
        """Stop handing over ``bus``'s messages."""
        self._buses = [(b, h) for b, h in self._buses if b is not bus]

    def run_until(self, t_end: float, *, max_events: int = 10_000_000) -> None:
        """Run every event due at or before ``t_end``; the clock then reads ``t_end``.

        Raises:
            RuntimeError: more than ``max_events`` events (a callback rescheduling itself at
                the same instant for ever would otherwise never return).
        """
        events = self._events
        budget = max_events
        self.deliver()
        while events and events[0][0] <= t_end:
            budget -= 1
            if budget < 0:
                raise RuntimeError(f"more than {max_events} events before t = {t_end} s")
            when, _, callback = heapq.heappop(events)
            self._now = when
            callback()
            self.events_run += 1
            self.deliver()
        self._now = max(self._now, t_end)

    def deliver(self) -> None:
        """Hand every message waiting on an attached bus to its handler, until all are quiet.

        Handlers may send in turn; the rounds are bounded (a handler that answers every
        message with another would otherwise loop for ever).
        """
        for _ in range(100):
            moved = False
            for bus, handler in self._buses:
                while (msg := bus.recv(0.0)) is not None:
                    handler(msg)
                    moved = True
            if not moved:
                return
        raise RuntimeError("messages still flowing after 100 delivery rounds at one instant")


class NodeHub:
    """A clock for the ESC nodes that hands every frame of their one shared bus end to each
    of them: ``attach`` registers the node's handler here, and the hub itself is attached to
    the real clock once. (The nodes only send on that end, and need not hear each other.)
    python-can's virtual bus deep-copies every frame once per other end: with an end per node
    that copying was a fifth of the demo's CPU and a quarter of a campaign run's (cProfile)."""

    def __init__(self, clock: Clock, bus: can.BusABC) -> None:
        self.clock = clock
        self.handlers: list[Callable[[can.Message], None]] = []
        clock.attach(bus, self._deliver)

    def _deliver(self, msg: can.Message) -> None:
        for handler in self.handlers:
            handler(msg)

    def now(self) -> float:
        return self.clock.now()

    def call_at(self, when: float, callback: Callable[[], None]) -> None:
        self.clock.call_at(when, callback)

    def attach(self, bus: can.BusABC, handler: Callable[[can.Message], None]) -> None:
        del bus  # the shared end, attached once by the hub
        self.handlers.append(handler)


class LocalChannel:
    """A CAN bus inside one thread on a :class:`VirtualClock`, whose ends (:meth:`end`) do
    what python-can's virtual bus does with ``preserve_timestamps``: a frame sent on one end
    reaches every other end's FIFO queue as a copy of its own, with the sender's stamp. Without
    the virtual bus's locks, deep copies and receive loop, which were a fifth of a
    fault-campaign run (nothing here waits: :meth:`LocalBus.recv` never blocks). No acceptance
    filters."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.queues: list[collections.deque[can.Message]] = []

    def end(self, *, receives: bool = True) -> LocalBus:
        """A new end; ``receives=False``: one that only sends (a flight controller's, so
        nothing queues up on it unread)."""
        return LocalBus(self, receives=receives)


class LocalBus(can.BusABC):
    """One end of a :class:`LocalChannel`."""

    def __init__(self, channel: LocalChannel, *, receives: bool = True) -> None:
        self.local = channel
        self.channel_info = f"local bus {channel.name}"
        self.queue: collections.deque[can.Message] = collections.deque()
        if receives:
            channel.queues.append(self.queue)
        self._open = True
        super().__init__(channel=channel.name)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        name = self.local.name
        for q in self.local.queues:
            if q is not self.queue:
                q.append(
                    can.Message(
                        timestamp=msg.timestamp,
                        arbitration_id=msg.arbitration_id,
                        is_extended_id=msg.is_extended_id,
                        is_remote_frame=msg.is_remote_frame,
                        is_error_frame=msg.is_error_frame,
                        channel=name,
                        dlc=msg.dlc,
                        data=bytearray(msg.data),
                        is_fd=msg.is_fd,
                        bitrate_switch=msg.bitrate_switch,
                        error_state_indicator=msg.error_state_indicator,
                    )
                )

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The oldest frame waiting, or None at once (``timeout`` is not waited)."""
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        return self.queue.popleft() if self.queue else None

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            if any(q is self.queue for q in self.local.queues):
                self.local.queues = [q for q in self.local.queues if q is not self.queue]
        super().shutdown()


def raw_command_filter() -> can.typechecking.CanFilters:
    """Acceptance filter of RawCommand message frames only (what a node's controller needs)."""
    return [{"can_id": RAW_COMMAND_ID << 8, "can_mask": 0xFFFF80, "extended": True}]


@dataclass(frozen=True, slots=True)
class EscNodeConfig:
    """One simulated ESC.

    Attributes:
        node_id: its DroneCAN node id, 1-127.
        esc_index: the index it reports in ``esc.Status``, 0-31.
        command_index: the RawCommand element it obeys; None = ``esc_index`` (a Myxa's single
            ``esc_index`` parameter sets both).
        condition: its propeller or fault (``companion.sim.conditions``), e.g. ``"D2"``.
        onset_s: seconds after the node starts when ``condition`` appears (healthy ``"T"``
            before); None = from the start.
    """

    node_id: int
    esc_index: int = 0
    command_index: int | None = None
    condition: str = "T"
    onset_s: float | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.node_id <= 127:
            raise ValueError(f"node id must be 1-127, not {self.node_id}")
        if not 0 <= self.esc_index <= 31:
            raise ValueError(f"esc_index must be 0-31, not {self.esc_index}")
        if self.command_index is not None and not 0 <= self.command_index < 20:
            raise ValueError(f"command_index must be 0-19, not {self.command_index}")

    @property
    def command_element(self) -> int:
        """The RawCommand element obeyed."""
        return self.esc_index if self.command_index is None else self.command_index


def bench_params(params: VehicleParams = X500) -> VehicleParams:
    """``params`` on the test stand's supply, as ``companion dataset sim`` runs the bench."""
    return params.with_bench_supply(BENCH_SUPPLY_V)


class SimEscNode:
    """One ESC and its motor on a stand, on a python-can bus (see the module docstring).

    Args:
        config: node id, indices, condition.
        bus: the node's own end of the bus (its CAN controller); for virtual time open it with
            ``preserve_timestamps=True``, ideally with :func:`raw_command_filter`.
        clock: a :class:`VirtualClock` or :class:`WallClock`.
        params: the motor, propeller and ESC (default the X500's, on the bench supply).
        seed: the physics (phases); the sensors use ``seed + SENSOR_SEED_OFFSET``; the node's
            timing (phase, jitter, frame loss) a stream of its own.
        status_rate_hz: ``esc.Status`` rate (default the ESC parameters', 100 Hz).
        keepalive_s: silence after which the motor stops.
        warn_temperature_c: above this the node reports health WARNING.
        priority: of the ``esc.Status`` transfers (0 highest).
        motors: the vehicle's motors, shared with its other nodes
            (:mod:`companion.sim.vehicle_motors`); None steps a motor of the node's own on
            ``params`` (the stand).
    """

    def __init__(
        self,
        config: EscNodeConfig,
        bus: can.BusABC,
        clock: Clock,
        *,
        params: VehicleParams | None = None,
        seed: int = 0,
        status_rate_hz: float | None = None,
        keepalive_s: float = 0.5,
        warn_temperature_c: float = 85.0,
        priority: int = 16,
        motors: MotorSource | None = None,
    ) -> None:
        self.config = config
        self.shared = motors
        self.bus = bus
        self.clock = clock
        self.params = bench_params() if params is None else params
        esc = self.params.esc
        self.rate_hz = esc.sample_rate_hz if status_rate_hz is None else float(status_rate_hz)
        self.keepalive_s = keepalive_s
        self.warn_temperature_c = warn_temperature_c
        self.priority = priority
        onset = None if config.onset_s is None else np.array([[config.onset_s]])
        self.motor = MotorBank(
            self.params, [[config.condition]], rate_hz=self.rate_hz, onset_s=onset, seed=seed
        )
        self.sensors = SensorBank(self.params, (1, 1), seed=seed + SENSOR_SEED_OFFSET)
        self._rng = np.random.default_rng([seed, config.node_id])
        self.decoder = Decoder()
        self._tid: dict[str, int] = {"status": 0, "node_status": 0}
        self.boot_t = math.nan
        self._due = math.nan  # when the pending esc.Status is due (the node's own clock)
        self._phase = float(self._rng.uniform(0.0, 1.0 / self.rate_hz))  # within the period
        self._k = 0  # status messages due so far
        self.command: int | None = None
        """The command element in force (None before the first one)."""
        self.command_t = -math.inf
        self.throttle = 0.0
        self.temperature_c = self.motor.t_amb
        self.statuses_sent = 0
        self.node_statuses_sent = 0
        self.commands_heard = 0
        self.keepalive_stops = 0
        self.send_errors = 0
        self._running = False

    @property
    def node_id(self) -> int:
        return self.config.node_id

    def start(self) -> None:
        """Boot: attach to the clock, send the first NodeStatus, schedule the periodic ones."""
        clock = self.clock
        self.boot_t = clock.now()
        self._running = True
        clock.attach(self.bus, self.on_message)
        self._node_status()
        self._due = max(self._status_time(0), self.boot_t)  # not before it boots
        clock.call_at(self._due, self._status)

    def stop(self) -> None:
        """Stop sending (pending callbacks return without doing anything)."""
        self._running = False

    def on_message(self, msg: can.Message) -> None:
        """A frame from the bus: a completed RawCommand sets the command in force."""
        tr = feed_message(self.decoder, msg)
        if tr is None or not isinstance(tr.message, RawCommand) or tr.source_node == self.node_id:
            return
        element = self.config.command_element
        if element < len(tr.message.cmd):  # a shorter command is not for this ESC
            self.command = tr.message.cmd[element]
            self.command_t = self.clock.now()
            self.commands_heard += 1

    def _status_time(self, k: int) -> float:
        esc = self.params.esc
        period = 1.0 / self.rate_hz
        # within 0.4 period, so the node's instants stay in order (as sense() keeps them)
        jitter = float(self._rng.normal(0.0, esc.timing_jitter_s))
        jitter = max(-0.4 * period, min(0.4 * period, jitter))
        return self.boot_t + self._phase + k * period + jitter

    def _throttle_now(self, now: float) -> float:
        if self.command is None:
            return 0.0
        if now - self.command_t > self.keepalive_s:
            if self.throttle > 0.0 or self.command > 0:
                self.keepalive_stops += 1
            self.command = None  # the ESC disarms: it waits for a fresh command
            return 0.0
        return min(max(self.command / CMD_MAX, 0.0), 1.0)

    def _status(self) -> None:
        if not self._running:
            return
        due = self._due  # the frame's stamp: when this ESC sends it (module docstring)
        self.throttle = self._throttle_now(self.clock.now())
        if self.shared is None:
            sample = self.motor.step_one(self.throttle)
        else:
            sample, self.throttle = self.shared.sample(
                self.config.esc_index, self.throttle, self._k
            )
        rpm, voltage, current, temp_c, errors = self.sensors.read_one(sample)
        self.temperature_c = float(sample.temperature[0, 0])
        if self._rng.random() >= self.params.esc.frame_loss:
            status = EscStatus(
                error_count=errors,
                voltage=voltage,
                current=current,
                temperature_k=temp_c + KELVIN,
                rpm=int(rpm),
                power_rating_pct=round(100.0 * self.throttle),
                esc_index=self.config.esc_index,
            )
            tid = self._next_tid("status")
            self._send(
                encode_esc_status(
                    status, node_id=self.node_id, transfer_id=tid, priority=self.priority
                ),
                due,
            )
            self.statuses_sent += 1
        self._k += 1
        self._due = self._status_time(self._k)
        self.clock.call_at(self._due, self._status)

    def _node_status(self) -> None:
        if not self._running:
            return
        now = self.boot_t + self.node_statuses_sent  # due: boot, then whole seconds after it
        hot = self.temperature_c > self.warn_temperature_c
        msg = NodeStatus(
            uptime_sec=int(now - self.boot_t),
            health=HEALTH_WARNING if hot else HEALTH_OK,
            mode=MODE_OPERATIONAL,
        )
        self._send(
            encode_node_status(
                msg, node_id=self.node_id, transfer_id=self._next_tid("node_status")
            ),
            now,
        )
        self.node_statuses_sent += 1
        # whole seconds after boot, as an uptime counter ticks
        self.clock.call_at(self.boot_t + self.node_statuses_sent, self._node_status)

    def _next_tid(self, kind: str) -> int:
        tid = self._tid[kind]
        self._tid[kind] = (tid + 1) % 32
        return tid

    def _send(self, frames: Sequence[Frame], stamp: float) -> None:
        try:
            for frame in frames:
                self.bus.send(frame_to_message(frame, timestamp=stamp))
        except (can.CanError, DroneCanError):  # a bus-off controller drops the transfer
            self.send_errors += 1


def start_nodes(
    configs: Sequence[EscNodeConfig],
    bus_factory: Callable[[], can.BusABC],
    clock: Clock,
    *,
    params: VehicleParams | None = None,
    seed: int = 0,
    keepalive_s: float = 0.5,
    motors: MotorSource | None = None,
) -> list[SimEscNode]:
    """Make and start one node per configuration, each on a bus of its own.

    Args:
        configs: the nodes; node ids must differ.
        bus_factory: opens one end of the shared bus (called once per node).
        clock: shared by all.
        params: as :class:`SimEscNode`.
        seed: node ``i`` gets ``seed + i`` (node 0 then draws what ``dataset sim`` draws for
            the same seed).
        keepalive_s: as :class:`SimEscNode`.
        motors: one vehicle's motors for all the nodes (each reports motor ``esc_index``);
            None: a stand each.

    Raises:
        ValueError: two nodes with one id.
    """
    ids = [c.node_id for c in configs]
    if len(set(ids)) != len(ids):
        raise ValueError(f"node ids must differ, got {ids}")
    nodes = [
        SimEscNode(
            c,
            bus_factory(),
            clock,
            params=params,
            seed=seed + i,
            keepalive_s=keepalive_s,
            motors=motors,
        )
        for i, c in enumerate(configs)
    ]
    for node in nodes:
        node.start()
    return nodes


__all__ = [  # WallClock is re-exported: its home was here (companion/sitl/wall_clock.py)
    "Clock",
    "EscNodeConfig",
    "LocalBus",
    "LocalChannel",
    "NodeHub",
    "SimEscNode",
    "VirtualClock",
    "WallClock",
    "bench_params",
    "raw_command_filter",
    "start_nodes",
]
