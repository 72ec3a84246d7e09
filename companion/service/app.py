"""`companion run`: the asyncio shell around the Pipeline and the response stage.

One ``TaskGroup`` of named tasks, each owning one kind of I/O; the decisions are made by
:class:`~companion.core.session.Session` (synchronous, no I/O), called right where a
record arrives:

- ``can``: the telemetry source (:func:`companion.io.sources.open_source`: the DroneCAN reader,
  :class:`~companion.io.dronecan.can_bus.EscBusReader`) hands every
  ``esc.Status`` and ``esc.RawCommand`` to the core in arrival order, in the loop's thread,
  with no queue between the frame and the decision. It only ever receives: the service never
  transmits on the CAN bus. A failing bus is reopened with backoff; meanwhile the Pipeline's
  timeouts report the silence as ``telemetry_lost``.
- ``mavlink``: MAVSDK v4 (:class:`~companion.io.mavlink.link.VehicleLink`): the vehicle state, PX4's
  actuator outputs when they are the throttle source, STATUSTEXT and the commands. It
  reconnects by itself; while it is down the detector runs on and the response stage sees the
  vehicle state go stale (so no command can pass the interlocks).
- ``mqtt``: the ground station's status (:class:`~companion.io.mqtt.publisher.MqttPublisher`),
  outbound
  only, from a bounded outbox: a dead broker never slows the core.
- ``commands``: carries out the response stage's actions one attempt at a time, and tells the
  stage how each ended; the latch is written to disk before the first attempt is sent.
- ``statustext``: the pilot's screen, from a small bounded queue, faults and actions first
  (:class:`~companion.service.pilot_texts.PilotTexts`).
- ``periodic``: the core's tick (timeouts of silent ESCs, retries, the throttle source's
  choice), the status and motor topics, the systemd watchdog and the loop-lag measurement.

SIGINT and SIGTERM stop the group cleanly. The clock (``clock`` and ``sleep``) is injected, so
the SITL demo runs the same shell faster than real time.
"""

from __future__ import annotations

import asyncio
import logging
import math
import signal
import time
from collections.abc import Awaitable, Callable
from typing import Any, Final

import can
import numpy as np

from companion.config.params import Settings
from companion.core import payloads
from companion.core.assemble import assemble
from companion.core.latch_store import save_latch
from companion.core.live import take_drained
from companion.core.session import Session
from companion.detect.assessment import Event
from companion.detect.engine import READING
from companion.errors import CompanionError, SourceError
from companion.io.mavlink.commands import PX4_POLICY_PARAMS
from companion.io.mavlink.gate import GateEvent
from companion.io.mavlink.link import VehicleLink, policy_warnings
from companion.io.mqtt.outbox import SPOOL_FILE
from companion.io.mqtt.publisher import MqttPublisher, read_password_file
from companion.io.sources import TelemetrySource, open_source
from companion.respond.latch import Latch
from companion.respond.stage import Action
from companion.service import sd_notify
from companion.service.advisory import AdvisoryKeeper
from companion.service.health import CpuMeter, Latencies
from companion.service.intake import LiveIntake
from companion.service.pilot_texts import PilotTexts
from companion.service.recorder import FlightRecorder
from companion.service.reports import ServiceReports
from companion.telemetry import EscReading, Setpoint, SourceStats, VehicleState
from companion.util.aio import cancel_all

log = logging.getLogger("companion.service")

TICK_S: Final = 0.05
"""The periodic task's period (s): timeouts are noticed within it, status is paced by it."""
ONE_SHOT_TASKS: Final = frozenset({"preflight"})
"""Tasks that end when their work is done; every other task runs until the service stops."""
CAN_BACKOFF_MAX_S: Final = 5.0

Sleep = Callable[[float], Awaitable[None]]


class Service(ServiceReports):
    """The onboard service for one params file.

    Args:
        settings: the loaded params (:func:`companion.config.params.load_settings`).
        clock: the monotonic clock every record is stamped on (s).
        sleep: sleeps for a duration of that clock (``asyncio.sleep`` in real time).
        bus: an open CAN bus to read instead of opening ``settings.can.bus`` (tests, the demo).
        dry_run: decide and report, never send a command (overrides the params).
        handle_signals: stop on SIGINT/SIGTERM (the CLI; not in tests).
    """

    def __init__(
        self,
        settings: Settings,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Sleep = asyncio.sleep,
        bus: can.BusABC | None = None,
        dry_run: bool = False,
        handle_signals: bool = False,
    ) -> None:
        self.settings = settings
        self.clock = clock
        self.sleep = sleep
        self._bus = bus
        self.handle_signals = handle_signals
        parts = assemble(settings, dry_run=dry_run)
        self.model_path, self.calibration_path = parts.model_path, parts.calibration_path
        self.pipeline = parts.pipeline
        self.response_settings = parts.response
        self.latch_file = parts.latch_file
        self.previous_latch: Latch | None = parts.previous_latch
        self.stage = parts.stage
        self._saved_latch: Latch | None = self.previous_latch
        self.advisory = AdvisoryKeeper(
            self.stage, parts.advisory_file, parts.previous_advisory, parts.advisory_error
        )
        """The advisory record: previous runs' withheld faults reported, this run's kept."""
        self.watched = payloads.watched(self.pipeline.calibration)
        self.vehicle_id = settings.mqtt.vehicle_id or settings.vehicle.name
        self.recorder: FlightRecorder | None = None
        self.publisher: MqttPublisher | None = None
        self.link: VehicleLink | None = None
        self.reader: TelemetrySource | None = None
        self._reader_totals: list[SourceStats] = []
        self.core: Session  # made in run(): the recorder is opened there
        self.decision_latency = Latencies()
        """Frame arrival (the reader's stamp) to the core's decision, per ESC reading."""
        self.source_latency = Latencies()
        """The frame's own receive stamp (wall time: SocketCAN's kernel stamp, python-can's
        on other interfaces) to the core's decision, per ESC reading: the whole path through
        the reader thread and the loop (meaningless if the wall clock steps meanwhile)."""
        self.command_latency = Latencies()
        """The response stage's action to the command handed to MAVSDK."""
        self.loop_lag = Latencies(1000)
        self.can_failures = 0
        self.drains = 0
        """Times Python took the C intake's decided inputs (at the tick, and on its wake)."""
        self.drain_cpu_s = 0.0
        """The process' CPU time spent in those drains (s; its other threads' too)."""
        self.intake_status: dict[str, Any] = {}
        """The C intake's state at its latest drain (``companion._rnn.Intake.status``)."""
        self.px4_warnings: list[str] = []
        self._notices: list[tuple[str, str]] = []
        """STATUSTEXTs held until MAVLink is connected (the recorder's failure at start)."""
        self._commands: asyncio.Queue[Action] = asyncio.Queue()
        self._statustext = PilotTexts()
        self._stop = asyncio.Event()
        self.started = asyncio.Event()
        """Set once every task is running (tests wait on it)."""

    # -- life cycle ------------------------------------------------------------------------

    def stop(self) -> None:
        """End :meth:`run` cleanly (idempotent, safe from a signal handler)."""
        self._stop.set()

    async def run(self) -> int:
        """Run until stopped; 0 on a clean stop."""
        s = self.settings
        if s.recorder.enabled:
            self.recorder = FlightRecorder(
                s.recorder.directory,
                metadata=self._metadata(),
                rotate_mb=s.recorder.rotate_mb,
                keep_mb=s.recorder.keep_mb,
            )
            self.recorder.watch_health(self._recorder_health)
        self.core = Session(
            self.pipeline,
            self.stage,
            source=s.throttle.source,
            auto_wait_s=s.throttle.auto_wait_s,
            recorder=self.recorder,
            publish_event=self._publish_event,
            statustext=self._queue_statustext if s.mavlink.statustext else None,
            event_payload=lambda e: payloads.event(e, vehicle=self.vehicle_id),
            action_payload=self._item_payload,
            lag_limit_s=s.can.lag_limit_s,
        )
        if self.previous_latch is not None:
            log.warning(
                "a previous run latched %s at t=%.3f (%s): no action will be sent again "
                "until %s is removed",
                self.previous_latch.kind,
                self.previous_latch.t,
                self.previous_latch.reason,
                self.latch_file,
            )
        notice = self.advisory.report(self.response_settings.policy)
        if notice is not None and s.mavlink.statustext:
            self._notices.append((notice, "warning"))
        if self.recorder is not None:
            self.recorder.record("service_start", self.clock(), **self._start_fields())
            for fault in self.advisory.previous:
                self.recorder.record("previous_fault", self.clock(), text=fault.describe())
        if s.mqtt.enabled:
            password = read_password_file(s.mqtt.password_file) if s.mqtt.password_file else ""
            self.publisher = MqttPublisher(
                s.mqtt.url,
                self.vehicle_id,
                tls_ca=s.mqtt.tls_ca,
                tls_cert=s.mqtt.tls_cert,
                tls_key=s.mqtt.tls_key,
                username=s.mqtt.username,
                password=password,
                outbox_size=s.mqtt.outbox_size,
                spool=s.state_directory / SPOOL_FILE,
                keepalive_s=s.mqtt.keepalive_s,
                # the periodic task builds one motor payload per 1/motor_hz, each carrying its
                # interval's extremes: a publisher period below that never replaces one unsent
                motor_period_s=0.9 / s.mqtt.motor_hz,
                clock=self.clock,
            )
        wants_outputs = s.throttle.source in ("mavlink", "auto")
        self.link = VehicleLink(
            s.mavlink.url,
            system_id=s.mavlink.system_id,
            parachute_component_id=s.mavlink.parachute_component_id,
            clock=self.clock,
            on_state=self._on_state,
            on_outputs=self._on_outputs if wants_outputs else None,
            output_channels=s.throttle.output_channels if wants_outputs else None,
            output_range=(s.throttle.output_min, s.throttle.output_max),
            output_rate_hz=s.throttle.rate_hz,
            reconnect_max_s=s.mavlink.reconnect_max_s,
            component_id=s.mavlink.component_id,
            source=s.mavlink.source,
            source_confirm_s=s.mavlink.source_confirm_s,
            on_event=self._on_link_event,
        )
        loop = asyncio.get_running_loop()
        if self.handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, self.stop)
        coros = {
            "can": self._can_task(),
            "mavlink": self.link.run(),
            "preflight": self._preflight_task(),
            **({"mqtt": self.publisher.run()} if self.publisher is not None else {}),
            "commands": self._commands_task(),
            "statustext": self._statustext_task(),
            "periodic": self._periodic_task(),
        }
        tasks = [asyncio.create_task(c, name=name) for name, c in coros.items()]
        try:
            await self._supervise(tasks)
        finally:
            if self.handle_signals:
                for sig in (signal.SIGINT, signal.SIGTERM):
                    loop.remove_signal_handler(sig)
            sd_notify.stopping()
            summary = self.summary()
            if self.recorder is not None:
                self.recorder.record("service_stop", self.clock(), **summary)
                self.recorder.close()
            log.info("stopped", extra={"fields": summary})
        return 0

    async def _supervise(self, tasks: list[asyncio.Task[Any]]) -> None:
        """Run until stopped; a task that ends by itself is a bug, logged, and the rest go on
        (a dead MQTT task must not take the detector with it).

        Not a ``TaskGroup``: on Python 3.11 a cancellation can be absorbed where
        ``asyncio.wait_for`` sees its inner call finish at the same instant (CPython gh-86296,
        fixed in 3.12), and a TaskGroup cancels once and then waits for ever (seen: the
        statustext task went back to its queue after a swallowed cancel, about one stop in
        five under load). The shutdown here cancels again until every task has ended,
        bounded.
        """
        stop = asyncio.create_task(self._announce_and_wait(), name="stopper")
        running = set(tasks)
        try:
            while running:
                done, running = await asyncio.wait(
                    {*running, stop}, return_when=asyncio.FIRST_COMPLETED
                )
                if stop in done:
                    running.discard(stop)
                    break
                for task in done:
                    exc = None if task.cancelled() else task.exception()
                    if exc is None and task.get_name() in ONE_SHOT_TASKS:
                        continue  # its work is done
                    log.error(
                        "task %s ended: %s (the others go on)",
                        task.get_name(),
                        "cancelled" if exc is None else f"{type(exc).__name__}: {exc}",
                        exc_info=exc,
                    )
                    self.core.internal_error(task.get_name(), exc or RuntimeError("ended"))
                running.discard(stop)
        finally:
            await cancel_all([*tasks, stop])

    async def _announce_and_wait(self) -> None:
        self.started.set()
        sd_notify.ready()
        log.info(
            "running: policy %s%s, throttle source %s, CAN %s, MAVLink %s",
            self.response_settings.policy,
            " (dry run)" if self.response_settings.dry_run else "",
            self.settings.throttle.source,
            self.settings.can.bus,
            self.settings.mavlink.url,
        )
        await self._stop.wait()

    # -- CAN -------------------------------------------------------------------------------

    async def _can_task(self) -> None:
        backoff = 0.25
        while True:
            try:
                self.reader = self._open_reader()
                backoff = 0.25
                await self.reader.run()
            except SourceError as exc:
                self.can_failures += 1
                log.error("CAN: %s (reopening in %.1f s)", exc, backoff)
                if self.recorder is not None:
                    self.recorder.record("can_failure", self.clock(), error=str(exc))
            finally:
                if self.reader is not None:
                    self._drain()  # what the intake decided before it stopped
                    self._reader_totals.append(self.reader.stats())
                    if isinstance(self.reader, LiveIntake):
                        self.reader.close()
                    self.reader = None
            if self._bus is not None:
                # an injected bus that failed cannot be reopened here: the timeouts report it
                await self._stop.wait()
                return
            await self.sleep(backoff)
            backoff = min(2 * backoff, CAN_BACKOFF_MAX_S)

    def _open_reader(self) -> TelemetrySource | LiveIntake:
        """The CAN reader of the params: the C intake (``can.reader = "c"``) or python-can
        with the Python decoder, one frame at a time (``"python"``, the reference)."""
        if self.settings.can.reader == "python":
            return open_source(
                self.settings, clock=self.clock, sink=self._on_can_record, connection=self._bus
            )
        return LiveIntake(
            self.settings,
            self.pipeline,
            source=self.core.source or self.core.requested_source,
            clock=self.clock,
            bus=self._bus,
            on_wake=self._drain,
        )

    def _drain(self) -> None:
        """What the C intake decided since the last drain, through the session (at the tick,
        and when the intake signals an event, an overload or the throttle source's choice)."""
        reader = self.reader
        if not isinstance(reader, LiveIntake):
            return
        t0 = time.process_time()
        self.drains += 1
        try:
            d = reader.drain()
            self.intake_status = d.status
            cfg = reader.config
            actions = take_drained(self.core, d, lag_limit_s=cfg.lag_limit_s, resume_s=cfg.resume_s)
            read = d.inputs["kind"] == READING
            self.decision_latency.extend(d.decided_mono[read] - d.inputs["t"][read])
            stamped = read & np.isfinite(d.source_t)
            self.source_latency.extend(d.decided_wall[stamped] - d.source_t[stamped])
        except Exception as exc:  # a bug must not end the reader: count, log, go on
            self.core.internal_error("can", exc)
            return
        finally:
            self.drain_cpu_s += time.process_time() - t0
        self._dispatch(actions)

    def _on_can_record(self, rec: EscReading | Setpoint) -> None:
        try:
            if isinstance(rec, EscReading):
                actions = self.core.reading(rec)
                self.decision_latency.add(self.clock() - rec.t)
                if rec.source_t == rec.source_t:
                    self.source_latency.add(time.time() - rec.source_t)
            else:
                actions = self.core.setpoint(rec, "raw_command")
        except Exception as exc:  # a bug must not end the reader: count, log, go on
            self.core.internal_error("can", exc)
            return
        self._dispatch(actions)

    # -- MAVLink ---------------------------------------------------------------------------

    def _on_state(self, state: VehicleState) -> None:
        try:
            actions = self.core.vehicle(state)
        except Exception as exc:
            self.core.internal_error("vehicle", exc)
            return
        self._dispatch(actions)

    def _on_link_event(self, event: GateEvent) -> None:
        was = f" (was {event.previous})" if event.previous else ""
        e = Event(event.t, -1, event.kind, signal=f"{event.source}{was}")
        try:
            self.core.link_event(e)
        except Exception as exc:
            self.core.internal_error("vehicle", exc)

    def _on_outputs(self, t: float, throttles: tuple[float, ...]) -> None:
        try:
            actions = self.core.outputs(t, throttles)
        except Exception as exc:
            self.core.internal_error("outputs", exc)
            return
        self._dispatch(actions)

    async def _preflight_task(self) -> None:
        """Once connected: read the PX4 parameters that decide whether a command can work,
        and say plainly if the chosen policy cannot act."""
        assert self.link is not None
        while not self.link.connected:
            await self.sleep(0.1)
        params = await self.link.read_params(PX4_POLICY_PARAMS)
        self.px4_warnings = policy_warnings(self.response_settings.policy, params)
        for text in self.px4_warnings:
            log.warning("PX4: %s", text)
            self._queue_statustext(text, "warning")
        if self.recorder is not None:
            self.recorder.record(
                "px4_params",
                self.clock(),
                **dict(params.items()),
            )

    # -- commands --------------------------------------------------------------------------

    def _dispatch(self, actions: list[Action]) -> None:
        for a in actions:
            self._commands.put_nowait(a)
        self.advisory.check()

    def _persist_latch(self) -> None:
        latch = self.stage.latch
        if latch is None or latch == self._saved_latch:
            return
        try:
            save_latch(self.latch_file, latch)
            self._saved_latch = latch
        except CompanionError as exc:
            # the action goes out anyway: a latch that cannot be saved only means a restarted
            # service might send it again, which is safer than not sending it now
            log.error("%s", exc)

    async def _commands_task(self) -> None:
        assert self.link is not None
        timeout = self.response_settings.ack_timeout_s
        while True:
            action = await self._commands.get()
            self._persist_latch()
            if not self.stage.still_wanted(action):
                continue  # a retry queued while the previous attempt was being acknowledged
            if action.dry_run:
                log.warning("dry run: would send %s (%s)", action.kind, action.reason)
                continue
            self.command_latency.add(self.clock() - action.t)
            result, detail = await self.link.command(action.kind, timeout_s=timeout)
            try:
                follow = self.core.outcome(self.clock(), action, result, detail)
            except Exception as exc:
                self.core.internal_error("outcome", exc)
                follow = []
            self._persist_latch()
            self._dispatch(follow)

    @property
    def statustext_dropped(self) -> int:
        """STATUSTEXT lines dropped at the queue's bound (state messages first)."""
        return self._statustext.dropped

    def _queue_statustext(self, text: str, severity: str) -> None:
        self._statustext.put(text, severity)

    def _recorder_health(self, failing: bool, text: str) -> None:
        """The recorder started failing or writes again: one STATUSTEXT each (the ground and
        the pilot see it, not only the journal; issue 27, finding 5), held until MAVLink is
        connected so that a card unwritable at start is not told to nobody."""
        if not self.settings.mavlink.statustext:
            return
        self._notices = [*self._notices[-1:], (text, "error" if failing else "notice")]
        self._flush_notices()

    def _flush_notices(self) -> None:
        if self._notices and self.link is not None and self.link.connected:
            for text, severity in self._notices:
                self._queue_statustext(text, severity)
            self._notices.clear()

    async def _statustext_task(self) -> None:
        assert self.link is not None
        while True:
            text, severity = await self._statustext.get()
            await self.link.statustext(text, severity)

    # -- MQTT and the periodic work --------------------------------------------------------

    def _publish_event(self, payload: dict[str, Any]) -> None:
        if self.publisher is not None:
            self.publisher.publish_event(payload)

    async def _periodic_task(self) -> None:
        s = self.settings
        cpu = CpuMeter(self.clock)
        status_every = 1.0 / s.mqtt.status_hz
        motor_every = 1.0 / s.mqtt.motor_hz
        interval = sd_notify.watchdog_interval()
        watchdog_every = interval / 3 if interval else math.inf
        next_status = next_motor = next_watchdog = self.clock()
        cpu_percent = math.nan
        due = self.clock()
        while True:
            due += TICK_S
            await self.sleep(max(0.0, due - self.clock()))
            now = self.clock()
            lag = max(0.0, now - due)
            self.loop_lag.add(lag)
            if now - due > 1.0:  # a stalled loop or a suspended process: don't catch up
                due = now
            self._drain()
            try:
                # the lag goes into the session: a silence no longer than the loop's own
                # stall is the service's, never a motor's (companion.util.looplag)
                self._dispatch(self.core.tick(now, lag))
                if self.core.source == "mavlink" and isinstance(self.reader, LiveIntake):
                    self.reader.set_source("mavlink")
            except Exception as exc:
                self.core.internal_error("tick", exc)
            self._flush_notices()
            if now >= next_watchdog:
                sd_notify.watchdog()
                next_watchdog = now + watchdog_every
            if self.publisher is None:
                continue
            if now >= next_motor:
                next_motor = now + motor_every
                for i, p in self.core.motor_payloads(self.watched, vehicle=self.vehicle_id):
                    self.publisher.publish_motor(i, p)
            if now >= next_status:
                next_status = now + status_every
                cpu_percent = cpu.percent()
                self.publisher.publish_status(self.status_payload(now, cpu_percent))
