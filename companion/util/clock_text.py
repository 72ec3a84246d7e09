"""Times as a person reads them: a live vehicle's stamps are wall-clock Unix seconds, a flight's
own clock (the demo's, a log's time since boot) starts near zero. The terminal monitor, its web
page (``static/common.js`` mirrors :func:`clock`) and replay's tables print them alike."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, Final

EPOCH_AFTER: Final = 1e9
"""A time above this is wall-clock (Unix seconds, a live vehicle; 2001-09-09 on); below it,
seconds of a flight (the demo's and a replay's virtual clock, a PX4 log's time since boot)."""


def clock(t: Any, decimals: int = 2) -> str:
    """``t`` as UTC ``HH:MM:SS.ss`` for wall-clock times, ``12.34 s`` for a flight's own
    clock (``decimals`` digits after the point either way); ``-`` for no number."""
    if not isinstance(t, int | float) or isinstance(t, bool) or t != t:  # noqa: PLR0124 (NaN)
        return "-"
    if t >= EPOCH_AFTER:
        stamp = datetime.fromtimestamp(float(t), tz=UTC)
        frac = stamp.microsecond // 10 ** (6 - decimals)
        return stamp.strftime("%H:%M:%S") + (f".{frac:0{decimals}d}" if decimals else "")
    return f"{t:.{decimals}f} s"
