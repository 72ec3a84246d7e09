"""The live DroneCAN reader: a python-can bus, frames decoded into ESC readings and set-points.

- :func:`parse_bus_spec` and :func:`open_bus`: a bus from a spec string, ``virtual:CHANNEL``
  (in-process, for tests and the simulated rig), ``socketcan:can0`` or
  ``slcan:/dev/ttyACM0[@BITRATE]`` (default 1 Mbit/s), with a :class:`CanBusError` that says how
  to fix a missing interface (docs/rig.md).
- :class:`TelemetryDecoder`: synchronous, no I/O. python-can messages in, through the DroneCAN
  :class:`~companion.io.dronecan.Decoder`, :class:`~companion.telemetry.EscReading` (from
  ``esc.Status``) and :class:`~companion.telemetry.Setpoint` (from ``esc.RawCommand``) out, with
  the ESC index mapped to the motor and everything counted. The virtual-time DroneCAN rig feeds it
  directly; :class:`EscBusReader` feeds it on the event loop.
- :class:`EscBusReader`: python-can's ``Notifier`` with an ``AsyncBufferedReader`` on the
  running loop, decoding every frame into two bounded ``asyncio.Queue``\\ s.

Timestamps: the interface's receive stamp (``can.Message.timestamp``: kernel time on SocketCAN,
the driver's ``time.time()`` on slcan and virtual buses, or the sender's stamp on a virtual bus
opened with ``preserve_timestamps``, which is how virtual time travels) is wall time, and a
Raspberry Pi has no RTC: NTP steps its clock. :class:`EscBusReader` therefore maps each frame's
stamp onto an injected monotonic clock in the thread that receives it, frame by frame
(:class:`MonotonicStamper`: the interface's spacing between frames is kept, a step of the
source clock re-anchors), and the records carry that time in ``t`` and the source's stamp in
``source_t``. Stamping when the queue is read instead would give a burst of frames one time
and ``dt = 0``. In virtual time, the virtual clock is the monotonic clock.

Queue policy: **drop oldest**. When a consumer falls behind and a queue is full, the oldest
record is discarded to make room and counted (``dropped_readings``, ``dropped_setpoints``).
The notifier is never blocked, and the consumer sees a gap (which the windowing treats as a
restart of that motor's history) followed by fresh data, never a backlog of stale readings.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import importlib.util
import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, TypeVar

import can

from companion.config.bus_spec import DEFAULT_BITRATE, SOCKETCAND, BusSpec, parse_bus_spec
from companion.errors import CanBusError
from companion.io.dronecan import (
    ESC_STATUS_ID,
    NODE_STATUS_ID,
    RAW_COMMAND_ID,
    Decoder,
    EscStatus,
    esc_reading,
    feed_message,
    setpoints,
)
from companion.io.dronecan.esc_sources import DEFAULT_CHANGE_AFTER_S, EscSources
from companion.io.dronecan.stamper import MonotonicStamper
from companion.telemetry import EscReading, Setpoint

ARPHRD_CAN: Final = 280
"""``/sys/class/net/*/type`` of a CAN interface (linux/if_arp.h)."""
HOW_TO: Final = "see docs/rig.md"
HANDOFF_FRAMES: Final = 4096
"""Frames the Python reader's notifier thread may hand the loop ahead of it (about 1 s of a busy
bus); beyond, the oldest are dropped and counted (``ReaderStats.dropped_frames``)."""

T = TypeVar("T")


def telemetry_filters() -> can.typechecking.CanFilters:
    """Acceptance filters of the message frames the reader decodes: esc.Status, esc.RawCommand
    and NodeStatus (type id in bits 8-23 of the 29-bit id, service flag clear).

    On SocketCAN the kernel applies them, so other traffic on a busy bus (GNSS, airspeed, a
    gimbal) never reaches the process; on other interfaces python-can applies them in the
    receiving thread, before a frame is handed to the event loop (measured with 5,000 other
    frames/s over socketcand: docs/performance.md).
    """
    return [
        {"can_id": type_id << 8, "can_mask": 0xFFFF80, "extended": True}
        for type_id in (ESC_STATUS_ID, RAW_COMMAND_ID, NODE_STATUS_ID)
    ]


def open_bus(
    spec: str | BusSpec,
    *,
    can_filters: can.typechecking.CanFilters | None = None,
    preserve_timestamps: bool = False,
) -> can.BusABC:
    """Open the bus of ``spec``.

    Args:
        spec: a :class:`BusSpec` or its text (:func:`parse_bus_spec`).
        can_filters: python-can acceptance filters (done in the kernel on SocketCAN).
        preserve_timestamps: virtual buses only: messages keep the sender's ``timestamp``
            instead of being stamped with ``time.time()`` (virtual time).

    Raises:
        CanBusError: the spec is malformed, the interface is missing, down or not CAN, the
            kernel has no SocketCAN, or the slcan driver (pyserial) or device is missing.
    """
    bus_spec = parse_bus_spec(spec) if isinstance(spec, str) else spec
    try:
        if bus_spec.interface == "virtual":
            return can.Bus(
                interface="virtual",
                channel=bus_spec.channel,
                can_filters=can_filters,
                preserve_timestamps=preserve_timestamps,
            )
        if bus_spec.interface == "socketcan":
            _check_socketcan(bus_spec.channel)
            return can.Bus(interface="socketcan", channel=bus_spec.channel, can_filters=can_filters)
        if bus_spec.interface == "socketcand":
            match = SOCKETCAND.match(bus_spec.channel)
            if match is None:
                raise CanBusError(f"{bus_spec}: expected socketcand:HOST:PORT/CHANNEL")
            return can.Bus(
                interface="socketcand",
                host=match["host"].strip("[]"),
                port=int(match["port"]),
                channel=match["channel"],
                tcp_tune=True,
                can_filters=can_filters,
            )
        _check_slcan(bus_spec.channel)
        return can.Bus(
            interface="slcan",
            channel=bus_spec.channel,
            bitrate=bus_spec.bitrate,
            can_filters=can_filters,
        )
    except CanBusError:
        raise
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            raise CanBusError(
                f"{bus_spec}: this kernel has no SocketCAN support (modprobe can can_raw; {HOW_TO})"
            ) from exc
        raise CanBusError(f"{bus_spec}: cannot open: {exc.strerror or exc} ({HOW_TO})") from exc
    except (can.CanError, ValueError) as exc:
        raise CanBusError(f"{bus_spec}: cannot open: {exc} ({HOW_TO})") from exc


def _check_socketcan(channel: str) -> None:
    """Fail early, and helpfully, on what python-can would report as a bare OSError."""
    up = f"sudo ip link set {channel} up type can bitrate {DEFAULT_BITRATE}"
    if not sys.platform.startswith("linux"):
        raise CanBusError(f"socketcan:{channel}: SocketCAN exists on Linux only; use slcan")
    net = Path("/sys/class/net") / channel
    if not net.exists():
        raise CanBusError(
            f"socketcan:{channel}: no network interface {channel!r} on this machine. Plug in "
            f"the CAN adapter and bring it up with '{up}'; for a serial (slcan) adapter use "
            f"--can slcan:/dev/ttyACM0 or slcand ({HOW_TO})"
        )
    with contextlib.suppress(OSError, ValueError):  # unreadable: let python-can try
        if int((net / "type").read_text()) != ARPHRD_CAN:
            raise CanBusError(f"socketcan:{channel}: {channel!r} is not a CAN interface")
        if not int((net / "flags").read_text(), 16) & 0x1:  # IFF_UP
            raise CanBusError(f"socketcan:{channel}: the interface is down; run '{up}'")


def _check_slcan(device: str) -> None:
    if importlib.util.find_spec("serial") is None:
        raise CanBusError(
            f"slcan:{device}: python-can's slcan driver needs pyserial (pip install pyserial); "
            f"or attach the adapter with slcand and use socketcan:slcan0 ({HOW_TO})"
        )
    if device.startswith("/") and not os.path.exists(device):
        raise CanBusError(f"slcan:{device}: no such device; is the adapter plugged in?")


# -- decoding -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ReaderStats:
    """Counts since the reader started.

    Attributes:
        frames: CAN frames received.
        accepted: valid DroneCAN transfers (any of the three known types).
        readings: ``EscReading`` records produced (invalid, NaN ones included).
        setpoints: ``Setpoint`` records produced (one per commanded motor).
        node_status: ``NodeStatus`` transfers seen.
        unmapped: ESC readings or commands of an ESC index the mapping does not name.
        rejections: frames and transfers the DroneCAN decoder refused, by reason
            (``error_frame``, ``bad_crc``, ``nonfinite``, ...; see ``companion.io.dronecan``).
        dropped_readings: readings discarded because the queue was full (oldest first), and
            frames the Python reader's notifier thread could not hand to a loop that far
            behind (:data:`HANDOFF_FRAMES`); the C intake's stale and overflowed inputs.
        dropped_setpoints: the same for set-points.
        internal_errors: exceptions the decoder swallowed (``rejections["internal_error"]``):
            bugs, 0 normally; :meth:`health_alarms` reports them.
        last_internal_error: the latest of those, ``where: Type: message`` ("" if none).
        foreign_commands: ``esc.RawCommand`` transfers from a node other than the flight
            controller's, dropped (:class:`TelemetryDecoder` ``command_node``).
        conflicting_readings: readings of an ESC index claimed by more than one node, or by
            a node other than the expected one (:class:`EscSources`): none reached the detector.
        node_changes: an index's node replaced after its silence (an ESC rebooted).
        last_conflict: the latest conflict in words ("" if none).
    """

    frames: int
    accepted: int
    readings: int
    setpoints: int
    node_status: int
    unmapped: int
    rejections: Mapping[str, int] = field(default_factory=dict)
    dropped_readings: int = 0
    dropped_setpoints: int = 0
    internal_errors: int = 0
    last_internal_error: str = ""
    foreign_commands: int = 0
    conflicting_readings: int = 0
    node_changes: int = 0
    last_conflict: str = ""

    def health_alarms(self) -> dict[str, str]:
        """What a service publishes as the reader's health: alarm kind -> text; {} if healthy."""
        alarms = {}
        if self.internal_errors:
            alarms["internal_error"] = (
                f"{self.internal_errors} CAN frame(s) dropped by an internal error "
                f"of the DroneCAN decoder (a bug; the reader goes on); last: "
                f"{self.last_internal_error}"
            )
        if self.foreign_commands:
            alarms["foreign_commands"] = (
                f"{self.foreign_commands} esc.RawCommand transfer(s) from a node other than the "
                "flight controller ignored (another commander on the bus, or stray frames)"
            )
        if self.conflicting_readings:
            alarms["conflicting_sources"] = (
                f"{self.conflicting_readings} ESC reading(s) of an index claimed by more than one "
                f"node not monitored; last: {self.last_conflict}"
            )
        return alarms


class TelemetryDecoder:
    """python-can messages to ESC readings and set-points (synchronous, no I/O, never raises).

    Readings and set-points come out in motor numbers: ``esc_to_motor`` maps the ESC index
    (what ``esc.Status`` reports, and the element of ``esc.RawCommand``) to the motor. A
    reading carries the motor in ``motor`` (what the Pipeline and
    :meth:`companion.telemetry.MotorSample.pair` key on), the index as reported in
    ``esc_index`` and the sending node in ``node``.

    Args:
        esc_to_motor: ESC index -> motor; None = identity. ESCs it does not name are counted in
            ``unmapped`` and dropped.
        n_motors: keep only the first ``n_motors`` RawCommand elements (None: all).
        decoder: the DroneCAN decoder (a default one if None).
        command_node: the flight controller's node id: ``esc.RawCommand`` from any other
            node is counted in ``foreign_commands`` and dropped (None: any node). A single-
            frame transfer has no CRC of its own, so a stray frame from another node that
            happens to carry RawCommand's id would otherwise become a set-point.
        esc_nodes: ESC index -> the node id expected to report it (params ``can.esc_nodes``;
            None or empty: learnt from the first node heard). Every reading carries what
            :class:`EscSources` found of its node in ``source_check``.
        node_change_s: how long an index's node must be silent before another is accepted.
    """

    def __init__(
        self,
        *,
        esc_to_motor: Mapping[int, int] | None = None,
        n_motors: int | None = None,
        decoder: Decoder | None = None,
        command_node: int | None = None,
        esc_nodes: Mapping[int, int] | None = None,
        node_change_s: float = DEFAULT_CHANGE_AFTER_S,
    ) -> None:
        self.esc_to_motor = None if esc_to_motor is None else dict(esc_to_motor)
        self.sources = EscSources(esc_nodes, node_change_s)
        self._refused = 0  # the decoder's stale + duplicate refusals so far
        self.n_motors = n_motors
        self.command_node = command_node
        self.foreign_commands = 0
        self.decoder = Decoder() if decoder is None else decoder
        self.readings = 0
        self.setpoints = 0
        self.node_status = 0
        self.unmapped = 0
        self.nodes_seen: set[int] = set()
        """Source node ids of every NodeStatus so far: the nodes alive on the bus."""

    def feed(self, msg: can.Message, t: float | None = None) -> EscReading | list[Setpoint] | None:
        """Decode one message.

        Args:
            msg: the frame (``msg.timestamp`` is the time, unless ``t`` is given).
            t: the frame's time on the reader's monotonic clock; the records then carry it as
                ``t`` and ``msg.timestamp`` as ``source_t`` (the message is restamped: it is
                the reader's own).

        Returns:
            An :class:`EscReading` when it completes an ``esc.Status``, a list of set-points
            when it completes an ``esc.RawCommand`` (possibly empty if no element is mapped),
            None otherwise (a frame in the middle of a transfer, another type, a rejection).
        """
        source_t = float("nan")
        if t is not None:
            source_t, msg.timestamp = msg.timestamp, t
        tr = feed_message(self.decoder, msg)  # never raises: a broken message is counted
        if tr is None:
            # an esc.Status transfer id going back or repeating: a second device with this id
            rej = self.decoder.rejections
            refused = rej.get("stale", 0) + rej.get("duplicate", 0)
            if refused != self._refused:  # only the call that refuses one changes the count
                self._refused = refused
                self.sources.refused(msg.arbitration_id, msg.timestamp)
            return None
        if tr.type_id == ESC_STATUS_ID:
            status = tr.message  # an EscStatus: the decoder pairs each id with its type
            motor = self._motor(status.esc_index) if isinstance(status, EscStatus) else None
            if motor is None or not isinstance(status, EscStatus):
                return None
            self.readings += 1
            check = self.sources.check(status.esc_index, tr.source_node, tr.t)
            return esc_reading(tr, motor=motor, source_t=source_t, source_check=check)
        if tr.type_id == RAW_COMMAND_ID:
            if self.command_node is not None and tr.source_node != self.command_node:
                self.foreign_commands += 1
                return None
            out = []
            for sp in setpoints(tr, n_motors=self.n_motors):
                motor = self._motor(sp.motor)
                if motor is not None:
                    out.append(Setpoint(sp.t, motor, sp.throttle, source_t))
            self.setpoints += len(out)
            return out
        if tr.type_id == NODE_STATUS_ID:
            self.node_status += 1
            self.nodes_seen.add(tr.source_node)
        return None

    def _motor(self, esc_index: int) -> int | None:
        if self.esc_to_motor is None:
            return esc_index
        motor = self.esc_to_motor.get(esc_index)
        if motor is None:
            self.unmapped += 1
        return motor

    def stats(self, dropped_readings: int = 0, dropped_setpoints: int = 0) -> ReaderStats:
        """A snapshot of the counts (the drops are the queue owner's)."""
        return ReaderStats(
            frames=self.decoder.frames,
            accepted=self.decoder.accepted,
            readings=self.readings,
            setpoints=self.setpoints,
            node_status=self.node_status,
            unmapped=self.unmapped,
            rejections=dict(self.decoder.rejections),
            dropped_readings=dropped_readings,
            dropped_setpoints=dropped_setpoints,
            internal_errors=self.decoder.internal_errors,
            last_internal_error=self.decoder.last_internal_error,
            foreign_commands=self.foreign_commands,
            conflicting_readings=self.sources.conflicting_readings,
            node_changes=self.sources.node_changes,
            last_conflict=self.sources.last_conflict,
        )


# -- the asyncio reader ---------------------------------------------------------------------


class _Stamping(can.Listener):
    """Runs in the notifier's thread: stamps each frame on arrival and hands it to the loop."""

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        stamper: MonotonicStamper,
        queue: asyncio.Queue[tuple[float, can.Message] | None],
    ) -> None:
        self.loop = loop
        self.stamper = stamper
        self.queue = queue
        self.error: Exception | None = None

        self.dropped = 0
        """Frames discarded because the hand-off was full (oldest first): a loop that fell
        this far behind sees fresh frames, never a backlog."""

    def on_message_received(self, msg: can.Message) -> None:
        t = self.stamper(msg.timestamp)
        self.loop.call_soon_threadsafe(self._put, (t, msg))

    def _put(self, item: tuple[float, can.Message]) -> None:
        self.dropped += _put_drop_oldest(self.queue, item)

    def on_error(self, exc: Exception) -> None:
        # the notifier thread's error would otherwise end the thread silently and leave the
        # reader waiting for ever: wake it
        self.error = exc
        self.loop.call_soon_threadsafe(_put_drop_oldest, self.queue, None)


class EscBusReader:
    """Read ESC telemetry off a bus into bounded queues, until cancelled.

    Use in the owner's task group::

        reader = EscBusReader(bus, esc_to_motor={0: 0, 1: 1, 2: 2, 3: 3})
        async with asyncio.TaskGroup() as tg:
            tg.create_task(reader.run(), name="can-reader")
            reading = await reader.readings.get()

    Args:
        bus: an open python-can bus (:func:`open_bus`).
        esc_to_motor: ESC index -> motor, see :class:`TelemetryDecoder`.
        n_motors: RawCommand elements kept, see :class:`TelemetryDecoder`.
        queue_size: capacity of each queue (records); when full, the oldest is dropped.
        shutdown_bus: shut the bus down when :meth:`run` ends (the reader owns it).
        poll_s: the notifier thread's receive timeout: how long stopping may wait for the
            thread.
        clock: the monotonic clock the records are stamped on (``time.monotonic``; the
            service's injected clock, a virtual clock in virtual time).
        sink: if given, every record is handed to it on the loop, in arrival order (readings
            and set-points interleaved as they came off the bus), instead of the two queues:
            the onboard service's core runs right there, with no queue between the frame and
            the decision. The sink must not raise (the service's catches and counts its own
            errors); if it does, :meth:`run` ends with that exception.
        command_node: the flight controller's node id (:class:`TelemetryDecoder`).
        esc_nodes, node_change_s: the nodes expected per ESC index, and the silence before a
            new one is accepted (:class:`TelemetryDecoder`).
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        esc_to_motor: Mapping[int, int] | None = None,
        n_motors: int | None = None,
        queue_size: int = 1024,
        shutdown_bus: bool = False,
        poll_s: float = 0.05,
        clock: Callable[[], float] = time.monotonic,
        sink: Callable[[EscReading | Setpoint], None] | None = None,
        command_node: int | None = None,
        esc_nodes: Mapping[int, int] | None = None,
        node_change_s: float = DEFAULT_CHANGE_AFTER_S,
    ) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.bus = bus
        self.decoder = TelemetryDecoder(
            esc_to_motor=esc_to_motor,
            n_motors=n_motors,
            command_node=command_node,
            esc_nodes=esc_nodes,
            node_change_s=node_change_s,
        )
        self.readings: asyncio.Queue[EscReading] = asyncio.Queue(queue_size)
        self.setpoints: asyncio.Queue[Setpoint] = asyncio.Queue(queue_size)
        self.dropped_readings = 0
        self.dropped_setpoints = 0
        self.shutdown_bus = shutdown_bus
        self.poll_s = poll_s
        self.stamper = MonotonicStamper(clock)
        self.sink = sink
        self.running = asyncio.Event()
        """Set once the notifier is listening (a test can then start sending)."""
        self._listener: _Stamping | None = None

    @classmethod
    def open(
        cls,
        spec: str | BusSpec,
        *,
        esc_to_motor: Mapping[int, int] | None = None,
        n_motors: int | None = None,
        queue_size: int = 1024,
    ) -> EscBusReader:
        """A reader that owns a bus opened from ``spec`` (shut down when :meth:`run` ends).

        Raises:
            CanBusError: as :func:`open_bus`.
        """
        bus = open_bus(spec)
        return cls(
            bus,
            esc_to_motor=esc_to_motor,
            n_motors=n_motors,
            queue_size=queue_size,
            shutdown_bus=True,
        )

    def stats(self) -> ReaderStats:
        """Counts so far (safe to call at any time, from the loop's thread)."""
        handoff = self._listener.dropped if self._listener is not None else 0
        return self.decoder.stats(self.dropped_readings + handoff, self.dropped_setpoints)

    async def run(self) -> None:
        """Receive and decode until cancelled; then stop the notifier (and the bus if owned).

        Raises:
            CanBusError: the bus failed while reading (adapter unplugged, interface down).
        """
        loop = asyncio.get_running_loop()
        # bounded: the notifier thread never builds a backlog the loop cannot catch up with
        buffer: asyncio.Queue[tuple[float, can.Message] | None] = asyncio.Queue(HANDOFF_FRAMES)
        listener = self._listener = _Stamping(loop, self.stamper, buffer)
        try:
            # no loop: the listener runs in the notifier's thread, where each frame arrives
            notifier = can.Notifier(self.bus, [listener], timeout=self.poll_s)
        except BaseException:
            self._close()
            raise
        try:
            self.running.set()
            while True:
                item = await buffer.get()
                # then drain what else is there without suspending once per message
                while True:
                    if item is None:
                        raise CanBusError(f"CAN bus failed: {listener.error}") from listener.error
                    self._handle(*item)
                    if buffer.empty():
                        break
                    item = buffer.get_nowait()
        finally:
            self.running.clear()
            notifier.stop(timeout=self.poll_s * 4)
            self._close()

    def _close(self) -> None:
        if self.shutdown_bus:
            self.bus.shutdown()

    def _handle(self, t: float, msg: can.Message) -> None:
        out = self.decoder.feed(msg, t)
        if out is None:
            return
        if self.sink is not None:
            if isinstance(out, EscReading):
                self.sink(out)
            else:
                for sp in out:
                    self.sink(sp)
            return
        if isinstance(out, EscReading):
            self.dropped_readings += _put_drop_oldest(self.readings, out)
        else:
            for sp in out:
                self.dropped_setpoints += _put_drop_oldest(self.setpoints, sp)


def _put_drop_oldest(queue: asyncio.Queue[T], item: T) -> int:
    """Put ``item``, discarding the oldest entry if the queue is full; 1 if one was dropped."""
    dropped = 0
    if queue.full():
        queue.get_nowait()
        dropped = 1
    queue.put_nowait(item)
    return dropped
