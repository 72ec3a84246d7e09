"""The flight controller through MAVSDK v4 (the native binding): state, outputs, commands.

:class:`VehicleLink` is what the asyncio shell uses. ``run()`` connects, subscribes and streams
:class:`~companion.telemetry.VehicleState` and ACTUATOR_OUTPUT_STATUS to callbacks; when the link
is lost it tears the MAVSDK instance down and builds a new one after a jittered exponential
backoff, for ever, without raising for a link problem. ``command()``, ``statustext()`` and
``read_params()`` never raise either: they return what happened.

Why the synchronous MAVSDK classes (``mavsdk.mavsdk``, ``mavsdk.plugins.*``) behind our own
executors rather than the ``mavsdk.asyncio`` wrappers (the same plugins): the wrappers run every
blocking call on the loop's default executor, shared with the whole service, so a parameter read
stuck in MAVSDK's 3 s retry could delay a parachute command; here commands have their own
threads (the calls themselves are :mod:`.calls`). Subscriptions are MAVSDK callbacks handed
to the loop with ``call_soon_threadsafe``, and plugin/instance destruction happens in a known
order, after the calls in flight have returned (destroying a plugin under a running call is
undefined in the native library).

Only the configured flight controller is the vehicle: on a UDP URL the gate
(:mod:`.gate`) holds the socket and MAVSDK, on a private loopback port, sees only the vehicle's
frames from the vehicle's address. Serial and TCP are point to point: the connection pins.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import random
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from mavsdk.component_type import ComponentType
from mavsdk.enums import ForwardingOption
from mavsdk.mavsdk import Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage
from mavsdk.plugins.param import Param, ParamError, ParamResult
from mavsdk.plugins.telemetry import Telemetry

from companion.io.mavlink.calls import (
    MavsdkSession,
    action_call,
    forget_when_done,
    returning_ok,
    route_mavsdk_logs,
    send_parachute,
)
from companion.io.mavlink.commands import (
    SEVERITIES,
    map_outputs,
    policy_warnings,
    statustext_chunks,
)
from companion.io.mavlink.gate import (
    GateEvent,
    SourceGuard,
    UdpGate,
    format_address,
    gate_addresses,
)
from companion.io.mavlink.home import ensure_usable_home
from companion.io.mavlink.state import EMIT_EVERY_S, StateTracker, target_vz_down
from companion.kinds import ACTION_KINDS
from companion.telemetry import VehicleState

__all__ = ["VehicleLink", "policy_warnings", "route_mavsdk_logs"]

#: A state is re-emitted at least this often (s) so the response stage can judge its age.
_HEARTBEAT_EMIT_S = EMIT_EVERY_S
#: No message from the vehicle for this long (s) is a lost link (MAVSDK's own timeout is 3 s).
_LINK_TIMEOUT_S = 3.0
#: One attempt to find the autopilot after (re)connecting, s.
_DISCOVERY_TIMEOUT_S = 5.0
#: Longest wait for MAVSDK calls in flight before an instance is destroyed, s.
_DRAIN_TIMEOUT_S = 10.0
_BACKOFF_START_S = 0.1


class VehicleLink:
    """The MAVLink link to PX4 through MAVSDK v4.

    Args:
        url: MAVSDK connection URL: ``udpin://127.0.0.1:14540`` (mavlink-router forwards
            there on the Pi) or ``serial:///dev/ttyAMA0:921600``.
        system_id: the vehicle's MAVLink system id (this companion uses the same one).
        parachute_component_id: where MAV_CMD_DO_PARACHUTE goes (MAV_COMP_ID_PARACHUTE, 161).
        clock: monotonic seconds; every VehicleState and output is stamped with it.
        on_state: called on the loop for every change of the vehicle state and at least
            every 0.2 s while connected; ``t`` is when the newest message arrived, so a state
            that is re-sent without news shows its age.
        on_outputs: called on the loop with (t, per-motor throttle in [0, 1]) for every
            ACTUATOR_OUTPUT_STATUS; NaN for a missing channel.
        output_channels: ACTUATOR_OUTPUT_STATUS index of each motor; None: outputs are not
            requested.
        output_range: the raw (min, max) that maps to (0, 1) (PX4's UAVCAN outputs: 0-8191).
        output_rate_hz: requested ACTUATOR_OUTPUT_STATUS rate (SET_MESSAGE_INTERVAL).
        reconnect_max_s: the longest backoff between connection attempts.
        logger: where link events go (one line per change, never per message).
        use_distance_sensor: report a downward DISTANCE_SENSOR's reading within its range as
            the height (``height_source`` "distance_sensor"), else the height above home.
        component_id: the autopilot's component id; 0: learned from the first autopilot
            HEARTBEAT of ``system_id``.
        source: the flight controller's address ``HOST:PORT`` (a numeric address), pinned;
            "": learned, the one address speaking as the vehicle for ``source_confirm_s``
            (:mod:`.gate`; a ``udpout://`` URL pins its own address).
        source_confirm_s: a learned source that has been silent this long may be replaced by
            a new one that has spoken this long (an event each, the state stale between), s.
        on_event: called on the loop with each source change of the gate
            (:class:`~companion.io.mavlink.gate.GateEvent`).
    """

    def __init__(
        self,
        url: str,
        *,
        system_id: int = 1,
        parachute_component_id: int = 161,
        clock: Callable[[], float] = time.monotonic,
        on_state: Callable[[VehicleState], None] | None = None,
        on_outputs: Callable[[float, tuple[float, ...]], None] | None = None,
        output_channels: tuple[int, ...] | None = None,
        output_range: tuple[float, float] = (0.0, 8191.0),
        output_rate_hz: float = 100.0,
        reconnect_max_s: float = 5.0,
        logger: logging.Logger | None = None,
        use_distance_sensor: bool = False,
        component_id: int = 1,
        source: str = "",
        source_confirm_s: float = 1.0,
        on_event: Callable[[GateEvent], None] | None = None,
    ) -> None:
        if not 1 <= system_id <= 255:
            raise ValueError(f"MAVLink system_id {system_id} is outside 1..255")
        if not 1 <= parachute_component_id <= 255:
            raise ValueError(f"parachute_component_id {parachute_component_id} outside 1..255")
        if output_range[1] <= output_range[0]:
            raise ValueError(f"output_range {output_range}: max must be above min")
        if not 0.0 < output_rate_hz <= 1000.0:
            raise ValueError(f"output_rate_hz {output_rate_hz} is outside (0, 1000]")
        if reconnect_max_s < _BACKOFF_START_S:
            raise ValueError(f"reconnect_max_s {reconnect_max_s} is below {_BACKOFF_START_S}")
        self._gate_bind, pinned = gate_addresses(url, source)
        self._guard: SourceGuard | None = None
        if self._gate_bind is not None or pinned is not None:
            self._guard = SourceGuard(
                system_id=system_id,
                component_id=component_id,
                parachute_component_id=parachute_component_id,
                source=pinned,
                confirm_s=source_confirm_s,
                on_event=self._gate_event,
            )
        self._gate: UdpGate | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._on_event = on_event
        self._url = url
        self._system_id = system_id
        self._chute_id = parachute_component_id
        self._clock = clock
        self._on_state = on_state
        self._on_outputs = on_outputs
        self._channels = output_channels
        self._range = output_range
        self._rate_hz = output_rate_hz
        self._reconnect_max_s = reconnect_max_s
        self._log = logger or logging.getLogger("companion.mavlink")
        self._use_distance = use_distance_sensor
        self._random = random.Random()
        self._session: MavsdkSession | None = None
        self._connected = False
        self._inflight: set[asyncio.Future[Any]] = set()
        self._cmd_pool: ThreadPoolExecutor | None = None
        self._io_pool: ThreadPoolExecutor | None = None
        self._statustext_id = 0
        # the newest vehicle state, field by field, with when each arrived
        self._tracker = StateTracker(use_distance_sensor=use_distance_sensor)
        self._stats: dict[str, int | float] = dict.fromkeys(
            ("connects", "reconnects", "link_losses", "connect_failures", "states", "outputs",
             "commands", "command_timeouts", "statustexts", "errors"), 0
        )  # fmt: skip
        self._stats["last_connect_s"] = math.nan

    # -- public ---------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        """True while MAVSDK sees the autopilot (heartbeats within its 3 s timeout)."""
        return self._connected

    @property
    def stats(self) -> dict[str, int | float]:
        """Counters: connects, reconnects, link_losses, connect_failures, states, outputs,
        commands, command_timeouts, statustexts, errors; last_connect_s (s to discover).
        With the gate (UDP URLs) also what it refused, by why (:class:`SourceGuard`'s
        ``rx_*`` counters, ``source_changes``) and ``vehicle_component`` (0 before the
        vehicle's first HEARTBEAT)."""
        out: dict[str, int | float] = dict(self._stats)
        if self._guard is not None:
            out.update(self._guard.stats)
            out["vehicle_component"] = self._guard.component_id
        return out

    @property
    def vehicle_source(self) -> str:
        """The vehicle's address as the gate knows it now ("" before it is learned, or
        without a gate)."""
        return format_address(self._guard.source) if self._guard is not None else ""

    async def run(self) -> None:
        """Connect and stream until cancelled; reconnect with jittered exponential backoff."""
        route_mavsdk_logs(self._log.getChild("native"))
        ensure_usable_home(self._log)  # before the first Mavsdk: a bad $HOME aborts it
        self._loop = asyncio.get_running_loop()
        self._cmd_pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mavlink-cmd")
        self._io_pool = ThreadPoolExecutor(max_workers=3, thread_name_prefix="mavlink-io")
        failures = 0
        ever_connected = False
        try:
            while True:
                session = MavsdkSession()
                had_link = False
                try:
                    had_link = await self._run_session(session, ever_connected)
                except asyncio.CancelledError:
                    raise
                except Exception as exc:  # a link problem never ends run(): logged, counted
                    self._stats["errors"] += 1
                    self._log.warning("mavlink link error: %s: %s", type(exc).__name__, exc)
                finally:
                    self._connected = False
                    self._session = None
                    await self._teardown(session)
                if had_link:
                    ever_connected = True
                    failures = 0
                else:
                    failures += 1
                    self._stats["connect_failures"] += 1
                delay = min(self._reconnect_max_s, _BACKOFF_START_S * 2.0 ** min(failures, 30))
                delay *= 0.5 + 0.5 * self._random.random()  # jitter: no lock-step retries
                self._log.info("mavlink reconnect in %.2f s (attempt %d)", delay, failures + 1)
                await asyncio.sleep(delay)
        finally:
            self._cmd_pool.shutdown(wait=False, cancel_futures=True)
            self._io_pool.shutdown(wait=False, cancel_futures=True)
            if self._gate is not None:
                self._gate.stop()
                self._gate = None

    async def command(self, kind: str, *, timeout_s: float) -> tuple[str, str]:
        """Send one attempt of a command and wait for its COMMAND_ACK.

        Args:
            kind: "land" (MAV_CMD_NAV_LAND through the Action plugin), "terminate"
                (MAV_CMD_DO_FLIGHTTERMINATION, param1 = 1) or "parachute"
                (MAV_CMD_DO_PARACHUTE, param1 = 2 release, to the parachute component).
            timeout_s: how long this attempt may wait for the ack, s.

        Returns:
            (result, detail): result "accepted", "denied", "timeout", "failed" or
            "not_connected"; detail says what the vehicle or MAVSDK answered.
        """
        if kind not in ACTION_KINDS:
            return "failed", f"unknown command kind {kind!r} (known: {', '.join(ACTION_KINDS)})"
        session = self._session
        if session is None or not self._connected or self._cmd_pool is None:
            return "not_connected", "no MAVLink link to the vehicle"
        self._stats["commands"] += 1
        if kind == "land":
            call: Callable[[], tuple[str, str]] = lambda: action_call(session.action.land)  # noqa: E731
        elif kind == "terminate":
            call = lambda: action_call(session.action.terminate)  # noqa: E731
        else:
            call = lambda: send_parachute(session.direct, self._system_id, self._chute_id)  # noqa: E731
        try:
            return await self._bounded(self._cmd_pool, call, timeout_s)
        except TimeoutError:
            self._stats["command_timeouts"] += 1
            return "timeout", f"no COMMAND_ACK for {kind} within {timeout_s:.3f} s"
        except Exception as exc:  # never raises: the response stage decides what next
            self._stats["errors"] += 1
            return "failed", f"{type(exc).__name__}: {exc}"

    async def statustext(self, text: str, severity: str = "warning") -> bool:
        """Send STATUSTEXT (split into 50-character chunks when longer).

        Returns:
            True when MAVSDK took every chunk; False when not connected, the severity is
            unknown or sending failed (never raises, waits at most 1 s).
        """
        session = self._session
        sev = SEVERITIES.get(severity)
        if session is None or not self._connected or self._io_pool is None or sev is None:
            return False
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = statustext_chunks(text, self._statustext_id)

        def send() -> tuple[str, str]:
            for chunk, msg_id, seq in chunks:
                fields = {"severity": sev, "text": chunk, "id": msg_id, "chunk_seq": seq}
                session.direct.send_message(
                    MavlinkMessage("STATUSTEXT", 0, 0, self._system_id, 0, json.dumps(fields))
                )
            return "ok", ""

        try:
            await self._bounded(self._io_pool, send, 1.0)
        except Exception as exc:
            self._log.debug("statustext not sent: %s: %s", type(exc).__name__, exc)
            return False
        self._stats["statustexts"] += 1
        return True

    async def read_params(
        self, names: Sequence[str], *, timeout_s: float = 3.0
    ) -> dict[str, float | None]:
        """Read PX4 parameters (integer or float); None for each one not read in time.

        MAVSDK reads one parameter at a time and retries an unanswered one for about 3 s, so
        the names are read in order and the ones left when ``timeout_s`` runs out are None.
        """
        out: dict[str, float | None] = dict.fromkeys(names)
        session = self._session
        if session is None or not self._connected or self._io_pool is None:
            return out
        results: dict[str, float] = {}

        def read() -> tuple[str, str]:
            for name in names:
                try:
                    results[name] = float(session.param.get_param_int(name))
                    continue
                except ParamError as exc:
                    if exc.result != ParamResult.WRONG_TYPE:
                        continue
                try:
                    results[name] = float(session.param.get_param_float(name))
                except ParamError:
                    continue
            return "ok", ""

        try:
            await self._bounded(self._io_pool, read, timeout_s)
        except Exception as exc:
            self._log.info("parameter read incomplete: %s", type(exc).__name__)
        out.update({k: v for k, v in dict(results).items() if k in out})
        return out

    # -- the session ----------------------------------------------------------------------
    async def _run_session(self, session: MavsdkSession, ever_connected: bool) -> bool:
        """One MAVSDK instance from connect to loss; True when the autopilot was found."""
        loop = asyncio.get_running_loop()
        assert self._io_pool is not None
        t0 = time.monotonic()
        url = self._url
        if self._guard is not None:
            if self._gate is None:  # once per run(): it outlives MAVSDK's sessions
                self._gate = UdpGate(
                    self._gate_bind, self._guard, clock=self._clock, logger=self._log
                )
                self._gate.start()
            url = self._gate.mavsdk_url

        def create() -> Any:
            config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
            config.system_id = self._system_id
            mavsdk = Mavsdk(config)
            session.mavsdk = mavsdk
            mavsdk.add_any_connection_with_handle_and_forwarding(url, ForwardingOption.OFF)
            return mavsdk

        mavsdk = await loop.run_in_executor(self._io_pool, create)
        deadline = time.monotonic() + _DISCOVERY_TIMEOUT_S
        while session.system is None:
            for system in mavsdk.get_systems():
                if system.get_system_id() == self._system_id and system.has_autopilot():
                    session.system = system
                    break
            else:
                if time.monotonic() > deadline:
                    self._log.info("mavlink: no autopilot %d on %s", self._system_id, self._url)
                    return False
                await asyncio.sleep(0.05)
        self._stats["last_connect_s"] = time.monotonic() - t0
        await loop.run_in_executor(self._io_pool, self._attach, session, loop)
        self._session = session
        self._connected = True
        self._stats["connects"] += 1
        if ever_connected:
            self._stats["reconnects"] += 1
        self._log.info(
            "mavlink connected to system %d on %s in %.2f s",
            self._system_id,
            self._url,
            self._stats["last_connect_s"],
        )
        await self._request_rates(session)
        while not session.lost.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(session.lost.wait(), _HEARTBEAT_EMIT_S)
            if self._clock() - self._tracker.rx_t > _LINK_TIMEOUT_S:
                session.lost.set()
                break
            self._emit(force=True)
        self._stats["link_losses"] += 1
        self._log.warning("mavlink link to system %d lost", self._system_id)
        return True

    def _attach(self, session: MavsdkSession, loop: asyncio.AbstractEventLoop) -> None:
        """Create the plugins and subscribe (on an io thread: these are native calls)."""

        def to_loop(handler: Callable[[Any], None]) -> Callable[[Any, Any], None]:
            def callback(data: Any, _user: Any) -> None:
                # RuntimeError: the loop is closing, and the session is being torn down anyway
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(handler, data)

            return callback

        def stamped_to_loop(handler: Callable[[Any, float], None]) -> Callable[[Any, Any], None]:
            # stamped here, on arrival (MAVSDK's thread), not when the loop gets to it: the
            # set-points are paired with ESC readings that the CAN reader stamps on arrival
            # too, and a busy loop would otherwise make every set-point look late (seen:
            # every motor command_lost with the outputs as the throttle source under load)
            def callback(data: Any, _user: Any) -> None:
                t = self._clock()
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(handler, data, t)

            return callback

        system = session.system
        self._tracker.touch(self._clock())
        tel = session.telemetry = Telemetry(system)
        session.action = Action(system)
        session.param = Param(system)
        session.direct = MavlinkDirect(system)
        tel.subscribe_armed(to_loop(self._on_armed))
        tel.subscribe_landed_state(to_loop(self._on_landed))
        tel.subscribe_flight_mode(to_loop(self._on_mode))
        tel.subscribe_position(to_loop(self._on_position))
        tel.subscribe_velocity_ned(to_loop(self._on_velocity))
        if self._use_distance:
            tel.subscribe_distance_sensor(to_loop(self._on_distance))
        # the vertical speed PX4 commands (no telemetry-plugin stream carries it): a
        # commanded descent is not a fall (docs/response.md, "One ESC silent")
        session.target_sub = session.direct.subscribe_message(
            "POSITION_TARGET_LOCAL_NED", to_loop(self._on_target)
        )
        if self._channels is not None:
            tel.subscribe_actuator_output_status(stamped_to_loop(self._on_output))

        def on_connection(connected: bool) -> None:
            if not connected:
                session.lost.set()

        session.connection_sub = system.subscribe_is_connected(
            lambda connected, _user: to_loop(on_connection)(connected, None)
        )

    async def _request_rates(self, session: MavsdkSession) -> None:
        """Ask for the streams (each a SET_MESSAGE_INTERVAL that PX4 acknowledges)."""
        requests: list[tuple[str, Callable[[], Any]]] = [
            ("position 10 Hz", lambda: session.telemetry.set_rate_position(10.0)),
            ("landed state 5 Hz", lambda: session.telemetry.set_rate_landed_state(5.0)),
        ]
        if self._channels is not None:
            requests.insert(
                0,
                (
                    f"ACTUATOR_OUTPUT_STATUS {self._rate_hz:g} Hz",
                    lambda: session.telemetry.set_rate_actuator_output_status(self._rate_hz),
                ),
            )
        assert self._io_pool is not None
        for what, call in requests:
            try:
                await self._bounded(self._io_pool, returning_ok(call), 3.0)
            except Exception as exc:
                self._stats["errors"] += 1
                self._log.warning("mavlink: request %s failed: %s", what, exc)

    async def _teardown(self, session: MavsdkSession) -> None:
        """Destroy the session after the calls in flight return (bounded)."""
        if session.mavsdk is None:
            return
        pending = [f for f in self._inflight if not f.done()]
        if pending:
            await asyncio.wait(pending, timeout=_DRAIN_TIMEOUT_S)

        def destroy() -> None:
            if session.system is not None and session.connection_sub is not None:
                session.system.unsubscribe_is_connected(session.connection_sub)
            for plugin in (session.telemetry, session.action, session.param, session.direct):
                if plugin is not None:
                    plugin.destroy()
            session.mavsdk.destroy()

        pool = self._io_pool
        try:
            if pool is not None:
                await asyncio.shield(asyncio.get_running_loop().run_in_executor(pool, destroy))
            else:
                destroy()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self._stats["errors"] += 1
            self._log.warning("mavlink teardown: %s: %s", type(exc).__name__, exc)

    async def _bounded(
        self, pool: ThreadPoolExecutor, call: Callable[[], tuple[str, str]], timeout_s: float
    ) -> tuple[str, str]:
        """Run a blocking MAVSDK call on ``pool``; give up waiting after ``timeout_s``.

        The call itself cannot be interrupted: it keeps running until MAVSDK returns, and
        teardown waits for it before destroying the instance.
        """
        future = asyncio.get_running_loop().run_in_executor(pool, call)
        self._inflight.add(future)
        future.add_done_callback(forget_when_done(self._inflight))
        return await asyncio.wait_for(asyncio.shield(future), timeout_s)

    def _gate_event(self, event: GateEvent) -> None:
        """From the gate's thread (the service's session logs and publishes it)."""
        loop, handler = self._loop, self._on_event
        if loop is not None and handler is not None:
            with contextlib.suppress(RuntimeError):  # the loop is closing
                loop.call_soon_threadsafe(self._call, handler, event)

    # -- callbacks, on the loop -----------------------------------------------------------
    def _on_armed(self, armed: bool) -> None:
        self._tracker.armed(self._clock(), bool(armed))
        self._emit()

    def _on_landed(self, state: Any) -> None:
        self._tracker.landed(self._clock(), getattr(state, "name", str(state)))
        self._emit()

    def _on_mode(self, mode: Any) -> None:
        self._tracker.mode(self._clock(), getattr(mode, "name", str(mode)))
        self._emit()

    def _on_position(self, position: Any) -> None:
        self._tracker.position(self._clock(), float(position.relative_altitude_m))
        self._emit()

    def _on_velocity(self, velocity: Any) -> None:
        self._tracker.velocity(self._clock(), float(velocity.down_m_s))
        self._emit()

    def _on_target(self, message: Any) -> None:
        self._tracker.commanded(self._clock(), target_vz_down(message))
        self._emit()

    def _on_distance(self, sensor: Any) -> None:
        self._tracker.distance(
            self._clock(),
            float(sensor.current_distance_m),
            float(sensor.minimum_distance_m),
            float(sensor.maximum_distance_m),
        )

    def _on_output(self, status: Any, now: float) -> None:
        self._tracker.touch(now)
        assert self._channels is not None
        values = map_outputs(int(status.active), status.actuator, self._channels, self._range)
        self._stats["outputs"] += 1
        if self._on_outputs is not None:
            self._call(self._on_outputs, now, values)

    def _emit(self, *, force: bool = False) -> None:
        state = self._tracker.snapshot(self._clock(), force=force)
        if state is None:
            return
        self._stats["states"] += 1
        if self._on_state is not None:
            self._call(self._on_state, state)

    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:  # a consumer's bug must not kill the link; logged with its trace
            self._stats["errors"] += 1
            self._log.exception("mavlink: callback %r failed", fn)
