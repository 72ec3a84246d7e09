"""The monitor against a real mosquitto on a free loopback port: the subscriber, ``companion
monitor --once --json`` as a process, and the web server's API (the pages themselves are in
tests/test_monitor_browser.py). The publisher is the synthetic fleet
(companion.sitl.fleet: the service's payload builders behind real MqttPublishers)."""

from __future__ import annotations

import asyncio
import json
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, TypeVar

import pytest
from conftest import require
from mosquitto import (  # noqa: F401 (the fixtures mosquitto and mosquitto_factory)
    Mosquitto,
    fixture_mosquitto,
    fixture_mosquitto_factory,
    free_port,
)

require("aiohttp", "the monitor extra: pip install -e '.[monitor]'")
require("fastjsonschema", "the monitor extra: pip install -e '.[monitor]'")

import aiohttp  # noqa: E402 (after the extra's check)
import aiomqtt  # noqa: E402

from companion.cli import main as cli_main  # noqa: E402
from companion.monitor.state import FleetState  # noqa: E402
from companion.monitor.subscriber import BrokerSettings, MonitorSubscriber  # noqa: E402
from companion.monitor.validate import MonitorError  # noqa: E402
from companion.monitor.web import WebServer  # noqa: E402
from companion.sitl.fleet import fleet, publish_fleet  # noqa: E402

T = TypeVar("T")
ROOT = Path(__file__).resolve().parents[1]


def run(coro: Awaitable[T], timeout_s: float = 60.0) -> T:
    async def bounded() -> T:
        async with asyncio.timeout(timeout_s):
            return await coro

    return asyncio.run(bounded())


async def until(cond: Callable[[], bool], timeout_s: float = 10.0) -> None:
    """Poll ``cond`` (bounded): the broker delivers asynchronously."""
    async with asyncio.timeout(timeout_s):
        while not cond():
            await asyncio.sleep(0.02)


async def monitor_once(url: str, *extra: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "companion",
        "monitor",
        "--broker",
        url,
        "--once",
        *extra,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        cwd=ROOT,
    )
    out, err = await asyncio.wait_for(proc.communicate(), 30.0)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


def test_once_json_shows_the_fleet_and_the_fault(mosquitto: Mosquitto) -> None:
    async def main() -> tuple[int, str, str]:
        vehicles = fleet(3, fault_vehicle="x500-02", fault_at_s=0.5)
        pub = asyncio.create_task(publish_fleet(mosquitto.url, vehicles, duration_s=6.0))
        await asyncio.sleep(2.5)  # the fault is confirmed at about 1.1 s
        result = await monitor_once(mosquitto.url, "--json", "--wait", "1.0")
        await pub
        return result

    rc, out, err = run(main())
    assert rc == 0, err
    snap = json.loads(out)
    assert snap["schema"] == "companion.monitor-snapshot/1"
    assert snap["broker"]["connected"] is True
    assert snap["rejected"] == 0
    by_id = {v["vehicle"]: v for v in snap["vehicles"]}
    assert sorted(by_id) == ["x500-01", "x500-02", "x500-03"]
    assert all(v["link"] == "online" for v in by_id.values())
    assert [m["state"] for m in by_id["x500-02"]["motors"]] == ["ok", "ok", "fault", "ok"]
    assert by_id["x500-02"]["latched_action"] == {"kind": "parachute", "acknowledged": True}
    assert [m["state"] for m in by_id["x500-01"]["motors"]] == ["ok"] * 4
    # motor payloads are not retained: one second of collection gets them all the same
    assert all(m["rpm"] is not None for m in by_id["x500-01"]["motors"])


def test_once_after_the_fleet_stopped_shows_it_offline_with_its_last_status(
    mosquitto: Mosquitto,
) -> None:
    async def main() -> tuple[int, str, str]:
        await publish_fleet(mosquitto.url, fleet(1), duration_s=1.0)
        return await monitor_once(mosquitto.url, "--json", "--wait", "0.5")

    rc, out, err = run(main())
    assert rc == 0, err
    (v,) = json.loads(out)["vehicles"]
    assert v["link"] == "offline"
    assert v["policy"] == "parachute"
    assert [m["state"] for m in v["motors"]] == ["ok"] * 4


def test_once_with_no_broker_says_so_and_fails() -> None:
    url = f"mqtt://127.0.0.1:{free_port()}"
    rc, out, err = run(monitor_once(url, "--json", "--wait", "0.2"))
    assert rc == 1
    assert "unreachable" in err
    assert json.loads(out)["broker"]["connected"] is False


def test_bad_command_lines_are_clear_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli_main(["monitor", "--json"]) == 1
    assert "--json goes with --once" in capsys.readouterr().err
    assert cli_main(["monitor", "--once", "--tls-ca", str(tmp_path / "nope.crt")]) == 1
    assert "--tls-ca" in capsys.readouterr().err
    assert cli_main(["monitor", "--once", "--broker", "http://x"]) == 1
    assert "mqtt://" in capsys.readouterr().err
    (tmp_path / "pw").write_text("secret\n")
    assert cli_main(["monitor", "--once", "--password-file", str(tmp_path / "pw")]) == 1
    assert "--username" in capsys.readouterr().err
    with pytest.raises(MonitorError, match="--broker"):
        BrokerSettings("mqtt://user:pw@127.0.0.1:1")


def test_bad_payloads_are_counted_and_the_view_goes_on(mosquitto: Mosquitto) -> None:
    async def main() -> FleetState:
        state = FleetState()
        sub = MonitorSubscriber(BrokerSettings(mosquitto.url), state)
        task = asyncio.create_task(sub.run())
        await asyncio.wait_for(sub.connected.wait(), 10.0)
        async with aiomqtt.Client("127.0.0.1", mosquitto.port) as c:
            await c.publish("companion/x500-09/status", b"{broken", qos=1)
            await c.publish("companion/x500-09/motor/0", b'{"schema": "companion.motor/1"}', qos=1)
            await c.publish("companion/x500-09/online", b'"maybe"', qos=1)
            await c.publish("companion/x500-09/online", b"true", qos=1)
        await until(lambda: state.accepted >= 1 and sum(state.rejections.values()) >= 3)
        await publish_fleet(mosquitto.url, fleet(1), duration_s=1.0)
        await until(
            lambda: "x500-01" in state.vehicles and state.vehicles["x500-01"].online is False
        )
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return state

    state = run(main())
    assert state.rejections == {"json": 1, "schema": 2}
    assert state.vehicles["x500-09"].online is True
    assert state.vehicles["x500-01"].status is not None, "good payloads after bad ones still land"


async def _sse_frame(session: aiohttp.ClientSession, url: str) -> dict[str, Any]:
    async with session.get(url) as r:
        assert r.headers["Content-Type"].startswith("text/event-stream")
        async for line in r.content:
            if line.startswith(b"data: "):
                frame: dict[str, Any] = json.loads(line[6:])
                return frame
    raise AssertionError("the stream ended")


def test_web_api_is_read_only_and_the_password_is_enforced(mosquitto: Mosquitto) -> None:
    async def main() -> None:
        state = FleetState()
        server = WebServer(state, host="127.0.0.1", port=0, password="s3cret")
        sub = MonitorSubscriber(BrokerSettings(mosquitto.url), state, on_change=server.notify)
        await server.start()
        task = asyncio.create_task(sub.run())
        base = f"http://127.0.0.1:{server.port}"
        try:
            await publish_fleet(
                mosquitto.url, fleet(2, fault_vehicle="x500-01", fault_at_s=0.2), duration_s=1.5
            )
            async with aiohttp.ClientSession() as anon, anon.get(f"{base}/api/snapshot") as r:
                assert r.status == 401
                assert "Basic" in r.headers["WWW-Authenticate"]
            auth = {"Authorization": aiohttp.encode_basic_auth("ground", "s3cret")}
            async with aiohttp.ClientSession(headers=auth) as s:
                async with s.get(f"{base}/api/snapshot") as r:
                    assert r.status == 200
                    snap = await r.json()
                assert [v["vehicle"] for v in snap["vehicles"]] == ["x500-01", "x500-02"]
                async with s.get(f"{base}/api/vehicle/x500-01") as r:
                    detail = await r.json()
                assert any(e.get("result") == "accepted" for e in detail["events"])
                assert len(detail["history"]["2"]["samples"]) >= 5
                async with s.get(f"{base}/api/vehicle/nobody") as r:
                    assert r.status == 404
                for page in ("/", "/vehicle/x500-01", "/static/fleet.js", "/static/plot.js"):
                    async with s.get(base + page) as r:
                        assert r.status == 200
                        assert "default-src 'self'" in r.headers["Content-Security-Policy"]
                for method in ("POST", "PUT", "DELETE"):
                    async with s.request(method, f"{base}/api/snapshot") as r:
                        assert r.status == 405, method
                fleet_frame = await _sse_frame(s, f"{base}/api/stream")
                assert len(fleet_frame["fleet"]["vehicles"]) == 2
                frame = await _sse_frame(s, f"{base}/api/stream/x500-01")
                assert frame["vehicle"]["motors"][2]["state"] == "fault"
                assert frame["broker"]["connected"] is True
            wrong = {"Authorization": aiohttp.encode_basic_auth("ground", "wrong")}
            async with aiohttp.ClientSession(headers=wrong) as s, s.get(f"{base}/") as r:
                assert r.status == 401
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            await server.stop()

    run(main())
