"""The monitor's MQTT side: subscribe to every vehicle's topics and feed a
:class:`~companion.monitor.state.FleetState`.

:class:`MonitorSubscriber` is the read-only mirror of
:class:`companion.io.mqtt.publisher.MqttPublisher`:
the same URL forms, TLS and credentials (the service's ``[mqtt]`` settings: docs/mqtt.md), one
connection that reconnects with jittered exponential backoff and never raises for a broker
problem; the state shows the broker as unreachable, with the reason, meanwhile. It publishes
nothing: the monitor cannot command an aircraft.
"""

from __future__ import annotations

import asyncio
import logging
import os
import random
import socket
import ssl
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import aiomqtt

from companion.io.mqtt.publisher import (
    MqttConfigError,
    _describe,
    _parse_url,
    _tls_context,
    read_password_file,
)
from companion.monitor.state import FleetState
from companion.monitor.validate import MonitorError

LOG = logging.getLogger(__name__)

TOPICS: Final = (
    ("companion/+/online", 1),
    ("companion/+/status", 0),
    ("companion/+/event", 1),
    ("companion/+/motor/+", 0),
)
"""What a ground station subscribes to (docs/mqtt.md), with the QoS of each."""
RECONNECT_MIN_S: Final = 0.1
RECONNECT_MAX_S: Final = 2.0
"""The longest wait between attempts: the view is back within about this of the broker."""


@dataclass(frozen=True, slots=True)
class BrokerSettings:
    """Where the broker is and how to log in (as the service's ``[mqtt]`` section).

    Raises:
        MonitorError: a bad URL, TLS file or credentials (at construction).
    """

    url: str = "mqtt://127.0.0.1:1883"
    tls_ca: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    username: str = ""
    password_file: Path | None = None
    keepalive_s: int = 10

    def __post_init__(self) -> None:
        try:
            _parse_url(self.url, self.tls_ca is not None)
        except MqttConfigError as exc:
            raise MonitorError(f"--broker: {exc}") from exc
        if self.password_file is not None and not self.username:
            raise MonitorError("--password-file needs --username (MQTT has no password alone)")

    def _connection(self) -> tuple[str, int, ssl.SSLContext | None, str | None]:
        """Host, port, TLS context and password, every file read (a bad one raises here)."""
        try:
            host, port, tls = _parse_url(self.url, self.tls_ca is not None)
            context = _tls_context(self.tls_ca, self.tls_cert, self.tls_key) if tls else None
            password = read_password_file(self.password_file) if self.password_file else None
        except MqttConfigError as exc:
            raise MonitorError(str(exc)) from exc
        return host, port, context, password

    def client(self) -> aiomqtt.Client:
        """A fresh client (one per attempt; inside the running loop)."""
        host, port, context, password = self._connection()
        return aiomqtt.Client(
            host,
            port,
            username=self.username or None,
            password=password,
            # unique: two monitors on one broker must not take over each other's session
            identifier=f"companion-monitor-{socket.gethostname()[:20]}-{os.getpid()}-"
            f"{random.randrange(1 << 30):x}",
            keepalive=self.keepalive_s,
            timeout=float(self.keepalive_s),
            tls_context=context,
            logger=LOG.getChild("paho"),
        )

    def check(self) -> None:
        """Read every file once so a bad TLS or password file fails before anything runs.

        Raises:
            MonitorError: naming the file and the problem.
        """
        self._connection()


class MonitorSubscriber:
    """Follows the broker until cancelled, feeding ``state``.

    Args:
        settings: the broker. state: what it feeds (and whose ``broker`` it keeps current).
        on_change: called after every message and connection change (the web server's wake).
        reconnect_max_s: the longest wait between attempts (s).
    """

    def __init__(
        self,
        settings: BrokerSettings,
        state: FleetState,
        *,
        on_change: Callable[[], None] | None = None,
        reconnect_max_s: float = RECONNECT_MAX_S,
    ) -> None:
        self.settings = settings
        self.state = state
        self._on_change = on_change or (lambda: None)
        self._reconnect_max_s = reconnect_max_s
        self._failures = 0
        self.connected = asyncio.Event()
        """Set while subscribed (tests and ``--once`` wait on it)."""
        self.attempts = 0

    async def run(self) -> None:
        """Connect, subscribe, feed the state; reconnect on any broker failure. Returns only
        when cancelled."""
        url = self.settings.url
        self.state.set_broker(url, False, "connecting")
        while True:
            self.attempts += 1
            try:
                async with self.settings.client() as client:
                    await client.subscribe(list(TOPICS))
                    self._failures = 0
                    self.state.set_broker(url, True)
                    self.connected.set()
                    self._on_change()
                    LOG.info("monitor: subscribed to %s", url)
                    async for message in client.messages:
                        body = message.payload
                        if isinstance(body, str):
                            body = body.encode()
                        elif not isinstance(body, bytes | bytearray):
                            body = b""
                        self.state.handle(message.topic.value, bytes(body))
                        self._on_change()
            except aiomqtt.MqttError as exc:
                self._failed(url, exc)
            except OSError as exc:  # a TLS or socket failure outside aiomqtt's wrapping
                self._failed(url, exc)
            self.connected.clear()
            self._on_change()
            cap = min(self._reconnect_max_s, RECONNECT_MIN_S * 2.0 ** min(self._failures, 30))
            await asyncio.sleep(cap * random.uniform(0.5, 1.0))

    def _failed(self, url: str, exc: BaseException) -> None:
        self._failures += 1
        text = _describe(exc)
        if self.state.broker["connected"] or self._failures == 1:
            LOG.warning("monitor: broker %s unreachable: %s", url, text)
        self.state.set_broker(url, False, text)
