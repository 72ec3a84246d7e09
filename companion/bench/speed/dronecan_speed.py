"""Speed of the DroneCAN decoder on pre-built frames.

``python -m companion.bench.speed.dronecan_speed``.

The stream is what the companion sees on a quadcopter's bus, and more: ``--escs`` ESC nodes
sending ``esc.Status`` (3 frames) at 100 Hz, the flight controller's ``esc.RawCommand`` for
four motors (1 frame) at 100 Hz and every node's ``NodeStatus`` at 1 Hz, interleaved frame by
frame across nodes. The frames are built first; only :meth:`Decoder.feed` is timed (and,
separately, the python-can path through :func:`feed_message` on pre-built ``can.Message``
objects). Requirement: at least 50,000 frames/s in pure Python.

The C rows time the compiled telemetry decoder (:class:`~companion.io.dronecan.c_decoder.
CTelemetryDecoder`: reassembly, checks, the ESC map, the source checks, engine input records
out) on the same stream as ``FRAME_DTYPE`` records: the whole stream in one call (the C loop
alone), and in bursts of ``--burst`` frames (a live intake hands over what one read returned);
beside it the Python path that does the same work, :class:`TelemetryDecoder` on pre-built
``can.Message`` objects. Both must give the same counts.
"""

from __future__ import annotations

import argparse
import platform
import random
import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.io.dronecan import (
    Decoder,
    EscStatus,
    Frame,
    NodeStatus,
    RawCommand,
    encode_esc_status,
    encode_node_status,
    encode_raw_command,
    feed_message,
    frame_to_message,
)
from companion.io.dronecan.c_decoder import CTelemetryDecoder
from companion.io.dronecan.can_bus import TelemetryDecoder
from companion.io.dronecan.frame_array import frames_from_messages
from companion.util.hostinfo import cpu_model

if TYPE_CHECKING:
    import can

#: A bus of 1 Mbit/s carries at most about 8,000 frames/s of this size: the decoder's rate over
#: that is its headroom.
BUS_FRAMES_PER_S = 8000
REQUIRED_FRAMES_PER_S = 50_000


def build_stream(seconds: float, escs: int, seed: int = 0) -> list[tuple[int, bytes, float]]:
    """Frames ``(can_id, data, t)`` of ``seconds`` of traffic, in bus order."""
    rng = random.Random(seed)
    frames: list[tuple[int, bytes, float]] = []
    fc_node = 1
    for step in range(round(seconds * 100)):
        t = step * 0.01
        tid = step & 0x1F
        per_node = [
            encode_raw_command(
                RawCommand(tuple(rng.randrange(0, 8192) for _ in range(4))),
                node_id=fc_node,
                transfer_id=tid,
            )
        ]
        for esc in range(escs):
            status = EscStatus(
                error_count=step // 1000,
                voltage=rng.uniform(14.0, 16.8),
                current=rng.uniform(0.5, 30.0),
                temperature_k=rng.uniform(300.0, 340.0),
                rpm=rng.randrange(1000, 12000),
                power_rating_pct=rng.randrange(0, 100),
                esc_index=esc,
            )
            per_node.append(encode_esc_status(status, node_id=10 + esc, transfer_id=tid))
        if step % 100 == 0:
            for node in [fc_node, *range(10, 10 + escs)]:
                status_msg = NodeStatus(uptime_sec=step // 100, health=0, mode=0)
                per_node.append(encode_node_status(status_msg, node_id=node, transfer_id=tid))
        # Interleave the nodes' frames as arbitration would: each node's frames stay in order.
        # A frame of this size takes about 130 us on a 1 Mbit/s bus.
        queues = [list(fr) for fr in per_node]
        k = 0
        while queues:
            queue = queues[rng.randrange(len(queues))]
            frame = queue.pop(0)
            frames.append((frame.can_id, frame.data, t + 1.3e-4 * k))
            k += 1
            if not queue:
                queues.remove(queue)
    return frames


def build_garbage(n: int, seed: int = 1) -> list[tuple[int, bytes, float]]:
    """``n`` random frames of the three known types from the same nodes: the rejection path
    (a babbling node must not be able to starve the decoder)."""
    rng = random.Random(seed)
    types = (1030, 1034, 341)
    return [
        (
            (rng.randrange(32) << 24) | (rng.choice(types) << 8) | rng.choice((1, *range(10, 18))),
            rng.randbytes(rng.randint(1, 8)),
            1e-4 * i,
        )
        for i in range(n)
    ]


def _time_feed(frames: Sequence[tuple[int, bytes, float]]) -> tuple[float, Decoder]:
    decoder = Decoder()
    feed = decoder.feed
    start = time.perf_counter()
    for can_id, data, t in frames:
        feed(can_id, data, t=t)
    return time.perf_counter() - start, decoder


def _time_messages(messages: Sequence[can.Message]) -> float:
    decoder = Decoder()
    start = time.perf_counter()
    for msg in messages:
        feed_message(decoder, msg)
    return time.perf_counter() - start


def _time_c(records: NDArray[np.void], burst: int) -> tuple[float, CTelemetryDecoder]:
    decoder = CTelemetryDecoder()
    times = records["t"].copy()
    start = time.perf_counter()
    for lo in range(0, len(records), burst):
        decoder.feed(records[lo : lo + burst], times[lo : lo + burst])
    return time.perf_counter() - start, decoder


def _c_rows(
    frames: Sequence[tuple[int, bytes, float]], repeat: int, burst: int, label: str
) -> tuple[float, float]:
    """Print the C decoder's rows (and the Python telemetry decoder's beside them); the C
    rate of the whole stream in one call and in bursts (frames/s, means)."""
    messages = [frame_to_message(Frame(c, d), timestamp=t) for c, d, t in frames]
    records = frames_from_messages(messages)
    one = [_time_c(records, len(records)) for _ in range(repeat)]
    bursts = [_time_c(records, burst) for _ in range(repeat)]
    py = TelemetryDecoder()
    start = time.perf_counter()
    for msg in messages:
        py.feed(msg, msg.timestamp)
    py_s = time.perf_counter() - start
    same = one[-1][1].stats() == py.stats() == bursts[-1][1].stats()
    n = len(frames)
    one_mean = sum(e for e, _ in one) / repeat
    burst_mean = sum(e for e, _ in bursts) / repeat
    print(
        f"{label:<9} {n / one_mean:,.0f} frames/s mean in one call ({1e9 * one_mean / n:.0f} "
        f"ns/frame); {n / burst_mean:,.0f} in bursts of {burst} ({1e9 * burst_mean / n:.0f} "
        f"ns/frame); Python TelemetryDecoder {n / py_s:,.0f} frames/s "
        f"({1e6 * py_s / n:.2f} us/frame): C {py_s / burst_mean:.0f}x; "
        f"counts {'the same' if same else 'DIFFER'}"
    )
    return (n / one_mean, n / burst_mean) if same else (0.0, 0.0)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print the table; exit status 1 below the required rate."""
    parser = argparse.ArgumentParser(prog="python -m companion.bench.speed.dronecan_speed")
    parser.add_argument("--seconds", type=float, default=30.0, help="seconds of bus traffic")
    parser.add_argument("--escs", type=int, default=8, help="ESC nodes on the bus")
    parser.add_argument("--repeat", type=int, default=5, help="timed repetitions")
    parser.add_argument("--no-python-can", action="store_true", help="skip the can.Message path")
    parser.add_argument("--burst", type=int, default=32, help="frames per call of the C rows")
    args = parser.parse_args(argv)

    frames = build_stream(args.seconds, args.escs)
    times = []
    decoder = Decoder()
    for _ in range(args.repeat):
        elapsed, decoder = _time_feed(frames)
        times.append(elapsed)
    best, mean = min(times), sum(times) / len(times)
    transfers = decoder.accepted
    print("companion.io.dronecan decoder speed (Decoder.feed on pre-built frames)")
    print(f"machine   {cpu_model()}, {platform.platform()}, Python {platform.python_version()}")
    print(
        f"command   {' '.join(['python -m companion.bench.speed.dronecan_speed', *sys.argv[1:]])}"
    )
    print(
        f"stream    {len(frames):,} frames, {transfers:,} transfers: {args.escs} ESCs esc.Status "
        f"100 Hz, RawCommand 100 Hz, NodeStatus 1 Hz ({args.seconds:g} s of bus)"
    )
    print(f"checks    rejections {sum(decoder.rejections.values())} (must be 0)")
    rate_best, rate_mean = len(frames) / best, len(frames) / mean
    print(
        f"feed      {rate_mean:,.0f} frames/s mean, {rate_best:,.0f} best of {args.repeat}; "
        f"{1e6 * mean / len(frames):.2f} us/frame; {transfers / mean:,.0f} transfers/s"
    )
    if not args.no_python_can:
        import can  # noqa: PLC0415 (the optional python-can row)

        messages = [frame_to_message(Frame(c, d), timestamp=t) for c, d, t in frames]
        msg_times = [_time_messages(messages) for _ in range(args.repeat)]
        msg_mean = sum(msg_times) / len(msg_times)
        print(
            f"can.Msg   {len(frames) / msg_mean:,.0f} frames/s mean through feed_message "
            f"(python-can {can.__version__})"
        )
    garbage = build_garbage(len(frames))
    garbage_times = []
    for _ in range(args.repeat):
        elapsed, garbage_decoder = _time_feed(garbage)
        garbage_times.append(elapsed)
    garbage_mean = sum(garbage_times) / len(garbage_times)
    print(
        f"garbage   {len(garbage) / garbage_mean:,.0f} frames/s mean on {len(garbage):,} random "
        f"frames of the known types ({garbage_decoder.accepted} accepted, "
        f"{sum(garbage_decoder.rejections.values()):,} rejections)"
    )
    c_one, _ = _c_rows(frames, args.repeat, max(1, args.burst), "C feed")
    _c_rows(garbage, args.repeat, max(1, args.burst), "C garbage")
    ok = rate_mean >= REQUIRED_FRAMES_PER_S and not decoder.rejections and c_one > 0
    print(
        f"verdict   {'ok' if ok else 'TOO SLOW or rejections'}: required "
        f"{REQUIRED_FRAMES_PER_S:,} frames/s; {rate_mean / BUS_FRAMES_PER_S:.0f}x a full "
        f"1 Mbit/s bus (~{BUS_FRAMES_PER_S:,} frames/s)"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
