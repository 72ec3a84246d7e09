"""The live DroneCAN reader: bus specs, opening errors, and EscBusReader on a virtual bus.

Every bus here is python-can's in-process ``virtual`` interface, on a channel name of its own
per test. The reader runs a notifier thread, so tests wait for counts with a bounded poll
(never a bare sleep and hope).
"""

from __future__ import annotations

import asyncio
import itertools
import math
import threading
import time
from collections.abc import Callable, Coroutine, Iterator
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.bench.speed.can_speed import build_messages, measure
from companion.config.bus_spec import DEFAULT_BITRATE, BusSpec, parse_bus_spec
from companion.errors import CanBusError
from companion.io.dronecan import (
    RAW_COMMAND_ID,
    EscStatus,
    NodeStatus,
    RawCommand,
    encode_esc_status,
    encode_node_status,
    encode_raw_command,
    frame_to_message,
)
from companion.io.dronecan import decoder as decoder_module
from companion.io.dronecan.can_bus import EscBusReader, TelemetryDecoder, open_bus
from companion.io.dronecan.stamper import MonotonicStamper
from companion.telemetry import EscReading, Setpoint

_names = itertools.count()


@pytest.fixture
def channel() -> str:
    return f"test-can-bus-{next(_names)}"


@pytest.fixture
def sender(channel: str) -> Iterator[can.BusABC]:
    bus = open_bus(f"virtual:{channel}")
    yield bus
    bus.shutdown()


def status(esc_index: int = 0, rpm: int = 5000, power: int = 49) -> EscStatus:
    return EscStatus(7, 16.0, 3.5, 300.0, rpm, power, esc_index)


def send_status(bus: can.BusABC, msg: EscStatus, node_id: int, tid: int) -> None:
    for frame in encode_esc_status(msg, node_id=node_id, transfer_id=tid):
        bus.send(frame_to_message(frame))


def send_command(bus: can.BusABC, cmd: tuple[int, ...], tid: int, node_id: int = 10) -> None:
    for frame in encode_raw_command(RawCommand(cmd), node_id=node_id, transfer_id=tid):
        bus.send(frame_to_message(frame))


def run_with_reader(
    reader: EscBusReader, body: Callable[[EscBusReader], Coroutine[Any, Any, None]]
) -> None:
    """Run ``body`` while ``reader.run()`` runs in a task group; cancel the reader after."""

    async def main() -> None:
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(reader.run(), name="reader")
            await asyncio.wait_for(reader.running.wait(), 2.0)
            try:
                await body(reader)
            finally:
                task.cancel()

    asyncio.run(main())


async def until(condition: Callable[[], bool], timeout_s: float = 3.0) -> None:
    """Poll ``condition`` (the notifier thread delivers asynchronously), bounded."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not condition():
        if loop.time() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.002)


# -- specs and opening -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("virtual:bench", BusSpec("virtual", "bench")),
        ("socketcan:can0", BusSpec("socketcan", "can0")),
        ("slcan:/dev/ttyACM0", BusSpec("slcan", "/dev/ttyACM0", DEFAULT_BITRATE)),
        ("slcan:/dev/ttyACM0@500k", BusSpec("slcan", "/dev/ttyACM0", 500_000)),
        ("slcan:/dev/ttyACM0@1M", BusSpec("slcan", "/dev/ttyACM0", 1_000_000)),
        ("slcan:COM3@250000", BusSpec("slcan", "COM3", 250_000)),
    ],
)
def test_bus_specs_parse(text: str, expected: BusSpec) -> None:
    assert parse_bus_spec(text) == expected
    assert parse_bus_spec(str(expected)) == expected


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("can0", "INTERFACE:CHANNEL"),
        ("pcan:PCAN_USBBUS1", "INTERFACE:CHANNEL"),
        ("socketcan:", "no channel"),
        ("socketcan:can0@1M", "ip link"),
        ("virtual:x@1M", "no bit rate"),
        ("slcan:/dev/ttyACM0@fast", "not a number"),
        ("slcan:/dev/ttyACM0@5M", "outside"),
    ],
)
def test_bad_bus_specs_say_why(text: str, says: str) -> None:
    with pytest.raises(CanBusError, match=says):
        parse_bus_spec(text)


def test_a_missing_socketcan_interface_says_how_to_bring_it_up() -> None:
    with pytest.raises(CanBusError) as info:
        open_bus("socketcan:nocan7")
    text = str(info.value)
    assert "ip link set nocan7 up type can bitrate 1000000" in text
    assert "docs/rig.md" in text


def test_a_missing_slcan_adapter_is_a_clear_error() -> None:
    with pytest.raises(CanBusError, match=r"pyserial|no such device"):
        open_bus("slcan:/dev/no-such-adapter")


# -- the reader ------------------------------------------------------------------------------


def test_reader_gives_readings_and_setpoints_in_motor_numbers(
    channel: str, sender: can.BusABC
) -> None:
    # ESC index 2 is motor 0, 0 is motor 1; ESC 1 is not configured
    reader = EscBusReader(
        open_bus(f"virtual:{channel}"), esc_to_motor={2: 0, 0: 1}, shutdown_bus=True
    )

    async def body(r: EscBusReader) -> None:
        send_status(sender, status(esc_index=2, rpm=4321), node_id=22, tid=0)
        send_status(sender, status(esc_index=1), node_id=21, tid=0)
        send_command(sender, (8191, 4096, 0), tid=0)
        for frame in encode_node_status(NodeStatus(3, 0, 0), node_id=22, transfer_id=0):
            sender.send(frame_to_message(frame))
        await until(lambda: r.stats().node_status == 1)
        reading = r.readings.get_nowait()
        assert isinstance(reading, EscReading)
        assert (reading.motor, reading.rpm, reading.voltage) == (0, 4321.0, 16.0)
        assert (reading.esc_index, reading.node) == (2, 22)  # what the ESC said, and who
        assert math.isclose(reading.temperature, 300.0 - 273.15)
        assert reading.error_count == 7
        assert reading.power_rating_pct == 49
        assert reading.t > 0  # the bus's receive timestamp
        assert r.readings.empty()  # ESC 1 is not mapped
        sps = [r.setpoints.get_nowait() for _ in range(2)]
        assert r.setpoints.empty()
        assert [(s.motor, s.throttle) for s in sps] == [(1, 1.0), (0, 0.0)]
        assert all(isinstance(s, Setpoint) and s.t > 0 for s in sps)
        stats = r.stats()
        assert (stats.readings, stats.setpoints, stats.unmapped) == (1, 2, 2)
        assert stats.accepted == 4
        assert stats.frames == 3 + 3 + 1 + 1
        assert r.decoder.nodes_seen == {22}

    run_with_reader(reader, body)


def test_a_full_queue_drops_the_oldest_and_counts(channel: str, sender: can.BusABC) -> None:
    reader = EscBusReader(open_bus(f"virtual:{channel}"), queue_size=3, shutdown_bus=True)

    async def body(r: EscBusReader) -> None:
        for k in range(10):
            send_status(sender, status(rpm=1000 + k), node_id=20, tid=k)
            send_command(sender, (k,), tid=k)
        await until(lambda: r.stats().readings == 10 and r.stats().setpoints == 10)
        stats = r.stats()
        assert (stats.dropped_readings, stats.dropped_setpoints) == (7, 7)
        kept = [r.readings.get_nowait().rpm for _ in range(3)]
        assert kept == [1007.0, 1008.0, 1009.0]  # the newest survive

    run_with_reader(reader, body)


def test_garbage_and_error_frames_are_counted_not_raised(channel: str, sender: can.BusABC) -> None:
    reader = EscBusReader(open_bus(f"virtual:{channel}"), shutdown_bus=True)

    async def body(r: EscBusReader) -> None:
        sender.send(can.Message(is_error_frame=True, arbitration_id=0x20000080))
        sender.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\xc0"))
        sender.send(can.Message(arbitration_id=0x1040A14, data=b""))  # no tail byte
        frames = encode_esc_status(status(), node_id=20, transfer_id=5)
        bad = bytes([frames[1].data[0] ^ 0xFF]) + frames[1].data[1:]  # corrupt the middle
        for data in (frames[0].data, bad, frames[2].data):
            sender.send(can.Message(arbitration_id=frames[0].can_id, data=data))
        send_status(sender, status(rpm=77), node_id=20, tid=6)  # and a good one after
        await until(lambda: r.stats().readings == 1)
        rejections = r.stats().rejections
        assert rejections["error_frame"] == 1
        assert rejections["standard_id"] == 1
        assert rejections["bad_dlc"] == 1
        assert rejections["bad_crc"] == 1
        assert r.readings.get_nowait().rpm == 77.0

    run_with_reader(reader, body)


def test_cancellation_stops_the_notifier_and_shuts_the_bus(channel: str) -> None:
    bus = open_bus(f"virtual:{channel}")
    reader = EscBusReader(bus, shutdown_bus=True)
    before = set(threading.enumerate())

    async def main() -> None:
        task = asyncio.create_task(reader.run())
        await asyncio.wait_for(reader.running.wait(), 2.0)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(main())
    assert not reader.running.is_set()
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=1))  # shut down
    assert set(threading.enumerate()) <= before  # the notifier thread has ended


class _FailingBus(can.BusABC):
    """A bus whose controller fails on the first receive (an unplugged adapter)."""

    def __init__(self) -> None:
        super().__init__(channel="failing")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("bus off")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError("adapter unplugged")


# python-can's notifier thread hands the error to the loop (on_error) and then re-raises it in
# the thread ("raise anyway"), which pytest reports as an unhandled thread exception
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_failing_bus_ends_the_reader_with_a_can_bus_error() -> None:
    reader = EscBusReader(_FailingBus(), shutdown_bus=True)

    async def main() -> None:
        await asyncio.wait_for(reader.run(), 3.0)

    with pytest.raises(CanBusError, match="adapter unplugged"):
        asyncio.run(main())


def test_a_decoder_bug_is_a_health_alarm_not_an_exception(monkeypatch: pytest.MonkeyPatch) -> None:
    decoder = TelemetryDecoder()
    frames = encode_raw_command(RawCommand((100, 200)), node_id=10, transfer_id=0)
    good = decoder.feed(frame_to_message(frames[0]))
    assert isinstance(good, list)
    assert [sp.motor for sp in good] == [0, 1]
    healthy = decoder.stats()
    assert (healthy.internal_errors, healthy.last_internal_error) == (0, "")
    assert healthy.health_alarms() == {}

    def broken_parser(payload: bytes) -> object:
        raise RuntimeError("parser bug")

    signature = decoder_module._TYPES[RAW_COMMAND_ID][0]
    monkeypatch.setitem(decoder_module._TYPES, RAW_COMMAND_ID, (signature, broken_parser))
    for tid in range(1, 4):  # no exception escapes; readings still come through
        frames = encode_raw_command(RawCommand((100, 200)), node_id=10, transfer_id=tid)
        assert decoder.feed(frame_to_message(frames[0])) is None
    for frame in encode_esc_status(status(rpm=900), node_id=20, transfer_id=1):
        out = decoder.feed(frame_to_message(frame))
    assert isinstance(out, EscReading)
    assert out.rpm == 900.0
    stats = decoder.stats()
    assert stats.internal_errors == 3
    assert stats.rejections["internal_error"] == 3
    assert stats.last_internal_error == "feed: RuntimeError: parser bug"
    alarms = stats.health_alarms()
    assert list(alarms) == ["internal_error"]
    assert alarms["internal_error"].startswith("3 CAN frame(s) dropped by an internal error")
    assert alarms["internal_error"].endswith("last: feed: RuntimeError: parser bug")


def test_the_speed_benchmark_decodes_every_frame() -> None:
    result = asyncio.run(measure(build_messages(3000), timeout_s=20.0))
    assert result.stats.frames == 3000
    assert not result.stats.rejections
    assert result.stats.readings > 900
    assert result.frames_per_s > 0


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 0x3FFFFFFF),
            st.binary(max_size=9),
            st.booleans(),
            st.booleans(),
        ),
        max_size=40,
    )
)
def test_arbitrary_frames_never_crash_the_decoder(
    frames: list[tuple[int, bytes, bool, bool]],
) -> None:
    decoder = TelemetryDecoder(esc_to_motor={0: 0, 3: 1})
    for t, (can_id, data, extended, error) in enumerate(frames):
        msg = can.Message(
            timestamp=t * 0.001,
            arbitration_id=can_id & (0x1FFFFFFF if extended else 0x7FF),
            is_extended_id=extended,
            is_error_frame=error,
            data=data[:8],
        )
        out = decoder.feed(msg)
        assert out is None or isinstance(out, EscReading | list)
    assert decoder.stats().frames == len(frames)


# -- the monotonic clock -------------------------------------------------------------------------


def test_stamper_keeps_the_spacing_and_absorbs_clock_steps() -> None:
    """Source stamps 10 ms apart, delivered 1-3 ms late, with the wall clock stepping back
    100 s and later forward 100 s: the mapped times keep the 10 ms spacing, never go back,
    never run ahead of the monotonic clock, and both steps are counted."""
    now = [1000.0]
    stamper = MonotonicStamper(lambda: now[0])
    out, wall = [], 5e8
    for k in range(300):
        if k == 100:
            wall -= 100.0
        if k == 200:
            wall += 100.0
        wall += 0.01
        now[0] += 0.01
        delay = 0.001 + 0.002 * ((k * 7) % 3) / 2
        now[0] += delay
        out.append(stamper(wall))
        now[0] -= delay
    dt = [b - a for a, b in itertools.pairwise(out)]
    assert min(dt) >= 0.0
    assert sum(1 for d in dt if abs(d - 0.01) > 0.0025) <= 4  # the re-anchoring frames only
    assert stamper.steps == 2
    assert out[-1] <= now[0] + 0.003


def test_reader_stamps_each_frame_when_it_arrives_not_when_the_loop_reads_it(
    channel: str,
) -> None:
    """Frames arrive every 10 ms while the event loop is busy for 0.25 s: the records still
    carry times 10 ms apart (stamping when the queue is read would give one time to the whole
    burst and dt = 0), on the injected monotonic clock, with the source stamp beside it."""
    reader = EscBusReader(open_bus(f"virtual:{channel}"), shutdown_bus=True)
    sender = open_bus(f"virtual:{channel}")

    def send() -> None:
        for k in range(20):
            send_status(sender, status(rpm=1000 + k), node_id=20, tid=k % 32)
            threading.Event().wait(0.01)

    async def body(r: EscBusReader) -> None:
        t0 = time.monotonic()
        thread = threading.Thread(target=send)
        thread.start()
        time.sleep(0.25)  # the loop is blocked: frames pile up in the thread's hand-over
        thread.join()
        await until(lambda: r.readings.qsize() == 20)
        got = [r.readings.get_nowait() for _ in range(20)]
        ts = [x.t for x in got]
        assert all(t0 <= t <= time.monotonic() for t in ts)
        gaps = [b - a for a, b in itertools.pairwise(ts)]
        assert min(gaps) > 0.004
        assert sum(gaps) / len(gaps) == pytest.approx(0.01, abs=0.004)
        assert all(abs(x.source_t - time.time()) < 5.0 for x in got)  # the bus's wall stamp

    try:
        run_with_reader(reader, body)
    finally:
        sender.shutdown()


def test_NoBlindnessAfterClockStep_at_the_reader(channel: str) -> None:  # noqa: N802
    """A virtual bus that keeps the sender's stamps, whose clock steps back 100 s halfway:
    the reader's records go on monotonically, so the set-points after the step are not
    older than the ones before (which is what blinded the detector)."""
    reader = EscBusReader(
        open_bus(f"virtual:{channel}", preserve_timestamps=True), shutdown_bus=True
    )
    sender = open_bus(f"virtual:{channel}", preserve_timestamps=True)

    async def body(r: EscBusReader) -> None:
        base = time.time()
        for k in range(40):
            stamp = base + 0.01 * k - (100.0 if k >= 20 else 0.0)
            for frame in encode_raw_command(RawCommand((4096,)), node_id=10, transfer_id=k % 32):
                msg = frame_to_message(frame)
                msg.timestamp = stamp
                sender.send(msg)
            await asyncio.sleep(0.01)
        await until(lambda: r.setpoints.qsize() == 40)
        ts = [r.setpoints.get_nowait().t for _ in range(40)]
        assert all(b >= a for a, b in itertools.pairwise(ts))
        assert r.stamper.steps == 1

    try:
        run_with_reader(reader, body)
    finally:
        sender.shutdown()


def test_a_frame_a_little_out_of_order_does_not_shift_the_stamps_after_it() -> None:
    """Issue 29 (found by the demo's stamps): one frame 5 ms older than the one before it takes
    that frame's time, and the frames after it keep their own spacing (before, the offset grew
    by the 5 ms for good and every later frame was stamped on arrival)."""
    now = [100.0]
    stamper = MonotonicStamper(lambda: now[0])
    assert stamper(50.0) == 100.0  # anchored: offset 50
    now[0] = 100.02
    assert stamper(50.010) == pytest.approx(100.010)
    assert stamper(50.005) == pytest.approx(100.010)  # out of order: the previous time
    now[0] = 100.03
    assert stamper(50.020) == pytest.approx(100.020)  # the spacing kept, not 100.025 or now
    assert stamper.steps == 0
