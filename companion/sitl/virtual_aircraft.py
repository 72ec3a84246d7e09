"""A simulated aircraft's CAN bus in virtual time, feeding the service's core as the live
service would: simulated DroneCAN ESC nodes (the simulator's physics) obey ``esc.RawCommand``
frames that a simulated flight controller sends at 100 Hz; every frame on the bus goes through
the real :class:`~companion.io.dronecan.can_bus.TelemetryDecoder` into
:class:`~companion.core.session.Session`, and the vehicle state arrives every 0.1 s as the
MAVLink adapter would hand it over. No sleeping: a minute of flight takes a few seconds.

Used by the fault-injection campaign (:mod:`companion.campaign`), tests/test_service_core.py
(interlocks and failure modes, fast) and the silence scenarios, beside the real-time end-to-end
tests with MAVSDK and mosquitto (tests/test_service.py). With a
:class:`~companion.sitl.virtual_link.VirtualLink` the vehicle state and the commands go through
the mock PX4's MAVLink bytes and the service's source gate instead of a state function.

Failure modes it can play (each from a time on the bus's clock): a lost ESC stream
(:meth:`SimAircraft.gap`), the service stalled (:meth:`~SimAircraft.stall`), a fault striking a
running motor (:meth:`~SimAircraft.fault`), a slower stream (:meth:`~SimAircraft.decimate`),
a stepped clock (:meth:`~SimAircraft.step_clock`), a flood of frames (:meth:`~SimAircraft.burst`),
a rogue sender of esc.Status (:meth:`~SimAircraft.rogue`), random frames
(``garbage_per_tick``), set-points lost (``commands_enabled``), a second ESC node
(:meth:`~SimAircraft.add_node`).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import os
import random
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import can

from companion.core.live import take_drained
from companion.core.session import Session
from companion.detect.intake import Intake, IntakeConfig
from companion.io.dronecan import (
    CMD_MAX,
    ESC_STATUS_ID,
    RAW_COMMAND_ID,
    EscStatus,
    RawCommand,
    encode_esc_status,
    encode_raw_command,
    frame_to_message,
)
from companion.io.dronecan.can_bus import TelemetryDecoder
from companion.io.dronecan.esc_sources import DEFAULT_CHANGE_AFTER_S
from companion.io.dronecan.frame_array import frames_from_messages
from companion.kinds import STATES
from companion.respond.stage import Action
from companion.sitl.esc_nodes import (
    EscNodeConfig,
    LocalChannel,
    NodeHub,
    SimEscNode,
    VirtualClock,
    start_nodes,
)
from companion.sitl.virtual_link import VirtualLink
from companion.telemetry import VehicleState

_channels = itertools.count()
FC_NODE_ID = 1
"""PX4's usual DroneCAN node id: the sender of RawCommand."""


def hover_profile(t: float) -> float:
    """Idle for 1 s, a 2 s ramp to 0.45, then hover with a slow +-0.05 wave."""
    if t < 1.0:
        return 0.08
    if t < 3.0:
        return 0.08 + (t - 1.0) / 2.0 * 0.37
    return 0.45 + 0.05 * math.sin(2 * math.pi * (t - 3.0) / 7.0)


def flying(
    height_m: float = 20.0,
    *,
    armed_at: float = 0.0,
    vz: float = 0.0,
    vz_cmd: float = math.nan,
) -> Callable[[float], VehicleState]:
    """Armed from ``armed_at``, in the air from a second later at ``height_m``, climbing at
    ``vz`` (m/s, negative: descending) while commanded ``vz_cmd`` (NaN: not reported)."""

    def state(t: float) -> VehicleState:
        armed = t >= armed_at
        in_air = t >= armed_at + 1.0
        h = height_m if in_air else 0.0
        if math.isnan(vz_cmd):  # as the state was before it carried a command
            return VehicleState(t, armed, in_air, h, vz, "POSCTL", "home")
        return VehicleState(
            t, armed, in_air, h, vz, "POSCTL", "home", commanded_vertical_speed_m_s=vz_cmd
        )

    return state


@dataclass
class SimResult:
    actions: list[Action] = field(default_factory=list)
    action_times: list[float] = field(default_factory=list)
    states: dict[int, list[tuple[float, str]]] = field(default_factory=dict)
    frames: int = 0
    foreign_frames: int = 0


class SimAircraft:
    """ESC nodes, a RawCommand sender and a vehicle-state source around one Session.

    Args:
        core: the service core under test.
        throttle: t -> throttle for every motor (the flight controller's mixer output).
        vehicle: t -> the vehicle state, or None for "no MAVLink link" (nothing sent).
        conditions: motor -> (condition, onset_s) of its ESC node (healthy "T" otherwise).
        n_motors: ESC nodes 0..n-1 (node ids 20+).
        seed: the physics and the node timing.
        decoder: more keyword arguments of the TelemetryDecoder (``esc_nodes``,
            ``node_change_s``).
        link: t -> the flight controller's state as the mock PX4 reports it, over a
            :class:`~companion.sitl.virtual_link.VirtualLink` (then ``vehicle`` is unused and
            every action is a COMMAND_LONG the mock answers); made by the caller with
            :meth:`make_link`.
        ack_timeout_s: with a link, how long an unanswered command waits (the live link's
            timeout) before its outcome is ``timeout``.
        reader: ``python``: every frame through the Python TelemetryDecoder into the session,
            one at a time; ``c``: the live service's C path (:mod:`companion.detect.intake`):
            frames decoded and decided in C as they arrive, the session told in blocks at the
            tick and when the intake signals, at most 100 times a second (the gaps and slower
            streams are then played on the frames, as the bus would lose them).
        lag_limit_s: the C path's staleness limit (params ``can.lag_limit_s``).
    """

    def __init__(
        self,
        core: Session,
        *,
        throttle: Callable[[float], float] = hover_profile,
        vehicle: Callable[[float], VehicleState | None] | None = None,
        conditions: Mapping[int, tuple[str, float | None]] | None = None,
        n_motors: int = 4,
        seed: int = 7,
        decoder: Mapping[str, object] | None = None,
        link: Callable[[VirtualClock], VirtualLink] | None = None,
        ack_timeout_s: float = 0.5,
        reader: str = "python",
        lag_limit_s: float = 0.1,
    ) -> None:
        self.core = core
        self.throttle = throttle
        self.vehicle = vehicle if vehicle is not None else flying()
        self.clock = VirtualClock()
        self.link = None if link is None else link(self.clock)
        self.ack_timeout_s = ack_timeout_s
        channel = LocalChannel(f"service-sim-{next(_channels)}")
        self._buses: list[can.BusABC] = []

        def bus(*, receives: bool = True) -> can.BusABC:
            b = channel.end(receives=receives)
            self._buses.append(b)
            return b

        conditions = conditions or {}
        configs = [
            EscNodeConfig(20 + i, i, None, *conditions.get(i, ("T", None))) for i in range(n_motors)
        ]
        # the bus is a LocalChannel (python-can's virtual bus, less its locks and deep
        # copies). No acceptance filter on the nodes' end: a filtered frame read as "nothing
        # waiting" would stop VirtualClock.deliver draining it at the first stray frame and
        # the RawCommands behind it would arrive late (the node's keep-alive then stops its
        # motor). The nodes decode and ignore what is not a RawCommand, as a real ESC does.
        # the nodes share one end of the bus (NodeHub: a frame is copied once per end)
        shared = bus()
        self._hub = NodeHub(self.clock, shared)
        self._shared = shared
        self.nodes: list[SimEscNode] = start_nodes(configs, lambda: shared, self._hub, seed=seed)
        self._bus = bus
        self.fc_bus = bus(receives=False)  # the flight controller only sends
        self.companion_bus = bus()
        self.decoder = TelemetryDecoder(
            esc_to_motor={i: i for i in range(n_motors)},
            n_motors=n_motors,
            command_node=FC_NODE_ID,
            **(decoder or {}),  # type: ignore[arg-type]
        )
        self.intake = (
            None
            if reader == "python"
            else self._intake(core, dict(decoder or {}), lag_limit_s, n_motors)
        )
        self._drain_at = -math.inf  # the next drain the rate limit allows
        self._drain_due = False
        self._ends: dict[int, int] = {}  # node -> transfers it started (the C path's decimation)
        self.clock.attach(self.companion_bus, self._on_frame)
        self.result = SimResult()
        self.commands_enabled = True
        """False: the flight controller stops sending RawCommand (set-points lost)."""
        self.rng = random.Random(seed)
        self.ack: str | None = "accepted"
        """The vehicle's answer to every command (None: no answer ever)."""
        self.nan_motors: set[int] = set()
        """Motors whose readings arrive with NaN current (a broken sensor), from now on."""
        self.garbage_per_tick = 0
        """Random frames (unrelated ids, random payloads) sent per 10 ms."""
        self._tid = 0
        self.n_motors = n_motors
        self._gaps: list[tuple[int, float, float]] = []
        self._stall_until = -math.inf
        self._stalled: list[can.Message] = []
        self._decimate: list[tuple[frozenset[int], int, float]] = []
        self._kept: dict[int, int] = {}
        self._steps: list[tuple[float, float]] = []
        self._rogue_tid = 0
        self.clock.call_at(0.0, self._command)
        self.clock.call_at(0.0, self._state)
        self.clock.call_at(0.0, self._tick)

    def add_node(self, config: EscNodeConfig, at: float, *, seed: int = 99) -> SimEscNode:
        """Another ESC node (on a stand of its own) that boots at ``at`` and obeys the
        RawCommands like the others: a second node claiming an ESC index, or a rebooted ESC."""
        node = SimEscNode(config, self._shared, self._hub, seed=seed)
        self.nodes.append(node)
        self.clock.call_at(at, node.start)
        return node

    def stop_node(self, node: SimEscNode, at: float) -> None:
        """``node`` falls silent at ``at`` (unplugged, or rebooting)."""
        self.clock.call_at(at, node.stop)

    # -- the simulated flight controller --------------------------------------------------

    def _command(self) -> None:
        now = self.clock.now()
        if self.commands_enabled:
            u = min(1.0, max(0.0, self.throttle(now)))
            cmd = tuple([round(u * CMD_MAX)] * self.n_motors)
            for frame in encode_raw_command(
                RawCommand(cmd), node_id=FC_NODE_ID, transfer_id=self._tid
            ):
                self.fc_bus.send(frame_to_message(frame, timestamp=now))
            self._tid = (self._tid + 1) % 32
        for _ in range(self.garbage_per_tick):
            can_id = self.rng.getrandbits(29)
            if (can_id >> 8) & 0xFFFF == RAW_COMMAND_ID:
                # that would be a second commander, which the ESCs obey (another scenario);
                # stray RawCommands reach the companion alone in the decoder's own tests
                can_id ^= 1 << 8
            self.fc_bus.send(
                can.Message(
                    arbitration_id=can_id,
                    is_extended_id=True,
                    data=bytes(self.rng.getrandbits(8) for _ in range(self.rng.randint(0, 8))),
                    timestamp=now,
                )
            )
        self.clock.call_at(now + 0.01, self._command)

    def _state(self) -> None:
        now = self.clock.now()
        if now < self._stall_until:  # the service is stopped: nothing reaches it
            self.clock.call_at(now + 0.1, self._state)
            return
        s = self.vehicle(now) if self.link is None else self.link.poll()
        if s is not None:
            self._actions(self.core.vehicle(s))
        self.clock.call_at(now + (0.1 if self.link is None else 0.02), self._state)

    def _tick(self) -> None:
        now = self.clock.now()
        if now < self._stall_until:  # the late tick comes at the stall's end (stall())
            self.clock.call_at(now + 0.05, self._tick)
            return
        if self.intake is not None:  # the service drains before its tick
            self._drain()
        self._actions(self.core.tick(now))
        if self.intake is not None and self.core.source == "mavlink":
            self.intake.set_source("mavlink")
        self.clock.call_at(now + 0.05, self._tick)

    # -- the companion's end of the bus ----------------------------------------------------

    def gap(self, motor: int, at: float, duration: float) -> None:
        """The ESC of ``motor`` is not heard during ``[at, at + duration)`` (its frames are
        lost on the bus: a real gap on the bus's clock)."""
        self._gaps.append((motor, at, at + duration))

    def stall(self, at: float, duration: float) -> None:
        """The service stops for ``duration`` s from ``at`` (SIGSTOP, a GC pause): nothing is
        read, no tick runs; the frames queue with their receive stamps. At the end the late
        tick runs first (told its lag), before the queued frames are read: the worst order."""

        def start() -> None:
            self._stall_until = at + duration

        def end() -> None:
            self._stall_until = -math.inf
            if self.intake is not None:
                self._drain()
            self._actions(self.core.tick(self.clock.now(), duration))
            queued, self._stalled = self._stalled, []
            for msg in queued:
                self._on_frame(msg)

        self.clock.call_at(at, start)
        self.clock.call_at(at + duration, end)

    def fault(self, motor: int, condition: str, at: float) -> None:
        """From ``at``, motor ``motor`` has ``condition`` (``companion.sim.conditions``: "D2",
        "prop_loss", "motor_stop", ...): a fault striking a running motor."""
        node = next(n for n in self.nodes if n.config.esc_index == motor)
        node.motor.set_condition(0, condition, at - node.boot_t)

    def decimate(self, motors: set[int], keep_every: int, at: float) -> None:
        """From ``at`` the ESCs of ``motors`` are heard at 1/``keep_every`` of their rate
        (every ``keep_every``-th reading: an ESC set to report at 50 or 25 Hz)."""
        self._decimate.append((frozenset(motors), keep_every, at))

    def step_clock(self, at: float, offset: float) -> None:
        """From ``at`` the frames' stamps are ``offset`` s off: the wall clock stepped (NTP),
        so the kernel's receive stamps move and the reader's monotonic time does not."""
        self._steps.append((at, offset))

    def burst(self, at: float, n: int, *, seed: int = 0) -> None:
        """At ``at``, ``n`` random frames reach the companion at once (a babbling node, a
        relay flushing its buffer): they all carry the same receive stamp."""
        rng = random.Random(seed)

        def send() -> None:
            now = self.clock.now()
            for _ in range(n):
                can_id = rng.getrandbits(29)
                if (can_id >> 8) & 0xFFFF == RAW_COMMAND_ID:
                    can_id ^= 1 << 8
                data = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 8)))
                self._on_frame(can.Message(arbitration_id=can_id, is_extended_id=True,
                                           data=data, timestamp=now))  # fmt: skip

        self.clock.call_at(at, send)

    def rogue(self, node_id: int, esc_index: int, at: float, *, rpm: int = 131_071,
              voltage: float = -12.0, rate_hz: float = 100.0) -> None:  # fmt: skip
        """From ``at`` a node ``node_id`` sends esc.Status for ``esc_index`` with impossible
        values: the largest rpm the message can carry, a negative bus voltage, 900 A and
        2,000 K."""
        status = EscStatus(error_count=0, voltage=voltage, current=900.0, temperature_k=2000.0,
                           rpm=rpm, power_rating_pct=127, esc_index=esc_index)  # fmt: skip

        def send() -> None:
            now = self.clock.now()
            for frame in encode_esc_status(status, node_id=node_id, transfer_id=self._rogue_tid):
                self._on_frame(frame_to_message(frame, timestamp=now))
            self._rogue_tid = (self._rogue_tid + 1) % 32
            self.clock.call_at(now + 1.0 / rate_hz, send)

        self.clock.call_at(at, send)

    def _stamped(self, msg: can.Message) -> float | None:
        """The reader's time of ``msg`` (None: its stamp), the stamp moved by a clock step."""
        t = msg.timestamp
        for at, offset in self._steps:
            if t >= at:
                msg.timestamp = t + offset
                return t
        return None

    def _heard(self, motor: int, t: float) -> bool:
        """False when a slower stream skips this reading of ``motor``."""
        for motors, keep_every, at in self._decimate:
            if motor in motors and t >= at:
                k = self._kept.get(motor, 0)
                self._kept[motor] = k + 1
                return k % keep_every == 0
        return True

    # -- the C path --------------------------------------------------------------------------

    def _intake(
        self, core: Session, decoder: dict[str, object], lag_limit_s: float, n_motors: int
    ) -> Intake:
        config = IntakeConfig(
            esc_to_motor={i: i for i in range(n_motors)},
            esc_nodes=decoder.pop("esc_nodes", {}),  # type: ignore[arg-type]
            command_node=FC_NODE_ID,
            node_change_s=float(decoder.pop("node_change_s", DEFAULT_CHANGE_AFTER_S)),  # type: ignore[arg-type]
            lag_limit_s=lag_limit_s,
            source=core.requested_source,
            resume_s=float(core.pipeline.config.telemetry_timeout_s),
        )
        if decoder:
            raise ValueError(f"the C path takes esc_nodes and node_change_s only, not {decoder}")
        self._wake_fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        return Intake(core.pipeline, config, self._wake_fd)

    def _c_frame(self, msg: can.Message) -> None:
        """One frame to the C intake, as the bus delivers it; the session told when the intake
        signals (at most every 10 ms, as the service drains)."""
        assert self.intake is not None
        if self.nan_motors:
            raise ValueError("nan_motors needs the python reader (it rewrites decoded readings)")
        if self._lost_on_bus(msg):
            return
        self.intake.feed(frames_from_messages([msg]), self.clock.now())
        try:
            os.read(self._wake_fd, 8)
        except BlockingIOError:
            return
        now = self.clock.now()
        if now >= self._drain_at:
            self._drain()
        elif not self._drain_due:
            self._drain_due = True
            self.clock.call_at(self._drain_at, self._drain)

    def _lost_on_bus(self, msg: can.Message) -> bool:
        """Whether a gap or a slower stream loses this frame (an esc.Status of a motor's node)."""
        can_id = msg.arbitration_id
        if (can_id >> 8) & 0xFFFF != ESC_STATUS_ID or not msg.data:
            return False
        node, t = can_id & 0x7F, msg.timestamp
        motor = node - 20
        if any(m == motor and a <= t < b for m, a, b in self._gaps):
            return True
        if not self._decimate:
            return False
        start = msg.data[-1] & 0x80
        if start:
            self._ends[node] = self._ends.get(node, 0) + 1
        k = self._ends.get(node, 0) - 1
        return any(
            motor in motors and t >= at and k % keep_every != 0
            for motors, keep_every, at in self._decimate
        )

    def _drain(self) -> None:
        assert self.intake is not None
        self._drain_due = False
        self._drain_at = self.clock.now() + 0.01
        d = self.intake.drain()
        cfg = self.intake.config
        self._actions(
            take_drained(self.core, d, lag_limit_s=cfg.lag_limit_s, resume_s=cfg.resume_s)
        )
        a = d.result.assessments
        for t, m, code in zip(
            a["t"].tolist(), a["motor"].tolist(), a["state"].tolist(), strict=True
        ):
            changes = self.result.states.setdefault(m, [])
            state = STATES[code]
            if (changes[-1][1] if changes else "starting") != state:
                changes.append((t, state))

    def _on_frame(self, msg: can.Message) -> None:
        if self.clock.now() < self._stall_until:
            self._stalled.append(msg)
            return
        self.result.frames += 1
        if self.intake is not None:
            self._c_frame(msg)
            return
        reader_t = self._stamped(msg) if self._steps else None
        out = self.decoder.feed(msg, msg.timestamp if reader_t is None else reader_t)
        if out is None:
            return
        if isinstance(out, list):
            for sp in out:
                self._actions(self.core.setpoint(sp, "raw_command"))
            return
        if any(m == out.motor and a <= out.t < b for m, a, b in self._gaps):
            return
        if self._decimate and not self._heard(out.motor, out.t):
            return
        if out.motor in self.nan_motors:
            out = dataclasses.replace(out, current=math.nan)
        before = self.core.pipeline.states()[out.motor] if out.motor < self.n_motors else ""
        self._actions(self.core.reading(out))
        if out.motor < self.n_motors:
            after = self.core.pipeline.states()[out.motor]
            if after != before:
                self.result.states.setdefault(out.motor, []).append((out.t, after))

    def _actions(self, actions: list[Action]) -> None:
        for a in actions:
            self.result.actions.append(a)
            self.result.action_times.append(self.clock.now())
            if a.dry_run:
                continue
            if self.link is not None:
                answer = self.link.command(a.kind)
                result, detail = answer or ("timeout", "no COMMAND_ACK")
                delay = 0.005 if answer is not None else self.ack_timeout_s
                self.clock.call_at(self.clock.now() + delay,
                                   functools.partial(self._outcome, a, result, detail))  # fmt: skip
            elif self.ack is not None:
                # the flight controller answers 5 ms later, as MAVSDK hands the ack back
                self.clock.call_at(self.clock.now() + 0.005, functools.partial(self._ack, a))

    def _ack(self, a: Action) -> None:
        assert self.ack is not None
        self._actions(self.core.outcome(self.clock.now(), a, self.ack))

    def _outcome(self, a: Action, result: str, detail: str) -> None:
        self._actions(self.core.outcome(self.clock.now(), a, result, detail))

    def run(self, t_end: float) -> SimResult:
        self.clock.run_until(t_end)
        if self.intake is not None:  # the session up to date with what the intake decided
            self._drain()
        return self.result

    def close(self) -> None:
        if self.intake is not None:
            os.close(self._wake_fd)
        for node in self.nodes:
            node.stop()
        for b in self._buses:
            b.shutdown()

    def state_at(self, motor: int, t: float) -> str:
        """The motor's state at time ``t`` (from the recorded changes)."""
        state = "starting"
        for tc, s in self.result.states.get(motor, []):
            if tc > t:
                break
            state = s
        return state
