"""Clocks for the closed loop: simulated time is the loop's own, a clock only decides how it
maps onto the wall (STYLE: time is injected, never read by the core).

- :class:`VirtualClock`: as fast as possible (data sets, the detection benchmark).
- :class:`ScaledClock`: ``speed`` times real time (1.0 for a mock vehicle that a rig or a
  companion computer talks to in real time, 10.0 for a fast soak test); a late step is not
  made up by sleeping less later than needed, and the lag is counted.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol


class Clock(Protocol):
    """What the closed loop asks of a clock."""

    def wait_until(self, t_sim_s: float) -> None:
        """Return when simulated time ``t_sim_s`` (s from the start) may be shown."""
        ...


class VirtualClock:
    """Never waits: the loop runs as fast as the machine allows."""

    def __init__(self) -> None:
        self.now_s = 0.0

    def wait_until(self, t_sim_s: float) -> None:
        self.now_s = t_sim_s


class ScaledClock:
    """Paces simulated time at ``speed`` x real time.

    Args:
        speed: simulated seconds per wall second (> 0).
        monotonic: the wall clock (s); injected so tests need not sleep.
        sleep: sleeps for a duration (s).

    Raises:
        ValueError: a speed that is not positive.
    """

    def __init__(
        self,
        speed: float = 1.0,
        *,
        monotonic: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.speed = float(speed)
        self._monotonic, self._sleep = monotonic, sleep
        self._start: float | None = None
        self.late_steps = 0
        """Steps that were due before the loop got to them (the machine is too slow)."""

    def wait_until(self, t_sim_s: float) -> None:
        now = self._monotonic()
        if self._start is None:
            self._start = now - t_sim_s / self.speed
        due = self._start + t_sim_s / self.speed
        if due > now:
            self._sleep(due - now)
        elif now - due > 1e-3:
            self.late_steps += 1


__all__ = ["Clock", "ScaledClock", "VirtualClock"]
