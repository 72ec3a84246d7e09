"""The dashboard in a real browser: Debian's Chromium and chromedriver, driven headless by
selenium, against ``companion monitor --web`` and a real mosquitto, with the synthetic fleet
publishing (``python -m companion.sitl.fleet``, the service's payload builders) until
the SITL demo lands. Screenshots go to screenshots/ (git-ignored) for people to look at.

Everything is loopback, every wait is bounded, and each process started here is stopped here.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from datetime import datetime
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

import pytest
from conftest import require, require_tool
from mosquitto import Mosquitto, accepts, free_port

T = TypeVar("T")
ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / "screenshots"
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
STEP_TIMEOUT_S = 20.0

pytestmark = pytest.mark.slow


def wait_for(what: str, probe: Callable[[], T | None], timeout_s: float = STEP_TIMEOUT_S) -> T:
    """Poll ``probe`` every 50 ms until it returns something truthy (bounded)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = probe()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.05)


@pytest.fixture(name="browser")
def fixture_browser(tmp_path: Path) -> Iterator[Any]:
    require_tool(
        CHROMIUM.exists() and CHROMEDRIVER.exists(),
        "chromium and chromium-driver",
        "apt-get install chromium chromium-driver",
    )
    require("selenium", "the dev extra: pip install -e '.[dev]'")
    from selenium import webdriver  # noqa: PLC0415 (after the check: a skip, not an error)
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
        f"--user-data-dir={tmp_path / 'chromium'}",
        "--window-size=1400,1100",
    ):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(STEP_TIMEOUT_S)
    driver.set_script_timeout(STEP_TIMEOUT_S)
    try:
        yield driver
    finally:
        driver.quit()


class Procs:
    """The monitor and the publisher, as processes; all stopped at the end."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        with (self.directory / f"{name}.log").open("wb") as log:  # the child keeps its own copy
            proc = subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=log, stderr=log)
        self.procs.append(proc)
        return proc

    def monitor(self, broker_url: str) -> str:
        port = free_port()
        proc = self.start(
            "monitor",
            "-m",
            "companion",
            "monitor",
            "--broker",
            broker_url,
            "--web",
            f"127.0.0.1:{port}",
        )
        wait_for("the dashboard to listen", lambda: proc.poll() is not None or accepts(port))
        assert proc.poll() is None, (self.directory / "monitor.log").read_text()
        return f"http://127.0.0.1:{port}"

    def fleet(self, broker_url: str, *args: str) -> None:
        self.start("synthetic", "-m", "companion.sitl.fleet", "--broker", broker_url, *args)

    def stop(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


@pytest.fixture(name="procs")
def fixture_procs(tmp_path: Path) -> Iterator[Procs]:
    procs = Procs(tmp_path)
    try:
        yield procs
    finally:
        procs.stop()


def js(driver: Any, script: str) -> Any:
    return driver.execute_script(script)


def shoot(driver: Any, name: str) -> Path:
    SHOTS.mkdir(exist_ok=True)
    path = SHOTS / name
    assert driver.save_screenshot(str(path)), path
    return path


def epoch(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def test_fault_shows_within_two_seconds_and_the_action_is_logged(
    browser: Any, procs: Procs, tmp_path: Path
) -> None:
    require_tool(
        shutil.which("mosquitto") is not None or Path("/usr/sbin/mosquitto").exists(),
        "mosquitto",
        "apt-get install mosquitto",
    )
    broker = Mosquitto(tmp_path / "broker")
    broker.start()
    try:
        base = procs.monitor(broker.url)
        procs.fleet(
            broker.url,
            "--vehicles",
            "3",
            "--duration",
            "40",
            "--fault-vehicle",
            "x500-01",
            "--fault-at",
            "6",
        )
        browser.get(base + "/")
        tiles = wait_for(
            "three vehicle tiles",
            lambda: js(
                browser, "return document.querySelectorAll('.tile[data-vehicle]').length === 3"
            ),
        )
        assert tiles
        shoot(browser, "monitor-fleet.png")
        browser.get(base + "/vehicle/x500-01")
        wait_for(
            "motor tiles",
            lambda: js(
                browser, "return document.querySelectorAll('.mtile[data-motor]').length === 4"
            ),
        )
        assert (
            js(browser, "return document.querySelector('.mtile[data-motor=\"2\"]').dataset.state")
            != "fault"
        )

        def fault_seen() -> float | None:
            state = js(
                browser,
                "const m = document.querySelector('.mtile[data-motor=\"2\"]');"
                "return m ? m.dataset.state : null",
            )
            return time.time() if state == "fault" else None

        seen_at = wait_for("motor 2 in fault", fault_seen, timeout_s=30.0)
        with urllib.request.urlopen(base + "/api/vehicle/x500-01", timeout=10) as r:
            detail = json.load(r)
        (fault,) = [e for e in detail["events"] if e.get("kind") == "fault"]
        lag = seen_at - epoch(fault["time"])
        assert lag <= 2.0, f"the fault tile turned {lag:.2f} s after the fault's confirmation"
        log = wait_for(
            "the action in the event log",
            lambda: js(
                browser,
                "return [...document.querySelectorAll('#events tr')].map(r => r.textContent)"
                ".filter(t => t.includes('parachute') && t.includes('accepted')).join('|')",
            ),
        )
        assert "critical" in log
        # the event's time reads as a clock (a live vehicle's) or flight seconds, not epoch
        assert re.search(r"\d\d:\d\d:\d\d\.\d\d|\d\.\d\d s", log), log
        assert "FAULT motor 2" in js(browser, "return document.getElementById('alert').textContent")
        time.sleep(1.0)  # a second of plot after the fault, for the people looking
        shoot(browser, "monitor-vehicle.png")
        browser.get(base + "/")
        wait_for(
            "the fleet tile in alarm",
            lambda: js(
                browser,
                "return document.querySelector('.tile.alarm[data-vehicle=\"x500-01\"]') !== null",
            ),
        )
        shoot(browser, "monitor-fleet-alarm.png")
        stats = js(browser, "return window.monitorStats")
        assert stats["frames"] > 0
    finally:
        broker.kill()


def test_broker_down_shows_unreachable_and_recovers(
    browser: Any, procs: Procs, tmp_path: Path
) -> None:
    broker = Mosquitto(tmp_path / "broker")  # its port is chosen; nothing listens there yet
    try:
        base = procs.monitor(broker.url)
        browser.get(base + "/")

        def banner(state: str) -> bool:
            return bool(
                js(browser, f"return document.getElementById('broker').dataset.state === '{state}'")
            )

        wait_for("the broker unreachable banner", lambda: banner("broker_unreachable"))
        text = js(browser, "return document.getElementById('broker').textContent")
        assert "broker unreachable" in text
        assert str(broker.port) in text
        shoot(browser, "monitor-broker-unreachable.png")
        broker.start()
        procs.fleet(broker.url, "--vehicles", "1", "--duration", "30")
        wait_for("the banner to clear", lambda: banner("connected"))
        wait_for(
            "the vehicle once the broker is back",
            lambda: js(
                browser,
                "return document.querySelector("
                '\'.tile[data-vehicle="x500-01"][data-link="online"]\') !== null',
            ),
        )
        broker.kill()  # and down again while the page is open
        wait_for("the banner again", lambda: banner("broker_unreachable"))
    finally:
        broker.kill()


WIDTHS = (1280, 1400, 1920)
CLIPPED_JS = """
const out = [];
for (const tile of document.querySelectorAll(arguments[0])) {
  const box = tile.getBoundingClientRect();
  for (const e of [tile, ...tile.querySelectorAll('*')]) {
    if (e.matches('.last')) continue;  // the fleet tile's last event: an ellipsis by design
    const r = e.getBoundingClientRect();
    if (e.clientWidth > 0 && e.scrollWidth > e.clientWidth + 1)
      out.push(e.tagName + ' ' + JSON.stringify(e.textContent.slice(0, 40)) + ' scroll ' +
        e.scrollWidth + ' > client ' + e.clientWidth);
    else if (r.width > 0 && r.right > box.right + 0.5)
      out.push(e.tagName + ' ' + JSON.stringify(e.textContent.slice(0, 40)) + ' ends at ' +
        r.right.toFixed(1) + ' past its tile at ' + box.right.toFixed(1));
  }
}
return out;
"""
PLOT_PEAK_JS = """
const h = window.monitorPlots && window.monitorPlots[arguments[0]];
if (!h) return null;
const k = h.channels.indexOf(arguments[1]);
let top = -Infinity;
for (const [, values] of h.samples) if (values[k] !== null) top = Math.max(top, values[k]);
return {top: top, threshold: h.thresholds[k], samples: h.samples.length};
"""


def test_tiles_fit_the_fault_trace_crosses_its_line_and_the_landed_vehicle_shows(
    browser: Any, procs: Procs, tmp_path: Path
) -> None:
    """Issue 27, finding of deliverable 5 (headless Chromium, a confirmed D2): at 1,400 px
    the motor tiles clipped the predicted and threshold columns ("predic", "thr 1.8"); the
    trace of the motor that confirmed at 1.03x its threshold never reached the line (the
    10 Hz payload and the plot kept a sample of each interval, not its extreme); after the
    parachute the healthy motors read ``starting``. The synthetic fleet's fault crosses its
    threshold only between payloads (companion.sitl.fleet), then the vehicle lands. At 1,280,
    1,400 and 1,920 px: no element of a tile is wider than its box or runs past the tile,
    the plotted maximum of the confirmed channel is over its threshold, and the stopped
    motors show ``disarmed``. Screenshots in the test's tmp dir."""
    from companion.sitl.fleet import FAULT_CHANNEL  # noqa: PLC0415 (the test's own import)

    require_tool(
        shutil.which("mosquitto") is not None or Path("/usr/sbin/mosquitto").exists(),
        "mosquitto",
        "apt-get install mosquitto",
    )
    broker = Mosquitto(tmp_path / "broker")
    broker.start()
    try:
        base = procs.monitor(broker.url)
        procs.fleet(
            broker.url, "--vehicles", "2", "--duration", "60", "--fault-at", "2"
        )  # x500-01's motor 2: confirmed at about 2.9 s, landed 4 s later
        browser.get(base + "/vehicle/x500-01")

        def tiles(what: str) -> list[str | None]:
            return js(  # type: ignore[no-any-return]
                browser,
                "return [...document.querySelectorAll('.mtile[data-motor]')]"
                f".map(m => m.dataset.{what} || null)",
            )

        wait_for("motor 2 in fault", lambda: tiles("state")[2:3] == ["fault"], timeout_s=30.0)
        wait_for(  # the status says so: the vehicle is down
            "the landed vehicle",
            lambda: tiles("state") == ["starting", "starting", "fault", "starting"],
            timeout_s=30.0,
        )
        time.sleep(0.5)  # the status and the motor payloads of the landed vehicle
        problems: list[str] = []  # every finding is reported, not only the first
        if tiles("shown") != ["disarmed", "disarmed", "fault", "disarmed"]:
            problems.append(f"after the parachute the motors read {tiles('shown')}")
        peak = js(
            browser,
            PLOT_PEAK_JS.replace("arguments[0]", "'2'").replace(
                "arguments[1]", json.dumps(FAULT_CHANNEL)
            ),
        )
        if not peak or not peak["samples"] or not peak["top"] > peak["threshold"]:
            problems.append(
                f"motor 2's {FAULT_CHANNEL} plotted up to {peak and peak['top']}, its threshold "
                f"{peak and peak['threshold']}: the confirmed fault's trace never crosses its line"
            )
        for width in WIDTHS:
            browser.set_window_size(width, 1100)
            wait_for(
                f"the page at {width} px",
                partial(js, browser, f"return window.innerWidth === {width}"),
            )
            time.sleep(0.4)  # a few frames re-render the tiles at the new width
            clipped = js(browser, CLIPPED_JS.replace("arguments[0]", "'.mtile[data-motor]'"))
            shot = tmp_path / f"vehicle-{width}.png"
            assert browser.save_screenshot(str(shot))
            if clipped:
                problems.append(
                    f"vehicle page at {width} px ({shot}): {clipped[:4]} of {len(clipped)}"
                )
        browser.get(base + "/")
        wait_for(
            "the fleet's tiles",
            lambda: js(
                browser, "return document.querySelectorAll('.tile[data-vehicle]').length === 2"
            ),
        )
        for width in WIDTHS:
            browser.set_window_size(width, 1100)
            time.sleep(0.4)
            clipped = js(browser, CLIPPED_JS.replace("arguments[0]", "'.tile[data-vehicle]'"))
            shot = tmp_path / f"fleet-{width}.png"
            assert browser.save_screenshot(str(shot))
            if clipped:
                problems.append(
                    f"fleet page at {width} px ({shot}): {clipped[:4]} of {len(clipped)}"
                )
        motors = js(
            browser,
            "return [...document.querySelectorAll("
            "'.tile[data-vehicle=\"x500-01\"] .m')].map(m => m.textContent)",
        )
        if motors != ["0 disarmed", "1 disarmed", "2 fault", "3 disarmed"]:
            problems.append(f"the fleet tile's motors read {motors}")
        assert problems == [], "\n".join(problems)
    finally:
        broker.kill()
