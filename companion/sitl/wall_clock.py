"""The simulated hardware's clock in real time: :class:`WallClock` (split out of
:mod:`companion.sitl.esc_nodes`, which re-exports it; :class:`~companion.sitl.mock_vehicle.
ScaledWallClock` runs it faster or slower)."""

from __future__ import annotations

import asyncio
import heapq
import itertools
import math
import time
from collections.abc import Callable
from typing import Final

import can

Handler = Callable[[can.Message], None]


class WallClock:
    """Real time on the running asyncio loop: the nodes' events in time order, and python-can
    notifiers.

    :meth:`now` is the loop's monotonic clock moved to the Unix epoch at construction, so it
    agrees with the receive timestamps python-can puts on messages (``time.time()``, or the
    kernel's on SocketCAN) while never jumping with the system clock. Construct it inside the
    loop; :meth:`close` stops the notifiers and pending callbacks.

    The events wait in one heap of the clock's own behind a single loop timer, and run in
    time order, as on :class:`VirtualClock`. With ``loop.call_at`` each, a process running
    behind its clock ran every due timer in one pass: each 100 Hz node then caught up one
    period per pass while a 1 Hz NodeStatus, due later, went straight out, so the bus carried
    frames out of their stamps' order (measured: a NodeStatus stamped 0.45 s after the
    esc.Status frames behind it), which no real bus does and which the service's reader takes
    for a step of the clock. A catch-up runs at most :attr:`BATCH` events at a time, then lets
    the loop (the service) run.
    """

    BATCH: Final = 100
    """Events per pass while behind (about 10 ms of the nodes' work)."""

    def __init__(self, *, poll_s: float = 0.05) -> None:
        self.loop = asyncio.get_running_loop()
        self.offset = time.time() - self.loop.time()
        self.poll_s = poll_s
        self._notifiers: list[can.Notifier] = []
        self._events: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._timer: asyncio.Handle | None = None
        self._timer_when = math.inf
        self._running = False

    def now(self) -> float:
        return self.loop.time() + self.offset

    def _loop_time(self, when: float) -> float:
        """:meth:`now`'s ``when`` on the loop's clock."""
        return when - self.offset

    def call_at(self, when: float, callback: Callable[[], None]) -> None:
        heapq.heappush(self._events, (when, next(self._seq), callback))
        if not self._running:
            self._arm()

    def _arm(self) -> None:
        if not self._events:
            return
        when = self._events[0][0]
        if self._timer is not None:
            if self._timer_when <= when:
                return
            self._timer.cancel()
        self._timer_when = when
        self._timer = self.loop.call_at(self._loop_time(when), self._run)

    def _run(self) -> None:
        self._timer, self._timer_when = None, math.inf
        now = self.now()
        events = self._events
        self._running = True
        try:
            for _ in range(self.BATCH):
                if not events or events[0][0] > now:
                    break
                heapq.heappop(events)[2]()
        finally:
            self._running = False
        if events and events[0][0] <= now:  # still behind: the rest after the loop's turn
            self._timer_when = events[0][0]
            self._timer = self.loop.call_soon(self._run)
        else:
            self._arm()

    def attach(self, bus: can.BusABC, handler: Handler) -> None:
        # handlers run on the loop: the notifier hands messages over with call_soon_threadsafe
        self._notifiers.append(can.Notifier(bus, [handler], timeout=self.poll_s, loop=self.loop))

    async def sleep_until(self, when: float) -> None:
        """Sleep until :meth:`now` reads ``when``."""
        await asyncio.sleep(max(0.0, when - self.now()))

    def close(self) -> None:
        """Stop every notifier and drop the callbacks not yet run (idempotent)."""
        for notifier in self._notifiers:
            notifier.stop(timeout=self.poll_s * 4)
        self._notifiers.clear()
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._events.clear()
