"""The C telemetry decoder (cext/cmp_dronecan.c, companion.io.dronecan.c_decoder) against the
Python path (TelemetryDecoder, Decoder, EscSources), record for record and count for count: the
fuzz corpus and strategies of test_dronecan_fuzz, the vectors and rejection cases of
test_dronecan_codec, every float16 bit pattern, and scenario streams (4 ESCs at 100 Hz with
RawCommand and lost, duplicated and reordered frames, stale transfer ids, two nodes on one ESC
index, two devices on one node id, expected nodes, a node change after silence, timeouts,
frames of every kind DroneCAN refuses)."""

from __future__ import annotations

import math
import random
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from test_dronecan_codec import (
    CMD_FRAMES,
    ESC_FRAMES,
    VECTOR_FRAMES,
    VECTOR_PAYLOAD,
    flip,
    frames_of,
    status,
)
from test_dronecan_fuzz import commands, frames_st, known_ids, mutate, statuses, valid_traffic

from companion import _rnn
from companion.detect import engine
from companion.io.dronecan import (
    ESC_STATUS_ID,
    ESC_STATUS_SIGNATURE,
    NODE_STATUS_ID,
    NODE_STATUS_SIGNATURE,
    RAW_COMMAND_ID,
    RAW_COMMAND_SIGNATURE,
    Decoder,
    DroneCanError,
    EscStatus,
    Frame,
    NodeStatus,
    RawCommand,
    crc16,
    encode_esc_status,
    encode_node_status,
    encode_raw_command,
    esc_status_payload,
    message_id,
    signature_crc,
    transfer_frames,
)
from companion.io.dronecan.c_decoder import INPUT_DTYPE, CTelemetryDecoder
from companion.io.dronecan.can_bus import TelemetryDecoder
from companion.io.dronecan.frame_array import FRAME_DTYPE, frames_from_messages
from companion.kinds import CONFLICTING_SOURCES, NODE_CHANGED
from companion.telemetry import EscReading

NAN = math.nan
SOURCE_FLAG: dict[str, int] = {
    "": 0,
    CONFLICTING_SOURCES: _rnn.INF_CONFLICT,
    NODE_CHANGED: _rnn.INF_NODE_CHANGED,
}


@dataclass(frozen=True)
class Fed:
    """One frame as fed: the reader's monotonic time ``t`` and the frame's own fields."""

    can_id: int
    data: bytes
    t: float
    extended: bool = True
    error: bool = False
    remote: bool = False
    dlc: int | None = None
    fd: bool = False


def message(f: Fed, stamp: float) -> can.Message:
    return can.Message(
        timestamp=stamp,
        arbitration_id=f.can_id,
        is_extended_id=f.extended,
        is_error_frame=f.error,
        is_remote_frame=f.remote,
        dlc=f.dlc,
        data=f.data,
        is_fd=f.fd,
        check=False,
    )


def python_path(
    fed: Sequence[Fed], stamps: Sequence[float], **kw: Any
) -> tuple[NDArray[np.void], NDArray[np.float64], NDArray[np.int32], TelemetryDecoder]:
    """The Python reader's records as the engine's inputs (what Pipeline.push and
    push_setpoint hand it), their source stamps and power ratings."""
    timeout, size = kw.pop("transfer_timeout_s", 0.1), kw.pop("max_transfer_bytes", 64)
    dec = TelemetryDecoder(
        decoder=Decoder(transfer_timeout_s=timeout, max_transfer_bytes=size), **kw
    )
    rows: list[tuple[Any, ...]] = []
    source_t: list[float] = []
    power: list[int] = []
    for f, stamp in zip(fed, stamps, strict=True):
        out = dec.feed(message(f, stamp), f.t)
        if isinstance(out, EscReading):
            flags = _rnn.INF_ERROR_COUNT | SOURCE_FLAG[out.source_check]
            rows.append(
                (
                    out.t,
                    NAN,
                    NAN,
                    out.rpm,
                    out.voltage,
                    out.current,
                    out.temperature,
                    out.error_count,
                    _rnn.IN_READING,
                    out.motor,
                    flags,
                    out.node,
                )
            )
            source_t.append(out.source_t)
            power.append(out.power_rating_pct)
        elif out is not None:
            for sp in out:
                rows.append(
                    (
                        sp.t,
                        sp.throttle,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        0.0,
                        0,
                        _rnn.IN_SETPOINT,
                        sp.motor,
                        0,
                        -1,
                    )
                )
                source_t.append(sp.source_t)
                power.append(-1)
    return (
        np.array(rows, INPUT_DTYPE),
        np.array(source_t, np.float64),
        np.array(power, np.int32),
        dec,
    )


def assert_same(
    fed: Sequence[Fed], *, bursts: int = 1, seed: int = 0, **kw: Any
) -> CTelemetryDecoder:
    """Both paths over ``fed`` (the C one in ``bursts`` random bursts): the same records, bit
    for bit, the same counts and words."""
    stamps = [1.7e9 + 1e-3 * k for k in range(len(fed))]
    ref, ref_source, ref_power, py = python_path(fed, stamps, **kw)
    frames = frames_from_messages([message(f, s) for f, s in zip(fed, stamps, strict=True)])
    times = np.array([f.t for f in fed], np.float64)
    c = CTelemetryDecoder(**kw)
    cuts = (
        sorted(random.Random(seed).sample(range(1, len(fed)), min(bursts - 1, len(fed) - 1)))
        if len(fed) > 1
        else []
    )
    parts = [
        c.feed_with_power(frames[a:b], times[a:b])
        for a, b in zip([0, *cuts], [*cuts, len(fed)], strict=True)
    ]
    got = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, INPUT_DTYPE)
    got_source = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0)
    got_power = np.concatenate([p[2] for p in parts]) if parts else np.zeros(0, np.int32)
    assert len(got) == len(ref), (len(got), len(ref))
    for name in INPUT_DTYPE.names or ():
        np.testing.assert_array_equal(got[name], ref[name], err_msg=name)
    assert got.tobytes() == ref.tobytes()  # bit for bit: -0.0, NaN, padding
    np.testing.assert_array_equal(got_source, ref_source)
    np.testing.assert_array_equal(got_power, ref_power)
    assert c.stats(3, 4) == py.stats(3, 4)
    assert c.nodes_seen == py.nodes_seen
    assert c.counts()["last_change"] == py.sources.last_change
    return c


def frames(fs: Sequence[Frame], t0: float = 0.0, dt: float = 1e-4, **kw: Any) -> list[Fed]:
    return [Fed(f.can_id, f.data, t0 + dt * i, **kw) for i, f in enumerate(fs)]


# --- the binding -----------------------------------------------------------------------------


def test_layouts_and_names_match_the_python() -> None:
    assert FRAME_DTYPE.itemsize == _rnn.CAN_FRAME_SIZE
    assert INPUT_DTYPE == engine.INPUT_DTYPE
    documented = [
        "error_frame",
        "remote_frame",
        "standard_id",
        "fd_frame",
        "bad_dlc",
        "bad_id",
        "service_frame",
        "anonymous",
        "unknown_type",
        "wrong_toggle",
        "short_frame",
        "duplicate",
        "stale",
        "incomplete",
        "missing_start",
        "out_of_order",
        "id_mismatch",
        "oversize",
        "timeout",
        "bad_crc",
        "bad_payload",
        "nonfinite",
    ]
    assert list(_rnn.DC_REASON_NAMES) == documented


def test_bad_buffers_and_arguments_are_clear_errors() -> None:
    t = _rnn.Telemetry()
    fr = np.zeros(2, FRAME_DTYPE)
    out, src, pw = np.zeros(40, INPUT_DTYPE), np.zeros(40), np.zeros(40, np.int32)
    with pytest.raises(ValueError, match="frames must hold"):
        t.feed(np.zeros(2, np.float64), np.zeros(2), out, src, pw)
    with pytest.raises(ValueError, match="2 frames need as many times"):
        t.feed(fr, np.zeros(3), out, src, pw)
    with pytest.raises(ValueError, match="times must hold float64"):
        t.feed(fr, np.zeros(2, np.float32), out, src, pw)
    with pytest.raises(ValueError, match="must hold as many"):
        t.feed(fr, np.zeros(2), out, np.zeros(39), pw)
    with pytest.raises(ValueError, match="power_out must hold int32"):
        t.feed(fr, np.zeros(2), out, src, np.zeros(40, np.int64))
    ro = np.zeros(40, INPUT_DTYPE)
    ro.flags.writeable = False
    with pytest.raises(TypeError, match="writable"):
        t.feed(fr, np.zeros(2), ro, src, pw)
    with pytest.raises(TypeError, match="feed"):
        t.feed(fr, np.zeros(2))  # type: ignore[call-arg]
    assert t.counts()["frames"] == 0  # nothing taken by a refused call
    for kw in (
        {"transfer_timeout_s": 0.0},
        {"transfer_timeout_s": math.inf},
        {"max_transfer_bytes": 0},
        {"node_change_s": 0.0},
        {"n_motors": -1},
        {"esc_to_motor": {0: -2}},
        {"esc_nodes": {1: -5}},
        {"command_node": -3},
    ):
        with pytest.raises(DroneCanError):
            CTelemetryDecoder(**kw)
    with pytest.raises(DroneCanError, match="FRAME_DTYPE"):
        CTelemetryDecoder().feed(np.zeros(3, np.float64), np.zeros(3))
    with pytest.raises(DroneCanError, match="as many times"):
        CTelemetryDecoder().feed(fr, np.zeros(5))


def test_feed_stops_before_the_outputs_run_short() -> None:
    cmd = encode_raw_command(RawCommand((100, 200, 300, 400)), node_id=1, transfer_id=0)
    fed = [
        Fed(cmd[0].can_id, bytes(cmd[0].data[:-1]) + bytes(((0xC0 | k % 32),)), 0.01 * k)
        for k in range(10)
    ]
    fr = frames_from_messages([message(f, 0.0) for f in fed])
    t = _rnn.Telemetry()
    cap = _rnn.TELEM_MAX_OUT + 6
    out, src, pw = np.zeros(cap, INPUT_DTYPE), np.zeros(cap), np.zeros(cap, np.int32)
    n_out, taken = t.feed(fr, np.array([f.t for f in fed]), out, src, pw)
    assert (n_out, taken) == (8, 2)  # 8 set-points; 18 slots left < 20: stop
    assert t.counts()["frames"] == 2
    assert list(out["motor"][:8]) == [0, 1, 2, 3] * 2
    # The wrapper grows its buffers and takes everything.
    assert len(assert_same(fed).counts()["rejections"]) == 0


# --- the codec's vectors and rejection cases ------------------------------------------------


def test_notes_vector_and_every_float16() -> None:
    vec = transfer_frames(
        VECTOR_PAYLOAD,
        type_id=ESC_STATUS_ID,
        signature=ESC_STATUS_SIGNATURE,
        node_id=1,
        transfer_id=5,
        priority=16,
    )
    assert [f.data for f in vec] == VECTOR_FRAMES
    c = assert_same(frames(vec))
    assert c.stats().readings == 1
    # Every float16 bit pattern as voltage, current and temperature (subnormals, -0, inf, NaN).
    fed: list[Fed] = []
    base = bytearray(esc_status_payload(status(esc_index=1)))
    for bits in range(1 << 16):
        payload = bytearray(base)
        payload[4 + 2 * (bits % 3) : 6 + 2 * (bits % 3)] = bits.to_bytes(2, "little")
        fs = transfer_frames(
            bytes(payload),
            type_id=ESC_STATUS_ID,
            signature=ESC_STATUS_SIGNATURE,
            node_id=10,
            transfer_id=bits % 32,
            priority=16,
        )
        fed += frames(fs, t0=0.01 * bits)
    c = assert_same(fed, bursts=7)
    assert c.stats().readings == 1 << 16
    assert c.stats().rejections["nonfinite"] > 0


def codec_cases() -> dict[str, tuple[list[Fed], dict[str, Any]]]:
    esc = [(f.can_id, f.data) for f in ESC_FRAMES]
    cmd = [(f.can_id, f.data) for f in CMD_FRAMES]

    def seq(items: Sequence[tuple[int, bytes]], **kw: Any) -> list[Fed]:
        return [Fed(c, d, 1e-4 * i, **kw) for i, (c, d) in enumerate(items)]

    bad_crc = list(esc)
    bad_crc[1] = (esc[1][0], flip(esc[1][1], 3))
    short = list(esc)
    short[1] = (esc[1][0], esc[1][1][:5] + esc[1][1][-1:])
    good = esc_status_payload(status())
    crc = crc16(bytes(6), signature_crc(RAW_COMMAND_SIGNATURE))
    forged_ids = [f[0] for f in frames_of(bytes(9), RAW_COMMAND_ID, RAW_COMMAND_SIGNATURE)]
    forged = [
        (forged_ids[0], bytes((crc & 0xFF, crc >> 8)) + bytes(5) + b"\x81"),
        (forged_ids[1], bytes(1) + b"\x61"),
    ]
    never_ending = [esc[0]] + [
        (esc[1][0], esc[1][1][:7] + bytes((esc[1][1][7] ^ (0x20 * (i % 2)),))) for i in range(12)
    ]
    a = [(f.can_id, f.data) for f in encode_esc_status(status(rpm=1), node_id=10, transfer_id=7)]
    b = [(f.can_id, f.data) for f in encode_esc_status(status(rpm=2), node_id=10, transfer_id=8)]
    moved = esc[1][0] ^ (1 << 24)
    other = [(f.can_id, f.data) for f in encode_esc_status(status(), node_id=10, transfer_id=4)]
    cases: dict[str, tuple[list[Fed], dict[str, Any]]] = {
        "bad_crc": (seq(bad_crc), {}),
        "lost_middle": (seq([esc[0], esc[2]]), {}),
        "lost_first": (seq([esc[1], esc[2]]), {}),
        "toggle": (seq([(cmd[0][0], flip(cmd[0][1], 7, 0x20))]), {}),
        "reordered": (seq([esc[0], esc[2], esc[1]]), {}),
        "out_of_order": (seq([esc[0], other[1]]), {}),
        "id_mismatch": (seq([esc[0], (moved, esc[1][1])]), {}),
        "duplicated": (seq([esc[0], esc[0], esc[1], esc[1], esc[2], esc[2]]), {}),
        "stale_delayed": (seq([a[0], a[1], a[2], b[0], a[0], b[1], b[2]]), {}),
        "error": (seq(cmd, error=True), {}),
        "remote": (seq(cmd, remote=True), {}),
        "standard": (seq(cmd, extended=False), {}),
        "dlc7": (seq(cmd, dlc=7), {}),
        "fd": (seq(cmd, fd=True), {}),
        "lengths": (seq([(cmd[0][0], b""), (cmd[0][0], bytes(9))]), {}),
        "bad_ids": (
            seq(
                [
                    (1 << 29, cmd[0][1]),
                    (-1, cmd[0][1]),
                    ((1 << 32) | cmd[0][0], cmd[0][1]),
                    (cmd[0][0] | 0x80, cmd[0][1]),
                    (cmd[0][0] & ~0x7F, cmd[0][1]),
                    (message_id(priority=8, type_id=1031, node_id=1), cmd[0][1]),
                ]
            ),
            {},
        ),
        "short_frame": (seq(short), {}),
        "oversize_10": (seq(esc), {"max_transfer_bytes": 10}),
        "never_ending": (seq(never_ending), {}),
        "payload_13": (seq(frames_of(good[:13], ESC_STATUS_ID, ESC_STATUS_SIGNATURE)), {}),
        "payload_15": (seq(frames_of(good + b"\0", ESC_STATUS_ID, ESC_STATUS_SIGNATURE)), {}),
        "padding": (seq(frames_of(flip(good, 13, 1), ESC_STATUS_ID, ESC_STATUS_SIGNATURE)), {}),
        "cmd_3": (seq(frames_of(b"\0\0\0", RAW_COMMAND_ID, RAW_COMMAND_SIGNATURE)), {}),
        "cmd_pad": (seq(frames_of(b"\0\x01", RAW_COMMAND_ID, RAW_COMMAND_SIGNATURE)), {}),
        "node_6": (seq(frames_of(bytes(6), NODE_STATUS_ID, NODE_STATUS_SIGNATURE)), {}),
        "forged_short": (seq(forged), {}),
        "long_payload": (
            seq(frames_of(bytes(60), RAW_COMMAND_ID, RAW_COMMAND_SIGNATURE)),
            {"max_transfer_bytes": 1000},
        ),
        "empty_cmd": (seq([(cmd[0][0], b"\xc0")]), {}),
    }
    return cases


@pytest.mark.parametrize("case", sorted(codec_cases()))
def test_codec_rejection_cases(case: str) -> None:
    fed, kw = codec_cases()[case]
    assert_same(fed, **kw)


def test_timeout_lazily_by_sweep_and_by_expire() -> None:
    esc = frames(ESC_FRAMES)
    lazy = [esc[0], Fed(esc[1].can_id, esc[1].data, 0.01), Fed(esc[2].can_id, esc[2].data, 0.2)]
    assert assert_same(lazy, transfer_timeout_s=0.05).stats().rejections == {
        "timeout": 1,
        "missing_start": 1,
    }
    swept = [esc[0]] + [
        Fed(f.can_id, f.data, 0.3 + i)
        for i, f in enumerate(encode_raw_command(RawCommand((1,)), node_id=1, transfer_id=0))
    ]
    assert assert_same(swept, transfer_timeout_s=0.05).stats().rejections == {"timeout": 1}
    py, c = Decoder(), CTelemetryDecoder()
    for f in esc[:2]:
        py.feed(f.can_id, f.data, t=f.t)
    c.feed(frames_from_messages([message(f, 0.0) for f in esc[:2]]), [f.t for f in esc[:2]])
    for t in (0.05, 0.2):
        py.expire(t)
        c.expire(t)
        assert c.stats().rejections == dict(py.rejections)
    assert c.stats().rejections == {"timeout": 1}


# --- scenario streams -------------------------------------------------------------------------


def quad_stream(
    rng: random.Random,
    seconds: float,
    *,
    nodes: Sequence[int] = (10, 11, 12, 13),
    index: Sequence[int] = (0, 1, 2, 3),
    t0: float = 0.0,
    tid0: int = 0,
    loss: float = 0.0,
    dup: float = 0.0,
    swap: float = 0.0,
) -> list[Fed]:
    """4 ESCs' esc.Status and the flight controller's RawCommand at 100 Hz, NodeStatus at 1 Hz,
    interleaved, transfer ids from ``tid0``; frames lost, duplicated or swapped with the next
    at the given rates."""
    out: list[Fed] = []
    for step in range(round(seconds * 100)):
        t = t0 + 0.01 * step
        per: list[list[Frame]] = [
            encode_raw_command(
                RawCommand(tuple(rng.randrange(-50, 8192) for _ in range(4))),
                node_id=1,
                transfer_id=tid0 + step,
            )
        ]
        for node, esc in zip(nodes, index, strict=True):
            msg = EscStatus(
                step // 10,
                rng.uniform(14, 17),
                rng.uniform(-1, 40),
                rng.uniform(290, 350),
                rng.randrange(-100, 12000),
                rng.randrange(128),
                esc,
            )
            per.append(encode_esc_status(msg, node_id=node, transfer_id=tid0 + step))
        if step % 100 == 0:
            per += [
                encode_node_status(
                    NodeStatus(step // 100, 0, 0), node_id=n, transfer_id=step // 100
                )
                for n in (1, *nodes)
            ]
        k = 0
        while per:
            q = rng.choice(per)
            f = q.pop(0)
            if not q:
                per.remove(q)
            r = rng.random()
            fed = Fed(f.can_id, f.data, t + 1.3e-4 * k)
            k += 1
            if r < loss:
                continue
            out.append(fed)
            if r < loss + dup:
                out.append(fed)
            elif r < loss + dup + swap and len(out) >= 2:
                out[-1], out[-2] = out[-2], out[-1]
    return out


QUAD: dict[str, Any] = {"esc_to_motor": {0: 0, 1: 1, 2: 2, 3: 3}, "n_motors": 4, "command_node": 1}


def test_four_escs_at_100_hz_clean_and_damaged() -> None:
    clean = assert_same(quad_stream(random.Random(1), 3.0), bursts=13, **QUAD)
    s = clean.stats()
    assert (s.readings, s.setpoints, s.rejections) == (1200, 1200, {})
    assert clean.nodes_seen == {1, 10, 11, 12, 13}
    damaged = quad_stream(random.Random(2), 5.0, loss=0.02, dup=0.02, swap=0.02)
    s = assert_same(damaged, bursts=29, **QUAD).stats()
    assert {"wrong_toggle", "duplicate", "missing_start"} <= set(s.rejections)
    # a map that leaves ESC 3 out and swaps two motors; all commands kept; any commander
    assert_same(damaged, esc_to_motor={0: 1, 1: 0, 2: 2}, n_motors=None, seed=3, bursts=5)
    assert_same(damaged, n_motors=2, command_node=7)  # every RawCommand foreign


def test_stale_transfer_id() -> None:
    new = encode_raw_command(RawCommand((5,)), node_id=1, transfer_id=10)
    old = encode_raw_command(RawCommand((4,)), node_id=1, transfer_id=9)
    st_new = encode_esc_status(status(esc_index=0), node_id=10, transfer_id=10)
    st_old = encode_esc_status(status(esc_index=0, rpm=1), node_id=10, transfer_id=9)
    fed = frames([*new, *old, *st_new, *st_old, *st_new], dt=0.002)
    s = assert_same(fed).stats()
    # the refused first frames' continuations find no transfer: missing_start
    assert s.rejections == {"stale": 2, "duplicate": 1, "missing_start": 4}


def test_two_nodes_on_one_esc_index_then_one_alone() -> None:
    a = quad_stream(random.Random(4), 2.0, nodes=(10, 11, 12, 13), index=(0, 1, 2, 3))
    b = quad_stream(random.Random(5), 2.0, nodes=(20, 21, 22, 23), index=(0, 5, 6, 7), t0=0.004)
    mixed = sorted(a + [f for f in b if f.can_id & 0x7F == 20], key=lambda f: f.t)
    # node 20 silent: node 10 alone again (the transfer ids go on)
    later = quad_stream(random.Random(6), 4.0, t0=2.0, tid0=200)
    c = assert_same(mixed + later, bursts=9, **QUAD, node_change_s=1.0)
    s = c.stats()
    assert s.conflicting_readings > 0
    assert s.last_conflict == "nodes 10, 20 report ESC 0"


def test_two_devices_sharing_a_node_id() -> None:
    rng = random.Random(7)
    fed: list[Fed] = []
    for step in range(300):  # two ESCs on node 10, their transfer ids 20 apart
        t = 0.01 * step
        for k, (tid, esc) in enumerate(((step, 0), (step + 20, 1))):
            msg = status(esc_index=esc, rpm=rng.randrange(5000))
            fed += frames(encode_esc_status(msg, node_id=10, transfer_id=tid), t0=t + 0.003 * k)
    c = assert_same(fed, esc_to_motor={0: 0, 1: 1}, node_change_s=0.5, bursts=4)
    assert c.stats().last_conflict == "two devices with node id 10 report ESC 0"


def test_expected_nodes_and_a_node_change_after_silence() -> None:
    fed = quad_stream(random.Random(8), 1.0)
    fed += quad_stream(random.Random(9), 1.0, nodes=(10, 11, 14, 13), t0=4.5)  # ESC 2: node 14
    exp = assert_same(fed, **QUAD, esc_nodes={0: 10, 1: 11, 2: 12, 3: 13, 40: 3})
    assert exp.stats().last_conflict == "node 14 reports ESC 2, expected node 12"
    assert exp.stats().node_changes == 0
    learn = assert_same(fed, **QUAD, esc_nodes={0: 10})
    assert learn.stats().node_changes == 1
    assert learn.counts()["last_change"] == "ESC 2: node 14 in place of node 12"
    assert_same(fed, **QUAD, node_change_s=10.0)  # not silent long enough: a conflict


def test_frames_dronecan_refuses_and_odd_stamps() -> None:
    cmd = CMD_FRAMES[0]
    rng = random.Random(10)
    fed = quad_stream(rng, 0.5)
    odd: list[Fed] = []
    for k in range(400):
        t = 0.5 + 1e-3 * k
        which = rng.randrange(9)
        data = bytes(rng.randbytes(rng.randrange(0, 12)))
        odd.append(
            [
                Fed(cmd.can_id, cmd.data, t, error=True),
                Fed(cmd.can_id, cmd.data, t, remote=True),
                Fed(cmd.can_id & 0x7FF, cmd.data, t, extended=False),
                Fed(cmd.can_id, cmd.data, t, fd=True),
                Fed((1 << 29) + k, cmd.data, t),
                Fed(cmd.can_id, data, t, dlc=rng.choice((None, -1, 0, 8, 15, 300))),
                Fed(cmd.can_id, cmd.data, rng.choice((NAN, math.inf, -math.inf, -5.0))),
                Fed(rng.randrange(1 << 29), data or b"\x00", t),
                Fed((1 << 40) | cmd.can_id, cmd.data, t),
            ][which]
        )
    assert_same(fed + odd + quad_stream(rng, 0.5, t0=1.0), **QUAD, bursts=6)


# --- the fuzz corpus --------------------------------------------------------------------------

fed_st = st.builds(
    Fed,
    known_ids,
    st.binary(min_size=0, max_size=12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.one_of(st.none(), st.integers(-2, 16)),
    st.booleans(),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(fed_st, frames_st.map(lambda x: Fed(*x))), max_size=60))
def test_arbitrary_frames_alike(fed: list[Fed]) -> None:
    assert_same(fed, esc_to_motor={0: 0, 1: 1, 5: 2}, command_node=None)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(known_ids, st.binary(min_size=1, max_size=8)), max_size=80))
def test_random_frames_of_known_types_alike(items: list[tuple[int, bytes]]) -> None:
    fed = [Fed(c, d, 0.001 * i) for i, (c, d) in enumerate(items)]
    assert_same(fed, transfer_timeout_s=0.05, max_transfer_bytes=16, node_change_s=0.02)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(statuses, min_size=1, max_size=20),
    st.lists(commands, max_size=10),
    st.randoms(use_true_random=False),
)
def test_valid_traffic_alike(
    msgs: list[EscStatus], cmds: list[RawCommand], rng: random.Random
) -> None:
    queues = [
        frames(encode_esc_status(m, node_id=10 + i % 3, transfer_id=i), t0=0.01 * i)
        for i, m in enumerate(msgs)
    ]
    queues += [
        frames(encode_raw_command(m, node_id=1, transfer_id=i), t0=0.01 * i)
        for i, m in enumerate(cmds)
    ]
    fed = sorted((f for q in queues for f in q), key=lambda f: (f.t, rng.random()))
    assert_same(fed, n_motors=rng.choice((None, 0, 3, 20)), command_node=rng.choice((None, 1)))


def test_mutation_run_alike() -> None:
    """The fuzz module's seeded run: more than 100,000 mutated frames of ten nodes."""
    rng = random.Random(20261214)
    traffic = valid_traffic(rng, steps=4200)
    mutated = mutate(rng, traffic.frames, rate=0.08, stats=Counter())
    fed = [Fed(c, d, t, ext, err, rem, dlc) for c, d, t, ext, err, rem, dlc in mutated]
    assert len(fed) >= 100_000
    c = assert_same(
        fed,
        bursts=50,
        esc_to_motor={k: k for k in range(8)},
        n_motors=8,
        command_node=1,
        max_transfer_bytes=16,
    )
    s = c.stats()
    assert s.readings > 25_000
    assert len(s.rejections) >= 15
    # the same corpus with learnt nodes, a short change window and any commander
    assert_same(fed[:30_000], esc_nodes={k: 10 + k for k in range(4)}, node_change_s=0.05)
