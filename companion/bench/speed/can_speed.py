"""Speed of the live reader through python-can: ``python -m companion.bench.speed.can_speed``.

The whole receive path of :class:`~companion.io.dronecan.can_bus.EscBusReader`: a sender thread puts
pre-built frames on a python-can ``virtual`` bus as fast as it can; the reader's ``Notifier``
thread receives them and hands them to the event loop (``AsyncBufferedReader``), where the
DroneCAN decoder turns them into readings and set-points in bounded queues, which a consumer
task empties. Timed: from the first frame sent to the last frame decoded. The stream is
``companion.bench.speed.dronecan_speed``'s (8 ESCs' esc.Status, RawCommand, NodeStatus), cut to
``--frames``. Requirement: at least 10,000 frames/s (a saturated 1 Mbit/s bus carries about
8,000). Bounded: it stops after ``--frames`` frames, or fails after ``--timeout`` seconds.

The sender shares the interpreter (and its lock) with the reader, and python-can's virtual
bus copies every message it delivers, so the rate measured is a lower bound of what the
reader alone sustains; the sender's own rate is printed beside it.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import can

from companion.bench.speed.dronecan_speed import BUS_FRAMES_PER_S, build_stream
from companion.io.dronecan import Frame, frame_to_message
from companion.io.dronecan.can_bus import EscBusReader, ReaderStats, open_bus
from companion.util.hostinfo import cpu_model

REQUIRED_FRAMES_PER_S = 10_000
FRAMES_PER_S_OF_STREAM = 2_509
"""Frames in one second of :func:`build_stream` traffic with 8 ESCs (to size the stream)."""


@dataclass(frozen=True, slots=True)
class SpeedResult:
    """One timed run: frames through the whole reader, and the sender's own rate."""

    frames: int
    elapsed_s: float
    send_s: float
    stats: ReaderStats

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.elapsed_s


def build_messages(n: int, escs: int = 8) -> list[can.Message]:
    """``n`` frames of bus traffic as python-can messages."""
    seconds = n / (FRAMES_PER_S_OF_STREAM * escs / 8) + 1.0
    stream = build_stream(seconds, escs)[:n]
    if len(stream) < n:
        raise ValueError(f"stream too short: {len(stream)} < {n}")
    # each frame carries the stream's own time, and the reader's bus keeps it
    # (preserve_timestamps): the decoder's transfer timeout and transfer-id rules then see
    # the bus's real spacing however fast the sender thread runs. Stamped on arrival
    # instead, a sender descheduled mid-transfer on a loaded machine tore a transfer
    # (a rejection the test counted: seen twice in CI).
    return [frame_to_message(Frame(can_id, data), timestamp=t) for can_id, data, t in stream]


async def measure(messages: Sequence[can.Message], *, timeout_s: float = 60.0) -> SpeedResult:
    """Send ``messages`` from a thread and time the reader until it has decoded them all.

    Raises:
        TimeoutError: not all decoded within ``timeout_s``.
    """
    channel = f"companion-can-speed-{os.getpid()}"
    reader = EscBusReader(
        open_bus(f"virtual:{channel}", preserve_timestamps=True), queue_size=4096, shutdown_bus=True
    )
    sender = open_bus(f"virtual:{channel}")
    n = len(messages)
    sent: list[float] = []

    def send_all() -> None:
        start = time.perf_counter()
        for msg in messages:
            sender.send(msg)
        sent.append(time.perf_counter() - start)

    async def consume() -> None:
        while True:  # ended by cancellation
            await reader.readings.get()
            while not reader.setpoints.empty():
                reader.setpoints.get_nowait()

    try:
        async with asyncio.TaskGroup() as tg:
            read_task = tg.create_task(reader.run(), name="can-reader")
            consume_task = tg.create_task(consume(), name="consumer")
            await reader.running.wait()
            thread = threading.Thread(target=send_all, name="can-speed-sender", daemon=True)
            start = time.perf_counter()
            thread.start()
            async with asyncio.timeout(timeout_s):
                while reader.decoder.decoder.frames < n:
                    await asyncio.sleep(0.001)
            elapsed = time.perf_counter() - start
            read_task.cancel()
            consume_task.cancel()
        thread.join(timeout_s)
    except BaseExceptionGroup as group:  # the task group wraps the timeout: unwrap it
        raise group.exceptions[0] from None
    finally:
        sender.shutdown()
    return SpeedResult(n, elapsed, sent[0] if sent else float("nan"), reader.stats())


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print the result; exit status 1 below the required rate."""
    parser = argparse.ArgumentParser(prog="python -m companion.bench.speed.can_speed")
    parser.add_argument("--frames", type=int, default=100_000, help="frames to send (100,000)")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs (3)")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds per run at most")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.repeat < 1:
        parser.error("--frames and --repeat must be >= 1")
    messages = build_messages(args.frames)
    results = [asyncio.run(measure(messages, timeout_s=args.timeout)) for _ in range(args.repeat)]
    rates = [r.frames_per_s for r in results]
    mean = sum(rates) / len(rates)
    last = results[-1].stats
    print("companion.bench.speed.can_speed: python-can virtual bus -> Notifier ->")
    print("    AsyncBufferedReader -> DroneCAN decoder -> EscReading/Setpoint queues (drop oldest)")
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"machine   {cpu_model()}, {os.cpu_count()} cores, load average {load}")
    print(f"          {platform.platform()}")
    print(f"versions  Python {platform.python_version()}, python-can {can.__version__}")
    print(f"command   {' '.join(['python -m companion.bench.speed.can_speed', *sys.argv[1:]])}")
    print(
        f"stream    {args.frames:,} frames: 8 ESCs esc.Status, RawCommand, NodeStatus "
        f"({last.readings:,} readings, {last.setpoints:,} set-points per run)"
    )
    for i, r in enumerate(results):
        print(
            f"run {i + 1}     {r.frames_per_s:,.0f} frames/s ({r.elapsed_s:.2f} s; the sender "
            f"alone {r.frames / r.send_s:,.0f} frames/s); dropped {r.stats.dropped_readings}, "
            f"rejected {sum(r.stats.rejections.values())}"
        )
    ok = mean >= REQUIRED_FRAMES_PER_S and not any(r.stats.rejections for r in results)
    print(
        f"verdict   {'ok' if ok else 'TOO SLOW or rejections'}: {mean:,.0f} frames/s mean of "
        f"{len(results)}, required {REQUIRED_FRAMES_PER_S:,}; {mean / BUS_FRAMES_PER_S:.1f}x a "
        f"saturated 1 Mbit/s bus (~{BUS_FRAMES_PER_S:,} frames/s)"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
