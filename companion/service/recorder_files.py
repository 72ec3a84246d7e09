"""The recorder's disk writes, which may fail at any time (a full disk, a vanished
directory): :class:`WriteGuard` counts a file's errors, logs the first of an episode and its
end and holds off retrying for ``retry_s``; :class:`LineFile` appends whole lines or chunks
and cuts off one that failed half-written, so a file never holds a torn record anywhere but
at its end (docs/recorder.md, "Errors")."""

from __future__ import annotations

import contextlib
import logging
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from companion.service.logs import log_fields

Buffer = Any
"""bytes or a contiguous NumPy array (its ``nbytes`` is its length)."""

log = logging.getLogger("companion.recorder")  # the recorder's logger: its messages are its own


class WriteGuard:
    """One file's error accounting: count, log the first error of an episode and its end,
    refuse to try again before ``retry_s`` has passed."""

    def __init__(
        self,
        what: str,
        clock: Callable[[], float],
        retry_s: float,
        on_change: Callable[[], None] | None = None,
    ) -> None:
        self.what, self.clock, self.retry_s = what, clock, retry_s
        self.on_change = on_change
        """Called after each change of :attr:`failing` (the recorder's health follows it)."""
        self.failing = False
        self.reason = ""
        """The error of the current (or last) failing episode, as logged."""
        self.path: Path | None = None
        """The file of the current (or last) failing episode."""
        self.retry_at = -math.inf
        self.errors = 0
        self.dropped = 0
        self._episode_errors = 0
        self._episode_dropped = 0

    def allowed(self, count: int = 1) -> bool:
        """Whether to try now; if not, ``count`` records are dropped."""
        if self.failing and self.clock() < self.retry_at:
            self.drop(count)
            return False
        return True

    def drop(self, count: int = 1) -> None:
        self.dropped += count
        self._episode_dropped += count

    def failed(self, path: Path, exc: BaseException, count: int = 1) -> None:
        """A write of ``count`` records failed (they are dropped)."""
        self.errors += 1
        self._episode_errors += 1
        self.drop(count)
        self.retry_at = self.clock() + self.retry_s
        if not self.failing:
            self.failing = True
            reason = getattr(exc, "strerror", None) or str(exc)
            self.reason, self.path = reason, path
            log_fields(
                log,
                logging.ERROR,
                f"recorder: cannot write the {self.what} ({reason}); dropping records, "
                f"retrying every {self.retry_s:g} s",
                event="recorder_error",
                file=str(path),
                error=reason,
            )
            if self.on_change is not None:
                self.on_change()

    def succeeded(self, path: Path) -> None:
        if self.failing:
            self.failing = False
            log_fields(
                log,
                logging.WARNING,
                f"recorder: writing the {self.what} again after {self._episode_errors} "
                f"error(s), {self._episode_dropped} record(s) lost",
                event="recorder_recovered",
                file=str(path),
                errors=self._episode_errors,
                lost=self._episode_dropped,
            )
            self._episode_errors = self._episode_dropped = 0
            if self.on_change is not None:
                self.on_change()


class LineFile:
    """An append-only file of whole lines on a raw descriptor: a line that fails half-written
    is cut off (ftruncate to the last whole line) before the next one is written."""

    def __init__(self, path: Path, first: bytes, *, overwrite: bool) -> None:
        self.path = path
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC
        flags |= os.O_TRUNC if overwrite else os.O_EXCL
        self._fd = os.open(path, flags, 0o644)
        self.size = 0  # bytes of whole lines
        self._dirty = False
        try:
            self.write(first)
        except BaseException:
            os.close(self._fd)
            self._fd = -1
            raise

    def write(self, data: bytes | Sequence[Buffer]) -> None:
        """Write ``data`` (whole lines or chunks: bytes, or buffers written as one ``writev``)
        or raise OSError having written none of it."""
        if self._fd < 0:
            raise OSError(f"{self.path}: closed")
        if self._dirty:
            os.ftruncate(self._fd, self.size)
            self._dirty = False
        done = 0
        try:
            if isinstance(data, bytes):  # one record's chunk (the per-record path): one write
                whole = data
                total = len(data)
                done = os.write(self._fd, data)
            else:
                parts: list[Buffer] = list(data)
                whole = None
                total = sum(len(p) if isinstance(p, bytes) else p.nbytes for p in parts)
                done = os.writev(self._fd, parts)
            if done < total:  # a short write (a signal, a nearly full disk): the rest in turn
                rest = memoryview(whole if whole is not None else _joined(parts))
                while done < total:
                    done += os.write(self._fd, rest[done:])
        except OSError:
            self._dirty = done > 0
            raise
        self.size += total

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            if self._dirty:  # leave whole lines only, if the disk lets us
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, self.size)
            os.close(fd)


def _joined(parts: Sequence[Buffer]) -> bytes:
    return b"".join(memoryview(p).cast("B") for p in parts)
