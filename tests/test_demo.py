"""`companion demo` end to end, in real time, with real parts: the closed-loop X500 behind the
mock PX4 (MAVSDK really connected over loopback UDP), its simulated DroneCAN ESC nodes on a
python-can virtual bus, the onboard service unchanged, and a real mosquitto receiving the
ground-station topics (every payload checked against its schema).

Each run is short (the fault soon after take-off, a low cruise): 12 to 20 s of wall time.
"""

from __future__ import annotations

import asyncio
import io
import json
import socket
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mosquitto import Mosquitto
from rich.console import Console
from test_service import Heard, check_payloads, ground_station

from companion.cli import main
from companion.demo.live import TIMELINE_LINES, LiveView, timeline_panel
from companion.demo.scenario import (
    VEHICLE_ID,
    DemoError,
    DemoOptions,
    DemoRun,
    check_options,
    run_demo,
)
from companion.demo.timeline import ORDER
from companion.demo.virtual import fly_virtual, virtual_settings
from companion.detect.stream import Pipeline
from companion.io.logs.flight_export import export
from companion.io.logs.recording import read_recording
from companion.io.logs.sources import load
from companion.replay.engine import replay
from companion.respond.safety import SKULL_FRACTURE_J

TEST_TIMEOUT_S = 90.0


def fly(
    options: DemoOptions, broker_port: int | None = None, view: LiveView | None = None
) -> tuple[dict[str, Any], Heard, list[DemoRun]]:
    runs: list[DemoRun] = []

    def on_start(run: DemoRun) -> None:
        runs.append(run)

    async def go() -> tuple[dict[str, Any], Heard]:
        async with ground_station(broker_port or 1, VEHICLE_ID) as heard:
            summary = await run_demo(
                options, on_start=on_start, on_tick=view.update if view else None
            )
            await asyncio.sleep(0.3)
        return summary, heard

    summary, heard = asyncio.run(asyncio.wait_for(go(), TEST_TIMEOUT_S))
    return summary, heard, runs


def milestones(summary: dict[str, Any]) -> list[str]:
    return [e["event"] for e in summary["events"] if e["event"] in ORDER]


# -- the demo, as the README runs it (shorter) -------------------------------------------------


@pytest.fixture(scope="module")
def parachute_demo(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[dict[str, Any], Heard, DemoRun, LiveView, io.StringIO]]:
    """One demo run shared by the tests that read it (the broker lives as long): a confirmed
    D2 on motor 1 at 20 m, acted on with the parachute. A lost blade in real time is flown by
    the denied termination and the CLI run below, and into the parachute in virtual time."""
    mosquitto = Mosquitto(tmp_path_factory.mktemp("broker"))
    mosquitto.start()
    try:
        yield _parachute_demo(tmp_path_factory, mosquitto)
    finally:
        mosquitto.kill()


def _parachute_demo(
    tmp_path_factory: pytest.TempPathFactory, mosquitto: Mosquitto
) -> tuple[dict[str, Any], Heard, DemoRun, LiveView, io.StringIO]:
    record = tmp_path_factory.mktemp("demo") / "rec"
    out = io.StringIO()
    view = LiveView(Console(file=out, force_terminal=True, width=140))
    options = DemoOptions(
        fault="D2",
        motor=1,
        at_s=12.0,
        altitude_m=20.0,
        policy="parachute",
        record=record,
        broker=mosquitto.url,
        # 0.6 x real time: this run carries the live view, a broker and the test's schema-
        # checking subscriber in one interpreter beside the closed-loop vehicle, and at full
        # speed on 2 loaded cores the vehicle fell a second behind its clock (its readings then
        # arrived in bursts, and the gaps restarted the motors' histories). The service runs
        # on the same scaled clock, unchanged; what is checked does not depend on the speed.
        speed=0.6,
    )
    try:
        summary, heard, runs = fly(options, mosquitto.port, view)
    finally:
        view.close()
    return summary, heard, runs[0], view, out


def test_demo_d2_parachute_end_to_end(
    parachute_demo: tuple[dict[str, Any], Heard, DemoRun, LiveView, io.StringIO],
) -> None:
    summary, heard, run, _, _ = parachute_demo
    # every milestone, in order
    assert milestones(summary) == list(ORDER), (summary["events"], summary["vehicle_lag_max_s"])
    assert summary["in_order"]
    d = summary["delays_s"]
    assert 0.0 < d["onset_to_confirmation"] <= d["onset_to_command_received"] <= d["onset_to_ack"]
    # MAVSDK really connected: it asked for messages and intervals on connecting, and the
    # parachute command reached component 161 and was acknowledged
    assert {511, 512} & {c[1] for c in run.px4.commands}
    assert [(k, r) for _, k, r in run.px4.received] == [("parachute", 0)]
    assert summary["commands"] == 1
    assert run.service.stage.latch is not None
    assert run.service.stage.latch.acknowledged
    assert run.service.stage.latch.motors == (1,)
    assert summary["service"]["throttle_source"] == "raw_command"
    assert summary["service"]["mavlink_connected"]
    assert summary["service"]["internal_errors"] == 0
    # the outcome from the thesis' models: under canopy, below 19.8 J
    o = summary["outcome"]
    assert o["kind"] == "parachute"
    assert o["impact_energy_j"] < SKULL_FRACTURE_J
    assert o["ground_t"] > o["command_t"] > 12.0
    # the ground station heard it all over mosquitto, schema-valid
    check_payloads(heard)
    assert {"status", "motor", "event", "action"} <= heard.kinds()
    assert [p["motor"] for p in heard.of("event") if p["kind"] == "fault"][:1] == [1]
    # issue 27, deliverable 5 (seen in the dashboard on a demo with a confirmed D2): the
    # confirming statistic's trace never reached its threshold line, because the 10 Hz motor
    # payloads carried one sample of each interval. Measured on this run (seed 0): the heard
    # ``value`` of motor 1's ``load.torque.150`` peaked at 0.0024 against a threshold of
    # 0.081, its ``max`` at 0.102. The heard payloads' ``max`` must cross the threshold of the
    # statistic that confirmed.
    fault = next(p for p in heard.of("event") if p["kind"] == "fault")
    assert fault["motor"] == 1
    peaks = [
        s["max"]
        for p in heard.of("motor")
        if p["motor"] == fault["motor"]
        for s in p["stats"]
        if s["channel"] == fault["signal"] and s.get("max") is not None
    ]
    assert peaks, "no motor payload of the faulty motor carried its interval's max"
    assert max(peaks) > fault["threshold"], (max(peaks), fault)
    assert "accepted" in [p["result"] for p in heard.of("action")]
    # the recording: the flight recorder's file (its CSV and input log by export)
    rec = Path(summary["recording"])
    assert sorted(p.suffix for p in rec.iterdir()) == [".flight"]
    with tempfile.TemporaryDirectory() as out:
        (flight,) = rec.iterdir()
        csv, _, torn = export(flight, out)
        rows = read_recording(csv)
        assert torn == 0
        assert "fault" in set(rows["state"][rows["motor"] == 1].tolist())


def test_live_view_renders_the_monitor_view_from_valid_payloads(
    parachute_demo: tuple[dict[str, Any], Heard, DemoRun, LiveView, io.StringIO],
) -> None:
    _, _, _, view, out = parachute_demo
    assert view.rejected == 0  # every payload the view took passed the monitor's schemas
    assert VEHICLE_ID in view.fleet.vehicles
    text = out.getvalue()
    for word in (VEHICLE_ID, "SITL vehicle", "timeline", "confirmation", "parachute"):
        assert word in text, word


def test_replaying_the_demo_recording_reproduces_its_events(
    parachute_demo: tuple[dict[str, Any], Heard, DemoRun, LiveView, io.StringIO],
) -> None:
    summary, _, run, _, _ = parachute_demo
    (log,) = Path(summary["recording"]).glob("*.flight")
    result = replay(load(log), Pipeline.from_files(n_motors=4))
    live = [
        (round(p["t"], 6), p["motor"], p["kind"])
        for p in run.timeline.kind("event")
        if p["kind"] in ("warning", "fault")
    ]
    again = [
        (round(e.t, 6), e.motor, e.kind) for e in result.events if e.kind in ("warning", "fault")
    ]
    assert live
    assert again == live


# -- no fault, a denied command ----------------------------------------------------------------


def test_a_healthy_flight_sends_no_command(tmp_path: Path) -> None:
    summary, _, runs = fly(
        DemoOptions(fault="none", duration_s=12.0, altitude_m=8.0, policy="terminate")
    )
    assert summary["commands"] == 0
    assert runs[0].px4.received == []
    assert summary["outcome"]["kind"] == "flying"
    kinds = {e["event"] for e in summary["events"]}
    assert "confirmation" not in kinds
    assert "fault" not in kinds
    assert summary["service"]["readings"] > 4 * 100 * 8  # the telemetry did flow


def test_a_denied_termination_falls_back_to_land(tmp_path: Path) -> None:
    options = DemoOptions(
        fault="prop_loss",
        motor=2,
        at_s=8.0,
        altitude_m=8.0,
        policy="terminate",
        fallback="land",
        deny="terminate",
        duration_s=14.0,
    )
    summary, _, runs = fly(options)
    assert [(k, r) for _, k, r in runs[0].px4.received] == [("terminate", 2), ("land", 0)]
    events = [e["event"] for e in summary["events"]]
    assert events.index("command_decided") < events.index("command_denied")
    assert events.index("command_denied") < events.index("fallback_decided")
    assert summary["outcome"]["kind"] in ("landing", "landed", "crashed")
    assert runs[0].vehicle.commands
    assert runs[0].vehicle.commands[0][1] == "land"


# -- options -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "words"),
    [
        (DemoOptions(fault="chipped"), ["--fault", "chipped", "prop_loss"]),
        (DemoOptions(motor=4), ["--motor 4", "0..3"]),
        (DemoOptions(speed=0.0), ["--speed"]),
        (DemoOptions(policy="pray"), ["--policy", "graded"]),
        (DemoOptions(broker="http://x"), ["--broker", "mqtt://"]),
        (DemoOptions(at_s=99.0, duration_s=30.0), ["--at 99", "0..30"]),
    ],
)
def test_bad_options_say_which(options: DemoOptions, words: list[str]) -> None:
    with pytest.raises(DemoError) as err:
        check_options(options)
    for w in words:
        assert w in str(err.value)


def test_a_run_lasts_long_enough_for_its_fault_to_be_found() -> None:
    assert DemoOptions().end_s == pytest.approx(32.0)  # a lost blade: found in tenths
    assert DemoOptions(fault="none").end_s == pytest.approx(30.0)
    # a hot ESC warms for 13-20 s before the thermal channel confirms it (23 s in virtual time
    # on the demo's mission): 12 s would end the run before the detector could answer
    assert DemoOptions(fault="hot_esc").end_s == pytest.approx(60.0)
    assert DemoOptions(fault="hot_esc", duration_s=25.0).end_s == pytest.approx(25.0)


def test_a_busy_mavlink_port_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert main(["demo", "--headless", "--mavlink-port", str(port)]) == 1
    err = capsys.readouterr().err
    assert f"--mavlink-port {port}: busy" in err
    assert "Traceback" not in err


def test_the_cli_names_an_unknown_fault(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--json", "--fault", "nope"]) == 1
    err = capsys.readouterr().err
    assert "--fault 'nope': unknown" in err
    assert json.dumps("x")  # nothing printed on stdout for a refused run
    assert capsys.readouterr().out == ""


# -- faster than real time, and virtual time ---------------------------------------------------


def test_the_cli_demo_at_twice_real_time_gives_the_json_timeline(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["demo", "--json", "--speed", "2", "--fault", "prop_loss", "--motor", "0", "--at", "8",
            "--altitude", "8", "--policy", "terminate", "--duration", "18",
            "--record", str(tmp_path / "rec")]  # fmt: skip
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == json.loads((tmp_path / "rec" / "timeline.json").read_text())
    # asked 2x; a loaded machine that does not hold it flies what it measured (speed_check)
    assert summary["speed"]["asked"] == 2.0
    assert summary["scenario"]["speed"] == summary["speed"]["used"] <= 2.0
    # the command reached the vehicle and it obeyed; the milestones' order is checked in real
    # time only: on a loaded machine the vehicle falls behind a faster clock (reported)
    assert [c["kind"] for c in summary["vehicle_commands"]] == ["terminate"]
    assert summary["outcome"]["kind"] == "terminated"
    assert summary["vehicle_lag_max_s"] >= 0.0
    assert {"fault_onset", "confirmation", "command_received", "ack", "impact"} <= {
        e["event"] for e in summary["events"]
    }
    # a free fall from 8 m: eq. 25 at the fall's speed, above the 19.8 J of a parachute
    assert summary["outcome"]["impact_energy_j"] > SKULL_FRACTURE_J


def test_virtual_time_run_finds_the_prop_loss_and_opens_the_parachute() -> None:
    r = fly_virtual(["T", "T", "prop_loss", "T"], [None, None, 14.0, None], end_s=24.0, seed=3)
    assert r.fault_motors[:1] == [2]
    assert r.first_fault_t is not None
    assert r.first_fault_t > 14.0
    assert [(k, m) for _, k, m in r.actions] == [("parachute", (2,))]
    assert [x[1:] for x in r.received] == [("parachute", "accepted")]
    assert r.outcome.kind == "parachute"
    assert r.outcome.impact_energy_j is not None
    assert r.outcome.impact_energy_j < SKULL_FRACTURE_J


@pytest.mark.parametrize("policy", ["advisory", "graded"])
def test_virtual_time_run_per_remaining_policy(policy: str) -> None:
    """The policies the real-time tests above do not fly: advisory warns and never acts;
    graded picks the parachute at 20 m (above its safe height plus the margin)."""
    r = fly_virtual(
        ["T", "prop_loss", "T", "T"],
        [None, 14.0, None, None],
        end_s=24.0,
        seed=4,
        settings=virtual_settings(policy),
    )
    assert r.fault_motors[:1] == [1]
    if policy == "advisory":
        assert r.actions == []
        assert r.outcome.kind == "flying"
    else:
        assert [k for _, k, _ in r.actions] == ["parachute"]
        assert r.outcome.kind == "parachute"


def test_the_embedded_broker_carries_mqtt_and_refuses_a_busy_port() -> None:
    """--embedded-broker: amqtt (the demo extra) on loopback, reached by the same aiomqtt
    client the service and the monitor use; a busy port is a clear error."""
    pytest.importorskip("amqtt", reason="the demo extra (amqtt) is not installed")
    import aiomqtt  # noqa: PLC0415

    from companion.demo.demo_command import _embedded_broker  # noqa: PLC0415
    from companion.errors import CompanionError  # noqa: PLC0415

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]

    async def roundtrip() -> bytes:
        async with _embedded_broker(port), aiomqtt.Client("127.0.0.1", port) as c:
            await c.subscribe("companion/demo/#")
            await c.publish("companion/demo/status", b'{"ok": true}', qos=1)
            async for m in c.messages:
                return bytes(m.payload)  # type: ignore[arg-type,unused-ignore]
        raise AssertionError("no message")

    assert asyncio.run(asyncio.wait_for(roundtrip(), 20.0)) == b'{"ok": true}'

    async def busy() -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            s.listen()
            async with _embedded_broker(s.getsockname()[1]):
                pass

    with pytest.raises(CompanionError, match="cannot listen"):
        asyncio.run(busy())


def _mqtt_packet(kind: int, body: bytes) -> bytes:
    """An MQTT 3.1.1 control packet (remaining length below 128)."""
    assert len(body) < 128
    return bytes([kind, len(body)]) + body


def test_the_embedded_broker_stops_although_a_monitor_never_acknowledges() -> None:
    """A monitor that subscribed at QoS 1 and then stopped reading (hung, or its network
    gone): amqtt's shutdown waits for every delivery in flight, 5 s each; measured, a demo
    with two monitors attached stayed up 47 minutes after its timeline. The run ends within
    the broker's few seconds of grace, with a warning instead of a traceback."""
    pytest.importorskip("amqtt", reason="the demo extra (amqtt) is not installed")
    import aiomqtt  # noqa: PLC0415

    from companion.demo import demo_command  # noqa: PLC0415

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    topic = b"companion/#"
    connect = b"\x00\x04MQTT\x04\x02\x00\x3c" + b"\x00\x04hang"
    subscribe = b"\x00\x01" + len(topic).to_bytes(2, "big") + topic + b"\x01"

    async def run() -> float:
        async with demo_command._embedded_broker(port):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(_mqtt_packet(0x10, connect))
            assert (await reader.readexactly(4))[0] == 0x20  # CONNACK
            writer.write(_mqtt_packet(0x82, subscribe))
            assert (await reader.readexactly(5))[0] == 0x90  # SUBACK
            async with aiomqtt.Client("127.0.0.1", port) as c:
                for k in range(20):
                    await c.publish("companion/demo/status", b"%d" % k, qos=1)
            await asyncio.sleep(0.5)  # the deliveries to the silent subscriber are in flight
            t0 = time.monotonic()
        took = time.monotonic() - t0
        writer.close()
        return took

    took = asyncio.run(asyncio.wait_for(run(), 60.0))
    assert took <= demo_command.BROKER_SHUTDOWN_S + 2.0


def test_the_timeline_panel_keeps_the_story_through_a_burst_of_events() -> None:
    # after the parachute the disarmed motors' set-points stop: a burst of command_lost events
    # must not push the onset, the confirmation or the command off the live panel
    story = ["fault_onset", "first_warning", "confirmation", "command_decided"]
    events = [{"t": 12.0 + 0.01 * k, "event": e, "detail": e} for k, e in enumerate(story)]
    events += [
        {"t": 13.0 + 0.1 * k, "event": "command_lost", "detail": f"lost {k}"} for k in range(15)
    ]
    events += [{"t": 20.0, "event": "impact", "detail": "impact"}]

    class Timeline:
        def events(self, outcome: object) -> list[dict[str, Any]]:
            return events

    class Vehicle:
        outcome = None

    class Run:
        timeline = Timeline()
        vehicle = Vehicle()

    out = io.StringIO()
    Console(file=out, width=100).print(timeline_panel(Run()))  # type: ignore[arg-type]
    lines = [ln for ln in out.getvalue().splitlines() if ln.startswith("│") and ln.strip("│ ")]
    assert len(lines) == TIMELINE_LINES
    text = "\n".join(lines)
    for name in [*story, "impact"]:
        assert name in text, name
    assert "lost 14" in text  # the newest others fill the rest
    assert "lost 10" in text
    assert "lost 9" not in text
