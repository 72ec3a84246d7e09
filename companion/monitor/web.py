"""The web dashboard: a small aiohttp server, read-only, live over Server-Sent Events.

Pages (``static/``, plain HTML, CSS and JavaScript, no build step, no third-party script):

- ``/``: the fleet, a tile per vehicle (link, armed, policy, motor states, last event);
- ``/vehicle/<id>``: one vehicle, motor tiles coloured by state, the last 60 s of each
  motor's watched statistics against their thresholds (canvas plots, ``static/plot.js``), the
  event log, and the last known status once it went offline (retained ``status``/``online``).

Data: ``/api/snapshot`` and ``/api/vehicle/<id>`` (JSON), ``/api/stream`` and
``/api/stream/<id>`` (SSE: a frame at most every :data:`PUSH_PERIOD_S` while something changes,
and at least every :data:`IDLE_PUSH_S` so ``stale`` and "broker unreachable" show without any
message). Only GET routes exist: nothing on the page or the server can command an aircraft.
The server binds to loopback unless told otherwise, and refuses to listen anywhere else
without a password (HTTP basic authentication, any user name).
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import hmac
import ipaddress
import json
import logging
from collections.abc import Awaitable, Callable
from importlib import resources
from pathlib import Path
from typing import Any, Final

from aiohttp import web

from companion.monitor.state import FleetState
from companion.monitor.validate import MonitorError

LOG = logging.getLogger(__name__)

PUSH_PERIOD_S: Final = 0.1
"""Frames to one page at most this often (10 Hz: the motor payloads' rate)."""
IDLE_PUSH_S: Final = 1.0
"""A frame at least this often, changed or not (ages, stale vehicles, the broker's state)."""
STATIC: Final = Path(str(resources.files("companion.monitor").joinpath("static")))
HEADERS: Final = {
    # the pages load only their own files: no inline script, no other origin
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-store",
}


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT`` (loopback) or ``[::1]:PORT``.

    Raises:
        MonitorError: not of that form, or a port outside 0..65535.
    """
    host, sep, port_text = text.rpartition(":")
    if not sep or not port_text.isdigit() or int(port_text) > 65535:
        raise MonitorError(f"--web {text!r}: use HOST:PORT, e.g. 127.0.0.1:8080")
    host = host.strip("[]") or "127.0.0.1"
    return host, int(port_text)


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: it may resolve anywhere


class WebServer:
    """The dashboard over ``state``.

    Args:
        state: the fleet (fed by the subscriber in the same event loop).
        host, port: where to listen (port 0: any free port, see :attr:`port` once started).
        password: required of every request (basic auth) when given; None: no password,
            allowed on loopback only.

    Raises:
        MonitorError: a non-loopback host without a password.
    """

    def __init__(self, state: FleetState, *, host: str, port: int, password: str | None) -> None:
        if not is_loopback(host) and not password:
            raise MonitorError(
                f"--web {host}:{port}: the dashboard listens off loopback only with a password "
                "(--web-password-file FILE); it refuses to start without one"
            )
        self.state = state
        self.host = host
        self.port = port
        self._password = password
        self._wakes: set[asyncio.Event] = set()
        self._runner: web.AppRunner | None = None
        self.frames_sent = 0

    def notify(self) -> None:
        """Something changed (the subscriber's ``on_change``): wake every open stream."""
        for wake in self._wakes:
            wake.set()

    def app(self) -> web.Application:
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._page("fleet.html"))
        app.router.add_get("/vehicle/{vehicle}", self._page("vehicle.html"))
        app.router.add_get("/api/snapshot", self._snapshot)
        app.router.add_get("/api/vehicle/{vehicle}", self._vehicle)
        app.router.add_get("/api/stream", self._stream)
        app.router.add_get("/api/stream/{vehicle}", self._stream)
        app.router.add_static("/static/", STATIC, follow_symlinks=False)
        return app

    async def start(self) -> None:
        """Listen (returns once bound; :attr:`port` is then the real port)."""
        self._runner = web.AppRunner(self.app(), access_log=None, shutdown_timeout=1.0)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except OSError as exc:
            await self._runner.cleanup()
            raise MonitorError(f"--web {self.host}:{self.port}: cannot listen ({exc})") from exc
        server = getattr(site, "_server", None)
        if server is not None and server.sockets:
            self.port = int(server.sockets[0].getsockname()[1])
        LOG.info("monitor: dashboard on http://%s:%d/", self.host, self.port)

    async def stop(self) -> None:
        self.notify()
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    async def serve(self) -> None:
        """Start, then run until cancelled."""
        await self.start()
        try:
            await asyncio.Event().wait()
        finally:
            await self.stop()

    # -- handlers ----------------------------------------------------------------------------

    @web.middleware
    async def _guard(
        self, request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
    ) -> web.StreamResponse:
        if self._password is not None and not self._authorised(request):
            return web.Response(
                status=401,
                text="password required",
                headers={"WWW-Authenticate": 'Basic realm="companion monitor"'},
            )
        response = await handler(request)
        if not response.prepared:
            response.headers.update(HEADERS)
        return response

    def _authorised(self, request: web.Request) -> bool:
        header = request.headers.get("Authorization", "")
        if not header.startswith("Basic "):
            return False
        try:
            _user, _, given = base64.b64decode(header[6:], validate=True).decode().partition(":")
        except (binascii.Error, UnicodeDecodeError):
            return False
        assert self._password is not None
        return hmac.compare_digest(given.encode(), self._password.encode())

    def _page(self, name: str) -> Callable[[web.Request], Awaitable[web.StreamResponse]]:
        async def handler(_request: web.Request) -> web.StreamResponse:
            return web.FileResponse(STATIC / name, headers={"Content-Type": "text/html"})

        return handler

    async def _snapshot(self, _request: web.Request) -> web.Response:
        return web.json_response(self.state.snapshot(), dumps=_dumps)

    async def _vehicle(self, request: web.Request) -> web.Response:
        detail = self.state.vehicle_detail(request.match_info["vehicle"])
        if detail is None:
            raise web.HTTPNotFound(text=f"no vehicle {request.match_info['vehicle']!r} seen")
        return web.json_response(detail, dumps=_dumps)

    def _frame(self, vehicle: str | None, after_seq: int) -> tuple[dict[str, Any], int]:
        if vehicle is None:
            return {"kind": "fleet", "fleet": self.state.snapshot()}, 0
        detail = self.state.vehicle_detail(vehicle, after_seq)
        frame = {
            "kind": "vehicle",
            "broker": self.state.broker,
            "vehicle": detail,
            "rejected": sum(self.state.rejections.values()),
        }
        return frame, (detail["seq"] if detail is not None else after_seq)

    async def _stream(self, request: web.Request) -> web.StreamResponse:
        vehicle = request.match_info.get("vehicle")
        response = web.StreamResponse(
            headers={**HEADERS, "Content-Type": "text/event-stream", "X-Accel-Buffering": "no"}
        )
        await response.prepare(request)
        wake = asyncio.Event()
        self._wakes.add(wake)
        seq = 0
        loop = asyncio.get_running_loop()
        try:
            while True:
                wake.clear()
                frame, seq = self._frame(vehicle, seq)
                await response.write(b"data: " + _dumps(frame).encode() + b"\n\n")
                self.frames_sent += 1
                sent_at = loop.time()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(IDLE_PUSH_S):
                        await wake.wait()
                # at most one frame per PUSH_PERIOD_S: a burst of messages is one frame
                await asyncio.sleep(max(0.0, sent_at + PUSH_PERIOD_S - loop.time()))
        except (ConnectionResetError, ConnectionError):
            pass  # the page closed: a closed browser raises on send before ws.closed flips
        finally:
            self._wakes.discard(wake)
        return response


def _dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)
