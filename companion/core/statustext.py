"""STATUSTEXT by priority: the pilot's screen gets every fault and action at once, and at most
one line a second per kind of state message.

Issue 27, finding 4: a motor whose telemetry arrives at 25 Hz flips between ``not monitoring
(rate too low)`` and ``not monitoring (starting)`` hundreds of times a minute; each was a
STATUSTEXT (639 in 48 s, up to about 28 a second in a loaded run) to PX4 and QGroundControl,
burying anything that mattered. Here, on the records' own clock (replay and virtual time limit
as the live service does):

- a fault or a common cause (:data:`companion.kinds.STATUSTEXT_UNLIMITED`), every action and
  every judgement of a fault go out at once: never limited, never held (:meth:`urgent`);
- every other kind (``telemetry_lost``, ``not_monitoring``, ``rate_too_low``, ``time_step``):
  the first line goes at once, the next ones of the same kind within the window are held and
  counted, and when the window ends one line says what happened meanwhile:
  ``motor 2: not monitoring (rate too low) (x37 in 10 s)`` (``on motors 0, 1, 2`` added when
  several motors took part). While a kind keeps flapping its window doubles after each summary
  (1, 2, 4, 8 s, at most :data:`MAX_WINDOW_S`), so a flap that lasts minutes costs a line every
  10 s, not every second; once the flap is over (nothing held in the last second of a
  window) the window is :data:`WINDOW_S` again.

The windows are :class:`companion.util.ratelimit.Burst`, the log's own rate limit.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final

from companion.kinds import STATUSTEXT_UNLIMITED
from companion.util.ratelimit import Burst

WINDOW_S: Final = 1.0
"""At most one state message per kind per this long (s)."""
MAX_WINDOW_S: Final = 10.0
"""The longest window a kind that keeps flapping grows to (s)."""


@dataclass
class _Kind:
    burst: Burst = field(default_factory=lambda: Burst(limit=1, window_s=WINDOW_S))
    motors: set[int] = field(default_factory=set)
    last_text: str = ""
    last_t: float = 0.0
    severity: str = "warning"
    recent: deque[float] = field(default_factory=deque)
    """When this kind's last lines went out, within the last :data:`WINDOW_S`."""


@dataclass
class StatustextLimiter:
    """Between the session and the shell's STATUSTEXT queue (see the module's docstring).

    Args:
        send: the non-blocking (text, severity) callable the session was given.

    Attributes:
        sent: lines sent. held: state messages held into a summary line.
        peak: kind -> the most state lines of that kind sent within any :data:`WINDOW_S`
            (the fault-injection campaign holds it to 1).
    """

    send: Callable[[str, str], None]
    sent: int = 0
    held: int = 0
    peak: dict[str, int] = field(default_factory=dict)
    _kinds: dict[str, _Kind] = field(default_factory=dict)

    def _state_line(self, kind: str, k: _Kind, t: float, text: str, severity: str) -> None:
        d = k.recent
        d.append(t)
        while d[0] <= t - WINDOW_S:
            d.popleft()
        self.peak[kind] = max(self.peak.get(kind, 0), len(d))
        self.urgent(text, severity)

    def urgent(self, text: str, severity: str) -> None:
        """An action, a judgement of a fault: sent now, whatever else is going on."""
        self.sent += 1
        self.send(text, severity)

    def event(self, kind: str, t: float, text: str, motor: int, severity: str) -> None:
        """A Pipeline event worth a STATUSTEXT, at ``t`` on the records' clock."""
        if kind in STATUSTEXT_UNLIMITED:
            self.urgent(text, severity)
            return
        k = self._kinds.get(kind)
        if k is None:
            k = self._kinds[kind] = _Kind()
        b = k.burst
        if b.ended(t):
            if b.held:  # the window ended with lines held, no tick since: one line for all
                self._hold(k, t, text, motor, severity)
                self._summary(kind, k, t, extra=1)
                return
            b.window_s = WINDOW_S  # quiet for a whole window: the next flap starts at 1 s
        if not b.allow(t):
            self.held += 1
            self._hold(k, t, text, motor, severity)
            return
        k.motors.clear()
        self._state_line(kind, k, t, text, severity)

    @staticmethod
    def _hold(k: _Kind, t: float, text: str, motor: int, severity: str) -> None:
        if motor >= 0:
            k.motors.add(motor)
        k.last_text, k.severity, k.last_t = text, severity, t

    def tick(self, t: float) -> None:
        """Periodic: a kind whose window ended with lines held sends its summary."""
        for kind, k in self._kinds.items():
            if k.burst.held and k.burst.ended(t):
                self._summary(kind, k, t)

    def burst_held(self, kind: str) -> int:
        """Lines of ``kind`` held now, not yet in a summary."""
        k = self._kinds.get(kind)
        return 0 if k is None else k.burst.held

    def _summary(self, kind: str, k: _Kind, t: float, extra: int = 0) -> None:
        b = k.burst
        span = t - b.start  # the window's start: the last line of this kind
        n = b.take_held() + extra
        where = ""
        if len(k.motors) > 1:
            where = f" on motors {', '.join(map(str, sorted(k.motors)))}"
        self._state_line(kind, k, t, f"{k.last_text} (x{n} in {span:.0f} s{where})", k.severity)
        k.motors.clear()
        b.restart(t)
        # still flapping (a line held within the last second): a longer window; else the
        # flap is over and the next line of this kind goes at once again
        flapping = t - k.last_t < WINDOW_S
        b.window_s = min(2 * b.window_s, MAX_WINDOW_S) if flapping else WINDOW_S
