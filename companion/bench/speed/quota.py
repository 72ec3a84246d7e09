"""The Pi stand-in: a command held to a share of one core by a CPU quota,
``python -m companion.bench.speed.quota --cpu 10 -- CMD ...``.

A Raspberry Pi's core is several times slower than this machine's; a CFS bandwidth quota gives a
process (and every child it starts) ``--cpu`` % of one core per period, so a program that needs
more than that falls behind exactly as it would on a slower core. The kernel's own interface:

- cgroup v2 (``cgroup2`` mounted with ``cpu`` in its ``cgroup.controllers``): ``cpu.max`` =
  ``"QUOTA PERIOD"`` in microseconds, e.g. ``"10000 100000"`` for 10 %;
- cgroup v1 (a ``cgroup`` mount with the ``cpu`` controller): ``cpu.cfs_period_us`` = 100000,
  then ``cpu.cfs_quota_us`` = 10000.

Whichever this kernel has (v2 where it has the controller, else v1). A cgroup of its own is made
under the hierarchy's root (``companion-quota-PID-N``) and removed at the end, after any process
left in it is killed. The child is moved in **before it execs**: it starts as ``/bin/sh``, stops
itself (``kill -STOP $$``), this process writes its pid to ``cgroup.procs`` and continues it, and
only then does it ``exec`` the command; the command never runs a cycle outside the quota. Its
children are born inside the cgroup.

The result carries the cgroup's own throttling counters (``cpu.stat``: ``nr_periods``,
``nr_throttled``, ``throttled_time`` in ns on v1, ``throttled_usec`` on v2): how many periods
the command wanted more than its quota. Needs root (creating a cgroup); a clean error otherwise,
or where there is no ``cpu`` controller. docs/performance.md ("The Pi stand-in") has the method.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Final

from companion.errors import CompanionError

MOUNTINFO: Final = Path("/proc/self/mountinfo")
MIN_QUOTA_US: Final = 1000
"""The kernel refuses a CFS quota below 1 ms (``cpu.cfs_quota_us`` and ``cpu.max`` alike)."""
MIN_PERIOD_US: Final = 1000
MAX_PERIOD_US: Final = 1_000_000
WRAPPER: Final = 'kill -STOP $$ && exec "$@"'
"""The child's first program: it stops itself until it is in the cgroup, then becomes the
command (``$@``: the command's words, never re-parsed by the shell)."""
_STOP_WAIT_S: Final = 5.0
_names = itertools.count()


class QuotaError(CompanionError):
    """A quota that cannot be set: not root, no ``cpu`` controller, a cgroup file refused, or a
    quota the kernel does not take. The message says which and what to do."""


@dataclass(frozen=True, slots=True)
class CpuQuota:
    """A share of one core: ``percent`` of every ``period_us``.

    Raises:
        QuotaError: a period outside 1 ms..1 s, or a share that makes a quota below 1 ms.
    """

    percent: float
    period_us: int = 100_000

    def __post_init__(self) -> None:
        if not MIN_PERIOD_US <= self.period_us <= MAX_PERIOD_US:
            raise QuotaError(
                f"period {self.period_us} us is outside {MIN_PERIOD_US}..{MAX_PERIOD_US} us"
            )
        if not (math.isfinite(self.percent) and self.percent > 0) or self.quota_us < MIN_QUOTA_US:
            raise QuotaError(
                f"a quota of {self.percent} % of {self.period_us} us is below the kernel's "
                f"minimum of {MIN_QUOTA_US} us: use a larger share or a longer period"
            )

    @property
    def quota_us(self) -> int:
        """CPU time allowed per period (us)."""
        return round(self.percent / 100.0 * self.period_us)

    def writes(self, version: int) -> list[tuple[str, str]]:
        """The cgroup files to write, in order, and their contents."""
        if version == 2:
            return [("cpu.max", f"{self.quota_us} {self.period_us}")]
        # the period first: the quota is read against it
        return [
            ("cpu.cfs_period_us", str(self.period_us)),
            ("cpu.cfs_quota_us", str(self.quota_us)),
        ]


@dataclass(frozen=True, slots=True)
class Hierarchy:
    """Where the ``cpu`` controller is mounted: cgroup ``version`` 1 or 2 at ``path``."""

    version: int
    path: Path


@dataclass(frozen=True, slots=True)
class Throttling:
    """A cgroup's ``cpu.stat``: periods run, periods throttled, time throttled (s); CPU used (s,
    cgroup v2 only: v1 keeps it in the separate ``cpuacct`` controller)."""

    nr_periods: int
    nr_throttled: int
    throttled_s: float
    usage_s: float | None = None

    def __sub__(self, other: Throttling) -> Throttling:
        usage = (
            None if self.usage_s is None or other.usage_s is None else self.usage_s - other.usage_s
        )
        return Throttling(
            self.nr_periods - other.nr_periods,
            self.nr_throttled - other.nr_throttled,
            self.throttled_s - other.throttled_s,
            usage,
        )


def _unescape(field: str) -> str:
    """mountinfo writes space, tab, newline and backslash in a path as octal escapes."""
    for code, char in (("\\040", " "), ("\\011", "\t"), ("\\012", "\n"), ("\\134", "\\")):
        field = field.replace(code, char)
    return field


def parse_mountinfo(text: str) -> list[tuple[str, Path, frozenset[str]]]:
    """The cgroup mounts of a ``/proc/self/mountinfo`` text: (fstype, mount point, options)."""
    out = []
    for line in text.splitlines():
        left, sep, right = line.partition(" - ")
        fields, tail = left.split(), right.split()
        if not sep or len(fields) < 5 or len(tail) < 3:
            continue
        if tail[0] in ("cgroup", "cgroup2"):
            out.append((tail[0], Path(_unescape(fields[4])), frozenset(tail[2].split(","))))
    return out


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except OSError as exc:
        raise QuotaError(f"cannot read {path}: {exc.strerror or exc}") from None


def find_hierarchy(
    mountinfo: str, controllers: Callable[[Path], str] = lambda p: _read(p / "cgroup.controllers")
) -> Hierarchy:
    """The hierarchy that has the ``cpu`` controller: v2 where its ``cgroup.controllers`` lists
    it (a hybrid system mounts a v2 tree with no controllers beside the v1 ones), else v1.

    Raises:
        QuotaError: no cgroup mount has the ``cpu`` controller.
    """
    mounts = parse_mountinfo(mountinfo)
    for fstype, path, _ in mounts:
        if fstype == "cgroup2":
            with contextlib.suppress(QuotaError):
                if "cpu" in controllers(path).split():
                    return Hierarchy(2, path)
    for fstype, path, options in mounts:
        if fstype == "cgroup" and "cpu" in options:
            return Hierarchy(1, path)
    raise QuotaError(
        "no cgroup hierarchy has the cpu controller (mount cgroup2 with cpu in "
        "cgroup.controllers, or a cgroup v1 'cpu' hierarchy): a CPU quota cannot be set here"
    )


def parse_cpu_stat(text: str) -> Throttling:
    """A ``cpu.stat`` text (v1: ``throttled_time`` in ns; v2: ``throttled_usec``, ``usage_usec``).

    Raises:
        QuotaError: a text without ``nr_periods`` and ``nr_throttled``.
    """
    values: dict[str, int] = {}
    for line in text.splitlines():
        key, _, value = line.partition(" ")
        with contextlib.suppress(ValueError):
            values[key] = int(value)
    if "nr_periods" not in values or "nr_throttled" not in values:
        raise QuotaError(f"cpu.stat without throttling counters: {text[:80]!r}")
    if "throttled_usec" in values:
        throttled = values["throttled_usec"] / 1e6
    else:
        throttled = values.get("throttled_time", 0) / 1e9
    usage = values["usage_usec"] / 1e6 if "usage_usec" in values else None
    return Throttling(values["nr_periods"], values["nr_throttled"], throttled, usage)


def wrapper_argv(cmd: Sequence[str]) -> list[str]:
    """The child's command line: the stopping shell (:data:`WRAPPER`), then the command.

    Raises:
        QuotaError: an empty command.
    """
    if not cmd:
        raise QuotaError("no command to run under the quota")
    return ["/bin/sh", "-c", WRAPPER, "companion-quota", *cmd]


def _write(path: Path, text: str) -> None:
    try:
        path.write_text(text)
    except OSError as exc:
        raise QuotaError(f"cannot write {text!r} to {path}: {exc.strerror or exc}") from None


class QuotaCgroup:
    """A cgroup of its own with the quota set, removed on exit (its processes killed first).

    Args:
        quota: the share.
        hierarchy: where to make it (default: :func:`find_hierarchy` on this machine).
        name: the cgroup's directory name (default ``companion-quota-PID-N``).

    Raises:
        QuotaError: on entering, not root, no controller, or a file the kernel refuses.
    """

    def __init__(
        self, quota: CpuQuota, *, hierarchy: Hierarchy | None = None, name: str | None = None
    ) -> None:
        self.quota = quota
        self._hierarchy = hierarchy
        self.name = name or f"companion-quota-{os.getpid()}-{next(_names)}"
        self.path: Path | None = None
        self.version = 0

    def __enter__(self) -> QuotaCgroup:
        if os.geteuid() != 0:
            raise QuotaError(
                f"a CPU quota needs root to make a cgroup (running as uid {os.geteuid()}): "
                "run as root, or hold the command with systemd-run -p CPUQuota=... instead"
            )
        h = self._hierarchy or find_hierarchy(_read(MOUNTINFO))
        self.version = h.version
        # a v2 child gets the cpu files only if its parent hands the controller down
        if h.version == 2 and "cpu" not in _read(h.path / "cgroup.subtree_control").split():
            _write(h.path / "cgroup.subtree_control", "+cpu")
        path = h.path / self.name
        try:
            path.mkdir()
        except OSError as exc:
            raise QuotaError(f"cannot make the cgroup {path}: {exc.strerror or exc}") from None
        self.path = path
        try:
            for file, text in self.quota.writes(h.version):
                _write(path / file, text)
        except QuotaError:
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

    def _dir(self) -> Path:
        if self.path is None:
            raise QuotaError("the cgroup is not made yet (use QuotaCgroup as a context manager)")
        return self.path

    def add(self, pid: int) -> None:
        """Move process ``pid`` (its threads too) into the cgroup."""
        _write(self._dir() / "cgroup.procs", str(pid))

    def pids(self) -> list[int]:
        return [int(p) for p in _read(self._dir() / "cgroup.procs").split()]

    def stat(self) -> Throttling:
        """The cgroup's throttling counters since it was made."""
        return parse_cpu_stat(_read(self._dir() / "cpu.stat"))

    def close(self) -> None:
        """Kill what is left in the cgroup and remove it (bounded: 5 s)."""
        if self.path is None:
            return
        deadline = time.monotonic() + 5.0
        while True:
            try:
                left = self.pids()
            except QuotaError:
                left = []
            for pid in left:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            try:
                self.path.rmdir()
            except OSError as exc:
                if time.monotonic() > deadline:
                    raise QuotaError(
                        f"cannot remove the cgroup {self.path}: {exc.strerror or exc}"
                    ) from None
                time.sleep(0.05)
                continue
            self.path = None
            return


def spawn(cgroup: QuotaCgroup, cmd: Sequence[str], **popen: Any) -> subprocess.Popen[bytes]:
    """Start ``cmd`` inside ``cgroup``, moved in before it execs (:data:`WRAPPER`).

    Raises:
        QuotaError: the child did not stop, or could not be moved (it is killed, never run
            outside the quota).
    """
    proc: subprocess.Popen[bytes] = subprocess.Popen(wrapper_argv(cmd), **popen)
    try:
        _wait_stopped(proc)
        cgroup.add(proc.pid)
    except BaseException:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGKILL)
        with contextlib.suppress(ChildProcessError):
            proc.wait()
        raise
    os.kill(proc.pid, signal.SIGCONT)
    return proc


def _wait_stopped(proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + _STOP_WAIT_S
    while time.monotonic() < deadline:
        pid, status = os.waitpid(proc.pid, os.WNOHANG | os.WUNTRACED)
        if pid == 0:
            time.sleep(0.001)
            continue
        if os.WIFSTOPPED(status):
            return
        # it ended before stopping: Popen must not wait for it again
        proc.returncode = os.waitstatus_to_exitcode(status)
        raise QuotaError(
            f"the wrapper shell ended before the quota was set (exit {proc.returncode})"
        )
    raise QuotaError(f"the wrapper shell did not stop within {_STOP_WAIT_S} s")


@dataclass(frozen=True, slots=True)
class QuotaRun:
    """One command's run under a quota (:func:`run`)."""

    command: list[str]
    returncode: int
    cgroup_version: int
    files: list[tuple[str, str]]
    moved: str
    wall_s: float
    cpu_s: float
    cpu_percent: float
    throttling: Throttling


def run(cmd: Sequence[str], quota: CpuQuota, *, timeout_s: float | None = None) -> QuotaRun:
    """Run ``cmd`` to its end under ``quota`` in a cgroup of its own, and report.

    CPU is the reaped children's (``RUSAGE_CHILDREN``: the command and the children it waited
    for); on cgroup v2 the cgroup's own ``usage_usec`` is in :attr:`QuotaRun.throttling`.

    Raises:
        QuotaError: as :class:`QuotaCgroup` and :func:`spawn`; ``timeout_s`` passed (the
            command and its children are killed).
    """
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with QuotaCgroup(quota) as cg:
        t0 = time.monotonic()
        proc = spawn(cg, cmd)
        try:
            code = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            cg.close()  # kills the command and its children
            proc.wait()
            raise QuotaError(f"{cmd[0]} ran longer than {timeout_s} s: killed") from None
        wall = time.monotonic() - t0
        stat = cg.stat()
        files = quota.writes(cg.version)
        version = cg.version
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return QuotaRun(
        command=list(cmd),
        returncode=code,
        cgroup_version=version,
        files=files,
        moved="before exec",
        wall_s=round(wall, 3),
        cpu_s=round(cpu, 3),
        cpu_percent=round(100.0 * cpu / wall, 1) if wall > 0 else float("nan"),
        throttling=stat,
    )


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m companion.bench.speed.quota",
        description="Run a command held to a share of one core by a CPU quota (needs root).",
    )
    p.add_argument("--cpu", type=float, required=True, help="%% of one core, e.g. 10")
    p.add_argument("--period-us", type=int, default=100_000, help="CFS period (100000 us)")
    p.add_argument("--timeout", type=float, help="kill the command after this many s")
    p.add_argument("--json", type=Path, help="write the result here too")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD [ARGS...]")
    args = p.parse_args(argv)
    cmd = args.command[1:] if args.command[:1] == ["--"] else args.command
    try:
        result = run(cmd, CpuQuota(args.cpu, args.period_us), timeout_s=args.timeout)
    except QuotaError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    data = asdict(result)
    # on stderr: the command's own output keeps stdout
    for key, value in data.items():
        print(f"quota: {key:14s} {value}", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(data, indent=2))
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
