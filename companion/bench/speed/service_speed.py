"""The onboard service in its own process, as on the Pi:
``python -m companion.bench.speed.service_speed``.

``companion run`` (unchanged, its own interpreter) reads a simulated aircraft's CAN bus from
this process over loopback TCP (python-can's ``socketcand`` interface against
:class:`~companion.sitl.socketcand_relay.SocketcandRelay`), with 4 ESC nodes at 100 Hz obeying a
flight controller's esc.RawCommand at 100 Hz, plus ``--unrelated`` frames/s of other traffic
(random ids of other DroneCAN types), and talks MAVLink to the mock PX4 over loopback UDP.

Measured, for the issue's targets (docs/performance.md):

- frame to decision: the relay stamps each frame with the wall clock as it writes it (as
  SocketCAN's kernel stamps do); the service measures that stamp to the Pipeline's and the
  response stage's decision for every ESC reading (``source`` latency: TCP, python-can's
  parser, the reader thread, the loop), and the reader's own arrival stamp to the decision
  (``decision`` latency); p50, p99, max from the service's own record at its stop;
- the service's CPU (utime + stime from /proc over the measured window, % of one core) and
  its peak RSS (VmHWM);
- that the service sent nothing on the bus (the relay counts ``< send >``).

The driver (ESC physics, the unrelated traffic, the relay, the mock PX4) runs in this process
on the same 2 cores, so the figures include that competition. Bounded: ``--duration`` s.
"""

from __future__ import annotations

import argparse
import asyncio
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
from typing import Any

from pymavlink.dialects.v20 import common as mav2

from companion.io.logs.input_log import OtherRecord, read_input_log
from companion.sitl.mock_px4 import MockPx4
from companion.sitl.rt_aircraft import RealTimeAircraft, write_params
from companion.sitl.socketcand_relay import SocketcandRelay
from companion.util.hostinfo import cpu_model

TARGET_P99_MS = 2.0
TARGET_CPU_PERCENT = 10.0
TARGET_RSS_MB = 120.0
_TICKS = os.sysconf("SC_CLK_TCK")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS  # utime, stime


def _hwm_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1e3
    return float("nan")


async def _measure(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    mav_port = _free_udp_port()
    async with RealTimeAircraft() as aircraft:
        relay_bus = aircraft.bus()
        with SocketcandRelay(relay_bus, unrelated_per_s=args.unrelated) as relay:
            params = write_params(
                work,
                mavlink_port=mav_port,
                mqtt_url=None,
                policy="advisory",
                bus=f"socketcand:127.0.0.1:{relay.port}/can0",
            )
            with MockPx4(mav_port) as mock:
                mock.set_state(
                    armed=True,
                    landed_state=mav2.MAV_LANDED_STATE_IN_AIR,
                    relative_alt_m=20.0,
                    mode="POSCTL",
                )
                env = {**os.environ, "STATE_DIRECTORY": str(work / "state")}
                with (work / "service.log").open("wb") as err:
                    proc = subprocess.Popen(
                        [sys.executable, "-m", "companion", "run", "--params", str(params)],
                        env=env,
                        stdout=subprocess.DEVNULL,
                        stderr=err,
                    )
                try:
                    deadline = time.monotonic() + 30
                    while relay.clients == 0:
                        if proc.poll() is not None or time.monotonic() > deadline:
                            raise SystemExit(
                                f"the service did not connect; see {work / 'service.log'}"
                            )
                        await asyncio.sleep(0.1)
                    await asyncio.sleep(args.warmup)
                    cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
                    await asyncio.sleep(args.duration)
                    cpu1, t1 = _cpu_s(proc.pid), time.monotonic()
                    hwm = _hwm_mb(proc.pid)
                finally:
                    proc.send_signal(signal.SIGTERM)
                    try:
                        proc.wait(timeout=20)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
                frames, sends, unrelated_sent = (
                    relay.frames,
                    relay.client_sends,
                    relay.unrelated_sent,
                )
    (log,) = sorted((work / "recordings").glob("*.flight"))[-1:]
    summary: dict[str, Any] = {}
    with read_input_log(log) as records:
        for r in records:
            if isinstance(r, OtherRecord) and r.kind == "service_stop":
                summary = dict(r.fields)
    cpu_percent = 100.0 * (cpu1 - cpu0) / (t1 - t0)
    return {
        "machine": f"{cpu_model()}, {os.cpu_count()} CPUs, {platform.python_version()}",
        "duration_s": round(t1 - t0, 1),
        "relay_frames_per_s": round(frames / (t1 - t0 + args.warmup), 0),
        "unrelated_frames_per_s": round(unrelated_sent / (t1 - t0 + args.warmup), 0),
        "service_cpu_percent": round(cpu_percent, 1),
        "service_rss_peak_mb": round(hwm, 1),
        "service_sent_on_can": sends,
        "service_exit": proc.returncode,
        **{k: v for k, v in summary.items() if k.startswith(("source_", "decision_", "loop_"))},
        "readings": summary.get("readings"),
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=30.0, help="measured seconds (30)")
    p.add_argument("--warmup", type=float, default=5.0, help="seconds before measuring (5)")
    p.add_argument("--unrelated", type=int, default=5000, help="other frames/s (5000)")
    p.add_argument("--json", type=Path, help="write the result here too")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="companion-service-bench-") as tmp:
        result = asyncio.run(_measure(args, Path(tmp)))
    for k, v in result.items():
        print(f"{k:28s} {v}")
    checks = [
        ("frame to decision p99 <= 2 ms", (result.get("source_p99_ms") or 1e9) <= TARGET_P99_MS),
        ("CPU <= 10 % of one core", result["service_cpu_percent"] <= TARGET_CPU_PERCENT),
        ("RSS < 120 MB", result["service_rss_peak_mb"] < TARGET_RSS_MB),
        ("nothing sent on CAN", result["service_sent_on_can"] == 0),
    ]
    for name, ok in checks:
        print(f"{'met' if ok else 'NOT MET':8s} {name}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
