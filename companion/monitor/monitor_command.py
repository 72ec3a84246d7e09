"""``companion monitor``: the ground station's live view of every vehicle on a broker.

- ``companion monitor --broker mqtt://host[:port]``: the terminal view (rich), a red banner and
  the terminal bell on a fault or an action;
- ``--once [--json]``: collect for ``--wait`` seconds, print one snapshot, exit (1 when the
  broker cannot be reached);
- ``--web 127.0.0.1:8080``: the browser dashboard (read-only; off loopback only with
  ``--web-password-file``).

TLS and credentials are the service's ``[mqtt]`` settings as flags (docs/mqtt.md). This module
is imported by ``companion --help``: rich, aiohttp and aiomqtt are imported when it runs.
"""

# ruff: noqa: PLC0415 (imports inside the functions keep ``companion --help`` light)
from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from companion.errors import CompanionError

if TYPE_CHECKING:
    from companion.monitor.state import FleetState
    from companion.monitor.subscriber import BrokerSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--broker",
        default="mqtt://127.0.0.1:1883",
        help="mqtt://host[:port] or mqtts://host[:port] (default %(default)s)",
    )
    p.add_argument("--tls-ca", type=Path, help="CA file that signed the broker's certificate")
    p.add_argument("--tls-cert", type=Path, help="client certificate (with --tls-key)")
    p.add_argument("--tls-key", type=Path, help="client key (with --tls-cert)")
    p.add_argument("--username", default="", help="broker user name")
    p.add_argument("--password-file", type=Path, help="broker password: the file's first line")
    p.add_argument("--once", action="store_true", help="print one snapshot and exit")
    p.add_argument("--json", action="store_true", help="with --once: the snapshot as JSON")
    p.add_argument(
        "--wait",
        type=float,
        default=1.5,
        help="with --once: seconds to collect after subscribing (default 1.5)",
    )
    p.add_argument(
        "--web",
        metavar="HOST:PORT",
        help="serve the browser dashboard there instead of the terminal view",
    )
    p.add_argument(
        "--web-password-file",
        type=Path,
        help="the dashboard's password (first line); required off loopback",
    )
    p.add_argument(
        "--stale-after",
        type=float,
        default=3.0,
        help="s without a status before an online vehicle shows stale (default 3)",
    )
    p.add_argument("--no-bell", action="store_true", help="no terminal bell on an alert")


def _settings(args: argparse.Namespace) -> BrokerSettings:
    from companion.monitor.subscriber import BrokerSettings

    for flag in ("tls_ca", "tls_cert", "tls_key", "password_file", "web_password_file"):
        path = getattr(args, flag)
        if path is not None and not path.is_file():
            raise CompanionError(f"--{flag.replace('_', '-')} {path}: no such file")
    settings = BrokerSettings(
        args.broker, args.tls_ca, args.tls_cert, args.tls_key, args.username, args.password_file
    )
    settings.check()
    return settings


def run(args: argparse.Namespace) -> int:
    if args.json and not args.once:
        raise CompanionError("--json goes with --once (the live views are for people)")
    if not args.stale_after > 0 or not args.wait >= 0:
        raise CompanionError("--stale-after must be > 0 s and --wait >= 0 s")
    settings = _settings(args)
    from companion.monitor.state import FleetState

    state = FleetState(stale_after_s=args.stale_after)
    if args.once:
        return asyncio.run(_once(settings, state, args.wait, args.json))
    with contextlib.suppress(KeyboardInterrupt):
        if args.web:
            asyncio.run(_web(settings, state, args.web, args.web_password_file))
        else:
            asyncio.run(_terminal(settings, state, bell=not args.no_bell))
    return 0


async def _once(settings: BrokerSettings, state: FleetState, wait_s: float, as_json: bool) -> int:
    from companion.monitor.subscriber import MonitorSubscriber

    sub = MonitorSubscriber(settings, state)
    task = asyncio.create_task(sub.run(), name="monitor-subscriber")
    try:
        # the first attempt, bounded by the keepalive (a silent host), then the collection
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(settings.keepalive_s + 1.0):
                while not sub.connected.is_set() and sub.attempts < 2:
                    await asyncio.sleep(0.02)
        if sub.connected.is_set():
            await asyncio.sleep(wait_s)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    snapshot = state.snapshot()
    if as_json:
        json.dump(snapshot, sys.stdout, indent=1, allow_nan=False)
        sys.stdout.write("\n")
    else:
        from rich.console import Console

        from companion.monitor.render import render

        Console().print(render(snapshot))
    if not sub.connected.is_set() and not snapshot["broker"]["connected"] and not state.accepted:
        print(
            f"companion monitor: broker {settings.url} unreachable: {snapshot['broker']['error']}",
            file=sys.stderr,
        )
        return 1
    return 0


async def _terminal(settings: BrokerSettings, state: FleetState, *, bell: bool) -> None:
    from rich.console import Console
    from rich.live import Live

    from companion.monitor.render import render
    from companion.monitor.subscriber import MonitorSubscriber

    console = Console()
    sub = MonitorSubscriber(settings, state)
    rung = 0
    async with asyncio.TaskGroup() as tg:
        tg.create_task(sub.run(), name="monitor-subscriber")
        with Live(
            render(state.snapshot()), console=console, refresh_per_second=4, screen=False
        ) as live:
            while True:
                await asyncio.sleep(0.25)
                snapshot = state.snapshot()
                live.update(render(snapshot))
                if snapshot["alert_seq"] > rung:
                    rung = snapshot["alert_seq"]
                    if bell:
                        console.bell()


async def _web(
    settings: BrokerSettings, state: FleetState, address: str, password_file: Path | None
) -> None:
    from companion.io.mqtt.publisher import MqttConfigError, read_password_file
    from companion.monitor.subscriber import MonitorSubscriber
    from companion.monitor.web import WebServer, parse_address

    host, port = parse_address(address)
    password = None
    if password_file is not None:
        try:
            password = read_password_file(password_file)
        except MqttConfigError as exc:
            raise CompanionError(str(exc).replace("MQTT password", "dashboard password")) from exc
    server = WebServer(state, host=host, port=port, password=password)
    sub = MonitorSubscriber(settings, state, on_change=server.notify)
    await server.start()
    shown = f"[{server.host}]" if ":" in server.host else server.host
    print(
        f"companion monitor: dashboard on http://{shown}:{server.port}/ (broker {settings.url})",
        flush=True,
    )
    try:
        await sub.run()
    finally:
        await server.stop()
