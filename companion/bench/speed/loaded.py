"""The machine loaded: ``N`` busy processes at nice 0 for a benchmark's run, and the /proc
readings the service benchmark takes of a process (CPU, RSS, peak RSS, niceness).

"Both cores busy with another job at normal priority" (issue 29's loaded-machine target): each
load process is a pure-Python spin (the interpreter's own loop, no I/O, no memory growth) at
nice 0, the service's own priority, so the scheduler shares every core between them fairly.
Bounded twice: :class:`BusyLoad` kills them at its end, and each spins only until its own
deadline, so a benchmark that dies leaves no load behind for longer than that.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path
from types import TracebackType
from typing import Final

from companion.errors import CompanionError

MAX_LOAD: Final = 16
_TICKS: Final = os.sysconf("SC_CLK_TCK")
_SPIN: Final = (
    "import sys, time\n"
    "end = time.monotonic() + float(sys.argv[1])\n"
    "n = 0\n"
    "while time.monotonic() < end:\n"
    "    n += 1\n"
)


class LoadError(CompanionError, ValueError):
    """A load that cannot be made: a count outside 0..MAX_LOAD, or a lifetime that is not
    positive."""


def proc_cpu_s(pid: int) -> float:
    """CPU time of a process (utime + stime, s) from ``/proc/PID/stat``."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS


def proc_status_mb(pid: int, key: str) -> float:
    """A memory line of ``/proc/PID/status`` (``VmRSS``, ``VmHWM``) in MB; NaN when absent."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{key}:"):
            return int(line.split()[1]) / 1e3
    return float("nan")


def spin_argv(max_s: float) -> list[str]:
    """One load process's command line: spin for at most ``max_s`` seconds."""
    return [sys.executable, "-c", _SPIN, repr(float(max_s))]


class BusyLoad:
    """``n`` spinning processes at nice 0 while the context is open.

    Args:
        n: how many (0..:data:`MAX_LOAD`; 0 is no load).
        max_s: each one's own deadline (s), should the context never close.

    Raises:
        LoadError: ``n`` or ``max_s`` out of range.
    """

    def __init__(self, n: int, max_s: float) -> None:
        if not 0 <= n <= MAX_LOAD:
            raise LoadError(f"--load {n}: between 0 and {MAX_LOAD} busy processes")
        if not max_s > 0:
            raise LoadError(f"a load's lifetime must be positive, not {max_s}")
        self.n = n
        self.max_s = max_s
        self.procs: list[subprocess.Popen[bytes]] = []

    def __enter__(self) -> BusyLoad:
        try:
            for _ in range(self.n):
                p = subprocess.Popen(
                    spin_argv(self.max_s), stdout=subprocess.DEVNULL, stdin=subprocess.DEVNULL
                )
                self.procs.append(p)
                # nice 0 whatever this process's own niceness (lowering it needs root: then it
                # stays as inherited, and :meth:`niceness` says so)
                with contextlib.suppress(PermissionError):
                    os.setpriority(os.PRIO_PROCESS, p.pid, 0)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def niceness(self) -> list[int]:
        return [os.getpriority(os.PRIO_PROCESS, p.pid) for p in self.procs if p.poll() is None]

    def cpu_s(self) -> float:
        """CPU time the load processes have had so far (s, the living ones)."""
        total = 0.0
        for p in self.procs:
            with contextlib.suppress(OSError, IndexError, ValueError):
                total += proc_cpu_s(p.pid)
        return total

    def running(self) -> int:
        return sum(p.poll() is None for p in self.procs)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait()
        self.procs.clear()
