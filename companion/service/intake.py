"""The live path in C: CAN frames read, decoded and decided with no Python per frame (issue 29).

:class:`LiveIntake` is the service's telemetry source when ``can.reader = "c"`` (the default).
It owns a ``companion._rnn.Intake`` (``cext/cmp_intake.h``) bound to the session's engine:

- on SocketCAN and socketcand the intake's own C thread reads the socket (``recvmmsg`` and the
  kernel's stamps; the socketcand text parsed in C), decodes DroneCAN and has the engine decide
  each reading as it arrives, without the GIL;
- on the other python-can buses (virtual, slcan, an injected bus) a thread takes each burst
  of messages off the bus and hands it to the same C decoder in one call.

Python wakes when the intake has something to say (an event, an overload, the throttle source's
choice: the intake signals an eventfd) and at the service's tick, at most :data:`MAX_DRAIN_HZ`
times a second, and takes what was decided as one block (:meth:`LiveIntake.drain`) for the
session's bookkeeping, the response stage, the recorder and the ground station.

Overload (``cmp_intake.h``): a frame read more than ``can.lag_limit_s`` after it was received
is stale; the intake drops it and everything until frames have been fresh for
:data:`HOLD_S`, decides none of it, and says so (:attr:`Drained.overloaded`); the session
reports ``overloaded`` and judges no silence meanwhile.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Final

import can

from companion import _rnn
from companion.config.bus_spec import SOCKETCAND, parse_bus_spec
from companion.config.params import Settings
from companion.detect.intake import Drained, Intake, IntakeConfig
from companion.detect.stream import Pipeline
from companion.errors import CanBusError
from companion.io.dronecan.c_transport import open_socketcan, open_socketcand
from companion.io.dronecan.can_bus import ReaderStats, open_bus, telemetry_filters
from companion.io.dronecan.frame_array import frames_from_messages

log = logging.getLogger("companion.service")

MAX_DRAIN_HZ: Final = 100.0
"""Python takes the decided inputs at most this often (a wake sooner waits for the rest)."""
BURST: Final = 256
"""Messages of a python-can bus handed to the decoder in one call, at most."""


def intake_config(settings: Settings, pipeline: Pipeline, source: str) -> IntakeConfig:
    """The C intake's configuration from the params: the fields the Python reader takes
    (:func:`companion.io.dronecan.source.dronecan_source`) and ``can.lag_limit_s``."""
    c = settings.can
    return IntakeConfig(
        esc_to_motor=c.esc_map,
        esc_nodes=c.esc_node_map,
        command_node=c.fc_node_id,
        node_change_s=c.node_change_s,
        lag_limit_s=c.lag_limit_s,
        source=source,
        resume_s=float(pipeline.config.telemetry_timeout_s),
    )


class LiveIntake:
    """The C intake on one bus, for one session's engine (module docstring).

    Args:
        settings: the params (``[can]``: the bus, the map, the nodes, ``lag_limit_s``).
        pipeline: the session's detector, whose engine decides.
        source: the throttle source the session starts with (``auto``, ``raw_command``,
            ``mavlink``).
        clock: the service's monotonic clock; frames of a python-can bus are stamped on it.
            The C thread (SocketCAN, socketcand) stamps on CLOCK_MONOTONIC, so it is used only
            when ``clock`` is ``time.monotonic``.
        bus: an open python-can bus to read instead of opening ``can.bus`` (tests, the demo).
        on_wake: called on the loop when the intake signals (an event, an overload, a choice).
    """

    def __init__(
        self,
        settings: Settings,
        pipeline: Pipeline,
        *,
        source: str,
        clock: Callable[[], float] = time.monotonic,
        bus: can.BusABC | None = None,
        on_wake: Callable[[], None] | None = None,
    ) -> None:
        self.settings = settings
        self.pipeline = pipeline
        self.clock = clock
        self._bus = bus
        self.on_wake = on_wake
        self.config = intake_config(settings, pipeline, source)
        self._wake_fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self.intake = Intake(pipeline, self.config, self._wake_fd)
        self._failure: BaseException | None = None
        self._failed = asyncio.Event()
        self._stop = threading.Event()
        self._last_drain = -math.inf
        self._drain_due: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ignored_seen = 0
        self.transport = ""
        """What reads the frames: ``socketcan``, ``socketcand`` (the C thread) or ``bursts``."""

    # -- running ---------------------------------------------------------------------------

    async def run(self) -> None:
        """Read until cancelled; then stop the reader and close what it opened.

        Raises:
            CanBusError: the bus cannot be opened, or failed while reading.
        """
        loop = self._loop = asyncio.get_running_loop()
        closer = self._open()
        loop.add_reader(self._wake_fd, self._woken)
        try:
            await self._failed.wait()
            assert self._failure is not None
            raise CanBusError(f"CAN bus failed: {self._failure}") from self._failure
        finally:
            loop.remove_reader(self._wake_fd)
            self._stop.set()
            await asyncio.to_thread(self.intake.c.stop)
            closer()

    def _open(self) -> Callable[[], None]:
        """Open the transport and start reading it; the function that closes it."""
        spec = parse_bus_spec(self.settings.can.bus)
        real_clock = self.clock is time.monotonic
        if self._bus is None and real_clock and spec.interface == "socketcan":
            sock = open_socketcan(spec.channel, telemetry_filters())
            return self._thread(sock, _rnn.TR_SOCKETCAN, "socketcan")
        if self._bus is None and real_clock and spec.interface == "socketcand":
            match = SOCKETCAND.match(spec.channel)
            if match is None:
                raise CanBusError(f"{spec}: expected socketcand:HOST:PORT/CHANNEL")
            sock = open_socketcand(
                match["host"].strip("[]"), int(match["port"]), match["channel"], 5.0
            )
            return self._thread(sock, _rnn.TR_SOCKETCAND, "socketcand")
        bus = self._bus or open_bus(spec, can_filters=telemetry_filters())
        pump = threading.Thread(target=self._pump, args=(bus,), name="can-bursts", daemon=True)
        self.transport = "bursts"
        pump.start()

        def close() -> None:
            pump.join(timeout=1.0)
            if self._bus is None:
                bus.shutdown()

        return close

    def _thread(self, sock: socket.socket, transport: int, name: str) -> Callable[[], None]:
        try:
            self.intake.c.start(sock.fileno(), transport)
        except OSError:
            sock.close()
            raise
        self.transport = name
        return sock.close

    def _pump(self, bus: can.BusABC) -> None:
        """The python-can bus' thread: each burst of messages to the C decoder in one call."""
        try:
            while not self._stop.is_set():
                msg = bus.recv(timeout=0.05)
                if msg is None:
                    continue
                batch = [msg]
                while len(batch) < BURST:
                    more = bus.recv(timeout=0.0)
                    if more is None:
                        break
                    batch.append(more)
                self.intake.feed(frames_from_messages(batch), self.clock())
        except Exception as exc:  # the bus failed (adapter unplugged, interface down)
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        self._failure = exc

        def failed() -> None:
            self._failed.set()

        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(failed)

    def _woken(self) -> None:
        with contextlib.suppress(BlockingIOError):
            os.read(self._wake_fd, 8)
        error = self.intake.status()["error"]
        if error:
            text = (
                os.strerror(error) if error > 0 else "the socketcand server closed the connection"
            )
            self._failure = OSError(error, text) if error > 0 else ConnectionError(text)
            self._failed.set()
            return
        if self.on_wake is None:
            return
        wait = self._last_drain + 1.0 / MAX_DRAIN_HZ - time.monotonic()
        if wait <= 0:
            self.on_wake()
        elif self._drain_due is None and self._loop is not None:
            self._drain_due = self._loop.call_later(wait, self._due)

    def _due(self) -> None:
        self._drain_due = None
        if self.on_wake is not None:
            self.on_wake()

    # -- what was decided ------------------------------------------------------------------

    def drain(self) -> Drained:
        """Everything decided since the previous drain, as one block."""
        self._last_drain = time.monotonic()
        return self.intake.drain()

    def set_source(self, source: str) -> None:
        """The session chose the throttle source (``mavlink`` after ``auto_wait_s``)."""
        self.intake.set_source(source)

    def stats(self) -> ReaderStats:
        """The counts so far, as the Python reader gives them (the status payload's ``can``)."""
        c = self.intake.counts()
        s = self.intake.status()
        dropped = int(s["stale_dropped"]) + int(s["hold_dropped"]) + int(s["ring_dropped"])
        return ReaderStats(
            frames=int(c["frames"]),
            accepted=int(c["accepted"]),
            readings=int(c["readings"]),
            setpoints=int(c["setpoints"]),
            node_status=int(c["node_status"]),
            unmapped=int(c["unmapped"]),
            rejections=dict(c["rejections"]),
            dropped_readings=dropped,
            dropped_setpoints=0,
            foreign_commands=int(c["foreign_commands"]),
            conflicting_readings=int(c["conflicting_readings"]),
            node_changes=int(c["node_changes"]),
            last_conflict=str(c["last_conflict"]),
        )

    def close(self) -> None:
        """Release the wake fd (after :meth:`run` has ended)."""
        with contextlib.suppress(OSError):
            os.close(self._wake_fd)
