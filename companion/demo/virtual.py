"""The demo's scenario in virtual time: the same mock vehicle, ESC nodes and bus as
``companion demo``, and the service's synchronous core (:class:`~companion.core.session.
Session`, the decisions the live service makes, on the parts the service assembles from the
params, :func:`companion.core.assemble.assemble`: the same checks and the latch) fed frame by
frame through the real DroneCAN decoder, on a discrete-event clock. No sleeping and no MAVLink:
the vehicle state reaches the core every 0.1 s as the MAVLink adapter hands it over (in the
air by the adapter's rule, :func:`companion.io.mavlink.state.landed_in_air`), and the vehicle
answers every command 5 ms later (accepting it, or denying it when asked).

A minute of flight takes a few seconds: the benchmark (companion/bench/speed/demo_speed.py)
runs hundreds of these.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from typing import Any, Final

import can

from companion.config.airframe import shipped_params_path
from companion.config.params import Settings, load_settings
from companion.core import payloads
from companion.core.assemble import assemble
from companion.core.session import Session
from companion.detect.stream import Pipeline
from companion.io.dronecan.can_bus import TelemetryDecoder
from companion.io.mavlink.state import landed_in_air
from companion.respond.stage import Action
from companion.sitl.esc_nodes import VirtualClock
from companion.sitl.mock_vehicle import FC_NODE_ID, MockVehicle, Outcome, VehicleBus, demo_mission
from companion.telemetry import VehicleState

STATE_PERIOD_S: Final = 0.1
ACK_DELAY_S: Final = 0.005
TICK_S: Final = 0.05


@dataclass
class VirtualRun:
    """One virtual-time flight's result.

    Attributes:
        first_fault_t: vehicle time of the first confirmed fault (any motor), None if none.
        fault_motors: the motors confirmed faulty, in order.
        actions: (vehicle time, kind, motors) of every action decided (not dry run).
        received: (vehicle time, kind, result) of every command the vehicle answered.
        outcome: the vehicle's.
        events: (vehicle time, motor, kind) of every Pipeline event.
    """

    first_fault_t: float | None = None
    fault_motors: list[int] = field(default_factory=list)
    actions: list[tuple[float, str, tuple[int, ...]]] = field(default_factory=list)
    received: list[tuple[float, str, str]] = field(default_factory=list)
    outcome: Outcome = field(default_factory=Outcome)
    events: list[tuple[float, int, str]] = field(default_factory=list)


def virtual_settings(policy: str = "parachute", fallback: str = "terminate") -> Settings:
    s = load_settings(shipped_params_path(), environ={"STATE_DIRECTORY": "/nonexistent"})
    return replace(s, response=replace(s.response, policy=policy, fallback=fallback))


def fly_virtual(
    conditions: list[str],
    onset_s: list[float | None],
    *,
    end_s: float,
    settings: Settings | None = None,
    altitude_m: float = 20.0,
    seed: int = 0,
    deny: str | None = None,
    pipeline: Pipeline | None = None,
    vehicle_duration_s: float | None = None,
) -> VirtualRun:
    """Fly one demo scenario in virtual time to vehicle time ``end_s`` (or the impact + 1 s).

    Args:
        conditions, onset_s: per motor, as :class:`~companion.sitl.mock_vehicle.MockVehicle`.
        settings: the params (default: the shipped ones with the demo's policy, parachute),
            checked and assembled as the service does (a latch in their state directory is
            honoured: nothing is sent again).
        deny: a command kind the vehicle denies.
        pipeline: a fresh Pipeline to use (default: the settings' model and calibration).
        vehicle_duration_s: the length the wind is drawn for (default ``end_s + 20``): a
            real-time run's twin passes the demo's (``end_s + WIND_AFTER_END_S``).

    Raises:
        ConfigError: the settings disagree with their model or calibration.
    """
    s = settings or virtual_settings()
    n = s.vehicle.n_motors
    parts = assemble(s, pipeline=pipeline)
    result = VirtualRun()
    clock = VirtualClock()
    wind_s = end_s + 20.0 if vehicle_duration_s is None else vehicle_duration_s
    mission = demo_mission(altitude_m)
    vehicle = MockVehicle(
        mission, conditions, onset_s=onset_s, airframe=s.safety, duration_s=wind_s, seed=seed
    )
    bus = VehicleBus(vehicle, clock, seed=seed, preserve_timestamps=True)
    t0 = bus.t0

    def on_event(p: dict[str, Any]) -> None:
        if p.get("schema", "").startswith("companion.event/"):
            t = float(p["t"]) - t0
            motor = -1 if p["motor"] is None else int(p["motor"])
            result.events.append((t, motor, p["kind"]))
            if p["kind"] == "fault":
                if result.first_fault_t is None:
                    result.first_fault_t = t
                result.fault_motors.append(motor)

    core = Session(
        parts.pipeline,
        parts.stage,
        source="raw_command",
        publish_event=on_event,
        event_payload=lambda e: payloads.event(e, vehicle="virtual"),
    )
    decoder = TelemetryDecoder(
        esc_to_motor=dict(enumerate(s.can.esc_to_motor)), n_motors=n, command_node=FC_NODE_ID
    )

    def act(actions: list[Action]) -> None:
        for a in actions:
            if a.dry_run:
                continue
            result.actions.append((clock.now() - t0, a.kind, a.motors))
            clock.call_at(clock.now() + ACK_DELAY_S, functools.partial(answer, a))

    def answer(a: Action) -> None:
        denied = a.kind == deny
        result.received.append((clock.now() - t0, a.kind, "denied" if denied else "accepted"))
        if not denied:
            vehicle.command(a.kind)
        act(core.outcome(clock.now(), a, "denied" if denied else "accepted"))

    def on_frame(msg: can.Message) -> None:
        out = decoder.feed(msg, msg.timestamp)
        if out is None:
            return
        if isinstance(out, list):
            for sp in out:
                act(core.setpoint(sp, "raw_command"))
        else:
            act(core.reading(out))

    def state() -> None:
        now = clock.now()
        st = vehicle.state()
        in_air = landed_in_air(st.landed_state)
        act(
            core.vehicle(
                VehicleState(
                    now, st.armed, in_air, st.relative_alt_m, st.climb_m_s, st.mode, "home"
                )
            )
        )
        clock.call_at(now + STATE_PERIOD_S, state)

    def tick() -> None:
        now = clock.now()
        act(core.tick(now))
        clock.call_at(now + TICK_S, tick)

    companion_bus = bus.bus()
    clock.attach(companion_bus, on_frame)
    clock.call_at(t0, state)
    clock.call_at(t0, tick)
    try:
        t = t0
        while t < t0 + end_s:
            t = min(t + 1.0, t0 + end_s)
            clock.run_until(t)
            g = vehicle.outcome.ground_t
            if g is not None and vehicle.t > g + 1.0:
                break
    finally:
        bus.close()
    result.outcome = vehicle.outcome
    return result


def onset_to_action(run: VirtualRun, onset_s: float) -> float:
    """s from the fault's onset to the first action decided (NaN: none)."""
    return run.actions[0][0] - onset_s if run.actions else math.nan


__all__ = ["VirtualRun", "fly_virtual", "onset_to_action", "virtual_settings"]
