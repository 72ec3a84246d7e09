"""Ground-station status over MQTT against a real mosquitto (tests/mosquitto.py): the online
flag and the last will, the payloads and their schemas, outages, refusals, TLS, and the
publish_* calls of the core loop. Every wait is bounded; only 127.0.0.1 is used."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
import tracemalloc
import uuid
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiomqtt
import pytest
from conftest import REPO, require
from mosquitto import (  # noqa: F401 (the fixtures mosquitto and mosquitto_factory)
    Mosquitto,
    MosquittoFactory,
    TlsFiles,
    fixture_mosquitto,
    fixture_mosquitto_factory,
    free_port,
    make_tls,
)

from companion.core import payloads
from companion.detect.assessment import Assessment, Event
from companion.detect.stream import Pipeline
from companion.io.mqtt.publisher import (
    MAX_MOTORS,
    MqttConfigError,
    MqttPublisher,
    read_password_file,
)
from companion.telemetry import MotorSample, VehicleState

SCHEMAS = REPO / "docs" / "schemas"
WAIT_S = 15.0


def vehicle() -> str:
    """A vehicle id of its own per test: topics never mix across tests."""
    return f"test-{uuid.uuid4().hex[:10]}"


async def until(pred: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    """Poll ``pred`` until it holds; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.01)


@dataclass
class Seen:
    topic: str
    payload: Any
    retain: bool
    at: float


@dataclass
class Ground:
    """A ground station: subscribes to ``companion/<vehicle>/#`` and keeps what arrives."""

    port: int
    vehicle: str
    identifier: str | None = None
    clean_session: bool = True
    client_kw: dict[str, Any] = field(default_factory=dict)
    seen: list[Seen] = field(default_factory=list)
    _task: asyncio.Task[None] | None = None
    _ready: asyncio.Event = field(default_factory=asyncio.Event)

    async def __aenter__(self) -> Ground:
        self._ready = asyncio.Event()
        self._task = asyncio.create_task(self._run())
        done, _ = await asyncio.wait(
            [self._task, asyncio.create_task(self._ready.wait())], timeout=WAIT_S,
            return_when=asyncio.FIRST_COMPLETED,
        )  # fmt: skip
        if self._task in done:
            self._task.result()  # its error
        assert self._ready.is_set(), "the ground station did not subscribe"
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await self._task

    async def _run(self) -> None:
        async with aiomqtt.Client(
            "127.0.0.1",
            self.port,
            identifier=self.identifier,
            clean_session=self.clean_session,
            **self.client_kw,
        ) as client:
            await client.subscribe(f"companion/{self.vehicle}/#", qos=1)
            self._ready.set()
            async for m in client.messages:
                raw = m.payload if isinstance(m.payload, bytes) else str(m.payload).encode()
                self.seen.append(Seen(str(m.topic), json.loads(raw), m.retain, time.monotonic()))

    def on(self, suffix: str) -> list[Any]:
        topic = f"companion/{self.vehicle}/{suffix}"
        return [s.payload for s in self.seen if s.topic == topic]


async def running(publisher: MqttPublisher) -> asyncio.Task[None]:
    task = asyncio.create_task(publisher.run(), name="mqtt")
    await asyncio.sleep(0)
    return task


async def stop(task: asyncio.Task[None]) -> None:
    """Cancel run(): it must end by the cancellation, not by an error of its own."""
    assert not task.done(), f"run() ended by itself: {task}"
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await asyncio.wait_for(task, WAIT_S)


def run_async(main: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(asyncio.wait_for(main(), 120.0))


# -- payloads and schemas --------------------------------------------------------------------


@pytest.fixture(scope="module")
def validators() -> dict[str, Any]:
    jsonschema = require("jsonschema", "the payloads are checked against docs/schemas")
    out = {}
    for path in sorted(SCHEMAS.glob("*.schema.json")):
        schema = json.loads(path.read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
        out[path.name.removesuffix(".schema.json")] = jsonschema.Draft202012Validator(
            schema, format_checker=jsonschema.FormatChecker()
        )
    assert set(out) == {"online", "status", "motor", "event", "action", "judgement"}
    return out


def validate(validators: dict[str, Any], payload: Any) -> str:  # any JSON value
    """Validate a received payload by its ``schema`` field; returns the kind."""
    kind = payload["schema"].split(".", 1)[1].split("/", 1)[0]
    validators[kind].validate(payload)
    return str(kind)


@dataclass(frozen=True)
class Sample:
    """Real payloads of every kind, from a real Pipeline run (the shipped model)."""

    status: dict[str, Any]
    motors: list[dict[str, Any]]
    events: list[dict[str, Any]]
    assessments: list[Assessment]
    raw_events: list[Event]


def make_payloads(vid: str, pipeline: Pipeline) -> Sample:
    n = pipeline.n_motors
    assessments = []
    events: list[Event] = []
    for k in range(60):
        for i in range(n):
            # a healthy-looking hover for motor 0..n-1, then a NaN reading on motor 0
            nan = k == 59 and i == 0
            a = pipeline.push(
                MotorSample(
                    t=k * 0.01,
                    motor=i,
                    throttle=0.5,
                    rpm=math.nan if nan else 5200.0,
                    voltage=15.8,
                    current=6.0,
                    temperature=35.0,
                    setpoint_age=0.0,
                )
            )
            assessments.append(a)
            events += a.events
    events += pipeline.tick(2.0)  # every motor silent: telemetry_lost, one each
    events.append(Event(2.0, -1, "common_cause", motors=(0, 1, 2), signals=("a", "b", "c")))
    watched = payloads.watched(pipeline.calibration)
    status = payloads.status(
        vehicle=vid, t=2.0, states=pipeline.states(), reasons=pipeline.reasons(),
        policy="advisory", dry_run=True, throttle_source="raw_command",
        vehicle_state=VehicleState(1.5, armed=True, in_air=True, height_m=12.0, mode="POSCTL"),
        loop_lag_ms=0.4, loop_lag_max_ms=float("inf"), cpu_percent=3.2, rss_mb=80.0,
        monitored_fraction=0.97, mqtt={"connects": 1, "last_error": "", "x": float("nan")},
    )  # fmt: skip
    return Sample(
        status,
        [payloads.motor(a, watched, vehicle=vid) for a in assessments],
        [payloads.event(e, vehicle=vid) for e in events],
        assessments,
        events,
    )


@pytest.fixture(scope="module")
def pipeline() -> Pipeline:
    return Pipeline.from_files()


def test_every_payload_kind_validates_and_carries_no_nan(
    validators: dict[str, Any], pipeline: Pipeline
) -> None:
    vid = vehicle()
    p = Pipeline(pipeline.predictor, pipeline.calibration)
    sample = make_payloads(vid, p)
    kinds = {e["kind"] for e in sample.events}
    assert {"sensor_invalid", "telemetry_lost", "common_cause"} <= kinds
    others = [
        payloads.action(
            vehicle=vid, t=3.0, kind="parachute", reason="motor 2: fault on free_run.power.50",
            motors=(2,), attempt=2, result="timeout", trigger="fault",
        ),
        payloads.judgement(
            vehicle=vid, t=3.0, trigger="common_cause", motors=(0, 1, 2), action="terminate",
            blocked_by=("vehicle_state_stale",),
        ),
        payloads.status(vehicle=vid, t=0.0, states=[], policy="land", dry_run=False,
                        throttle_source="auto"),
    ]  # fmt: skip
    for payload in [sample.status, *sample.motors, *sample.events, *others]:
        text = json.dumps(payload, allow_nan=False)  # raises on any NaN or infinity
        validate(validators, json.loads(text))
    assert sample.status["health"]["loop_lag_max_ms"] is None  # inf is unknown, not a number
    assert sample.status["vehicle_state"]["age_s"] == pytest.approx(0.5)
    invalid = [m for m in sample.motors if m["measured"]["rpm"] is None]
    assert [(m["motor"], m["state"]) for m in invalid] == [(0, "sensor_invalid")]
    assert [s["channel"] for s in invalid[0]["stats"]] == [c.name for c in p.config.channels]
    assert {m["state"] for m in sample.motors} >= {"starting", "sensor_invalid"}
    for payload, e in zip(sample.events, sample.raw_events, strict=True):
        assert (payload["kind"], payload["message"]) == (e.kind, e.describe())
    assert sample.events[-1]["motor"] is None
    assert sample.events[-1]["severity"] == "critical"
    # a validator that accepts anything would pass all of that: it must refuse these
    bad = dict(sample.motors[0], state="broken")
    with pytest.raises(Exception, match="broken"):
        validators["motor"].validate(bad)
    with pytest.raises(Exception, match="schema"):
        validators["status"].validate(dict(sample.status, schema="companion.status/2"))


def test_motor_payload_refuses_another_calibrations_channels(pipeline: Pipeline) -> None:
    a = make_payloads(vehicle(), Pipeline(pipeline.predictor, pipeline.calibration)).assessments[0]
    with pytest.raises(ValueError, match="watched channels"):
        payloads.motor(a, payloads.watched(pipeline.calibration)[:1], vehicle="v")


def _with_stats(a: Assessment, scale: float, errors: tuple[float, float, float]) -> Assessment:
    stats = tuple(math.nan if math.isnan(x) else x * scale for x in a.stats)
    return dataclasses.replace(a, stats=stats, errors=errors)


def test_motor_payload_keeps_every_intervals_extreme(
    validators: dict[str, Any], pipeline: Pipeline
) -> None:
    """Issue 27, deliverable 5: the 10 Hz motor payload carried a sample of each interval
    (its newest assessment), so a statistic over its threshold on a reading between two
    payloads (a D2 confirmed at 1.03x) never showed. Now each statistic has ``max`` (the
    interval's largest, this assessment included) and ``max_over``, and ``errors_peak`` the
    largest error by magnitude with its sign; a NaN never hides a number; payloads without an
    interval (``peaks`` None) are exactly as before (backward compatible)."""
    p = Pipeline(pipeline.predictor, pipeline.calibration)
    base = next(a for a in make_payloads(vehicle(), p).assessments if a.motor == 1)
    watched = payloads.watched(p.calibration)
    thr = [w.threshold for w in watched]
    base = dataclasses.replace(base, stats=tuple(0.9 * x for x in thr))  # under every line
    interval = payloads.IntervalPeaks(p.n_motors)
    # five readings of motor 1; the middle one crosses every threshold at 1.03x
    readings = [
        _with_stats(base, 1.0, (0.01, 0.02, 0.0)),
        _with_stats(base, 1.0, (-0.30, 0.01, math.nan)),
        dataclasses.replace(base, stats=tuple(1.03 * x for x in thr), errors=(0.1, 0.5, 0.2)),
        dataclasses.replace(base, stats=(math.nan,) * len(thr), errors=(math.nan,) * 3),
        _with_stats(base, 1.0, (0.02, 0.03, 0.01)),
    ]
    for a in readings:
        interval.add(a)
    peaks = interval.take(1)
    assert peaks is not None
    assert peaks.samples == 5
    assert interval.take(1) is None  # taken: the next interval starts empty
    assert interval.take(0) is None  # another motor's interval is its own
    out = payloads.motor(readings[-1], watched, vehicle="v", peaks=peaks)
    validate(validators, json.loads(json.dumps(out, allow_nan=False)))
    for s, t in zip(out["stats"], thr, strict=True):
        assert s["value"] == pytest.approx(0.9 * t)
        assert s["over"] is False  # the sample the payload carried before: never over
        assert s["max"] == pytest.approx(1.03 * t)
        assert s["max_over"] is True
    assert out["errors_peak"] == {"E_rpm": -0.30, "E_P": 0.5, "E_T": 0.2}
    plain = payloads.motor(readings[-1], watched, vehicle="v")
    assert "errors_peak" not in plain
    assert all(set(s) == {"channel", "value", "threshold", "over"} for s in plain["stats"])
    # an interval with no number for a statistic: max null, never NaN
    interval.add(readings[3])
    empty = payloads.motor(readings[3], watched, vehicle="v", peaks=interval.take(1))
    assert {s["max"] for s in empty["stats"]} == {None}
    assert empty["errors_peak"] == {"E_rpm": None, "E_P": None, "E_T": None}
    validate(validators, json.loads(json.dumps(empty, allow_nan=False)))


def test_session_motor_payloads_carry_each_readers_interval(pipeline: Pipeline) -> None:
    """Issue 27, deliverable 5: what the service publishes (Session.motor_payloads) is each
    motor's newest assessment with the extremes of every assessment since that reader's
    previous payload; two readers (the MQTT publisher, the demo's live view) each get whole
    intervals of their own."""
    from companion.core.session import Session  # noqa: PLC0415 (core, imported where used)

    session = Session(Pipeline(pipeline.predictor, pipeline.calibration), None, logger=None)
    watched = payloads.watched(pipeline.calibration)
    assert session.motor_payloads(watched, vehicle="v") == []  # nothing yet; the reader starts
    seen: list[tuple[float, ...]] = []

    def fly(k0: int, k1: int) -> None:
        for k in range(k0, k1):
            session.sample(
                MotorSample(
                    t=k * 0.02, motor=0, throttle=0.5 + 0.1 * math.sin(k / 3),
                    rpm=5200.0 + 400.0 * math.sin(k / 2), voltage=15.8,
                    current=6.0 + 2.0 * math.cos(k / 2), temperature=35.0, setpoint_age=0.0,
                )
            )  # fmt: skip
            a = session.latest[0]
            assert a is not None
            seen.append(a.stats)

    fly(0, 300)
    first = session.motor_payloads(watched, vehicle="v")
    assert [i for i, _ in first] == [0]
    assert "max" in first[0][1]["stats"][0]
    assert first[0][1]["errors_peak"] is not None
    seen.clear()
    fly(300, 305)  # five readings: one 10 Hz interval at 50 Hz
    ((_, p0),) = session.motor_payloads(watched, vehicle="v")
    for k, stat in enumerate(p0["stats"]):
        values = [x[k] for x in seen if not math.isnan(x[k])]
        if values:
            assert stat["max"] == pytest.approx(max(values)), stat
            assert stat["max"] >= stat["value"]
        else:
            assert stat["max"] is None
    # the live view's first call starts its own intervals; the publisher's goes on
    assert (
        "max" not in session.motor_payloads(watched, vehicle="v", reader="live")[0][1]["stats"][0]
    )
    fly(305, 310)
    ((_, live),) = session.motor_payloads(watched, vehicle="v", reader="live")
    ((_, mqtt),) = session.motor_payloads(watched, vehicle="v")
    assert live["stats"] == mqtt["stats"]
    assert live["errors_peak"] == mqtt["errors_peak"]


# -- configuration -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "vid", "match"),
    [
        ("http://127.0.0.1", "v", "scheme"),
        ("mqtt://user:pw@127.0.0.1", "v", "credentials"),
        ("mqtt://", "v", "no host"),
        ("mqtt://127.0.0.1:99999", "v", "Port"),
        ("mqtt://127.0.0.1/a/topic", "v", "only mqtt"),
        ("mqtt://127.0.0.1", "a/b", "vehicle id"),
        ("mqtt://127.0.0.1", "#", "vehicle id"),
        ("mqtt://127.0.0.1", "", "vehicle id"),
    ],
)
def test_bad_settings_are_refused_by_name(url: str, vid: str, match: str) -> None:
    with pytest.raises(MqttConfigError, match=match):
        MqttPublisher(url, vid)


def test_bad_tls_and_limits_are_refused(tmp_path: Path) -> None:
    missing = tmp_path / "nope.crt"
    with pytest.raises(MqttConfigError, match=r"CA file .*nope\.crt"):
        MqttPublisher("mqtts://127.0.0.1", "v", tls_ca=missing)
    with pytest.raises(MqttConfigError, match="go together"):
        MqttPublisher("mqtts://127.0.0.1", "v", tls_cert=missing)
    with pytest.raises(MqttConfigError, match="outbox_size"):
        MqttPublisher("mqtt://127.0.0.1", "v", outbox_size=0)
    with pytest.raises(MqttConfigError, match="without a username"):
        MqttPublisher("mqtt://127.0.0.1", "v", password="x")
    p = MqttPublisher("mqtts://127.0.0.1", "v")
    assert (p.port, p.tls) == (8883, True)


def test_read_password_file(tmp_path: Path) -> None:
    f = tmp_path / "pw"
    f.write_text("  s3cret \nsecond line\n")
    assert read_password_file(f) == "s3cret"
    f.write_text("\n")
    with pytest.raises(MqttConfigError, match=r"pw: the first line is empty"):
        read_password_file(f)
    with pytest.raises(MqttConfigError, match=r"absent: cannot read"):
        read_password_file(tmp_path / "absent")


# -- the core loop's side ---------------------------------------------------------------------


def _publisher_memory() -> int:
    """Bytes now held by allocations made in the publisher's code (with frames anywhere in
    companion/io/mqtt/publisher.py). The process's total, measured before, counted whatever else
    allocated meanwhile: up to 93 KB of growth in 3 runs of 8 with the publisher unchanged
    (not pinned to one cause); an outbox that kept growing still shows here (its deque's
    blocks are allocated in publish_event)."""
    snap = tracemalloc.take_snapshot().filter_traces(
        [tracemalloc.Filter(True, "*companion/io/mqtt/publisher.py", all_frames=True)]
    )
    return sum(s.size for s in snap.statistics("filename"))


def test_publish_never_blocks_and_memory_stays_bounded() -> None:
    """10,000 calls of each while no broker exists: the outbox stays at its bound, the drops
    are counted, bad calls are counted, nothing raises."""

    async def main() -> None:
        port = free_port()  # nothing listens there
        pub = MqttPublisher(f"mqtt://127.0.0.1:{port}", vehicle(), outbox_size=100)
        task = await running(pub)
        await until(lambda: pub.stats["attempts"] >= 1 and not pub.connected, "a failed attempt")
        tracemalloc.start(25)
        try:
            for rounds in range(2):
                for k in range(10_000):
                    pub.publish_event({"k": k, "pad": "x" * 100})
                    pub.publish_status({"k": k})
                    pub.publish_motor(k % 4, {"k": k})
                pub.publish_motor(MAX_MOTORS, {})
                pub.publish_motor(-1, {})
                pub.publish_motor("2", {})  # type: ignore[arg-type]
                if rounds == 0:
                    first = _publisher_memory()
            second = _publisher_memory()
        finally:
            tracemalloc.stop()
        stats = pub.stats
        assert stats["outbox_len"] == 100
        assert stats["events_dropped"] == 20_000 - 100
        assert stats["rejected"] == 6
        assert second - first < 64 * 1024, f"memory grew by {second - first} bytes"
        assert not task.done()
        await stop(task)

    run_async(main)


# -- against a real broker ----------------------------------------------------------------------


def test_online_retained_and_last_will_on_kill_9(mosquitto: Mosquitto) -> None:
    """The service process is killed (SIGKILL): no DISCONNECT reaches the broker, which
    publishes the will; a ground station that connects later sees the retained false."""
    vid = vehicle()
    script = (
        "import asyncio, sys\n"
        "from companion.io.mqtt.publisher import MqttPublisher\n"
        "async def main():\n"
        f"    p = MqttPublisher({mosquitto.url!r}, {vid!r})\n"
        "    p.publish_status({'alive': True})\n"
        "    await p.run()\n"
        "asyncio.run(main())\n"
    )

    async def main() -> None:
        async with Ground(mosquitto.port, vid) as ground:
            child = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
            try:
                await until(lambda: ground.on("online") == [True], "online = true")
                await until(lambda: ground.on("status") == [{"alive": True}], "the status")
                os.kill(child.pid, signal.SIGKILL)
                child.wait(timeout=WAIT_S)
                await until(lambda: ground.on("online") == [True, False], "the last will")
            finally:
                child.kill()
                child.wait(timeout=WAIT_S)
        assert mosquitto.wait_log(f"Client companion-{vid} closed its connection")
        async with Ground(mosquitto.port, vid) as later:
            await until(lambda: bool(later.on("online") and later.on("status")), "the retained")
            online = [s for s in later.seen if s.topic.endswith("/online")]
            assert [(s.payload, s.retain) for s in online] == [(False, True)]
            status = [s for s in later.seen if s.topic.endswith("/status")]
            assert [(s.payload, s.retain) for s in status] == [({"alive": True}, True)]

    run_async(main)


def test_status_motor_event_arrive_validated_and_nothing_is_subscribed(
    mosquitto: Mosquitto, validators: dict[str, Any], pipeline: Pipeline
) -> None:
    vid = vehicle()
    sample = make_payloads(vid, Pipeline(pipeline.predictor, pipeline.calibration))
    clock = [100.0]

    async def main() -> None:
        pub = MqttPublisher(mosquitto.url, vid, clock=lambda: clock[0], motor_period_s=0.1)
        async with Ground(mosquitto.port, vid) as ground:
            task = await running(pub)
            await until(lambda: pub.connected, "the connection")
            pub.publish_status(sample.status)
            for e in sample.events:
                pub.publish_event(e)
            # motor 1: the first payload goes at once; with the injected clock standing still
            # every later one only replaces the pending one, and the newest goes when the clock
            # has moved on by the motor period
            m1 = [m for m in sample.motors if m["motor"] == 1]
            pub.publish_motor(1, m1[0])
            await until(lambda: len(ground.on("motor/1")) == 1, "motor 1's first payload")
            for m in m1[1:]:
                pub.publish_motor(1, m)
            clock[0] += 0.15  # past the period (0.1 itself is a float's hair short)
            await until(lambda: len(ground.on("motor/1")) == 2, "motor 1's newest payload")
            await until(lambda: len(ground.on("event")) == len(sample.events), "the events")
            await until(lambda: bool(ground.on("status")), "the status")
            # a payload that JSON cannot carry is dropped and counted, the others go on
            pub.publish_event({"bad": object()})
            pub.publish_event(sample.events[0])
            await until(lambda: len(ground.on("event")) == len(sample.events) + 1, "one more")
            await stop(task)
            await until(lambda: ground.on("online") == [True, False], "online = false")
        assert ground.on("motor/1") == [m1[0], m1[-1]]
        assert ground.on("event") == [*sample.events, sample.events[0]]
        assert ground.on("status") == [sample.status]
        kinds = [validate(validators, s.payload) for s in ground.seen if isinstance(s.payload, dict)
                 and "schema" in s.payload]  # fmt: skip
        assert {"status", "motor", "event"} <= set(kinds)
        for s in ground.seen:
            if s.topic.endswith("/online"):
                validators["online"].validate(s.payload)
        stats = pub.stats
        assert (stats["events_sent"], stats["rejected"], stats["motor_sent"]) == (
            len(sample.events) + 1,
            1,
            2,
        )
        log = mosquitto.log_text()
        assert f"Received PUBLISH from companion-{vid}" in log
        assert f"Received SUBSCRIBE from companion-{vid}" not in log
        assert f"Client companion-{vid} disconnected" in log  # the clean goodbye

    run_async(main)


def wait_saved(broker: Mosquitto, since: float) -> None:
    """Block until the broker's persistence db was written after ``since`` (bounded)."""
    db = broker.directory / "mosquitto.db"
    deadline = time.monotonic() + WAIT_S
    while not (db.exists() and db.stat().st_mtime >= since):
        assert time.monotonic() < deadline, "mosquitto did not save its db"
        time.sleep(0.02)


def test_broker_killed_mid_run_keeps_events_and_status_returns(
    mosquitto_factory: MosquittoFactory, validators: dict[str, Any]
) -> None:
    """SIGKILL of the broker mid-run and a restart: the events published during the outage
    arrive after it, in order, up to the outbox bound; the older ones beyond it are dropped and
    counted; the status is back soon after the broker (the figure goes to docs/mqtt.md)."""
    broker = mosquitto_factory(persistence=True)
    vid = vehicle()
    bound = 50
    ground_id = f"ground-{vid}"

    def status_now() -> dict[str, Any]:
        return payloads.status(
            vehicle=vid, t=time.monotonic(), states=["ok"], policy="advisory", dry_run=False,
            throttle_source="raw_command",
        )  # fmt: skip

    def ev(k: int) -> dict[str, Any]:
        return payloads.event(Event(float(k), 0, "warning", "s", 1.0, 0.5), vehicle=vid)

    async def main() -> None:
        pub = MqttPublisher(broker.url, vid, outbox_size=bound)  # reconnect_max_s 5 s
        task = await running(pub)
        # the ground station's session persists across the broker's restart (QoS 1 queue)
        saved_after = time.time() - 1.0
        async with Ground(broker.port, vid, identifier=ground_id, clean_session=False) as g1:
            await until(lambda: pub.connected, "the connection")
            first_ten = [ev(k) for k in range(10)]
            for e in first_ten:
                pub.publish_event(e)
            pub.publish_status(status_now())
            await until(lambda: len(g1.on("event")) == 10, "the first events")
            await until(lambda: pub.stats["events_sent"] == 10, "their acknowledgements")
        await asyncio.to_thread(wait_saved, broker, saved_after)
        broker.kill()
        t_kill = time.monotonic()
        await until(lambda: not pub.connected, "the outage to be noticed")
        outage = [ev(k) for k in range(10, 10 + bound + 7)]
        for e in outage:
            pub.publish_event(e)
        stop_status = asyncio.Event()

        async def status_at_2_hz() -> None:
            while not stop_status.is_set():
                pub.publish_status(status_now())
                await asyncio.sleep(0.5)

        ticker = asyncio.create_task(status_at_2_hz())
        await asyncio.sleep(3.0)  # the outage: the backoff grows towards its maximum
        assert pub.stats["outbox_len"] == bound
        assert pub.stats["events_dropped"] == 7
        await asyncio.to_thread(broker.start)
        t_back = time.monotonic()
        async with Ground(broker.port, vid, identifier=ground_id, clean_session=False) as g2:
            await until(
                lambda: any(s["t"] > t_kill for s in g2.on("status")), "a fresh status", 30.0
            )
            first = next(s.at for s in g2.seen if s.topic.endswith("/status")
                         and s.payload["t"] > t_kill)  # fmt: skip
            await until(lambda: len([e for e in g2.on("event") if e["t"] >= 10]) >= bound,
                        "the outbox's events")  # fmt: skip
            await asyncio.sleep(0.2)  # nothing more may come
        stop_status.set()
        await ticker
        status_back_s = first - t_back
        print(f"status back {status_back_s:.2f} s after the broker accepted again")
        assert status_back_s < 10.0  # generous: the design figure is <= reconnect_max_s
        # in order, no duplicates, the newest kept; the broker itself may redeliver some of the
        # first ten (its db, saved before the ground station acknowledged them, says in flight)
        after = [e for e in g2.on("event") if e["t"] >= 10]
        assert after == outage[-bound:]
        before = [e for e in g2.on("event") if e["t"] < 10]
        assert all(e in first_ten for e in before)
        for s in g2.seen:
            validate(validators, s.payload) if isinstance(s.payload, dict) else None
        stats = pub.stats
        assert (stats["connects"], stats["outages"]) == (2, 1)
        assert (stats["events_sent"], stats["events_dropped"]) == (10 + bound, 7)
        assert stats["outbox_len"] == 0
        await stop(task)

    run_async(main)


def test_broker_down_at_start(
    mosquitto_factory: MosquittoFactory, caplog: pytest.LogCaptureFixture
) -> None:
    broker = mosquitto_factory(persistence=True)
    vid = vehicle()

    async def main() -> None:
        saved_after = time.time() - 1.0
        async with Ground(broker.port, vid, identifier=f"g-{vid}", clean_session=False):
            pass
        await asyncio.to_thread(wait_saved, broker, saved_after)
        broker.kill()
        pub = MqttPublisher(broker.url, vid, reconnect_max_s=0.5)
        pub.publish_status({"early": 1})
        pub.publish_event({"e": 1})
        task = await running(pub)
        await until(lambda: pub.stats["attempts"] >= 4, "several attempts")
        assert not pub.connected
        assert pub.stats["outages"] == 1
        assert "Connection refused" in pub.stats["last_error"]
        warnings = [r for r in caplog.records if r.name == "companion.io.mqtt.publisher"
                    and r.levelname == "WARNING"]  # fmt: skip
        assert len(warnings) == 1, "one line per outage, not one per attempt"
        await asyncio.to_thread(broker.start)
        async with Ground(broker.port, vid, identifier=f"g-{vid}", clean_session=False) as g:
            await until(lambda: g.on("event") == [{"e": 1}], "the early event")
            # live, or retained on the re-subscription, or both: never another one
            await until(lambda: bool(g.on("status")), "the early status")
            assert all(s == {"early": 1} for s in g.on("status"))
        assert pub.stats["connects"] == 1
        await stop(task)

    with caplog.at_level("INFO", logger="companion.io.mqtt.publisher"):
        run_async(main)


def test_wrong_password_is_a_logged_counted_refusal(
    mosquitto_factory: MosquittoFactory, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    broker = mosquitto_factory(users={"companion": "right horse battery"})
    vid = vehicle()
    pw = tmp_path / "mqtt.password"
    pw.write_text("right horse battery\n")

    async def main() -> None:
        bad = MqttPublisher(broker.url, vid, username="companion", password="wrong",
                            reconnect_max_s=0.3)  # fmt: skip
        task = await running(bad)
        await until(lambda: bad.stats["refusals"] >= 3, "three refusals")
        assert not bad.connected
        assert bad.stats["outages"] == 1
        assert not task.done()
        assert "Not authorized" in bad.stats["last_error"]
        await stop(task)
        errors = [r for r in caplog.records if r.levelname == "ERROR"]
        assert len(errors) == 1
        assert "refused" in errors[0].getMessage()
        # the same broker, the password from the file: accepted
        good = MqttPublisher(broker.url, vid, username="companion",
                             password=read_password_file(pw))  # fmt: skip
        good.publish_status({"ok": True})
        ground_kw = {"username": "companion", "password": "right horse battery"}
        async with Ground(broker.port, vid, client_kw=ground_kw) as g:
            task = await running(good)
            await until(lambda: g.on("status") == [{"ok": True}], "the status")
            await stop(task)
        assert good.stats["refusals"] == 0

    with caplog.at_level("INFO", logger="companion.io.mqtt.publisher"):
        run_async(main)


@pytest.fixture
def tls_broker(mosquitto_factory: MosquittoFactory, tmp_path: Path) -> tuple[Mosquitto, TlsFiles]:
    tls = make_tls(tmp_path / "tls")
    return mosquitto_factory(tls=tls, require_client_cert=True), tls


def test_tls_with_a_test_ca(tls_broker: tuple[Mosquitto, TlsFiles]) -> None:
    broker, tls = tls_broker
    vid = vehicle()
    url = f"mqtts://127.0.0.1:{broker.port}"

    async def main() -> None:
        pub = MqttPublisher(url, vid, tls_ca=tls.ca, tls_cert=tls.client_cert,
                            tls_key=tls.client_key)  # fmt: skip
        pub.publish_status({"tls": True})
        ground_kw = {
            "tls_params": aiomqtt.TLSParameters(
                ca_certs=str(tls.ca), certfile=str(tls.client_cert), keyfile=str(tls.client_key)
            )
        }
        async with Ground(broker.port, vid, client_kw=ground_kw) as g:
            task = await running(pub)
            await until(lambda: g.on("status") == [{"tls": True}], "the status over TLS")
            await stop(task)
        # a broker certificate from another CA is not trusted; no client certificate, no entry
        cases: list[tuple[Path, Path | None, Path | None, str]] = [
            (tls.other_ca, tls.client_cert, tls.client_key, "CERTIFICATE_VERIFY_FAILED"),
            (tls.ca, None, None, "timed out"),
        ]
        for ca, cert, key, expect in cases:
            # keepalive 1 s: also the wait for the broker's answer (a refused client
            # certificate under TLS 1.3 only shows after the handshake)
            refused = MqttPublisher(url, vid, reconnect_max_s=0.3, keepalive_s=1.0, tls_ca=ca,
                                    tls_cert=cert, tls_key=key)  # fmt: skip
            task = await running(refused)
            await until(lambda: refused.stats["attempts"] >= 2, "two failed attempts")  # noqa: B023 (awaited here)
            assert not refused.connected
            assert refused.stats["connects"] == 0
            assert expect in refused.stats["last_error"]
            await stop(task)

    run_async(main)


def test_a_password_over_plain_mqtt_warns(caplog: pytest.LogCaptureFixture) -> None:
    """Issue 27, finding 9: a password over plain ``mqtt://`` was accepted without a word;
    it is still accepted (a broker on loopback is the shipped setup) but warned about, once;
    over ``mqtts://``, or without a password, nothing is said."""
    with caplog.at_level("WARNING", logger="companion.io.mqtt.publisher"):
        MqttPublisher("mqtt://192.0.2.7:1883", "x500", username="u", password="pw")
        plain = [r.getMessage() for r in caplog.records]
        caplog.clear()
        MqttPublisher("mqtts://192.0.2.7", "x500", username="u", password="pw")
        MqttPublisher("mqtt://192.0.2.7:1883", "x500", username="u")
        quiet = [r.getMessage() for r in caplog.records]
    assert len(plain) == 1, plain
    assert "password over plain mqtt://192.0.2.7:1883" in plain[0]
    assert "mqtts://" in plain[0]
    assert quiet == []


# -- events by priority (issue 27, finding 4) ---------------------------------------------------


def _ev(vid: str, t: float, kind: str, motor: int = 0, reason: str = "") -> dict[str, Any]:
    return payloads.event(Event(t, motor, kind, "s", 0.3, 0.2, reason=reason), vehicle=vid)


def _flight_backlog(vid: str, seconds: float) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """What ``seconds`` of a loaded flight publish as events: a fault, its judgement, the action
    decided and its ack early, a motor that stops being monitored, and the flood issue 27 saw
    (about 130 events/s of warnings and rate_too_low on four motors). Returns (every event in
    publishing order, the kept ones)."""
    out: list[dict[str, Any]] = []
    kept: list[dict[str, Any]] = []
    t = 0.0
    step = 1.0 / 130.0
    k = 0
    while t < seconds:
        if k == 40:
            early = [
                _ev(vid, t, "fault", 2),
                payloads.judgement(vehicle=vid, t=t, trigger="fault", motors=[2],
                                   action="parachute", blocked_by=[]),
                payloads.action(vehicle=vid, t=t, kind="parachute", reason="motor 2: fault",
                                motors=[2], attempt=1, result="decided", trigger="fault"),
                payloads.action(vehicle=vid, t=t + 0.004, kind="parachute",
                                reason="motor 2: fault", motors=[2], attempt=1,
                                result="accepted", trigger="fault"),
            ]  # fmt: skip
            out += early
            kept += early
        if k == 3000:
            nm = _ev(vid, t, "not_monitoring", 1, reason="rate_too_low")
            out.append(nm)
            kept.append(nm)
        out.append(_ev(vid, t, "rate_too_low" if k % 3 else "warning", k % 4))
        t += step
        k += 1
    return out, kept


def test_broker_down_45s_keeps_fault_action_ack_in_order(
    mosquitto_factory: MosquittoFactory, validators: dict[str, Any]
) -> None:
    """Issue 27, finding 4: with the broker down (45 s of a loaded flight's events: thousands
    of warnings, rate_too_low events, status and motor payloads, and a fault, its judgement,
    the action and its ack early), the old 1,000-event FIFO dropped the oldest first, the fault
    and the action with them. Now they are kept: after the reconnect the ground station gets
    the fault, the judgement, the action and its ack, then the not-monitoring event, all in
    publishing order and none dropped; the drops are only of the other kinds and are counted
    by kind in the stats and the status payload's health.mqtt.

    The 45 s are the publisher's virtual clock (the events of 45 s at the measured rate); the
    broker is really down (SIGKILL, restarted on the same port) for about 3 s."""
    broker = mosquitto_factory(persistence=True)
    vid = vehicle()
    ground_id = f"ground-{vid}"
    clock = [0.0]
    events, kept = _flight_backlog(vid, 45.0)
    assert len(events) > 5000

    async def main() -> None:
        pub = MqttPublisher(broker.url, vid, clock=lambda: clock[0])  # outbox_size 1000
        task = await running(pub)
        saved_after = time.time() - 1.0
        async with Ground(broker.port, vid, identifier=ground_id, clean_session=False):
            await until(lambda: pub.connected, "the connection")
        await asyncio.to_thread(wait_saved, broker, saved_after)
        broker.kill()
        await until(lambda: not pub.connected, "the outage to be noticed")
        for k, e in enumerate(events):  # 45 s of publishing, at once
            clock[0] = e["t"]
            pub.publish_event(e)
            pub.publish_motor(k % 4, {"k": k})
            if k % 65 == 0:
                pub.publish_status(payloads.status(
                    vehicle=vid, t=e["t"], states=["ok"] * 4, policy="parachute",
                    dry_run=False, throttle_source="raw_command", mqtt=pub.stats,
                ))  # fmt: skip
        stats = pub.stats
        pub.publish_status(payloads.status(
            vehicle=vid, t=clock[0], states=["ok"] * 4, policy="parachute", dry_run=False,
            throttle_source="raw_command", mqtt=stats,
        ))  # fmt: skip
        dropped = len(events) - 1000 - len(kept)
        assert stats["events_dropped"] == dropped  # the old FIFO: the kept ones too
        assert stats["outbox_kept"] == len(kept)
        assert stats["outbox_len"] == 1000 + len(kept)
        assert stats["events_dropped_rate_too_low"] + stats["events_dropped_warning"] == dropped
        for kind in ("fault", "action", "judgement", "not_monitoring"):
            assert f"events_dropped_{kind}" not in stats
        await asyncio.sleep(3.0)
        await asyncio.to_thread(broker.start)
        async with Ground(broker.port, vid, identifier=ground_id, clean_session=False) as g:
            await until(lambda: pub.stats["outbox_len"] == 0 and pub.connected, "the backlog",
                        60.0)  # fmt: skip
            await until(lambda: len(g.on("event")) >= 1000 + len(kept), "the events", 30.0)
            await asyncio.sleep(0.2)
        got = g.on("event")
        # the kept ones arrive, none dropped, in publishing order, the early ones first; of
        # the rest the newest 1,000; everything in publishing order, no duplicates
        assert [e for e in got if e in kept] == kept
        assert got[:4] == kept[:4]
        kept_ids = {id(e) for e in kept}
        survivors = {id(e) for e in [e for e in events if id(e) not in kept_ids][-1000:]}
        assert got == [e for e in events if id(e) in kept_ids or id(e) in survivors]
        status = g.on("status")[-1]
        validate(validators, status)
        assert status["health"]["mqtt"]["events_dropped"] == dropped
        assert status["health"]["mqtt"]["events_dropped_rate_too_low"] > 0
        await stop(task)

    run_async(main)


def test_kept_events_survive_a_crash_in_the_spool(
    mosquitto_factory: MosquittoFactory, tmp_path: Path
) -> None:
    """Issue 27, finding 4: a fault and its action published while the broker is down, then
    the service dies (no clean stop) before the broker is back: the next run's publisher, on
    the same spool in the state directory, sends them first, in order; the spool is empty once
    the broker has acknowledged them. (The old publisher kept events in memory only.)"""
    broker = mosquitto_factory()
    vid = vehicle()
    spool = tmp_path / "mqtt-outbox.jsonl"
    fault = _ev(vid, 1.0, "fault", 2)
    act = payloads.action(vehicle=vid, t=1.0, kind="land", reason="motor 2: fault", motors=[2],
                          attempt=1, result="accepted", trigger="fault")  # fmt: skip

    async def main() -> None:
        broker.kill()
        first = MqttPublisher(broker.url, vid, spool=spool)
        for e in (fault, _ev(vid, 1.0, "warning", 1), act):
            first.publish_event(e)
        # the crash: first is never run, never stopped; its spool lines are flushed, and the
        # process's death closes its files
        first.close()
        await asyncio.to_thread(broker.start)
        async with Ground(broker.port, vid) as g:
            second = MqttPublisher(broker.url, vid, spool=spool)
            assert second.stats["spool_recovered"] == 2
            task = await running(second)
            await until(lambda: len(g.on("event")) >= 2, "the recovered events")
            await until(lambda: second.stats["outbox_len"] == 0, "their acknowledgement")
            assert g.on("event") == [fault, act]
            await stop(task)
        assert spool.read_text() == ""
        third = MqttPublisher(broker.url, vid, spool=spool)
        assert third.stats["spool_recovered"] == 0
        third.close()

    run_async(main)


def test_a_torn_spool_line_is_counted_and_skipped(tmp_path: Path) -> None:
    """A crash mid-write leaves half a line: it is skipped and counted, the rest recovered."""
    spool = tmp_path / "mqtt-outbox.jsonl"
    vid = vehicle()
    pub = MqttPublisher(f"mqtt://127.0.0.1:{free_port()}", vid, spool=spool, keep_size=2)
    for t in (1.0, 2.0, 3.0):  # keep_size 2: the oldest kept event goes, counted
        pub.publish_event(_ev(vid, t, "fault", 0))
    assert pub.stats["events_dropped_fault"] == 1
    pub.close()
    with spool.open("a") as f:
        f.write('{"seq": 9, "event": {"schema": "compan')
    again = MqttPublisher(f"mqtt://127.0.0.1:{free_port()}", vid, spool=spool)
    assert again.stats["spool_recovered"] == 2
    assert again.stats["spool_errors"] == 1
    again.close()


def test_a_flapping_not_monitoring_never_pushes_out_the_fault() -> None:
    """Issue 27, finding 4: a motor flapping in and out of not_monitoring (tens of events a
    second at 25 Hz telemetry) fills the kept queue; beyond its bound the flapping events go,
    the early fault and the action stay."""
    vid = vehicle()
    pub = MqttPublisher(f"mqtt://127.0.0.1:{free_port()}", vid, keep_size=10)
    fault = _ev(vid, 1.0, "fault", 2)
    act = payloads.action(vehicle=vid, t=1.0, kind="land", reason="motor 2: fault", motors=[2],
                          attempt=1, result="accepted", trigger="fault")  # fmt: skip
    pub.publish_event(fault)
    pub.publish_event(act)
    flaps = [_ev(vid, 2.0 + k * 0.02, "not_monitoring", 0, reason="starting") for k in range(50)]
    for e in flaps:
        pub.publish_event(e)
    stats = pub.stats
    assert stats["outbox_kept"] == 10
    assert stats["events_dropped_not_monitoring"] == 42
    assert "events_dropped_fault" not in stats
    assert "events_dropped_action" not in stats
    head = [item.payload for item in pub._outbox.head(10)]
    assert head == [fault, act, *flaps[-8:]]
