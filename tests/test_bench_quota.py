"""The Pi stand-in (companion/bench/speed/quota.py), the load (loaded.py) and the service
benchmark's pure parts (service_speed.py): the cgroup files and their contents, the hierarchy
found from mountinfo, the throttling counters, the child moved in before it execs, the params'
reader, the checks. One real run under a quota needs root and a cpu controller (``needs_root``:
it skips elsewhere, saying why)."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

from companion.bench.speed import quota as q
from companion.bench.speed.loaded import BusyLoad, LoadError, spin_argv
from companion.bench.speed.service_speed import (
    checks,
    event_counts,
    parse_readers,
    with_reader,
)
from companion.io.logs.input_log import OtherRecord
from companion.sitl.rt_aircraft import write_params

# this machine's: cgroup v1 controllers beside a cgroup2 tree that has none (hybrid)
HYBRID = """\
32 23 0:29 / /sys/fs/cgroup rw,relatime - tmpfs tmpfs rw,mode=755
33 32 0:30 / /sys/fs/cgroup/cpu rw,relatime - cgroup cgroup rw,cpu
34 32 0:31 / /sys/fs/cgroup/cpuacct rw,relatime - cgroup cgroup rw,cpuacct
36 32 0:33 / /sys/fs/cgroup/memory rw,relatime - cgroup cgroup rw,memory
42 32 0:39 / /sys/fs/cgroup/unified rw,relatime - cgroup2 cgroup2 rw
"""
V2_ONLY = "30 23 0:26 / /sys/fs/cgroup rw,nosuid - cgroup2 cgroup2 rw,nsdelegate\n"
V1_JOINED = "25 23 0:22 / /sys/fs/cgroup/cpu\\040acct rw - cgroup cgroup rw,cpu,cpuacct\n"


def test_quota_files_v2_and_v1() -> None:
    ten = q.CpuQuota(10)
    assert ten.quota_us == 10_000
    assert ten.writes(2) == [("cpu.max", "10000 100000")]
    assert ten.writes(1) == [("cpu.cfs_period_us", "100000"), ("cpu.cfs_quota_us", "10000")]
    assert q.CpuQuota(25, period_us=20_000).writes(2) == [("cpu.max", "5000 20000")]
    assert q.CpuQuota(150).writes(1)[1] == ("cpu.cfs_quota_us", "150000")  # more than a core


@pytest.mark.parametrize(
    ("percent", "period"),
    [(0.0, 100_000), (-5.0, 100_000), (float("nan"), 100_000), (float("inf"), 100_000),
     (0.5, 100_000), (10.0, 500), (10.0, 2_000_000)],
)  # fmt: skip
def test_quota_refused(percent: float, period: int) -> None:
    with pytest.raises(q.QuotaError):
        q.CpuQuota(percent, period_us=period)


def test_hierarchy_from_mountinfo() -> None:
    def controllers(listing: dict[str, str]) -> Callable[[Path], str]:
        return lambda p: listing[str(p)]

    # hybrid: the v2 tree lists no cpu, so the v1 cpu hierarchy is the one
    hybrid = q.find_hierarchy(HYBRID, controllers({"/sys/fs/cgroup/unified": ""}))
    assert hybrid == q.Hierarchy(1, Path("/sys/fs/cgroup/cpu"))
    v2 = q.find_hierarchy(V2_ONLY, controllers({"/sys/fs/cgroup": "cpuset cpu io memory pids"}))
    assert v2 == q.Hierarchy(2, Path("/sys/fs/cgroup"))
    # a mount point with a space, and cpu joined with cpuacct
    assert q.find_hierarchy(V1_JOINED) == q.Hierarchy(1, Path("/sys/fs/cgroup/cpu acct"))
    with pytest.raises(q.QuotaError, match="no cgroup hierarchy has the cpu controller"):
        q.find_hierarchy(V2_ONLY, controllers({"/sys/fs/cgroup": "memory pids"}))
    with pytest.raises(q.QuotaError):
        q.find_hierarchy("")


def test_cpu_stat_v1_and_v2() -> None:
    v1 = q.parse_cpu_stat("nr_periods 36\nnr_throttled 30\nthrottled_time 3123696522\n")
    assert v1 == q.Throttling(36, 30, 3.123696522, None)
    v2 = q.parse_cpu_stat(
        "usage_usec 2500000\nuser_usec 2000000\nsystem_usec 500000\n"
        "nr_periods 50\nnr_throttled 10\nthrottled_usec 40000\n"
    )
    assert v2 == q.Throttling(50, 10, 0.04, 2.5)
    d = v2 - q.Throttling(20, 4, 0.01, 1.0)
    assert (d.nr_periods, d.nr_throttled, d.usage_s) == (30, 6, 1.5)
    assert d.throttled_s == pytest.approx(0.03)
    with pytest.raises(q.QuotaError, match="without throttling counters"):
        q.parse_cpu_stat("usage_usec 1\n")


def test_wrapper_argv() -> None:
    argv = q.wrapper_argv(["echo", "a b", "$HOME"])
    assert argv[:4] == ["/bin/sh", "-c", 'kill -STOP $$ && exec "$@"', "companion-quota"]
    assert argv[4:] == ["echo", "a b", "$HOME"]
    with pytest.raises(q.QuotaError, match="no command"):
        q.wrapper_argv([])


class _Recording(q.QuotaCgroup):
    """A cgroup that only records the pid it is handed, and what state that process is in."""

    def __init__(self, fail: bool = False) -> None:
        super().__init__(q.CpuQuota(10))
        self.fail = fail
        self.added: list[tuple[int, str]] = []

    def add(self, pid: int) -> None:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        self.added.append((pid, state))
        if self.fail:
            raise q.QuotaError("refused")


def test_spawn_moves_the_child_while_it_is_stopped() -> None:
    cg = _Recording()
    proc = q.spawn(cg, ["printf", "%s|", "a b", "$HOME"], stdout=subprocess.PIPE)
    out, _ = proc.communicate(timeout=30)
    assert cg.added == [(proc.pid, "T")]  # stopped: not yet the command
    assert out == b"a b|$HOME|"  # every word as given, none re-read by the shell
    assert proc.returncode == 0


def test_spawn_never_runs_the_command_when_the_move_fails(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    with pytest.raises(q.QuotaError, match="refused"):
        q.spawn(_Recording(fail=True), ["touch", str(marker)])
    assert not marker.exists()


def test_cgroup_writes_into_its_own_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    (tmp_path / "cgroup.subtree_control").write_text("memory\n")
    cg = q.QuotaCgroup(q.CpuQuota(10), hierarchy=q.Hierarchy(2, tmp_path), name="t1").__enter__()
    assert cg.path == tmp_path / "t1"
    assert (tmp_path / "t1" / "cpu.max").read_text() == "10000 100000"
    assert (tmp_path / "cgroup.subtree_control").read_text() == "+cpu"  # handed down
    (tmp_path / "t1" / "cpu.max").unlink()  # a real cgroup's files go with its directory
    cg.close()
    assert not (tmp_path / "t1").exists()
    with q.QuotaCgroup(q.CpuQuota(20), hierarchy=q.Hierarchy(1, tmp_path), name="t2") as cg1:
        files = sorted(p.name for p in (tmp_path / "t2").iterdir())
        assert files == ["cpu.cfs_period_us", "cpu.cfs_quota_us"]
        assert (tmp_path / "t2" / "cpu.cfs_quota_us").read_text() == "20000"
        for p in (tmp_path / "t2").iterdir():
            p.unlink()
    assert cg1.path is None


def test_not_root_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    with pytest.raises(q.QuotaError, match="needs root"), q.QuotaCgroup(q.CpuQuota(10)):
        pass
    assert q.main(["--cpu", "10", "--", "true"]) == 2


def test_cli_refuses_a_bad_quota(capsys: pytest.CaptureFixture[str]) -> None:
    assert q.main(["--cpu", "0.1", "--", "true"]) == 2
    assert "below the kernel's minimum" in capsys.readouterr().err


def _controller_or_skip() -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root: a CPU quota makes a cgroup")
    try:
        q.find_hierarchy(q.MOUNTINFO.read_text())
    except q.QuotaError as exc:
        pytest.skip(str(exc))


@pytest.mark.needs_root
def test_real_quota_runs_the_command_inside_and_removes_the_cgroup() -> None:
    _controller_or_skip()
    result = q.run(["true"], q.CpuQuota(10))
    assert result.returncode == 0
    assert result.moved == "before exec"
    assert result.throttling.nr_periods >= result.throttling.nr_throttled >= 0
    assert q.run(["sh", "-c", "exit 3"], q.CpuQuota(50)).returncode == 3
    with q.QuotaCgroup(q.CpuQuota(10)) as cg:
        assert cg.path is not None
        name = cg.path.name
        proc = q.spawn(cg, ["cat", "/proc/self/cgroup"], stdout=subprocess.PIPE)
        out, _ = proc.communicate(timeout=30)
        quota_file = "cpu.max" if cg.version == 2 else "cpu.cfs_quota_us"
        assert (cg.path / quota_file).read_text().split()[0] == "10000"
        where = cg.path
    assert f"/{name}\n" in out.decode()  # the command itself saw itself inside
    assert not where.exists()


def test_busy_load_is_bounded_and_ends() -> None:
    for bad in (-1, 17):
        with pytest.raises(LoadError):
            BusyLoad(bad, 10.0)
    with pytest.raises(LoadError):
        BusyLoad(1, 0.0)
    assert spin_argv(3.0)[-1] == "3.0"
    with BusyLoad(1, 30.0) as load:
        procs = list(load.procs)
        assert load.running() == 1
        assert load.niceness() == [0]
    assert all(p.returncode is not None for p in procs)
    assert load.procs == []


def test_reader_goes_into_the_can_table(tmp_path: Path) -> None:
    text = write_params(tmp_path, mavlink_port=14540, mqtt_url=None).read_text()
    got = with_reader(text, "c")
    assert '[can]\nreader = "c"\nbus = ' in got
    assert got.replace('reader = "c"\n', "") == text
    with pytest.raises(ValueError, match="a reader is a name"):
        with_reader(text, 'c"\n[x]')
    with pytest.raises(ValueError, match="no single"):
        with_reader("[vehicle]\n", "c")


def test_compare_list() -> None:
    assert parse_readers("python, c") == ["python", "c"]
    for bad in ("python", "c,c", "python,,c"):
        with pytest.raises(Exception, match="two or more distinct"):
            parse_readers(bad)


def test_event_counts_by_reason() -> None:
    records = [
        OtherRecord("event", 1.0, {"kind": "not_monitoring", "reason": "overloaded"}),
        OtherRecord("event", 2.0, {"kind": "not_monitoring", "reason": "overloaded"}),
        OtherRecord("event", 3.0, {"kind": "command_lost", "reason": ""}),
        OtherRecord("service_stop", 4.0, {"readings": 3}),
    ]
    assert event_counts(records) == {"command_lost": 1, "not_monitoring:overloaded": 2}


def test_checks_fail_on_a_missing_figure_and_count_overloads() -> None:
    good = {
        "service_rss_peak_mb": 60.0,
        "service_sent_on_can": 0,
        "service_internal_errors": 0,
        "decided_fraction": 1.0,
        "source_p99_ms": 5.0,
        "source_max_ms": 9.0,
        "monitored_fraction": 0.99,
        "events": {},
    }
    assert all(ok for _, ok in checks(good, quota=True, load=True))
    bad = {**good, "events": {"not_monitoring:overloaded": 1}}
    assert dict(checks(bad, quota=True, load=False))["no overload reported"] is False
    counted = {**good, "intake_overloads": 2}  # the C intake's own count
    assert dict(checks(counted, quota=True, load=False))["no internal errors"] is True
    broken = {**good, "service_internal_errors": 222}
    assert dict(checks(broken, quota=False, load=True))["no internal errors"] is False
    assert dict(checks(counted, quota=True, load=False))["no overload reported"] is False
    missing = {"service_sent_on_can": 0}
    loaded = dict(checks(missing, quota=False, load=True))
    assert loaded["no internal errors"] is False  # a summary that never came
    assert loaded["every reading decided"] is False
    assert loaded["monitored >= 95 %"] is False
    assert "CPU <= 4 % of one core" not in loaded  # the loaded run's CPU is not the target's
    plain = dict(checks(missing, quota=False, load=False))
    assert plain["CPU <= 4 % of one core"] is False
    assert plain["frame to decision p99 <= 1 ms"] is False
