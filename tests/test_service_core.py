"""The service's core on a simulated aircraft's CAN bus, in virtual time: the interlocks and
the live failure modes, each a named scenario that proves no false action and no silent
blindness (the real-time end-to-end tests with MAVSDK and mosquitto: tests/test_service.py).

Every scenario runs the shipped model and calibration on DroneCAN frames from the simulated
ESC nodes (tests/service_sim.py), through the real TelemetryDecoder, the Pipeline and the
response stage, exactly as `companion run` wires them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping

import pytest
from service_sim import SimAircraft, flying

from companion.config.airframe import X500_V1
from companion.config.response import ResponseSettings
from companion.core.assemble import build_stage
from companion.core.session import Session
from companion.detect.stream import Pipeline
from companion.telemetry import VehicleState

FAULT_AT = 12.0
"""The injected fault's onset (s): after take-off, the spool-up grace and the warm-up."""


@pytest.fixture(scope="module")
def pipeline_factory() -> Callable[[], Pipeline]:
    Pipeline.from_files()  # fail here, once, if the shipped model is missing
    return Pipeline.from_files


def make_core(
    pipeline_factory: Callable[[], Pipeline], source: str = "raw_command", **response: object
) -> Session:
    pipeline = pipeline_factory()
    settings = ResponseSettings(**{"policy": "terminate", **response})  # type: ignore[arg-type]
    stage = build_stage(settings, X500_V1, pipeline.n_motors)
    return Session(pipeline, stage, source=source, auto_wait_s=1.0)


@pytest.fixture
def aircraft(pipeline_factory: Callable[[], Pipeline]) -> Iterator[Callable[..., SimAircraft]]:
    made: list[SimAircraft] = []

    def make(
        *,
        vehicle: Callable[[float], VehicleState | None] | None = None,
        conditions: Mapping[int, tuple[str, float | None]] | None = None,
        source: str = "raw_command",
        **response: object,
    ) -> SimAircraft:
        core = make_core(pipeline_factory, source, **response)
        sim = SimAircraft(core, vehicle=vehicle, conditions=conditions)
        made.append(sim)
        return sim

    yield make
    for sim in made:
        sim.close()


MOTOR_STOP = {2: ("motor_stop", FAULT_AT)}


def test_a_stopped_motor_in_flight_commands_termination_once(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft(conditions=MOTOR_STOP)
    r = sim.run(FAULT_AT + 5.0)
    assert [a.kind for a in r.actions] == ["terminate"], [a.describe() for a in r.actions]
    a = r.actions[0]
    assert a.motors == (2,)
    assert a.trigger == "fault"
    assert FAULT_AT < a.t < FAULT_AT + 1.0, a.t
    assert sim.state_at(2, FAULT_AT + 4.0) == "fault"
    for m in (0, 1, 3):
        assert sim.state_at(m, FAULT_AT + 4.0) == "ok", r.states[m]


def test_a_healthy_flight_commands_nothing_and_is_monitored(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft()
    r = sim.run(30.0)
    assert r.actions == []
    fraction = sim.core.stats.monitored_fraction()
    assert fraction is not None
    assert fraction > 0.9, fraction
    assert all(s == "ok" for s in sim.core.pipeline.states())


@pytest.mark.parametrize(
    ("name", "vehicle", "response"),
    [
        ("disarmed", lambda t: VehicleState(t, False, False, 0.0, 0.0, "MANUAL", "home"), {}),
        ("landed", lambda t: VehicleState(t, True, False, 0.0, 0.0, "POSCTL", "home"), {}),
        ("below_min_height", flying(1.0), {"min_height_m": 2.0}),
        ("advisory", flying(), {"policy": "advisory"}),
        ("dry_run_sends_nothing_real", flying(), {"dry_run": True}),
        ("no_vehicle_state", lambda t: None, {}),
        ("stale_vehicle_state", lambda t: flying()(min(t, 5.0)) if t < 5.0 else None, {}),
    ],
)
def test_interlocks_block_the_action(
    aircraft: Callable[..., SimAircraft],
    name: str,
    vehicle: Callable[[float], VehicleState | None],
    response: dict[str, object],
) -> None:
    sim = aircraft(vehicle=vehicle, conditions=MOTOR_STOP, **response)
    r = sim.run(FAULT_AT + 4.0)
    # the fault is still found and reported: an interlock blocks the action, not the monitor
    assert sim.state_at(2, FAULT_AT + 3.0) == "fault", (name, r.states.get(2))
    real = [a for a in r.actions if not a.dry_run]
    assert real == [], (name, [a.describe() for a in real])
    if name == "dry_run_sends_nothing_real":
        assert [a.kind for a in r.actions] == ["terminate"]
    assert sim.core.stats.judgements >= 1, name


def test_spool_up_grace_blocks_a_fault_right_after_arming(
    aircraft: Callable[..., SimAircraft],
) -> None:
    # armed at FAULT_AT - 1 s with a 5 s grace: the fault is confirmed inside the grace
    sim = aircraft(
        vehicle=flying(armed_at=FAULT_AT - 1.5), conditions=MOTOR_STOP, spool_up_grace_s=5.0
    )
    r = sim.run(FAULT_AT + 2.0)
    assert sim.state_at(2, FAULT_AT + 1.5) == "fault"
    assert r.actions == []


def test_set_points_lost_in_flight_never_act(aircraft: Callable[..., SimAircraft]) -> None:
    sim = aircraft()
    sim.run(FAULT_AT)
    sim.commands_enabled = False  # the flight controller stops commanding (the ESCs stop too)
    r = sim.run(FAULT_AT + 10.0)
    assert r.actions == []
    states = sim.core.pipeline.states()
    assert "fault" not in states
    # not silent: every motor says why it is not watched
    assert all(s in ("command_lost", "not_monitoring") for s in states), states


def test_esc_telemetry_stops_is_reported_not_acted_on(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft()
    sim.run(FAULT_AT)
    sim.nodes[1].stop()  # one ESC goes silent while the others report
    r = sim.run(FAULT_AT + 5.0)
    assert r.actions == []
    assert sim.core.pipeline.states()[1] == "telemetry_lost"
    assert [s for i, s in enumerate(sim.core.pipeline.states()) if i != 1] == ["ok"] * 3


def test_every_esc_silent_is_telemetry_loss_not_a_fault(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft()
    sim.run(FAULT_AT)
    for node in sim.nodes:
        node.stop()
    r = sim.run(FAULT_AT + 5.0)
    assert r.actions == []
    assert sim.core.pipeline.states() == ["telemetry_lost"] * 4


def test_garbage_and_unrelated_traffic_change_nothing(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft(conditions=MOTOR_STOP)
    sim.garbage_per_tick = 40  # 4,000 random frames/s beside the ESCs' 1,200
    r = sim.run(FAULT_AT + 3.0)
    assert r.frames > 4000 * FAULT_AT
    assert [a.kind for a in r.actions] == ["terminate"]
    assert r.actions[0].motors == (2,)
    assert sim.core.stats.readings > 4 * 95 * FAULT_AT


def test_common_cause_while_flying_normally_is_not_acted_on(
    aircraft: Callable[..., SimAircraft],
) -> None:
    every_motor = dict.fromkeys(range(4), ("motor_stop", FAULT_AT))
    sim = aircraft(conditions=every_motor, vehicle=flying(vz=0.0))
    r = sim.run(FAULT_AT + 4.0)
    assert r.actions == [], [a.describe() for a in r.actions]


def test_common_cause_while_falling_is_an_emergency(aircraft: Callable[..., SimAircraft]) -> None:
    every_motor = dict.fromkeys(range(4), ("motor_stop", FAULT_AT))

    def falling(t: float) -> VehicleState:
        vz = -8.0 if t > FAULT_AT + 0.3 else 0.0
        return VehicleState(t, t >= 0, t >= 1.0, 40.0, vz, "POSCTL", "home")

    sim = aircraft(conditions=every_motor, vehicle=falling)
    r = sim.run(FAULT_AT + 4.0)
    assert len(r.actions) == 1, [a.describe() for a in r.actions]
    assert r.actions[0].trigger == "common_cause"


def test_mavlink_outputs_as_the_throttle_source(pipeline_factory: Callable[[], Pipeline]) -> None:
    # the set-points come as PX4's actuator outputs (already mapped by the MAVLink adapter);
    # the bus's RawCommand frames are then ignored (counted), never mixed in
    core = make_core(pipeline_factory, source="mavlink")
    sim = SimAircraft(core, conditions=MOTOR_STOP)
    try:

        def outputs() -> None:
            now = sim.clock.now()
            u = sim.throttle(now)
            sim._actions(core.outputs(now, (u, u, u, u)))
            sim.clock.call_at(now + 0.01, outputs)

        sim.clock.call_at(0.0, outputs)
        r = sim.run(FAULT_AT + 3.0)
    finally:
        sim.close()
    assert core.stats.ignored_setpoints > 0
    assert [a.kind for a in r.actions] == ["terminate"]
    assert r.actions[0].motors == (2,)


def test_auto_source_chooses_raw_command_when_present(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    core = make_core(pipeline_factory, source="auto")
    sim = SimAircraft(core)
    try:
        sim.run(3.0)
    finally:
        sim.close()
    assert core.source == "raw_command"


def test_auto_source_falls_back_to_mavlink_without_raw_command(
    pipeline_factory: Callable[[], Pipeline],
) -> None:
    core = make_core(pipeline_factory, source="auto")
    sim = SimAircraft(core)
    sim.commands_enabled = False
    try:
        sim.run(3.0)
    finally:
        sim.close()
    assert core.source == "mavlink"


def test_nan_readings_in_flight_are_sensor_invalid_never_an_action(
    aircraft: Callable[..., SimAircraft],
) -> None:
    sim = aircraft()
    sim.run(FAULT_AT)
    sim.nan_motors = {1}  # motor 1's current sensor fails: every reading NaN
    r = sim.run(FAULT_AT + 6.0)
    assert r.actions == []
    states = sim.core.pipeline.states()
    assert states[1] in ("sensor_invalid", "not_monitoring"), states
    assert sim.core.pipeline.reasons()[1] in ("", "invalid_readings")
    assert "fault" not in states
