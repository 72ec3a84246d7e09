"""How late the service's event loop runs: the measure that tells the service's own stall from
a silent bus or a silent ESC.

A stalled loop (a GC pause, an SD-card write, a busy CPU, SIGSTOP) reads nothing while it is
stalled: every source looks silent for as long as the stall, on the loop's clock. So a silence
no longer than the loop's recent lag may be the service's, never the bus's or a motor's. The
shell measures the lag (how late its periodic tick woke) and hands each sample to the session
(:meth:`companion.core.session.Session.tick`); the session and the response stage ask
:meth:`LoopLag.worst_since`. Floor 1 (standard library only), so that the core, the response
stage and the live-path work share one measure.
"""

from __future__ import annotations

import math
from collections import deque

HORIZON_S = 30.0
"""Samples older than this (s) are forgotten: a silence is judged against the stalls in it."""


class LoopLag:
    """The loop's lag samples of the last :data:`HORIZON_S` seconds, on the caller's clock.

    A sample ``(t, lag)`` says the loop was blind during ``[t - lag, t]``.
    """

    def __init__(self, horizon_s: float = HORIZON_S) -> None:
        self.horizon_s = float(horizon_s)
        self._samples: deque[tuple[float, float]] = deque()
        self.latest = 0.0
        """The newest sample (s)."""
        self.worst = 0.0
        """The largest sample since the start (s)."""

    def add(self, t: float, lag: float) -> None:
        """One measurement at ``t`` (s): the tick due at ``t - lag`` ran at ``t``. A lag that
        is not a finite number >= 0 is taken as 0 (the caller measures; it never raises)."""
        lag = float(lag) if math.isfinite(lag) and lag > 0.0 else 0.0
        self.latest = lag
        self.worst = max(self.worst, lag)
        s = self._samples
        if lag > 0.0:
            s.append((float(t), lag))
        while s and s[0][0] < t - self.horizon_s:
            s.popleft()

    def worst_since(self, t0: float) -> float:
        """The longest blind spell that overlaps ``[t0, now]`` (s; 0 if none): a silence that
        began at ``t0`` may be as long as this without any source having been silent."""
        worst = 0.0
        for t, lag in reversed(self._samples):
            if t < t0:
                break
            worst = max(worst, lag)
        return worst
