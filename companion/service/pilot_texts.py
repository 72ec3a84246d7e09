"""The STATUSTEXT queue between the session and the MAVLink link: faults and actions first.

The session (:class:`companion.core.statustext.StatustextLimiter`) already holds state
messages to one a second per kind; this queue makes sure that what is urgent is never delayed
behind them nor dropped for them while the link sends one line at a time (a fault's line, its
judgement and the action's go before any state message still waiting), and that the queue stays
bounded whatever the link does.
"""

from __future__ import annotations

import asyncio
from collections import deque
from typing import Final

URGENT: Final = frozenset(("emergency", "alert", "critical"))
"""Severities sent ahead of everything else (a fault, its judgement, an action)."""
SIZE: Final = 32
"""Lines waiting at most; beyond it the oldest state message goes first."""


class PilotTexts:
    """A bounded two-level queue of (text, severity): urgent lines first, each level in order.

    Attributes:
        dropped: lines dropped at the bound (state messages first; an urgent one only when
            ``size`` urgent lines are already waiting).
    """

    def __init__(self, size: int = SIZE) -> None:
        self.size = size
        self.dropped = 0
        self._urgent: deque[tuple[str, str]] = deque()
        self._state: deque[tuple[str, str]] = deque()
        self._ready = asyncio.Event()

    def __len__(self) -> int:
        return len(self._urgent) + len(self._state)

    def put(self, text: str, severity: str) -> None:
        """Queue a line (never blocks, never raises)."""
        urgent = severity in URGENT
        if len(self) >= self.size:
            self.dropped += 1
            if self._state:
                self._state.popleft()
            elif urgent:
                self._urgent.popleft()
            else:
                return  # a state message behind a full queue of urgent ones
        (self._urgent if urgent else self._state).append((text, severity))
        self._ready.set()

    async def get(self) -> tuple[str, str]:
        """The next line: the oldest urgent one, else the oldest state message."""
        while not len(self):
            self._ready.clear()
            await self._ready.wait()
        return (self._urgent or self._state).popleft()
