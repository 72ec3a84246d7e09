"""One rate limit for every line a person reads: the log's state changes
(:class:`companion.service.logs.StateLog`) and the pilot's STATUSTEXT
(:class:`companion.core.statustext.StatustextLimiter`).

A flapping input (a motor whose telemetry arrives at 25 Hz flips ``starting`` <->
``rate_too_low`` hundreds of times a minute) must become a few lines with a count, on the
records' own clock (so replay and virtual time limit exactly as the live service does), while
the lines that matter (a fault) always pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class Burst:
    """At most ``limit`` lines per window of ``window_s`` seconds of the caller's clock; the
    rest are held (counted) for the next line to report.

    A window starts at the first line after the previous window ended (not on a fixed grid), so
    a quiet input's first line always passes at once.

    Attributes:
        limit: lines allowed per window. window_s: the window (s).
        start: the current window's start (-inf: none yet). used: lines asked for in it.
        held: lines refused since the last :meth:`take_held`.
    """

    limit: float = 1.0
    window_s: float = 1.0
    start: float = -math.inf
    used: int = 0
    held: int = 0

    def allow(self, t: float, *, force: bool = False) -> bool:
        """Whether a line at ``t`` may go now (``force``: it goes anyway, and counts)."""
        if not t - self.start < self.window_s:  # a new window (also on NaN)
            self.start, self.used = t, 0
        self.used += 1
        if force or self.used <= self.limit:
            return True
        self.held += 1
        return False

    def ended(self, t: float) -> bool:
        """True once the current window is over at ``t``."""
        return not t - self.start < self.window_s

    def take_held(self) -> int:
        """The lines held since the last call (and start counting again)."""
        n, self.held = self.held, 0
        return n

    def restart(self, t: float) -> None:
        """A new window from ``t`` with one line used (a summary was just sent)."""
        self.start, self.used = t, 1
