"""`companion run` end to end, in real time, with real parts: the Service (its asyncio shell,
unchanged) reading DroneCAN frames from simulated ESC nodes on a python-can virtual bus,
MAVSDK v4 really connected to the pymavlink mock PX4 over loopback UDP, and a real mosquitto
(tests/mosquitto.py) receiving the ground-station topics, every payload checked against its
JSON Schema (docs/schemas/).

Each test flies one short simulated flight (about 10 s of wall time) and checks what reached
the vehicle: the command and its acknowledgement, or nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiomqtt
import can
import jsonschema
import pytest
from mosquitto import Mosquitto, fixture_mosquitto, fixture_mosquitto_factory  # noqa: F401
from pymavlink.dialects.v20 import common as mav2
from test_mavlink_source import Rogue

from companion.config.params import load_settings
from companion.io.logs.flight_export import export
from companion.io.logs.input_log import read_input_log
from companion.io.logs.recording import read_recording
from companion.service.app import Service
from companion.sitl.mock_px4 import MockPx4
from companion.sitl.rt_aircraft import RealTimeAircraft, write_params

ROOT = Path(__file__).resolve().parent.parent
SCHEMAS = ROOT / "docs" / "schemas"
FAULT_AT = 6.0
TERMINATE = mav2.MAV_CMD_DO_FLIGHTTERMINATION
TEST_TIMEOUT_S = 60.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def validator(kind: str) -> jsonschema.protocols.Validator:
    schema = json.loads((SCHEMAS / f"{kind}.schema.json").read_text())
    cls = jsonschema.validators.validator_for(schema)
    return cls(schema)


@dataclass
class Heard:
    """Everything the ground station received."""

    payloads: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    raw: list[tuple[str, bytes]] = field(default_factory=list)

    def kinds(self) -> set[str]:
        return {p["schema"].split("/")[0].removeprefix("companion.") for _, p in self.payloads}

    def of(self, kind: str) -> list[dict[str, Any]]:
        return [p for _, p in self.payloads if p["schema"] == f"companion.{kind}/1"]


@contextlib.asynccontextmanager
async def ground_station(url_port: int, vehicle: str) -> AsyncIterator[Heard]:
    heard = Heard()

    async def listen() -> None:
        while True:
            try:
                async with aiomqtt.Client("127.0.0.1", url_port) as client:
                    await client.subscribe(f"companion/{vehicle}/#", qos=1)
                    async for msg in client.messages:
                        raw = bytes(msg.payload)
                        heard.raw.append((str(msg.topic), raw))
                        value = json.loads(raw)
                        if isinstance(value, dict):
                            heard.payloads.append((str(msg.topic), value))
            except aiomqtt.MqttError:
                await asyncio.sleep(0.2)  # the broker is down in some tests: listen again

    task = asyncio.create_task(listen())
    await asyncio.sleep(0.3)
    try:
        yield heard
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


@contextlib.contextmanager
def mock_px4(port: int, **kw: Any) -> Iterator[MockPx4]:
    mock = MockPx4(port, **kw)
    mock.start()
    try:
        yield mock
    finally:
        mock.stop()


class NoTransmitBus(can.BusABC):
    """The service's end of the bus: a python-can virtual bus whose send() is counted and
    refused, so a test proves the service never transmits on the CAN bus."""

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self.sent = 0
        super().__init__(channel=inner.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent += 1
        raise can.CanOperationError("the service must never transmit on the CAN bus")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner._recv_internal(timeout)

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


@dataclass
class Flight:
    service: Service
    mock: MockPx4
    aircraft: RealTimeAircraft
    heard: Heard
    bus: NoTransmitBus


async def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not cond():
        if loop.time() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.05)


def flying(mock: MockPx4, height: float = 20.0) -> None:
    mock.set_state(
        armed=True,
        landed_state=mav2.MAV_LANDED_STATE_IN_AIR,
        relative_alt_m=height,
        climb_m_s=0.0,
        mode="POSCTL",
    )


def run_flight(
    tmp_path: Path,
    mosquitto: Mosquitto | None,
    script: Callable[[Flight], Any],
    *,
    conditions: dict[int, tuple[str, float | None]] | None = None,
    policy: str = "terminate",
    source: str = "raw_command",
    mock_kw: dict[str, Any] | None = None,
    before: Callable[[MockPx4], None] = flying,
) -> Flight:
    """Fly one flight: the service, the mock PX4, the aircraft and the ground station, with
    ``script`` (a coroutine function of the Flight) deciding what happens and when it ends."""
    port = free_udp_port()
    params = write_params(
        tmp_path,
        mavlink_port=port,
        mqtt_url=mosquitto.url if mosquitto is not None else None,
        policy=policy,
        source=source,
    )
    settings = load_settings(params, environ={"STATE_DIRECTORY": str(tmp_path / "state")})
    result: list[Flight] = []

    async def main() -> None:
        async with RealTimeAircraft(conditions=conditions) as aircraft:
            t0 = aircraft.clock.now()

            def outputs(t: float) -> list[float]:
                # PX4's UAVCAN outputs as ACTUATOR_OUTPUT_STATUS: the raw 0..8191 command
                u = aircraft.throttle(aircraft.clock.now() - t0)
                return [u * 8191.0] * 4

            with mock_px4(port, throttle=outputs, rate_hz=50.0, **(mock_kw or {})) as mock:
                before(mock)
                bus = NoTransmitBus(aircraft.bus())
                service = Service(settings, bus=bus)
                async with ground_station(
                    mosquitto.port if mosquitto else 1, settings.mqtt.vehicle_id
                ) as heard:
                    task = asyncio.create_task(service.run())
                    flight = Flight(service, mock, aircraft, heard, bus)
                    try:
                        await asyncio.wait_for(service.started.wait(), 10)
                        await script(flight)
                    finally:
                        service.stop()
                        done, _ = await asyncio.wait([task], timeout=10)
                        if not done:
                            stuck = [
                                (t.get_name(), t.get_stack(limit=3))
                                for t in asyncio.all_tasks()
                                if not t.done()
                            ]
                            raise AssertionError(f"the service did not stop: {stuck}")
                        task.result()
                        bus.shutdown()
                    result.append(flight)

    asyncio.run(asyncio.wait_for(main(), TEST_TIMEOUT_S))
    return result[0]


def check_payloads(heard: Heard) -> None:
    assert heard.payloads, "nothing reached the ground station"
    validators = {k: validator(k) for k in ("status", "motor", "event", "action", "judgement")}
    for topic, p in heard.payloads:
        kind = p["schema"].split("/")[0].removeprefix("companion.")
        errors = list(validators[kind].iter_errors(p))
        assert not errors, (topic, p, [e.message for e in errors])


def terminations(mock: MockPx4) -> list[tuple[float, int, tuple[float, ...], int]]:
    return [c for c in mock.commands if c[1] == TERMINATE]


# -- a fault reaches the command --------------------------------------------------------------


@pytest.mark.parametrize("source", ["raw_command", "mavlink"])
def test_a_motor_fault_reaches_termination_and_its_ack(
    tmp_path: Path, mosquitto: Mosquitto, source: str
) -> None:
    """A stopped motor: the termination, its ack, the ground station, the pilot and the
    recorder told. The raw_command flight has a rogue along (finding 3, end to end): a second
    MAVLink sender on another UDP port with system id 1, saying "disarmed, on the ground,
    descending at 15 m/s" from the moment the vehicle is known, blocked the termination
    (`disarmed`, `landed`). Now the termination goes out, the state the service saw stayed the
    flight controller's, and the status counts the rogue."""
    rogue_seen: list[int] = []

    async def script(f: Flight) -> None:
        with contextlib.ExitStack() as rogue:
            if source == "raw_command":
                port = int(f.service.settings.mavlink.url.rpartition(":")[2])
                link = f.service.link
                assert link is not None
                await wait_for(lambda: link.connected, 10, "the vehicle known")
                rogue.enter_context(Rogue(port, disarmed=True, falling=True, max_s=TEST_TIMEOUT_S))
            await wait_for(lambda: bool(terminations(f.mock)), FAULT_AT + 8, "the termination")
            await wait_for(
                lambda: f.service.stage.latch is not None and f.service.stage.latch.acknowledged,
                3,
                "the acknowledgement",
            )
            await asyncio.sleep(1.5)  # the status after the action reaches the ground station
            if source == "raw_command":
                state = f.service.core.vehicle_state
                assert state is not None
                assert state.armed
                assert state.vertical_speed_m_s > -2.0
                rogue_seen.extend(
                    int(p["health"]["mavlink"]["rx_other_source"])
                    for p in f.heard.of("status")
                    if p["health"]["mavlink"] and "rx_other_source" in p["health"]["mavlink"]
                )

    f = run_flight(tmp_path, mosquitto, script, conditions={2: ("motor_stop", FAULT_AT)},
                   source=source)  # fmt: skip
    if source == "raw_command":
        assert rogue_seen
        assert max(rogue_seen) > 100
    (cmd,) = terminations(f.mock)
    assert cmd[2][0] == 1.0  # param1: terminate
    assert f.service.core.source == source
    if source == "mavlink":
        assert f.service.core.stats.ignored_setpoints > 0  # the bus's RawCommands, unused
    assert f.bus.sent == 0  # the service never transmitted on the CAN bus
    latch = f.service.stage.latch
    assert latch is not None
    assert latch.kind == "terminate"
    assert latch.motors == (2,)
    assert (tmp_path / "state" / "latch.json").is_file()
    # the ground station heard the fault, the action and its result, all schema-valid
    check_payloads(f.heard)
    assert {"status", "motor", "event", "action"} <= f.heard.kinds()
    faults = [p for p in f.heard.of("event") if p["kind"] == "fault"]
    assert [p["motor"] for p in faults] == [2]
    results = [p["result"] for p in f.heard.of("action")]
    assert "accepted" in results
    # STATUSTEXT told the pilot
    assert any("TERMINATE" in text or "fault" in text for _, text in f.mock.statustexts)
    # the recorder has it all: the CSV (exported) with the fault, the inputs with the command
    (log,) = sorted((tmp_path / "recordings").glob("*.flight"))
    rec = read_recording(export(log, tmp_path / "exported")[0])
    assert "fault" in set(rec["state"][rec["motor"] == 2].tolist())
    with read_input_log(log) as records:
        kinds = [getattr(r, "kind", type(r).__name__) for r in records]
    assert "command_result" in kinds


# -- interlocks in real time ------------------------------------------------------------------


def landed(mock: MockPx4) -> None:
    mock.set_state(armed=True, landed_state=mav2.MAV_LANDED_STATE_ON_GROUND, relative_alt_m=0.0)


def disarmed(mock: MockPx4) -> None:
    mock.set_state(armed=False, landed_state=mav2.MAV_LANDED_STATE_ON_GROUND)


@pytest.mark.parametrize(
    ("name", "before", "policy"),
    [("disarmed", disarmed, "terminate"), ("landed", landed, "terminate"),
     ("advisory", flying, "advisory")],
)  # fmt: skip
def test_no_command_when_an_interlock_blocks(
    tmp_path: Path, name: str, before: Callable[[MockPx4], None], policy: str
) -> None:
    async def script(f: Flight) -> None:
        await wait_for(lambda: f.service.pipeline.states()[2] == "fault", FAULT_AT + 6, "fault")
        await asyncio.sleep(1.5)

    f = run_flight(tmp_path, None, script, conditions={2: ("motor_stop", FAULT_AT)},
                   policy=policy, before=before)  # fmt: skip
    assert terminations(f.mock) == [], name
    assert f.service.stage.latch is None
    assert f.service.core.stats.judgements >= 1


# -- live failure modes -----------------------------------------------------------------------


def test_broker_killed_and_restarted_mid_flight(tmp_path: Path, mosquitto: Mosquitto) -> None:
    async def script(f: Flight) -> None:
        await asyncio.sleep(3.0)
        mosquitto.kill()
        readings = f.service.core.stats.readings
        await asyncio.sleep(3.0)
        # detection unaffected while the broker is down
        assert f.service.core.stats.readings - readings > 4 * 100 * 2.5
        mosquitto.start()
        f.heard.payloads.clear()
        await wait_for(
            lambda: bool(f.heard.of("status")), 8, "the status after the broker returned"
        )
        await wait_for(lambda: set(f.service.pipeline.states()) == {"ok"}, 5, "every motor ok")

    f = run_flight(tmp_path, mosquitto, script)
    assert terminations(f.mock) == []
    assert "fault" not in f.service.pipeline.states()
    assert f.service.core.stats.internal_errors == 0
    check_payloads(f.heard)


def test_mavlink_peer_gone_and_back_no_false_action(tmp_path: Path) -> None:
    async def script(f: Flight) -> None:
        await asyncio.sleep(3.0)
        f.mock.pause()
        readings = f.service.core.stats.readings
        await asyncio.sleep(4.0)
        # detection goes on. Not all 1,600 readings: this test's ESC nodes share the loop with
        # the service and MAVSDK's reconnection, and starve with them on a loaded machine
        # (the service's own latency, in its own process: docs/performance.md)
        got = f.service.core.stats.readings - readings
        assert got > 4 * 100 * 4.0 * 0.5, (got, f.service.loop_lag.max)
        f.mock.resume()
        assert f.service.link is not None
        await wait_for(
            lambda: f.service.link is not None and f.service.link.connected, 8, "reconnect"
        )
        await wait_for(lambda: set(f.service.pipeline.states()) == {"ok"}, 5, "every motor ok")

    f = run_flight(tmp_path, None, script)
    assert terminations(f.mock) == []
    assert f.service.core.stats.internal_errors == 0
    assert f.service.link is not None
    assert f.service.link.stats["reconnects"] >= 1


def test_esc_telemetry_stops_is_telemetry_loss_not_an_action(tmp_path: Path) -> None:
    async def script(f: Flight) -> None:
        await asyncio.sleep(4.0)
        for node in f.aircraft.nodes:
            node.stop()
        await wait_for(
            lambda: f.service.pipeline.states() == ["telemetry_lost"] * 4, 3, "telemetry_lost"
        )
        await asyncio.sleep(1.0)

    f = run_flight(tmp_path, None, script)
    assert terminations(f.mock) == []


def test_a_restarted_service_does_not_resend_a_latched_action(tmp_path: Path) -> None:
    async def first(f: Flight) -> None:
        await wait_for(lambda: bool(terminations(f.mock)), FAULT_AT + 6, "the termination")
        await asyncio.sleep(0.5)

    f = run_flight(tmp_path, None, first, conditions={2: ("motor_stop", FAULT_AT)})
    assert len(terminations(f.mock)) == 1

    async def second(f: Flight) -> None:
        await wait_for(lambda: f.service.pipeline.states()[2] == "fault", FAULT_AT + 6, "fault")
        await asyncio.sleep(1.5)

    g = run_flight(tmp_path, None, second, conditions={2: ("motor_stop", FAULT_AT)})
    assert g.service.previous_latch is not None
    assert terminations(g.mock) == []


def test_a_recorder_that_cannot_write_is_seen_on_the_ground(
    tmp_path: Path, mosquitto: Mosquitto
) -> None:
    """Issue 27, finding 5: with the recorder's directory unusable the service wrote one
    journal line and nothing else. Now the MQTT status says ``health.recorder.state`` failing
    with the reason and the lines dropped, the pilot gets one STATUSTEXT when it fails
    (held until MAVLink is up: it failed at start) and one when it writes again."""
    blocker = tmp_path / "recordings"
    blocker.write_text("a file where the recorder's directory should be")  # ENOTDIR

    def recorder_texts(f: Flight) -> list[str]:
        return [t for _, t in f.mock.statustexts if t.startswith("recorder")]

    def recorder_status(f: Flight) -> list[dict[str, Any]]:
        return [p["health"]["recorder"] for p in f.heard.of("status")]

    async def script(f: Flight) -> None:
        await wait_for(lambda: bool(recorder_texts(f)), 8, "the recorder's STATUSTEXT")
        await wait_for(
            lambda: any(r["state"] == "failing" for r in recorder_status(f)), 5, "the status"
        )
        await asyncio.sleep(1.0)
        blocker.unlink()  # the card is back
        await wait_for(lambda: len(recorder_texts(f)) >= 2, 5, "the recovery's STATUSTEXT")
        await wait_for(lambda: recorder_status(f)[-1]["state"] == "ok", 5, "the status ok")

    f = run_flight(tmp_path, mosquitto, script)
    check_payloads(f.heard)
    texts = recorder_texts(f)
    assert len(texts) == 2, texts
    assert texts[0].startswith("recorder failing: cannot write the ")
    assert texts[1].startswith("recorder writing again")
    failing = next(r for r in recorder_status(f) if r["state"] == "failing")
    # (STATUSTEXT carries 50 characters a chunk: the first chunk starts the message)
    assert f"recorder failing: {failing['reason']}".startswith(texts[0])
    assert failing["file"].startswith(str(blocker))
    assert failing["dropped"] > 0
    assert failing["bytes"] == 0
    assert recorder_status(f)[-1]["bytes"] > 0
    assert terminations(f.mock) == []


def test_a_restart_reports_the_previous_advisory_fault_on_the_ground(
    tmp_path: Path, mosquitto: Mosquitto
) -> None:
    """Issue 27, finding 6: after a crash in advisory the restarted service's status showed
    every motor fresh and nothing of the fault confirmed before it. Now the advisory record
    left in the state directory is in every status (``previous_faults``, schema-valid) and
    one STATUSTEXT tells the pilot; nothing is sent, and no latch is made of it."""
    from companion.core.latch_store import advisory_path, save_advisory  # noqa: PLC0415
    from companion.respond.latch import AdvisoryFault  # noqa: PLC0415

    reason = "motor 2: fault on free_run.rpm.50 (0.99 > 0.092); policy advisory"
    left = AdvisoryFault(12.0, (2,), reason, "2026-12-25T07:00:00.000Z")
    save_advisory(advisory_path(tmp_path / "state"), (left,))

    async def script(f: Flight) -> None:
        await wait_for(lambda: len(f.heard.of("status")) >= 2, 8, "the status")
        await wait_for(
            lambda: any("previous run" in t for _, t in f.mock.statustexts), 5, "STATUSTEXT"
        )

    f = run_flight(tmp_path, mosquitto, script, policy="advisory")
    check_payloads(f.heard)
    for status in f.heard.of("status"):
        assert status["previous_faults"] == [
            {"motors": [2], "reason": reason, "time": "2026-12-25T07:00:00.000Z"}
        ]
    assert f.service.stage.latch is None
    assert not f.service.stage.restored
    assert [c for c in f.mock.commands if c[1] == TERMINATE] == []
