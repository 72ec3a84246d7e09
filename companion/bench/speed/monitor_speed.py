"""The monitor at fleet scale: ``python -m companion.bench.speed.monitor_speed``.

Twenty synthetic vehicles (:mod:`companion.sitl.fleet`: four motors at 10 Hz, the status
at 2 Hz, each through its own MqttPublisher) publish to a mosquitto on a free loopback port;
``companion monitor --web`` follows them, and headless Chromium shows the fleet page. Measured:

- message-to-screen latency: for every motor payload that reaches the screen, from the payload's
  build on the vehicle (its ``time``) to the page's DOM holding it (the page records it in
  ``window.monitorStats``; one clock, one machine). Requirement (issue 15): p95 <= 500 ms;
- the CPU of each process (monitor, publisher, broker), from /proc, over the measured window;
- the messages the monitor took and rejected in that window.

Needs mosquitto, chromium and chromium-driver (Debian) and selenium (the dev extra). Bounded:
it runs ``--warmup`` + ``--duration`` seconds and stops everything it started.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

from companion.util.hostinfo import cpu_model

REQUIRED_P95_MS: Final = 500.0
MOSQUITTO: Final = Path("/usr/sbin/mosquitto")
CHROMIUM: Final = Path("/usr/bin/chromium")
CHROMEDRIVER: Final = Path("/usr/bin/chromedriver")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _wait_port(port: int, proc: subprocess.Popen[bytes], timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args!r} exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port} after {timeout_s} s")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (s), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentile(values: Sequence[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


def _browser(profile: Path) -> Any:  # selenium has no stubs worth depending on
    from selenium import webdriver  # noqa: PLC0415 (a dev tool: import only when run)
    from selenium.webdriver.chrome.service import Service  # noqa: PLC0415

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--disable-dev-shm-usage",
        f"--user-data-dir={profile}",
        "--window-size=1400,1100",
    ):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(30)
    driver.set_script_timeout(30)
    return driver


def measure(vehicles: int, warmup_s: float, duration_s: float, page: str) -> dict[str, Any]:
    """One run; returns the numbers (see the module's doc)."""
    for tool in (MOSQUITTO, CHROMIUM, CHROMEDRIVER):
        if not tool.exists():
            raise SystemExit(
                f"{tool} is missing (apt-get install mosquitto chromium chromium-driver)"
            )
    procs: list[subprocess.Popen[bytes]] = []
    driver = None
    with tempfile.TemporaryDirectory(prefix="monitor-speed-") as tmp:
        d = Path(tmp)
        try:
            mqtt_port, web_port = _free_port(), _free_port()
            conf = d / "mosquitto.conf"
            conf.write_text(
                f"listener {mqtt_port} 127.0.0.1\nallow_anonymous true\n"
                + ("user root\n" if os.geteuid() == 0 else "")
            )
            broker = subprocess.Popen(
                [str(MOSQUITTO), "-c", str(conf)],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            procs.append(broker)
            _wait_port(mqtt_port, broker)
            url = f"mqtt://127.0.0.1:{mqtt_port}"
            with (d / "monitor.log").open("wb") as log:
                monitor = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "companion",
                        "monitor",
                        "--broker",
                        url,
                        "--web",
                        f"127.0.0.1:{web_port}",
                    ],
                    stdout=log,
                    stderr=log,
                )
            procs.append(monitor)
            _wait_port(web_port, monitor)
            total_s = warmup_s + duration_s + 5.0
            with (d / "synthetic.log").open("wb") as log:
                publisher = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "companion.sitl.fleet",
                        "--broker",
                        url,
                        "--vehicles",
                        str(vehicles),
                        "--duration",
                        str(total_s),
                    ],
                    stdout=log,
                    stderr=log,
                )
            procs.append(publisher)
            base = f"http://127.0.0.1:{web_port}"
            driver = _browser(d / "chromium")
            driver.get(base + (page if page.startswith("/") else "/" + page))
            time.sleep(warmup_s)
            driver.execute_script(
                "window.monitorStats.latencies = []; window.monitorStats.frames = 0"
            )
            snap0 = _snapshot(base)
            cpu0 = {p.pid: cpu_seconds(p.pid) for p in procs}
            t0 = time.monotonic()
            time.sleep(duration_s)
            wall = time.monotonic() - t0
            cpu1 = {p.pid: cpu_seconds(p.pid) for p in procs}
            snap1 = _snapshot(base)
            stats = driver.execute_script("return window.monitorStats")
        finally:
            if driver is not None:
                driver.quit()
            for p in reversed(procs):
                if p.poll() is None:
                    p.terminate()
            for p in procs:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=10)
    lat = [float(x) for x in stats["latencies"]]
    if not lat:
        raise SystemExit("the page recorded no latency: nothing reached the screen")
    cpu = {
        name: 100.0 * (cpu1[p.pid] - cpu0[p.pid]) / wall
        for name, p in zip(("broker", "monitor", "publisher"), procs, strict=True)
    }
    seen = {v["vehicle"] for v in snap1["vehicles"] if v["link"] == "online"}
    return {
        "vehicles": vehicles,
        "vehicles_online_on_page": len(seen),
        "page": page,
        "duration_s": round(wall, 2),
        "messages_per_s": round((snap1["accepted"] - snap0["accepted"]) / wall, 1),
        "rejected": snap1["rejected"] - snap0["rejected"],
        "frames_per_s": round(stats["frames"] / wall, 1),
        "latency_samples": len(lat),
        "latency_ms": {
            "p50": percentile(lat, 0.5),
            "p95": percentile(lat, 0.95),
            "p99": percentile(lat, 0.99),
            "max": max(lat),
        },
        "cpu_percent_of_one_core": {k: round(v, 1) for k, v in cpu.items()},
        "required_p95_ms": REQUIRED_P95_MS,
        "cpu": cpu_model() or platform.processor(),
        "cores": os.cpu_count(),
    }


def _snapshot(base: str) -> dict[str, Any]:
    with urllib.request.urlopen(base + "/api/snapshot", timeout=10) as r:
        snap: dict[str, Any] = json.load(r)
        return snap


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m companion.bench.speed.monitor_speed", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--warmup", type=float, default=5.0, help="s before measuring (default 5)")
    ap.add_argument("--duration", type=float, default=30.0, help="s measured (default 30)")
    ap.add_argument("--page", default="/", help="the page shown: / (fleet) or /vehicle/x500-01")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    r = measure(args.vehicles, args.warmup, args.duration, args.page)
    if args.json:
        print(json.dumps(r, indent=1))
    else:
        lat, cpu = r["latency_ms"], r["cpu_percent_of_one_core"]
        print(
            f"{r['vehicles']} vehicles ({r['vehicles_online_on_page']} online on the page), "
            f"{r['messages_per_s']} messages/s into the monitor, {r['rejected']} rejected, "
            f"{r['frames_per_s']} frames/s to the page {r['page']}"
        )
        print(
            f"message-to-screen latency over {r['latency_samples']} payloads: "
            f"p50 {lat['p50']:.0f} ms, p95 {lat['p95']:.0f} ms, p99 {lat['p99']:.0f} ms, "
            f"max {lat['max']:.0f} ms (required p95 <= {REQUIRED_P95_MS:.0f} ms)"
        )
        print(
            f"CPU (% of one core): monitor {cpu['monitor']}, publisher {cpu['publisher']}, "
            f"broker {cpu['broker']}; {r['cpu']}, {r['cores']} cores"
        )
    return 0 if r["latency_ms"]["p95"] <= REQUIRED_P95_MS else 1


if __name__ == "__main__":
    sys.exit(main())
