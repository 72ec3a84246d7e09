"""A small progress bar on stderr, with no dependency (tqdm is not a runtime dependency).

On a terminal the bar redraws in place, at most every ``min_interval_s``. When stderr is not
a terminal (a log file, CI) it prints a plain line now and then (every ``plain_interval_s``)
and one when done, so logs show progress without a flood of carriage returns. ``quiet``
prints nothing. Use it as a context manager (``with Progress(total, "label") as bar:
bar.update(k)``) or wrap an iterable (``for x in progress(items, "label"): ...``).
"""

from __future__ import annotations

import shutil
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sized
from types import TracebackType
from typing import TextIO, TypeVar

T = TypeVar("T")
BAR_WIDTH = 24


class Progress:
    """Progress of ``total`` units of work, drawn on ``stream`` (stderr by default).

    Args:
        total: units of work expected (0 or less draws no bar, only a count).
        label: what is being done, shown before the bar.
        quiet: draw nothing at all.
        stream: where to draw; ``sys.stderr`` when None.
        tty: whether ``stream`` is a terminal; asked of the stream when None.
        columns: terminal width; a longer line would wrap and defeat the redraw, so the label
            is cut to fit. Asked of the terminal when None.
        min_interval_s: least time between two redraws on a terminal.
        plain_interval_s: least time between two plain lines when not on a terminal.
        clock: monotonic seconds; injected so that tests need not sleep.
    """

    def __init__(
        self,
        total: int,
        label: str = "",
        *,
        quiet: bool = False,
        stream: TextIO | None = None,
        tty: bool | None = None,
        columns: int | None = None,
        min_interval_s: float = 0.1,
        plain_interval_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total = int(total)
        self.label = label
        self.quiet = quiet
        self.stream = sys.stderr if stream is None else stream
        self.tty = _isatty(self.stream) if tty is None else tty
        self.columns = shutil.get_terminal_size().columns if columns is None else columns
        self.min_interval_s = min_interval_s
        self.plain_interval_s = plain_interval_s
        self.clock = clock
        self.done = 0
        self.closed = False
        self._start = clock()
        self._last_draw = self._start
        self._width = 0
        if not quiet and self.tty:
            self._draw()

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        """Record ``n`` more units done; redraws if enough time has passed."""
        self.done += n
        if self.quiet or self.closed:
            return
        now = self.clock()
        interval = self.min_interval_s if self.tty else self.plain_interval_s
        if now - self._last_draw >= interval:
            self._last_draw = now
            self._draw()

    def close(self) -> None:
        """Draw the final state and end the line (idempotent)."""
        if self.closed:
            return
        self.closed = True
        if self.quiet:
            return
        self._draw(final=True)

    def render(self, elapsed_s: float, width: int | None = None) -> str:
        """The text of the bar after ``elapsed_s`` seconds (no carriage return).

        Args:
            elapsed_s: time since the start.
            width: if given, the label is shortened so that the line fits in it.
        """
        if self.total <= 0:
            tail = f"{self.done:,} in {elapsed_s:.1f} s"
        else:
            frac = min(1.0, self.done / self.total)
            filled = round(frac * BAR_WIDTH)
            bar = "#" * filled + "." * (BAR_WIDTH - filled)
            tail = f"[{bar}] {frac:4.0%} {self.done:,}/{self.total:,} {elapsed_s:.1f} s"
        label = self.label
        if width is not None and label and len(label) + 2 + len(tail) > width:
            room = width - len(tail) - 2
            label = label[: room - 3] + "..." if room > 3 else ""
        return f"{label}: {tail}" if label else tail

    def _draw(self, final: bool = False) -> None:
        elapsed = self.clock() - self._start
        if self.tty:
            # one column short of the width: a line that fills it wraps on some terminals
            text = self.render(elapsed, max(20, self.columns - 1))
            # pad with spaces so a shorter line fully covers the previous one
            pad = " " * max(0, self._width - len(text))
            self._width = len(text)
            self.stream.write("\r" + text + pad + ("\n" if final else ""))
        else:
            self.stream.write(self.render(elapsed) + "\n")
        self.stream.flush()


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # closed or not a real file
        return False


def progress(
    items: Iterable[T],
    label: str = "",
    *,
    total: int | None = None,
    quiet: bool = False,
    stream: TextIO | None = None,
) -> Iterator[T]:
    """Yield from ``items`` while drawing a :class:`Progress` bar of one unit per item.

    Args:
        items: what to iterate over.
        label: shown before the bar.
        total: the number of items; ``len(items)`` when None and ``items`` has a length.
        quiet: draw nothing.
        stream: where to draw (stderr by default).
    """
    if total is None:
        total = len(items) if isinstance(items, Sized) else 0
    with Progress(total, label, quiet=quiet, stream=stream) as bar:
        for item in items:
            yield item
            bar.update()
