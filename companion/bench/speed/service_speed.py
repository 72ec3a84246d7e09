"""The onboard service in its own process, as on the Pi:
``python -m companion.bench.speed.service_speed``.

``companion run`` (unchanged, its own interpreter) reads a simulated aircraft's CAN bus from
this process over loopback TCP (python-can's ``socketcand`` interface against
:class:`~companion.sitl.socketcand_relay.SocketcandRelay`), with 4 ESC nodes at 100 Hz obeying a
flight controller's esc.RawCommand at 100 Hz, plus ``--unrelated`` frames/s of other traffic
(random ids of other DroneCAN types), and talks MAVLink to the mock PX4 over loopback UDP.

Measured, for issue 29's targets (docs/performance.md):

- frame to decision: the relay stamps each frame with the wall clock as it writes it (as
  SocketCAN's kernel stamps do); the service measures that stamp to the Pipeline's and the
  response stage's decision for every ESC reading (``source`` latency: TCP, python-can's
  parser, the reader thread, the loop), and the reader's own arrival stamp to the decision
  (``decision`` latency); p50 and p99 over the service's newest 10,000 readings, max over the
  whole run, from the service's own record at its stop (``service_stop`` in its input log);
- readings decided (the service's count) against readings sent (the ESC nodes' esc.Status
  transfers from the service's connection to its stop), the monitored fraction (the share of
  spinning motor-samples in a deciding state, the status topic's figure) and the events the
  service recorded (``not_monitoring`` by reason, so an ``overloaded`` one shows);
- the service's CPU (utime + stime from /proc over the measured window, % of one core), its
  RSS at the window's start and end (growth) and its peak (VmHWM), its niceness;
- that the service sent nothing on the bus (the relay counts ``< send >``).

Options for the loaded and slow machines: ``--quota PCT`` holds the service process (only
it) to PCT % of one core by a CPU quota (:mod:`companion.bench.speed.quota`: the Pi stand-in),
with the cgroup's throttling counters over the window; ``--load N`` runs N busy processes at
nice 0 for the whole run (:mod:`companion.bench.speed.loaded`); ``--reader NAME`` sets the
service's ``[can] reader``; ``--compare python,c`` measures once per reader, one after the
other, and prints them side by side.

The driver (ESC physics, the unrelated traffic, the relay, the mock PX4) runs in this process
on the same 2 cores, so the figures include that competition. Bounded: ``--duration`` s (at most
an hour), the service's stop ``--stop-timeout`` s, then it is killed.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

from pymavlink.dialects.v20 import common as mav2

from companion.bench.speed.loaded import BusyLoad, proc_cpu_s, proc_status_mb
from companion.bench.speed.quota import CpuQuota, QuotaCgroup, QuotaError, Throttling, spawn
from companion.io.logs.input_log import OtherRecord, read_input_log
from companion.sitl.mock_px4 import MockPx4
from companion.sitl.rt_aircraft import RealTimeAircraft, write_params
from companion.sitl.socketcand_relay import SocketcandRelay
from companion.telemetry import EscReading
from companion.util.hostinfo import cpu_model

# issue 29's targets (docs/performance.md)
TARGET_CPU_PERCENT: Final = 4.0
TARGET_P50_MS: Final = 0.3
TARGET_P99_MS: Final = 1.0
TARGET_QUOTA_P99_MS: Final = 20.0
TARGET_MONITORED: Final = 0.95
TARGET_RSS_MB: Final = 80.0
DECIDED_SLACK: Final = 0.999
"""Readings decided / sent for "every reading": the few in flight at the stop are not a loss."""
MAX_DURATION_S: Final = 3600.0
_RSS_EVERY_S: Final = 5.0


def with_reader(params_text: str, reader: str) -> str:
    """The params text with ``reader = "NAME"`` in its ``[can]`` table.

    Raises:
        ValueError: a text without exactly one ``[can]`` table, or a name that is not a word.
    """
    if not reader.replace("_", "").isalnum():
        raise ValueError(f"--reader {reader!r}: a reader is a name such as c or python")
    if params_text.count("\n[can]\n") != 1:
        raise ValueError("the params have no single [can] table to set the reader in")
    return params_text.replace("\n[can]\n", f'\n[can]\nreader = "{reader}"\n')


def parse_readers(text: str) -> list[str]:
    """``--compare``'s list: two or more distinct reader names, comma-separated.

    Raises:
        argparse.ArgumentTypeError: fewer than two, a repeat, or an empty name.
    """
    names = [n.strip() for n in text.split(",")]
    if len(names) < 2 or "" in names or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(
            f"--compare {text!r}: two or more distinct readers, e.g. python,c"
        )
    return names


def event_counts(records: Sequence[OtherRecord]) -> dict[str, int]:
    """The recorded events by kind, ``not_monitoring`` (and any with a reason) by reason too."""
    counts: collections.Counter[str] = collections.Counter()
    for r in records:
        if r.kind != "event":
            continue
        kind, reason = str(r.fields.get("kind", "")), str(r.fields.get("reason") or "")
        counts[f"{kind}:{reason}" if reason else kind] += 1
    return dict(sorted(counts.items()))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _tail(path: Path, n: int = 5) -> str:
    with contextlib.suppress(OSError):
        return " | ".join(path.read_text(errors="replace").strip().splitlines()[-n:])
    return ""


def _loadavg() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


class _Window:
    """What the measured window reads of the service and its surroundings, at one instant."""

    def __init__(
        self, pid: int, cg: QuotaCgroup | None, load: BusyLoad, relay: SocketcandRelay
    ) -> None:
        self.t = time.monotonic()
        self.cpu = proc_cpu_s(pid)
        self.rss = proc_status_mb(pid, "VmRSS")
        self.throttling: Throttling | None = cg.stat() if cg is not None else None
        self.load_cpu = load.cpu_s()
        # the relay's counts over the window only (it runs on through the service's stop)
        self.frames, self.unrelated = relay.frames, relay.unrelated_sent
        self.loadavg = _loadavg()


def _start_service(params: Path, work: Path, cg: QuotaCgroup | None) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "companion", "run", "--params", str(params)]
    env = {**os.environ, "STATE_DIRECTORY": str(work / "state")}
    with (work / "service.log").open("wb") as err:
        kw: dict[str, Any] = {"env": env, "stdout": subprocess.DEVNULL, "stderr": err}
        return spawn(cg, cmd, **kw) if cg is not None else subprocess.Popen(cmd, **kw)


def _outrank(nice: int) -> int | None:
    """This process' threads (the simulated ESCs, the relay, the mock PX4: the stand-ins for
    hardware, which no load on the companion's cores can delay) at ``nice``, after the service
    has been started at its own; the niceness set, or None where it cannot be (not root)."""
    try:
        for tid in os.listdir("/proc/self/task"):
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
    except (OSError, ValueError):
        return None
    return nice


def _stop(proc: subprocess.Popen[bytes], timeout_s: float) -> float | None:
    """SIGTERM, then SIGKILL after ``timeout_s``: the seconds it took to stop by itself, or
    None (killed)."""
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None
    return time.monotonic() - t0


async def _run_window(
    args: argparse.Namespace,
    proc: subprocess.Popen[bytes],
    cg: QuotaCgroup | None,
    load: BusyLoad,
    relay: SocketcandRelay,
) -> tuple[_Window, _Window, float, float]:
    """Warm-up, then the measured window: its two ends, the peak RSS sampled in it, VmHWM."""
    await asyncio.sleep(args.warmup)
    w0 = _Window(proc.pid, cg, load, relay)
    rss_max, end = w0.rss, w0.t + args.duration
    while (left := end - time.monotonic()) > 0 and proc.poll() is None:
        await asyncio.sleep(min(_RSS_EVERY_S, left))
        with contextlib.suppress(OSError):
            rss_max = max(rss_max, proc_status_mb(proc.pid, "VmRSS"))
    if proc.poll() is not None:
        raise SystemExit(f"the service ended during the measurement (exit {proc.returncode})")
    w1 = _Window(proc.pid, cg, load, relay)
    return w0, w1, rss_max, proc_status_mb(proc.pid, "VmHWM")


async def _measure(args: argparse.Namespace, work: Path, reader: str | None) -> dict[str, Any]:
    mav_port = _free_udp_port()
    with contextlib.ExitStack() as stack:
        load = stack.enter_context(
            BusyLoad(args.load, args.warmup + args.duration + args.stop_timeout + 60.0)
        )
        cg = stack.enter_context(QuotaCgroup(CpuQuota(args.quota))) if args.quota else None
        async with RealTimeAircraft() as aircraft:
            with SocketcandRelay(aircraft.bus(), unrelated_per_s=args.unrelated) as relay:
                params = write_params(
                    work,
                    mavlink_port=mav_port,
                    mqtt_url=None,
                    policy="advisory",
                    bus=f"socketcand:127.0.0.1:{relay.port}/can0",
                )
                if reader is not None:
                    params.write_text(with_reader(params.read_text(), reader))
                with MockPx4(mav_port) as mock:
                    mock.set_state(
                        armed=True,
                        landed_state=mav2.MAV_LANDED_STATE_IN_AIR,
                        relative_alt_m=20.0,
                        mode="POSCTL",
                    )
                    _outrank(0)  # the service starts at the normal priority (a second reader too)
                    proc = _start_service(params, work, cg)
                    driver_nice = _outrank(args.driver_nice)
                    try:
                        deadline = time.monotonic() + 30
                        while relay.clients == 0:
                            if proc.poll() is not None or time.monotonic() > deadline:
                                raise SystemExit(
                                    "the service did not connect: "
                                    + (_tail(work / "service.log") or "no output")
                                )
                            # short: readings sent before the count starts would look decided
                            # without being sent
                            await asyncio.sleep(0.01)
                        sent0 = sum(n.statuses_sent for n in aircraft.nodes)
                        nice = os.getpriority(os.PRIO_PROCESS, proc.pid)
                        load_nice = load.niceness()
                        w0, w1, rss_max, hwm = await _run_window(args, proc, cg, load, relay)
                    finally:
                        stopped = _stop(proc, args.stop_timeout)
                    # at its end: it decides readings until it stops, so sent counts as long
                    sent1 = sum(n.statuses_sent for n in aircraft.nodes)
                    sends = relay.client_sends
    summary, events, logged = _read_log(work)
    dt = w1.t - w0.t
    out: dict[str, Any] = {
        "machine": f"{cpu_model()}, {os.cpu_count()} CPUs, {platform.python_version()}",
        "loadavg_start_end": f"{w0.loadavg} / {w1.loadavg}",
        "reader": reader or "(default)",
        "quota_percent": args.quota,
        "load_processes": f"{args.load} at nice {sorted(set(load_nice))}" if args.load else 0,
        "load_cpu_percent": round(100.0 * (w1.load_cpu - w0.load_cpu) / dt, 1),
        "duration_s": round(dt, 1),
        "relay_frames_per_s": round((w1.frames - w0.frames) / dt, 0),
        "unrelated_frames_per_s": round((w1.unrelated - w0.unrelated) / dt, 0),
        "service_cpu_percent": round(100.0 * (w1.cpu - w0.cpu) / dt, 1),
        "service_nice": nice,
        "driver_nice": driver_nice,
        **_quota_fields(w0.throttling, w1.throttling),
        "service_rss_start_end_mb": f"{w0.rss:.1f} / {w1.rss:.1f}",
        "service_rss_growth_mb": round(w1.rss - w0.rss, 1),
        "service_rss_sampled_max_mb": round(rss_max, 1),
        "service_rss_peak_mb": round(hwm, 1),
        "service_sent_on_can": sends,
        "service_internal_errors": summary.get("internal_errors"),
        "service_exit": proc.returncode if stopped is not None else "killed",
        "service_stop_s": round(stopped, 2) if stopped is not None else f"> {args.stop_timeout}",
        "readings_sent": sent1 - sent0,
        "readings_decided": summary.get("readings"),
        "readings_logged": logged,
        "monitored_fraction": _round(summary.get("monitored_fraction"), 4),
        "service_reader": summary.get("reader"),
        # the C intake's counts (overloads, drops, its own decided count and lag), if any
        **{
            k: v
            for k, v in summary.items()
            if k.startswith(("intake_", "drain")) or "overload" in k or "dropped" in k
        },
        **{k: v for k, v in summary.items() if k.startswith(("source_", "decision_", "loop_"))},
        "events": events,
    }
    # the service's own count; the input log's where a killed service left no summary
    readings = out["readings_decided"] if isinstance(out["readings_decided"], int) else logged
    out["decided_fraction"] = (
        round(readings / out["readings_sent"], 4) if out["readings_sent"] else None
    )
    return out


def _round(value: object, digits: int) -> object:
    return round(value, digits) if isinstance(value, float) else value


def _quota_fields(a: Throttling | None, b: Throttling | None) -> dict[str, Any]:
    if a is None or b is None:
        return {}
    d = b - a
    return {
        "quota_periods_throttled": f"{d.nr_throttled} of {d.nr_periods}",
        "quota_throttled_s": round(d.throttled_s, 2),
    }


def _read_log(work: Path) -> tuple[dict[str, Any], dict[str, int], int]:
    """The service's stop summary, its events and the readings it recorded (each one it
    decided), from its input log (nothing if it has none)."""
    logs = sorted((work / "recordings").glob("*.flight"))
    if not logs:
        return {}, {}, 0
    summary: dict[str, Any] = {}
    others: list[OtherRecord] = []
    readings = 0
    for log in logs:  # one power-on, rotated: its files in sequence order
        with read_input_log(log) as records:
            for r in records:
                if isinstance(r, EscReading):
                    readings += 1
                elif isinstance(r, OtherRecord):
                    others.append(r)
                    if r.kind == "service_stop":
                        summary = dict(r.fields)
    return summary, event_counts(others), readings


def checks(result: dict[str, Any], *, quota: bool, load: bool) -> list[tuple[str, bool]]:
    """Issue 29's targets that apply to this run (the plain run's, the quota's, the load's)."""

    def num(key: str, missing: float) -> float:
        # a figure the run did not produce fails its check, whichever way the check points
        v = result.get(key)
        return float(v) if isinstance(v, int | float) else missing

    def at_most(key: str, limit: float) -> bool:
        return num(key, float("inf")) <= limit

    def at_least(key: str, limit: float) -> bool:
        return num(key, float("-inf")) >= limit

    overloads = sum(n for k, n in result.get("events", {}).items() if "overload" in k)
    overloads += int(num("intake_overloads", 0.0))
    out = [
        ("RSS <= 80 MB", at_most("service_rss_peak_mb", TARGET_RSS_MB)),
        ("nothing sent on CAN", result.get("service_sent_on_can") == 0),
        # a run whose service counted internal errors measured a broken path, not a slow one
        ("no internal errors", result.get("service_internal_errors") == 0),
        ("every reading decided", at_least("decided_fraction", DECIDED_SLACK)),
    ]
    if quota:
        out += [
            ("frame to decision p99 <= 20 ms", at_most("source_p99_ms", TARGET_QUOTA_P99_MS)),
            ("frame to decision max <= 20 ms", at_most("source_max_ms", TARGET_QUOTA_P99_MS)),
            ("no overload reported", overloads == 0),
        ]
    elif not load:
        out += [
            ("CPU <= 4 % of one core", at_most("service_cpu_percent", TARGET_CPU_PERCENT)),
            ("frame to decision p50 <= 0.3 ms", at_most("source_p50_ms", TARGET_P50_MS)),
            ("frame to decision p99 <= 1 ms", at_most("source_p99_ms", TARGET_P99_MS)),
        ]
    if load:
        out.append(("monitored >= 95 %", at_least("monitored_fraction", TARGET_MONITORED)))
    return out


def _print(results: dict[str, dict[str, Any]], args: argparse.Namespace) -> None:
    labels = list(results)
    keys: list[str] = []
    for r in results.values():
        keys += [k for k in r if k not in keys]
    width = max(24, *(len(str(r.get("reader", ""))) for r in results.values()))
    if len(labels) > 1:
        print(f"{'':30s} " + " ".join(f"{lb:>{width}s}" for lb in labels))
    for k in keys:
        cells = [str(results[lb].get(k, "")) for lb in labels]
        print(f"{k:30s} " + " ".join(f"{c:>{width}s}" for c in cells))
    for lb, r in results.items():
        if "error" in r:
            continue
        for name, ok in checks(r, quota=bool(args.quota), load=bool(args.load)):
            print(
                f"{'met' if ok else 'NOT MET':8s} {name}" + (f" ({lb})" if len(labels) > 1 else "")
            )


def _arguments(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--duration", type=float, default=30.0, help="measured seconds (30)")
    p.add_argument("--warmup", type=float, default=5.0, help="seconds before measuring (5)")
    p.add_argument("--unrelated", type=int, default=5000, help="other frames/s (5000)")
    p.add_argument("--quota", type=float, help="hold the service to PCT %% of one core (root)")
    p.add_argument("--load", type=int, default=0, help="N busy processes at nice 0 (0)")
    p.add_argument(
        "--driver-nice",
        type=int,
        default=-10,
        help="the benchmark's own niceness once the service runs (-10, root): the simulated "
        "ESCs and flight controller stand for hardware, which a load on the companion's "
        "cores cannot delay (at 0 they share the load's starvation, and their late frames "
        "read as the service's gaps)",
    )
    readers = p.add_mutually_exclusive_group()
    readers.add_argument("--reader", help='the service\'s [can] reader ("c", "python")')
    readers.add_argument("--compare", type=parse_readers, help="readers to measure, e.g. python,c")
    p.add_argument("--stop-timeout", type=float, default=60.0, help="s for the service to stop")
    p.add_argument("--json", type=Path, help="write the result here too")
    p.add_argument("--keep", type=Path, help="keep the service's log and recordings here")
    args = p.parse_args(argv)
    if args.keep is not None and args.keep.exists() and any(args.keep.iterdir()):
        p.error(f"--keep {args.keep}: not empty")
    if not 0 < args.duration <= MAX_DURATION_S or not 0 <= args.warmup <= 600:
        p.error(f"--duration in (0, {MAX_DURATION_S:.0f}] s, --warmup in [0, 600] s")
    if args.quota is not None and not 0 < args.quota <= 100 * (os.cpu_count() or 1):
        p.error("--quota is a share of one core in %, e.g. 10")
    if not 0 < args.stop_timeout <= 600:
        p.error("--stop-timeout in (0, 600] s")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = _arguments(argv)
    readers: list[str | None] = list(args.compare) if args.compare else [args.reader]
    results: dict[str, dict[str, Any]] = {}
    for reader in readers:
        with contextlib.ExitStack() as stack:
            if args.keep is not None:
                # the service's log and recordings stay, one directory per reader
                work = args.keep / (reader or "service")
                work.mkdir(parents=True, exist_ok=False)
            else:
                tmp = tempfile.TemporaryDirectory(prefix="companion-service-bench-")
                work = Path(stack.enter_context(tmp))
            try:
                results[reader or "service"] = asyncio.run(_measure(args, work, reader))
            except (QuotaError, SystemExit, ValueError) as exc:
                if args.compare is None:
                    print(f"error: {exc}", file=sys.stderr)
                    return 2
                # one reader refused (not built yet, say) must not hide the other's figures
                results[reader or "service"] = {"reader": reader, "error": str(exc)}
    _print(results, args)
    if args.json:
        one = next(iter(results.values()))
        args.json.write_text(json.dumps(results if args.compare else one, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
