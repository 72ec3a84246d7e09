"""Ground-station status over MQTT (DESIGN.md "Status to the ground station"; docs/mqtt.md).

:class:`MqttPublisher` carries plain JSON-able mappings (built by
:mod:`companion.core.payloads`) to four topics under ``companion/<vehicle>/``:

- ``online``: ``true`` retained once connected, ``false`` retained as the last will and on a
  clean shutdown;
- ``status``: the latest status only, retained, QoS 0;
- ``motor/<i>``: the latest payload per motor only, at most one per ``motor_period_s``, QoS 0;
- ``event``: every event in order, QoS 1, through a bounded outbox that survives an outage
  of the broker (:mod:`companion.io.mqtt.outbox`): faults, actions, acks and not-monitoring
  events are kept ahead of the rest (and spooled to disk when given a file); beyond
  ``outbox_size`` the oldest of the other events are dropped, and counted by kind.

The ``publish_*`` methods are called from the synchronous core loop, hundreds of times a
second: they only store a reference and wake the sender, so they never block, never raise and
never grow memory without bound. :meth:`MqttPublisher.run` owns the connection: it reconnects
with jittered exponential backoff and never raises for a broker problem (it logs one line per
outage and counts it). The status channel is outbound only: the client subscribes to nothing,
so nothing received over MQTT can do anything.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import random
import re
import socket
import ssl
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Final
from urllib.parse import urlsplit

import aiomqtt
from aiomqtt.exceptions import MqttConnectError

from companion.errors import ConfigError
from companion.io.mqtt.outbox import KEEP_SIZE, Outbox
from companion.util.aio import cancel_all

LOG = logging.getLogger(__name__)

VEHICLE_ID: Final = re.compile(r"[A-Za-z0-9_.-]{1,64}")
"""Allowed vehicle ids: one topic level, no MQTT wildcards or separators."""
MAX_MOTORS: Final = 64
"""``publish_motor`` accepts motors 0..MAX_MOTORS-1 (bounds the latest-only slots)."""
RECONNECT_MIN_S: Final = 0.1
"""The first reconnect waits about this long; each failure doubles it up to the maximum."""
EVENT_BATCH: Final = 20
"""QoS 1 events in flight at once (one round trip per batch, not per event)."""
GOODBYE_TIMEOUT_S: Final = 1.0
"""How long a clean shutdown waits for ``online = false`` to be acknowledged."""


class MqttConfigError(ConfigError):
    """MQTT settings that cannot be used (URL, vehicle id, TLS or password files)."""


def read_password_file(path: Path) -> str:
    """The broker password: the file's first line, stripped of surrounding whitespace.

    Raises:
        MqttConfigError: the file cannot be read, is not UTF-8, or its first line is empty.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MqttConfigError(f"MQTT password file {path}: cannot read it ({exc})") from exc
    lines = text.splitlines()
    password = lines[0].strip() if lines else ""
    if not password:
        raise MqttConfigError(f"MQTT password file {path}: the first line is empty")
    return password


def _finite(value: Any) -> Any:  # JSON values are of any type
    """``value`` with every NaN or infinity replaced by None (JSON has neither)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def encode_json(payload: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON; NaN and infinities become null (MQTT consumers are JSON parsers).

    Raises:
        TypeError: a value JSON cannot carry (the publisher counts and drops such payloads).
    """
    try:
        if not isinstance(payload, dict):
            raise ValueError("not a dict")  # the slow path converts other mappings
        text = json.dumps(payload, allow_nan=False, separators=(",", ":"))
    except ValueError:  # a NaN or an infinity somewhere: the slow path only then
        text = json.dumps(_finite(payload), allow_nan=False, separators=(",", ":"))
    return text.encode()


def _parse_url(url: str, tls: bool) -> tuple[str, int, bool]:
    """(host, port, use TLS) of ``mqtt://host[:port]`` or ``mqtts://host[:port]``."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise MqttConfigError(f"MQTT url {url!r}: {exc}") from exc
    if parts.scheme not in ("mqtt", "mqtts"):
        raise MqttConfigError(f"MQTT url {url!r}: the scheme must be mqtt:// or mqtts://")
    if parts.username is not None or parts.password is not None:
        raise MqttConfigError(
            f"MQTT url {url!r}: credentials do not belong in the URL (use username and "
            "password_file)"
        )
    if not parts.hostname:
        raise MqttConfigError(f"MQTT url {url!r}: no host")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise MqttConfigError(f"MQTT url {url!r}: only mqtt[s]://host[:port] is understood")
    use_tls = tls or parts.scheme == "mqtts"
    return parts.hostname, port or (8883 if use_tls else 1883), use_tls


class _ClosingSSLSocket(ssl.SSLSocket):
    """Closes itself when its handshake fails: paho leaves such a socket to the garbage
    collector (a ResourceWarning and a file descriptor per refused attempt otherwise)."""

    def do_handshake(self, block: bool = False) -> None:
        try:
            super().do_handshake(block)
        except BaseException:
            self.close()
            raise


class _DemoteToDebug(logging.Filter):
    """paho's own lines (a failed read per refused attempt, ...) go to debug: the publisher
    logs one line per outage itself."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.levelno, record.levelname = logging.DEBUG, "DEBUG"
        return True


def _tls_context(ca: Path | None, cert: Path | None, key: Path | None) -> ssl.SSLContext:
    """A client context that verifies the broker (against ``ca``, else the system's CAs) and
    presents ``cert``/``key`` when given. Built here so a bad file is a clear error at start,
    not a reconnect loop."""
    if (cert is None) != (key is None):
        raise MqttConfigError("MQTT TLS: tls_cert and tls_key go together (give both or neither)")
    try:
        context = ssl.create_default_context(cafile=str(ca) if ca is not None else None)
    except (OSError, ssl.SSLError) as exc:
        raise MqttConfigError(f"MQTT TLS CA file {ca}: {exc}") from exc
    context.sslsocket_class = _ClosingSSLSocket
    if cert is not None and key is not None:
        try:
            context.load_cert_chain(str(cert), str(key))
        except (OSError, ssl.SSLError) as exc:
            raise MqttConfigError(f"MQTT TLS client certificate {cert} / key {key}: {exc}") from exc
    return context


class MqttPublisher:
    """Publishes a vehicle's status, motor payloads and events to an MQTT broker.

    Args:
        url: ``mqtt://host[:port]`` (1883) or ``mqtts://host[:port]`` (TLS, 8883).
        vehicle_id: the topic level ``companion/<vehicle_id>/`` (letters, digits, ``_.-``).
        tls_ca: CA file that signed the broker's certificate (implies TLS).
        tls_cert, tls_key: client certificate and key, for brokers that require one.
        username, password: broker credentials ("" for none; see :func:`read_password_file`).
        outbox_size: ordinary events held while the broker is unreachable (>= 1); beyond it
            the oldest are dropped and counted in ``events_dropped`` (and by kind).
        keep_size: faults, actions, acks and not-monitoring events held (>= 1): never
            dropped for another event, only beyond this bound of their own.
        spool: a file (in the state directory) where those are kept until acknowledged, so a
            crash or restart loses none; None: memory only.
        keepalive_s: MQTT keepalive (s, >= 1): the broker publishes the will after about 1.5
            times this without traffic; also the timeout of one broker round trip.
        reconnect_max_s: the longest wait between connection attempts (s, > 0).
        motor_period_s: at most one ``motor/<i>`` message per motor per this long (s; 0.1 =
            10 Hz); newer payloads replace older ones meanwhile.
        clock: monotonic seconds, for the motor rate limit and outage durations.
        logger: where connection changes go (one line per change, never per message).

    Raises:
        MqttConfigError: a bad URL, vehicle id, limit or TLS file.
    """

    def __init__(
        self,
        url: str,
        vehicle_id: str,
        *,
        tls_ca: Path | None = None,
        tls_cert: Path | None = None,
        tls_key: Path | None = None,
        username: str = "",
        password: str = "",
        outbox_size: int = 1000,
        keep_size: int = KEEP_SIZE,
        spool: Path | None = None,
        keepalive_s: float = 10.0,
        reconnect_max_s: float = 5.0,
        motor_period_s: float = 0.1,
        clock: Callable[[], float] = time.monotonic,
        logger: logging.Logger | None = None,
    ) -> None:
        if not VEHICLE_ID.fullmatch(vehicle_id):
            raise MqttConfigError(
                f"MQTT vehicle id {vehicle_id!r}: use 1-64 letters, digits, '_', '.' or '-'"
            )
        if not (isinstance(outbox_size, int) and outbox_size >= 1):
            raise MqttConfigError(f"MQTT outbox_size must be an integer >= 1, got {outbox_size}")
        if not (isinstance(keep_size, int) and keep_size >= 1):
            raise MqttConfigError(f"MQTT keep_size must be an integer >= 1, got {keep_size}")
        if not keepalive_s >= 1.0:
            raise MqttConfigError(f"MQTT keepalive_s must be >= 1 s, got {keepalive_s}")
        if not reconnect_max_s > 0.0:
            raise MqttConfigError(f"MQTT reconnect_max_s must be > 0 s, got {reconnect_max_s}")
        if not motor_period_s >= 0.0:
            raise MqttConfigError(f"MQTT motor_period_s must be >= 0 s, got {motor_period_s}")
        if password and not username:
            raise MqttConfigError("MQTT: a password without a username")
        self.host, self.port, self.tls = _parse_url(url, tls_ca is not None)
        self.url = url
        self.vehicle_id = vehicle_id
        self._tls_context = _tls_context(tls_ca, tls_cert, tls_key) if self.tls else None
        self._username = username
        self._password = password
        self._log = logger or LOG
        if password and not self.tls:
            # MQTT's CONNECT carries the password as it is: over plain TCP anyone on the path
            # reads it (issue 27, finding 9). Allowed (a broker on this computer's loopback
            # is the usual setup), but said.
            self._log.warning(
                "MQTT: a password over plain %s (no TLS): it crosses the network unencrypted; "
                "use mqtts:// unless the broker is on this computer",
                url,
            )
        self._keepalive = max(1, round(keepalive_s))
        self._reconnect_max_s = float(reconnect_max_s)
        self._motor_period_s = float(motor_period_s)
        self._clock = clock
        self._paho_log = self._log.getChild("paho")
        if not any(isinstance(f, _DemoteToDebug) for f in self._paho_log.filters):
            self._paho_log.addFilter(_DemoteToDebug())
        self.prefix = f"companion/{vehicle_id}"
        # the outbox and the latest-only slots: plain references, filled by publish_*
        self._outbox = Outbox(outbox_size, keep_size, spool, self._log)
        self._outbox_size = outbox_size
        self._status: Mapping[str, Any] | None = None
        self._last_status: Mapping[str, Any] | None = None
        self._motors: dict[int, Mapping[str, Any]] = {}
        self._motor_sent_at: dict[int, float] = {}
        # the sender's wake-up; publish_* may be called from another thread than run()'s
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread = 0
        self._wake: asyncio.Event | None = None
        self._connected = False
        self._in_outage = False
        self._outage_since = math.nan
        self._failures = 0
        self._stats: dict[str, Any] = {
            "connects": 0,
            "attempts": 0,
            "outages": 0,
            "refusals": 0,
            "events_sent": 0,
            "status_sent": 0,
            "motor_sent": 0,
            "rejected": 0,
            "last_error": "",
        }

    # -- the synchronous side: called by the core loop ------------------------------------

    def publish_status(self, payload: Mapping[str, Any]) -> None:
        """Replace the status to send (retained). Never blocks, never raises."""
        self._status = payload
        self._kick()

    def publish_motor(self, motor: int, payload: Mapping[str, Any]) -> None:
        """Replace motor ``motor``'s payload to send (latest only, never queued). Never
        blocks, never raises; a motor outside 0..MAX_MOTORS-1 is counted in ``rejected``."""
        if not (isinstance(motor, int) and 0 <= motor < MAX_MOTORS):
            self._stats["rejected"] += 1
            return
        self._motors[motor] = payload
        self._kick()

    def publish_event(self, payload: Mapping[str, Any]) -> None:
        """Queue an event (QoS 1, in order). Never blocks, never raises. A fault, an action,
        an ack or a not-monitoring event is kept (and spooled); of the others, with a full
        outbox, the oldest is dropped and counted in ``events_dropped`` (the newest say what
        the vehicle is doing now; the retained status says the rest)."""
        self._outbox.put(payload)
        self._kick()

    def _kick(self) -> None:
        wake, loop = self._wake, self._loop
        if wake is None or loop is None or wake.is_set():
            return
        try:
            if threading.get_ident() == self._loop_thread:
                wake.set()
            else:
                loop.call_soon_threadsafe(wake.set)
        except RuntimeError:  # the loop closed under us: the next run() re-binds
            pass

    def close(self) -> None:
        """Close the event spool's file (its content stays for the next run); ``run()`` does
        it when it ends, a publisher that never ran needs it."""
        self._outbox.close()

    @property
    def connected(self) -> bool:
        """True while a broker session is up (as far as this client knows)."""
        return self._connected

    @property
    def stats(self) -> dict[str, Any]:
        """Counters since construction: connects, attempts, outages (failures after a
        session or at start, one per outage), refusals (the broker said no: credentials,
        authorisation), events_sent, events_dropped, ``events_dropped_<kind>`` for each kind
        dropped (:func:`companion.io.mqtt.outbox.event_kind`), status_sent, motor_sent,
        rejected (bad motor index, payload JSON cannot carry), outbox_len, outbox_kept (kept
        events waiting), spool_recovered, spool_errors and last_error. Flat scalars: the
        status payload's ``health.mqtt`` carries them as they are."""
        box = self._outbox
        return {
            **self._stats,
            "events_dropped": box.dropped,
            **{f"events_dropped_{k}": n for k, n in sorted(box.dropped_by_kind.items())},
            "outbox_len": len(box),
            "outbox_kept": box.kept_len,
            "spool_recovered": box.spool_recovered,
            "spool_errors": box.spool_errors,
            "connected": self._connected,
        }

    # -- the asynchronous side -------------------------------------------------------------

    async def run(self) -> None:
        """Connect, publish and reconnect until cancelled (then ``online = false`` is
        published if a session is up, and the session closed cleanly). Never raises for a
        broker problem: refusals, resets and timeouts are logged once per outage and
        counted, and the next attempt follows a jittered exponential backoff."""
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        self._wake = asyncio.Event()
        self._wake.set()  # anything published before run() is sent on the first session
        try:
            while True:
                await self._session()
                await asyncio.sleep(self._backoff())
        finally:
            self._connected = False
            self._wake = None
            self._loop = None
            self._outbox.close()

    def _backoff(self) -> float:
        """Wait before the next attempt: half to all of min(max, RECONNECT_MIN_S * 2^n), so
        that several vehicles losing one broker do not come back in step, and never above
        ``reconnect_max_s`` (the status is back within that of the broker's return)."""
        cap = min(self._reconnect_max_s, RECONNECT_MIN_S * 2.0 ** min(self._failures, 30))
        return cap * random.uniform(0.5, 1.0)  # jitter, not cryptography

    def _client(self) -> aiomqtt.Client:
        client = aiomqtt.Client(
            self.host,
            self.port,
            username=self._username or None,
            password=self._password or None,
            identifier=f"companion-{self.vehicle_id}",
            will=aiomqtt.Will(f"{self.prefix}/online", b"false", qos=1, retain=True),
            keepalive=self._keepalive,
            timeout=float(self._keepalive),
            tls_context=self._tls_context,
            # small messages one at a time: without it Nagle and delayed ACKs hold each QoS 1
            # round trip for tens of milliseconds
            socket_options=((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),),
            logger=self._paho_log,
        )
        # a batch of events in flight is normal here, not the backlog aiomqtt warns about
        client.pending_calls_threshold = EVENT_BATCH + 2
        return client

    async def _session(self) -> None:
        """One connection attempt and, if it succeeds, the session until it breaks."""
        self._stats["attempts"] += 1
        task = asyncio.current_task()
        try:
            client = self._client()
            async with client:
                self._on_connected()
                try:
                    await client.publish(f"{self.prefix}/online", b"true", qos=1, retain=True)
                    await self._serve(client)
                except asyncio.CancelledError:
                    await self._goodbye(client)
                    raise
        except asyncio.CancelledError:
            self._connected = False
            raise
        except Exception as exc:  # any broker or network failure: retry
            self._connected = False
            if task is not None and task.cancelling():
                # cancelled while the session was closing (its error replaced the
                # cancellation): stop as asked
                raise asyncio.CancelledError from exc
            self._on_failure(exc)

    async def _serve(self, client: aiomqtt.Client) -> None:
        """The sender and the disconnect watch, until either ends (by the connection's error).

        Two tasks owned here rather than a TaskGroup: Python 3.11's TaskGroup leaves its
        parent marked as cancelled when a child fails after the body has ended, which would
        turn every lost broker into a shutdown."""
        tasks = (
            asyncio.create_task(self._watch(client), name="mqtt-watch"),
            asyncio.create_task(self._send(client), name="mqtt-send"),
        )
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            await cancel_all(tasks)
        for task in done:
            task.result()  # the connection's error
        raise aiomqtt.MqttError("the session ended")  # neither task ends without an error

    async def _goodbye(self, client: aiomqtt.Client) -> None:
        """On a clean shutdown: ``online = false`` before the clean disconnect (which makes
        the broker discard the will), bounded so a dead broker cannot hold the shutdown."""
        self._connected = False
        with contextlib.suppress(Exception):
            async with asyncio.timeout(GOODBYE_TIMEOUT_S):
                await client.publish(f"{self.prefix}/online", b"false", qos=1, retain=True)
        self._log.info("mqtt: closed the session with %s:%d", self.host, self.port)

    def _on_connected(self) -> None:
        self._connected = True
        self._failures = 0
        self._stats["connects"] += 1
        if self._in_outage:
            down = self._clock() - self._outage_since
            self._log.info(
                "mqtt: connected to %s:%d after %.1f s without a broker "
                "(%d events waiting, %d dropped so far)",
                self.host,
                self.port,
                down,
                len(self._outbox),
                self._outbox.dropped,
            )
        else:
            self._log.info("mqtt: connected to %s:%d", self.host, self.port)
        self._in_outage = False
        # the first message of every session is the latest status (retained, replacing
        # whatever the broker kept) and each motor's latest payload
        self._motor_sent_at.clear()
        if self._status is None:
            self._status = self._last_status
        if self._wake is not None:
            self._wake.set()

    def _on_failure(self, exc: BaseException) -> None:
        self._failures += 1
        text = _describe(exc)
        self._stats["last_error"] = text
        refused = isinstance(exc, MqttConnectError)
        if refused:
            self._stats["refusals"] += 1
        if not self._in_outage:
            # one line per outage, not one per attempt; the counters keep the rest
            self._in_outage = True
            self._outage_since = self._clock()
            self._stats["outages"] += 1
            level = logging.ERROR if refused else logging.WARNING
            self._log.log(
                level,
                "mqtt: %s %s:%d: %s; events are kept (up to %d) and the client retries "
                "every <= %.1f s",
                "the broker refused" if refused else "no session with",
                self.host,
                self.port,
                text,
                self._outbox_size,
                self._reconnect_max_s,
            )
        else:
            self._log.debug("mqtt: attempt %d failed: %s", self._failures, text)

    async def _watch(self, client: aiomqtt.Client) -> None:
        """Ends the session as soon as the connection drops (not only at the next publish).
        The client subscribes to nothing; a message that arrives anyway is ignored."""
        async for _message in client.messages:
            pass

    async def _send(self, client: aiomqtt.Client) -> None:
        """Drain: status first, then events in order (QoS 1, a batch at a time), then each
        motor's latest payload at most once per ``motor_period_s``."""
        wake = self._wake
        assert wake is not None  # run() set it
        while True:
            wait_s = None
            if wake.is_set():
                wake.clear()
            else:
                wait_s = self._motor_wait()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(wait_s):
                        await wake.wait()
                wake.clear()
            await self._send_status(client)
            while self._outbox:
                await self._send_events(client)
                await self._send_status(client)  # a fresh status never waits for a backlog
            await self._send_motors(client)

    def _motor_wait(self) -> float | None:
        """Seconds until the next pending motor payload may go (None: nothing pending)."""
        if not self._motors:
            return None
        now = self._clock()
        due = min(self._motor_sent_at.get(i, -math.inf) for i in self._motors)
        return max(0.0, min(self._motor_period_s, due + self._motor_period_s - now))

    async def _send_status(self, client: aiomqtt.Client) -> None:
        payload = self._status
        if payload is None:
            return
        body = self._encode(payload)
        if body is not None:
            await client.publish(f"{self.prefix}/status", body, qos=0, retain=True)
            self._stats["status_sent"] += 1
            self._last_status = payload
        if self._status is payload:  # not replaced while it was being sent
            self._status = None

    async def _send_events(self, client: aiomqtt.Client) -> None:
        """Up to EVENT_BATCH events at once, in publishing order; they leave the outbox only
        once the broker has acknowledged every one (a failure resends the batch: at least
        once, in order)."""
        batch = self._outbox.head(EVENT_BATCH)
        bodies = [self._encode(item.payload) for item in batch]
        topic = f"{self.prefix}/event"
        # one at a time in order into paho's queue; the acknowledgements are awaited together
        await asyncio.gather(*(client.publish(topic, b, qos=1) for b in bodies if b is not None))
        # publish_event may have dropped some of the batch meanwhile (a full queue): the
        # outbox removes only those still at their queue's head
        self._outbox.sent(batch)
        self._stats["events_sent"] += sum(b is not None for b in bodies)

    async def _send_motors(self, client: aiomqtt.Client) -> None:
        now = self._clock()
        for motor in sorted(self._motors):
            if now - self._motor_sent_at.get(motor, -math.inf) < self._motor_period_s:
                continue
            payload = self._motors.pop(motor)
            body = self._encode(payload)
            if body is None:
                continue
            await client.publish(f"{self.prefix}/motor/{motor}", body, qos=0)
            self._motor_sent_at[motor] = now
            self._stats["motor_sent"] += 1

    def _encode(self, payload: Mapping[str, Any]) -> bytes | None:
        try:
            return encode_json(payload)
        except (TypeError, ValueError, RecursionError) as exc:
            self._stats["rejected"] += 1
            self._stats["last_error"] = f"payload not JSON: {exc}"
            self._log.warning("mqtt: dropped a payload JSON cannot carry: %s", exc)
            return None


def _describe(exc: BaseException) -> str:
    """One line for an exception, unwrapping the TaskGroup's groups."""
    while isinstance(exc, BaseExceptionGroup) and exc.exceptions:
        exc = exc.exceptions[0]
    text = str(exc) or type(exc).__name__
    cause = exc.__cause__
    if cause is not None and str(cause) and str(cause) not in text:
        text = f"{text} ({cause})"
    return f"{type(exc).__name__}: {text}"
