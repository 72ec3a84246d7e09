"""One SITL demo run: the onboard service, unchanged, against a simulated aircraft.

- the vehicle: :class:`~companion.sitl.mock_vehicle.MockVehicle` (the closed-loop X500 flying
  :func:`~companion.sitl.mock_vehicle.demo_mission`), a propeller fault on one motor at a chosen
  time;
- its CAN bus: four simulated DroneCAN ESC nodes reporting its motors and its flight
  controller's esc.RawCommand, on a python-can virtual channel
  (:class:`~companion.sitl.mock_vehicle.VehicleBus`);
- its PX4: :class:`~companion.sitl.mock_vehicle.VehiclePx4` over loopback UDP, MAVLink 2, to
  which the service's MAVSDK really connects;
- the service: :class:`companion.service.app.Service` on the shipped params, with the demo's
  overrides only (:func:`demo_settings`): its bus, its MAVLink port, its policy, its recorder's
  directory, a fresh state directory (a latch from an earlier demo must not block this one),
  MQTT only with a broker.

Time: real time by default; ``speed`` > 1 runs the nodes, the commander and the service's
injected clock faster (:class:`~companion.sitl.mock_vehicle.ScaledWallClock`); MAVLink and
MAVSDK stay in real time. Whether this machine holds the speed is measured at the start of
each run (:mod:`companion.demo.speed_check`: the simulator's own lag behind its clock); a speed
it does not hold is lowered, from the measurement and saying so, or refused.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import socket
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final
from urllib.parse import urlsplit

from companion.config.airframe import shipped_params_path
from companion.config.params import Settings, load_settings
from companion.demo import speed_check
from companion.demo.speed_check import LagProbe, SpeedDecision
from companion.demo.timeline import Timeline
from companion.errors import CompanionError
from companion.kinds import ACTION_COMMANDS, FALLBACKS, MAV_RESULT_DENIED, POLICIES
from companion.service.app import Service
from companion.sim.conditions import CONDITIONS
from companion.sitl.esc_nodes import WallClock
from companion.sitl.mock_vehicle import (
    MockVehicle,
    ScaledWallClock,
    VehicleBus,
    VehiclePx4,
    demo_mission,
)

log = logging.getLogger("companion.demo")

VEHICLE_ID: Final = "sitl_demo"
"""The demo's MQTT vehicle id (never a real aircraft's name on a shared broker)."""
AFTER_IMPACT_S: Final = 1.5
"""s of vehicle time the run goes on after the impact (the status after it reaches the view)."""
NO_ACTION_S: Final = 12.0
"""s after the onset a run without a command ends (advisory, blocked, or a missed fault)."""
ONSET_WINDOW_S: Final = 2.0
"""s after the onset whose simulator lag the timeline reports (a lost blade is acted on in
tenths, a cut one within a second and a half)."""
WIND_AFTER_END_S: Final = 30.0
"""s of vehicle time the wind is drawn for beyond the run's end (the fall after a late
command). The wind's draw depends on its length: a flight in virtual time is the same flight
only with the same (:func:`companion.demo.virtual.fly_virtual`'s ``vehicle_duration_s``)."""
SLOW_FAULT_S: Final = {"hot_esc": 40.0}
""":data:`NO_ACTION_S` of a fault that shows only over tens of seconds: a hot ESC warms for
13-20 s before the thermal channel confirms it (docs/evaluation.md: 20.6 s the slowest mission
in the benchmark), so 12 s would end every such run before the detector could answer."""


class DemoError(CompanionError):
    """A demo option that cannot work (the message names the option)."""


@dataclass(frozen=True)
class DemoOptions:
    """What one demo run does.

    Attributes:
        fault: a condition of :data:`companion.sim.conditions.CONDITIONS` or ``none``.
        motor: the faulty motor, 0-based (the service's motor index).
        at_s: vehicle time of the fault's onset (s).
        policy: the response policy (the shipped params say ``advisory``; the demo's default
            is ``parachute``: docs/demo.md).
        fallback: sent when the command is denied or never acknowledged.
        seed: wind, noise, the rotors' phases, the nodes' timing.
        speed: simulated seconds per wall second (1 = real time).
        altitude_m: the mission's cruise height (m).
        duration_s: the longest run (vehicle time, s); None: the fault plus 12 s (a hot ESC:
            40 s), or 30 s.
        record: the recorder's directory (None: a temporary one, removed after).
        broker: an ``mqtt://host:port`` broker for the status, or None.
        deny: a command the mock PX4 denies (``terminate``, ``parachute``, ``land``).
        params: the params file (None: the shipped x500_v1.toml).
        mavlink_port: the service's MAVLink UDP port (None: a free one).
    """

    fault: str = "prop_loss"
    motor: int = 1
    at_s: float = 20.0
    policy: str = "parachute"
    fallback: str = "terminate"
    seed: int = 0
    speed: float = 1.0
    altitude_m: float = 30.0
    duration_s: float | None = None
    record: Path | None = None
    broker: str | None = None
    deny: str | None = None
    params: Path | None = None
    mavlink_port: int | None = None

    @property
    def faulty(self) -> bool:
        return self.fault not in ("none", "T")

    @property
    def end_s(self) -> float:
        if self.duration_s is not None:
            return self.duration_s
        if not self.faulty:
            return 30.0
        return self.at_s + SLOW_FAULT_S.get(self.fault, NO_ACTION_S)


def check_options(o: DemoOptions, n_motors: int = 4) -> None:
    """Raise :class:`DemoError` naming the first option that cannot work."""
    if o.fault != "none" and o.fault not in CONDITIONS:
        raise DemoError(f"--fault {o.fault!r}: unknown; one of none, {', '.join(CONDITIONS)}")
    if not 0 <= o.motor < n_motors:
        raise DemoError(f"--motor {o.motor}: the vehicle has motors 0..{n_motors - 1}")
    if o.policy not in POLICIES:
        raise DemoError(f"--policy {o.policy!r}: one of {', '.join(POLICIES)}")
    if o.fallback not in FALLBACKS:
        raise DemoError(f"--fallback {o.fallback!r}: one of {', '.join(FALLBACKS)}")
    if o.deny is not None and o.deny not in ACTION_COMMANDS:
        raise DemoError(f"--deny {o.deny!r}: one of {', '.join(ACTION_COMMANDS)}")
    if not (math.isfinite(o.speed) and o.speed > 0.0):
        # no upper limit: whether this machine holds a speed is measured (speed_check.py)
        raise DemoError(f"--speed {o.speed:g}: must be a number above 0")
    if not 5.0 <= o.altitude_m <= 120.0:
        raise DemoError(f"--altitude {o.altitude_m:g}: 5..120 m")
    if o.faulty and not 0.0 <= o.at_s < o.end_s:
        raise DemoError(f"--at {o.at_s:g}: must be within the run (0..{o.end_s:g} s)")
    if o.duration_s is not None and not 1.0 <= o.duration_s <= 600.0:
        raise DemoError(f"--duration {o.duration_s:g}: 1..600 s")
    if o.broker is not None:
        parts = urlsplit(o.broker)
        if parts.scheme != "mqtt" or not parts.hostname or parts.path not in ("", "/"):
            raise DemoError(f"--broker {o.broker!r}: expected mqtt://HOST[:PORT]")
        try:
            _ = parts.port
        except ValueError:
            raise DemoError(f"--broker {o.broker!r}: the port must be 1..65535") from None
    if o.mavlink_port is not None:
        check_port_free(o.mavlink_port)


def check_port_free(port: int) -> None:
    """Raise :class:`DemoError` if UDP ``port`` on 127.0.0.1 is taken or not a port."""
    if not 0 < port < 65536:
        raise DemoError(f"--mavlink-port {port}: not a UDP port")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise DemoError(
                f"--mavlink-port {port}: busy on 127.0.0.1 ({exc.strerror}); is another "
                "demo or a companion service running? pick another port"
            ) from None


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def demo_settings(
    o: DemoOptions, *, channel: str, port: int, record: Path, state: Path
) -> Settings:
    """The shipped params (or ``o.params``) with the demo's overrides (module docstring)."""
    base = load_settings(o.params or shipped_params_path(), environ={"STATE_DIRECTORY": str(state)})
    mqtt = replace(
        base.mqtt,
        enabled=o.broker is not None,
        url=o.broker or base.mqtt.url,
        vehicle_id=VEHICLE_ID,
    )
    return replace(
        base,
        can=replace(base.can, bus=f"virtual:{channel}"),
        mavlink=replace(base.mavlink, url=f"udpin://127.0.0.1:{port}", reconnect_max_s=0.5),
        mqtt=mqtt,
        recorder=replace(base.recorder, enabled=True, directory=record),
        response=replace(base.response, policy=o.policy, fallback=o.fallback),
    )


class DemoService(Service):
    """The service, unchanged, with a tap on what it publishes (the timeline and the live
    view read it whether or not a broker is there)."""

    def __init__(self, *args: Any, tap: Callable[[dict[str, Any]], None], **kw: Any) -> None:
        super().__init__(*args, **kw)
        self._tap = tap

    def _publish_event(self, payload: dict[str, Any]) -> None:
        super()._publish_event(payload)
        self._tap(payload)


@dataclass
class DemoRun:
    """A run in progress (the live view reads it) and, at the end, its result."""

    options: DemoOptions
    settings: Settings
    vehicle: MockVehicle
    bus: VehicleBus
    px4: VehiclePx4
    service: DemoService
    timeline: Timeline
    clock: WallClock
    record_dir: Path
    summary: dict[str, Any] = field(default_factory=dict)
    link_seen: bool = False
    """MAVSDK was connected to the mock PX4 at some point of the run."""
    probe: LagProbe | None = None
    """The speed check's measurement (None until the simulator reached its end)."""
    decision: SpeedDecision | None = None
    aborted: bool = False
    """The run was stopped at its probe: this machine did not hold its speed."""
    onset_lag_max_s: float = 0.0
    """The most the simulator ran behind its clock in the :data:`ONSET_WINDOW_S` after the
    fault's onset (s), when the fault is found and acted on: beyond
    :data:`~companion.demo.speed_check.LAG_BOUND_S` the run's delays include the
    simulator's lag, not only the service's."""
    lag_max_s: float = 0.0
    """The most the simulated vehicle fell behind the clock (s): a machine too slow for the
    chosen speed steps it late, and the timeline then mixes the vehicle's time (the fault,
    the fall) with the clock's (the service's events)."""

    def vehicle_time(self) -> float:
        return self.bus.vehicle_time(self.clock.now())

    def finished(self) -> bool:
        o, out = self.options, self.vehicle.outcome
        # the vehicle's own time: a machine too slow for the chosen speed flies less than the
        # clock says, and the run still covers the whole scenario
        t = min(self.vehicle_time(), self.vehicle.t)
        if out.ground_t is not None and t > out.ground_t + AFTER_IMPACT_S:
            return True
        return t > o.end_s

    def result(self) -> dict[str, Any]:
        s = self.timeline.summary(self.vehicle.outcome)
        core = self.service.core
        s["scenario"] = {
            "fault": self.options.fault,
            "motor": self.options.motor if self.options.faulty else None,
            "at_s": self.options.at_s if self.options.faulty else None,
            "policy": self.options.policy,
            "fallback": self.options.fallback,
            "deny": self.options.deny,
            "seed": self.options.seed,
            "speed": self.options.speed,
            "altitude_m": self.options.altitude_m,
            "params": str(self.settings.path),
            "broker": self.options.broker,
        }
        s["service"] = {
            "throttle_source": core.source,
            "readings": core.stats.readings,
            "internal_errors": core.stats.internal_errors,
            "states": self.service.pipeline.states(),
            "mavlink_connected": self.link_seen,
        }
        s["vehicle_commands"] = [
            {"t": round(self.bus.vehicle_time(t), 4), "kind": k, "result": r}
            for t, k, r in self.px4.received
        ]
        s["vehicle_lag_max_s"] = round(self.lag_max_s, 3)
        s["simulator_lag_after_onset_s"] = (
            round(self.onset_lag_max_s, 4) if self.options.faulty else None
        )
        s["recording"] = None if self.options.record is None else str(self.record_dir)
        return s


def _onset(o: DemoOptions, n: int) -> tuple[list[str], list[float | None]]:
    conditions = ["T"] * n
    onset: list[float | None] = [None] * n
    if o.faulty:
        conditions[o.motor] = o.fault
        onset[o.motor] = o.at_s
    return conditions, onset


SpeedCheck = Callable[[float, LagProbe, int], SpeedDecision]
"""(the speed asked, a probe, the probe's number) -> the decision (:func:`.speed_check.decide`;
a test injects its own)."""


def _decide(asked: float, probe: LagProbe, attempt: int) -> SpeedDecision:
    return speed_check.decide(asked, probe, attempt=attempt)


async def run_demo(
    o: DemoOptions,
    *,
    on_start: Callable[[DemoRun], None] | None = None,
    on_tick: Callable[[DemoRun], None] | None = None,
    on_speed: Callable[[SpeedDecision], None] | None = None,
    check_speed: SpeedCheck = _decide,
    tick_s: float = 0.25,
) -> dict[str, Any]:
    """Fly one demo run to its end and return its timeline summary (:mod:`.timeline`).

    The run first measures whether this machine holds ``o.speed``
    (:mod:`.speed_check`): if not, it is flown again from the start at the speed measured
    (``on_speed`` hears each such decision, to tell the user), or refused.

    ``on_start`` is called once everything runs (once per attempt), ``on_tick`` every
    ``tick_s`` wall seconds (the live view).

    Raises:
        DemoError: a bad option; the service did not start; the machine could not hold any
            speed measured (the message says what was asked and measured).
    """
    check_options(o)
    checks: list[dict[str, Any]] = []
    speed = o.speed
    for attempt in itertools.count(1):

        def decide(probe: LagProbe, attempt: int = attempt) -> SpeedDecision:
            return check_speed(o.speed, probe, attempt)

        run = await _fly(replace(o, speed=speed), decide, on_start, on_tick, tick_s)
        decision = run.decision
        if run.probe is None or decision is None:  # the run ended before its probe did
            break
        checks.append({**run.probe.to_json(), "held": decision.held, "message": decision.message})
        if decision.held:
            break
        if on_speed is not None:
            on_speed(decision)
        if decision.speed is None:
            raise DemoError(decision.message)
        speed = decision.speed
    assert run.summary
    run.summary["speed"] = speed_check.summary(o.speed, speed, checks)
    return run.summary


async def _fly(
    o: DemoOptions,
    decide: Callable[[LagProbe], SpeedDecision],
    on_start: Callable[[DemoRun], None] | None,
    on_tick: Callable[[DemoRun], None] | None,
    tick_s: float,
) -> DemoRun:
    """One attempt at ``o.speed``: the whole run, or until its speed probe failed (the run's
    ``aborted`` is then set and its summary is that of the flight so far)."""
    port = o.mavlink_port or free_udp_port()
    with contextlib.ExitStack() as stack:
        state = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="companion-demo-")))
        record = o.record if o.record is not None else state / "recordings"
        record.mkdir(parents=True, exist_ok=True)
        clock: WallClock = WallClock(poll_s=0.01) if o.speed == 1.0 else ScaledWallClock(o.speed)
        sleep = clock.sleep if isinstance(clock, ScaledWallClock) else asyncio.sleep
        conditions, onset = _onset(o, 4)
        # whatever was asked, the wind is drawn for the longest run plus the fall
        vehicle = MockVehicle(
            demo_mission(o.altitude_m),
            conditions,
            onset_s=onset,
            seed=o.seed,
            duration_s=o.end_s + WIND_AFTER_END_S,
        )
        # the frames keep their senders' stamps, the instant each simulated ESC or the flight
        # controller was due to send it (companion/sitl/esc_nodes.py): python-can would stamp
        # them with time.time() when the callback ran, so a stall of this process (a garbage
        # collection, another job on the CPU) made a hole in the telemetry that a real bus,
        # whose ESCs do not stall with the companion, never has; and faster than real time
        # its time.time() would read as a clock step
        bus = VehicleBus(vehicle, clock, seed=o.seed, preserve_timestamps=True)
        # LIFO: the notifiers stop (clock.close) before their buses are shut down
        stack.callback(bus.close)
        stack.callback(clock.close)
        settings = demo_settings(o, channel=bus.channel, port=port, record=record, state=state)
        loop = asyncio.get_running_loop()
        results = {ACTION_COMMANDS[o.deny]: MAV_RESULT_DENIED} if o.deny else {}
        px4 = VehiclePx4(
            port,
            vehicle,
            deliver=loop.call_soon_threadsafe,
            clock=clock.now,
            command_results=results,
            rate_hz=50.0,
        )
        timeline = Timeline(bus.t0, o.motor if o.faulty else None, o.at_s if o.faulty else None)
        timeline.received = px4.received  # the same list: the live view reads it as it grows
        service = DemoService(
            settings,
            clock=clock.now,
            sleep=sleep,
            bus=bus.bus(),
            tap=lambda p: timeline.payload(p, clock.now()),
        )
        run = DemoRun(o, settings, vehicle, bus, px4, service, timeline, clock, record)
        px4.start()
        stack.callback(px4.stop)
        task = asyncio.create_task(service.run(), name="service")
        try:
            try:
                await asyncio.wait_for(service.started.wait(), 20.0)
            except TimeoutError:
                raise DemoError("the service did not start within 20 s") from None
            if on_start is not None:
                on_start(run)
            await _watch(run, task, decide, on_tick, tick_s)
        finally:
            service.stop()
            done, _ = await asyncio.wait([task], timeout=15.0)
            if done and not task.cancelled() and task.exception() is not None:
                raise DemoError(f"the service failed: {task.exception()}")
        run.summary = run.result()
        if on_tick is not None and not run.aborted:
            on_tick(run)
        return run


async def _watch(
    run: DemoRun,
    task: asyncio.Task[Any],
    decide: Callable[[LagProbe], SpeedDecision],
    on_tick: Callable[[DemoRun], None] | None,
    tick_s: float,
) -> None:
    """Until the run is over: the simulator's lag, the speed probe, the live view."""
    o, vehicle, service = run.options, run.vehicle, run.service
    loop = asyncio.get_running_loop()
    deadline = loop.time() + o.end_s / o.speed + 60.0
    probing = True
    while not run.finished():
        if task.done():
            break
        if loop.time() > deadline:
            log.error("the demo ran out of wall time")
            break
        run.lag_max_s = max(run.lag_max_s, run.vehicle_time() - vehicle.t)
        if o.faulty:
            a, b = o.at_s, o.at_s + ONSET_WINDOW_S
            late = (lag for t, lag in run.bus.lags if a <= t <= b)
            run.onset_lag_max_s = max(run.onset_lag_max_s, *late, 0.0)
        run.link_seen |= bool(service.link is not None and service.link.connected)
        if probing and (probe := speed_check.measure(run.bus.lags, o.speed)) is not None:
            probing = False
            run.probe, run.decision = probe, decide(probe)
            if not run.decision.held:
                run.aborted = True  # run_demo flies it again slower, or refuses
                return
        if on_tick is not None:
            on_tick(run)
        await asyncio.sleep(tick_s)


__all__ = [
    "DemoError",
    "DemoOptions",
    "DemoRun",
    "DemoService",
    "check_options",
    "check_port_free",
    "demo_settings",
    "run_demo",
]
