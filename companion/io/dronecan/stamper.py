"""Receive stamps (wall time) onto the reader's monotonic clock, frame by frame.

The Python reader (:mod:`companion.io.dronecan.can_bus`) stamps with :class:`MonotonicStamper`;
the C intake (``cext/cmp_intake.c``, ``stamp``) applies the same rule to every frame it reads.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable


class MonotonicStamper:
    """Maps receive stamps (wall time) onto a monotonic clock, frame by frame.

    Each frame's time is its source stamp plus an offset, so the interface's spacing between
    frames (kernel time on SocketCAN: microseconds, unlike when a thread got round to it) is
    kept, also through a backlog. The offset is re-anchored to ``clock() - stamp`` when the
    mapped time would be in the future (the first frame, a frame delivered faster than any
    before: the offset tracks the smallest delivery delay, or a forward step of the source
    clock), and to the previous frame's time when it would go back by more than ``step_s`` (a
    backward step of the source clock). A frame only a little older than the one before it
    (out of order through two interfaces or a gateway) takes that frame's time and leaves the
    offset alone. The result never decreases and never runs ahead of ``clock()``.

    Args:
        clock: the monotonic clock (``time.monotonic``; a virtual clock in virtual time).
        step_s: a re-anchoring by more than this (s) is counted as a step in :attr:`steps`.

    Thread-safe: the notifier thread calls it; :attr:`steps` may be read from anywhere.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic, *, step_s: float = 0.25):
        self.clock = clock
        self.step_s = step_s
        self.offset = float("nan")
        self.steps = 0
        """Re-anchors after the first: steps of the source clock (and long stalls)."""
        self._last = -float("inf")
        self._lock = threading.Lock()

    def __call__(self, source_t: float) -> float:
        with self._lock:
            now = self.clock()
            t = source_t + self.offset
            if not math.isfinite(source_t):  # a driver without stamps: arrival time
                t = now
            elif not math.isfinite(t) or t > now:
                if math.isfinite(t) and t > now + self.step_s:
                    self.steps += 1  # the source clock stepped forward
                self.offset = now - source_t
                t = now
            if t < self._last:
                if t < self._last - self.step_s:
                    self.steps += 1  # the source clock stepped back: re-anchor after it
                    self.offset += self._last - t
                # else a frame a little out of order (two interfaces, a gateway): kept in
                # order, the offset left alone, or every frame after it would be stamped late
                t = self._last
            self._last = t
            return t
