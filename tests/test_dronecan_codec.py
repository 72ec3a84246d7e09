"""The DroneCAN codec: the NOTES test vector, bit-exact agreement with the ``dronecan`` package
in both directions (its message classes and its own serializer and framing are the reference;
never its node or drivers), every rejection reason, the record adapters and python-can's
``virtual`` bus (one process, no network)."""

from __future__ import annotations

import logging
import math
import random
import struct
from collections.abc import Iterable, Sequence
from types import SimpleNamespace
from typing import Any

import can
import dronecan  # the reference codec (no type hints: see the mypy override in pyproject)
import pytest
from dronecan import transport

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
    Transfer,
    crc16,
    encode_esc_status,
    encode_node_status,
    encode_raw_command,
    esc_reading,
    esc_status_payload,
    feed_message,
    float16_bits,
    frame_to_message,
    message_id,
    parse_esc_status,
    parse_raw_command,
    raw_command_payload,
    setpoints,
    signature_crc,
    transfer_frames,
)
from companion.io.dronecan import decoder as decoder_module
from companion.io.dronecan.messages import raw_command_count
from companion.telemetry import celsius_from_kelvin

DC_STATUS = dronecan.uavcan.equipment.esc.Status
DC_RAW = dronecan.uavcan.equipment.esc.RawCommand
DC_NODE = dronecan.uavcan.protocol.NodeStatus
N_RANDOM = 1000
NAN = float("nan")
INF = float("inf")

VECTOR_PAYLOAD = bytes.fromhex("070000004d4e0043b05c2efbd50c")
VECTOR_FRAMES = [bytes.fromhex(h) for h in ("ffcd070000004d85", "4e0043b05c2efb25", "d50c45")]


def feed_all(decoder: Decoder, frames: Iterable[Frame], t0: float = 0.0) -> list[Transfer]:
    """Feed frames 100 us apart; the transfers they complete."""
    out = []
    for i, frame in enumerate(frames):
        tr = decoder.feed(frame.can_id, frame.data, t=t0 + 1e-4 * i, extended=frame.extended)
        if tr is not None:
            out.append(tr)
    return out


def decode_one(frames: Sequence[Frame], decoder: Decoder | None = None) -> Transfer:
    decoder = decoder or Decoder()
    transfers = feed_all(decoder, frames)
    assert len(transfers) == 1, decoder.rejections
    return transfers[0]


def status(**overrides: Any) -> EscStatus:
    fields: dict[str, Any] = {"error_count": 3, "voltage": 15.5, "current": 4.25,
                              "temperature_k": 310.0, "rpm": 6000, "power_rating_pct": 40,
                              "esc_index": 2}  # fmt: skip
    fields.update(overrides)
    return EscStatus(**fields)


def random_float(rng: random.Random) -> float:
    """Floats that exercise float16: any magnitude, subnormals, exact values, rounding ties."""
    kind = rng.randrange(6)
    if kind == 0:
        return rng.uniform(-70000.0, 70000.0)  # beyond +-65504 saturates
    if kind == 1:
        return rng.uniform(-40.0, 400.0)
    if kind == 2:
        return float(rng.choice((-1, 1)) * 10.0 ** rng.uniform(-9, -4))  # subnormals, zero
    bits = rng.randrange(0x7C00) | (rng.randrange(2) << 15)  # a finite float16
    value: float = struct.unpack("<e", struct.pack("<H", bits))[0]
    if kind == 3:
        return value
    nxt: float = struct.unpack("<e", struct.pack("<H", min(bits + 1, 0xFBFF)))[0]
    return (value + nxt) / 2  # a tie, where libuavcan's rounding differs from IEEE's


def random_status_fields(rng: random.Random) -> dict[str, Any]:
    return {
        "error_count": rng.choice((rng.randrange(2**32), rng.randrange(-9, 0), 2**32 + 7)),
        "voltage": random_float(rng),
        "current": random_float(rng),
        "temperature": random_float(rng),
        "rpm": rng.randrange(-(2**18), 2**18),
        "power_rating_pct": rng.randrange(-3, 140),
        "esc_index": rng.randrange(-3, 40),
    }


def ours_from_dc_fields(fields: dict[str, Any]) -> EscStatus:
    f = dict(fields)
    return EscStatus(temperature_k=f.pop("temperature"), **f)


def dc_transfer(payload: Any, *, node: int, tid: int, priority: int) -> Any:
    return transport.Transfer(
        transfer_id=tid, source_node_id=node, payload=payload, transfer_priority=priority
    )


def dc_frames(tr: Any) -> list[Frame]:
    return [Frame(f.message_id, bytes(f.bytes)) for f in tr.to_frames()]


def dc_decode(frames: Sequence[Frame]) -> Any:
    """The dronecan package's own decode of our frames: its Transfer.from_frames."""
    tr = transport.Transfer()
    tr.from_frames([transport.Frame(f.can_id, f.data) for f in frames])
    return tr


# --- the NOTES test vector ----------------------------------------------------------------


def test_notes_test_vector_frames_exactly() -> None:
    frames = transfer_frames(
        VECTOR_PAYLOAD,
        type_id=ESC_STATUS_ID,
        signature=ESC_STATUS_SIGNATURE,
        node_id=1,
        transfer_id=5,
        priority=16,
    )
    assert [f.data for f in frames] == VECTOR_FRAMES
    msg = decode_one(frames).message
    assert isinstance(msg, EscStatus)
    assert msg == parse_esc_status(VECTOR_PAYLOAD)
    assert esc_status_payload(msg) == VECTOR_PAYLOAD
    # The values the dronecan package reads from the vector, and its frames of them.
    ref = DC_STATUS()
    ref._unpack(transport.bits_from_bytes(VECTOR_PAYLOAD))
    assert msg == EscStatus(ref.error_count, ref.voltage, ref.current, ref.temperature, ref.rpm,
                            ref.power_rating_pct, ref.esc_index)  # fmt: skip
    assert dc_frames(dc_transfer(ref, node=1, tid=5, priority=16)) == frames


def test_crc_and_signature_seeds_match_the_reference() -> None:
    assert crc16(b"123456789") == 0x29B1  # CRC-16-CCITT-FALSE check value
    assert signature_crc(ESC_STATUS_SIGNATURE) == DC_STATUS.base_crc
    assert signature_crc(RAW_COMMAND_SIGNATURE) == DC_RAW.base_crc
    assert signature_crc(NODE_STATUS_SIGNATURE) == DC_NODE.base_crc
    assert crc16(VECTOR_PAYLOAD, signature_crc(ESC_STATUS_SIGNATURE)) == 0xCDFF


def test_type_ids_and_signatures_match_the_reference() -> None:
    for cls, type_id, signature in (
        (DC_STATUS, ESC_STATUS_ID, ESC_STATUS_SIGNATURE),
        (DC_RAW, RAW_COMMAND_ID, RAW_COMMAND_SIGNATURE),
        (DC_NODE, NODE_STATUS_ID, NODE_STATUS_SIGNATURE),
    ):
        assert cls.default_dtid == type_id
        assert cls.get_data_type_signature() == signature


# --- cross-checks with the dronecan package, both directions --------------------------------


def test_esc_status_dronecan_to_ours_and_identical_encoding() -> None:
    rng = random.Random(1034)
    for i in range(N_RANDOM):
        fields = random_status_fields(rng)
        node, tid, prio = rng.randrange(1, 128), rng.randrange(32), rng.randrange(32)
        ref = DC_STATUS(**fields)
        ref_frames = dc_frames(dc_transfer(ref, node=node, tid=tid, priority=prio))
        tr = decode_one(ref_frames)
        expected = EscStatus(ref.error_count, ref.voltage, ref.current, ref.temperature,
                             ref.rpm, ref.power_rating_pct, ref.esc_index)  # fmt: skip
        assert tr.message == expected, (i, fields)
        assert (tr.source_node, tr.transfer_id, tr.priority, tr.type_id) == (node, tid, prio, 1034)
        assert tr.valid
        # Our encoder saturates and rounds exactly as dronecan does: the same frames.
        ours = encode_esc_status(ours_from_dc_fields(fields), node_id=node, transfer_id=tid,
                                 priority=prio)  # fmt: skip
        assert ours == ref_frames, (i, fields)


def test_esc_status_ours_to_dronecan() -> None:
    rng = random.Random(4301)
    for i in range(N_RANDOM):
        msg = ours_from_dc_fields(random_status_fields(rng))
        node, tid = rng.randrange(1, 128), rng.randrange(32)
        frames = encode_esc_status(msg, node_id=node, transfer_id=tid)
        ref = dc_decode(frames)
        got = ref.payload
        decoded = decode_one(frames).message
        assert (ref.source_node_id, ref.transfer_id, ref.transfer_priority) == (node, tid, 16)
        assert ref.data_type_id == ESC_STATUS_ID
        assert decoded == EscStatus(got.error_count, got.voltage, got.current, got.temperature,
                                    got.rpm, got.power_rating_pct, got.esc_index), i  # fmt: skip


def random_cmd(rng: random.Random) -> tuple[int, ...]:
    n = rng.choice((rng.randrange(21), 4, 8))
    return tuple(rng.randrange(-9000, 9000) for _ in range(n))  # some out of int14: saturate


def test_raw_command_dronecan_to_ours_and_identical_encoding() -> None:
    rng = random.Random(1030)
    sizes = set()
    for i in range(N_RANDOM):
        cmd = random_cmd(rng)
        node, tid, prio = rng.randrange(1, 128), rng.randrange(32), rng.randrange(32)
        ref_tr = dc_transfer(DC_RAW(cmd=list(cmd)), node=node, tid=tid, priority=prio)
        if not cmd:  # dronecan cannot frame an empty payload; ours sends a lone tail byte
            assert raw_command_payload(RawCommand(())) == b""
            continue
        ref_frames = dc_frames(ref_tr)
        sizes.add(len(ref_frames))
        tr = decode_one(ref_frames)
        assert tr.message == RawCommand(tuple(max(-8192, min(8191, c)) for c in cmd)), i
        assert (tr.source_node, tr.transfer_id, tr.priority, tr.type_id) == (node, tid, prio, 1030)
        ours = encode_raw_command(RawCommand(cmd), node_id=node, transfer_id=tid, priority=prio)
        assert ours == ref_frames, (i, cmd)
    assert sizes == {1, 2, 3, 4, 5, 6}  # 1 frame up to 4 commands, 6 frames for 20


def test_raw_command_ours_to_dronecan() -> None:
    rng = random.Random(3010)
    for i in range(N_RANDOM):
        cmd = random_cmd(rng) or (0,)
        node, tid = rng.randrange(1, 128), rng.randrange(32)
        frames = encode_raw_command(RawCommand(cmd), node_id=node, transfer_id=tid)
        ref = dc_decode(frames)
        assert (ref.source_node_id, ref.transfer_id, ref.transfer_priority) == (node, tid, 8)
        assert decode_one(frames).message == RawCommand(tuple(ref.payload.cmd)), i


def test_node_status_both_directions() -> None:
    rng = random.Random(341)
    for i in range(N_RANDOM):
        fields = {"uptime_sec": rng.randrange(-5, 2**32 + 5), "health": rng.randrange(5),
                  "mode": rng.randrange(9), "sub_mode": rng.randrange(9),
                  "vendor_specific_status_code": rng.randrange(2**16 + 3)}  # fmt: skip
        node, tid = rng.randrange(1, 128), rng.randrange(32)
        ref = DC_NODE(**fields)
        ref_frames = dc_frames(dc_transfer(ref, node=node, tid=tid, priority=24))
        ours = encode_node_status(NodeStatus(**fields), node_id=node, transfer_id=tid)
        assert ours == ref_frames, (i, fields)
        expected = NodeStatus(ref.uptime_sec, ref.health, ref.mode, ref.sub_mode,
                              ref.vendor_specific_status_code)  # fmt: skip
        assert decode_one(ours).message == expected
        back = dc_decode(ours).payload
        assert (back.uptime_sec, back.health, back.mode) == (ref.uptime_sec, ref.health, ref.mode)


def test_float16_bits_match_libuavcan_rounding() -> None:
    field = DC_STATUS()._fields["voltage"]  # a dronecan float16 value: its cast and conversion
    rng = random.Random(16)
    values = [random_float(rng) for _ in range(5000)]
    values += [0.0, -0.0, 65504.0, 65519.0, 65520.0, 1e9, -1e9, INF, -INF, 5.96e-8, 2.98e-8]
    for value in values:
        field.value = value
        assert float16_bits(value) == int(field._bits, 2), value
    assert float16_bits(NAN) == 0x7FFF
    assert float16_bits(INF) == 0x7BFF  # saturated: dronecan never sends an infinity


def test_float16_decode_matches_reference_for_every_bit_pattern() -> None:
    for bits in range(0x10000):
        ours = struct.unpack("<e", struct.pack("<H", bits))[0]
        ref = transport.f32_from_f16(bits)
        assert ours == ref or (math.isnan(ours) and math.isnan(ref)), hex(bits)


# --- the id, the tail byte, encoder arguments ---------------------------------------------


def test_29_bit_id_layout() -> None:
    assert message_id(priority=16, type_id=1034, node_id=20) == 0x10040A14
    frames = encode_esc_status(status(), node_id=127, transfer_id=31, priority=31)
    assert {f.can_id for f in frames} == {(31 << 24) | (1034 << 8) | 127}
    assert [f.data[-1] for f in frames] == [0x80 | 31, 0x20 | 31, 0x40 | 31]  # start, toggle, end
    single = encode_raw_command(RawCommand((1, 2, 3, 4)), node_id=1, transfer_id=33)
    assert len(single) == 1
    assert single[0].data[-1] == 0xC0 | 1
    assert all(f.extended for f in frames + single)


@pytest.mark.parametrize(
    "kwargs",
    [{"node_id": 0}, {"node_id": 128}, {"priority": 32}, {"priority": -1}],
)
def test_encoder_rejects_bad_ids(kwargs: dict[str, int]) -> None:
    args = {"node_id": 5, "transfer_id": 0, "priority": 16} | kwargs
    with pytest.raises(DroneCanError):
        encode_esc_status(status(), **args)


def test_encoder_rejects_non_integers_and_too_many_commands() -> None:
    with pytest.raises(DroneCanError, match="rpm"):
        encode_esc_status(status(rpm=6000.5), node_id=5, transfer_id=0)
    with pytest.raises(DroneCanError, match="at most 20"):
        encode_raw_command(RawCommand(tuple(range(21))), node_id=5, transfer_id=0)
    with pytest.raises(DroneCanError, match="cmd"):
        encode_raw_command(RawCommand((1.0,)), node_id=5, transfer_id=0)  # type: ignore[arg-type]


def test_raw_command_sizes() -> None:
    # Commands per payload size under the tail-array optimisation; -1: no sender makes it.
    assert [raw_command_count(n) for n in range(10)] == [0, -1, 1, -1, 2, -1, 3, 4, -1, 5]
    assert raw_command_count(35) == 20
    assert raw_command_count(36) == -1
    for n in range(21):
        payload = raw_command_payload(RawCommand((-8192,) * n))
        assert raw_command_count(len(payload)) == n
        assert parse_raw_command(payload) == RawCommand((-8192,) * n)


def test_empty_raw_command_is_one_tail_byte() -> None:
    frames = encode_raw_command(RawCommand(()), node_id=3, transfer_id=0)
    assert [f.data for f in frames] == [b"\xc0"]
    tr = decode_one(frames)
    assert tr.message == RawCommand(())
    assert setpoints(tr) == []


# --- every rejection reason ----------------------------------------------------------------

ESC_FRAMES = encode_esc_status(status(), node_id=10, transfer_id=3)
CMD_FRAMES = encode_raw_command(RawCommand((100, 200, 300, 400)), node_id=1, transfer_id=3)


def rejected(frames: Iterable[tuple[int, bytes]], reason: str, **feed: Any) -> Decoder:
    decoder = Decoder()
    for i, (can_id, data) in enumerate(frames):
        assert decoder.feed(can_id, data, t=1e-4 * i, **feed) is None
    assert decoder.rejections[reason] >= 1, decoder.rejections
    assert decoder.accepted == 0
    return decoder


def pairs(frames: Iterable[Frame]) -> list[tuple[int, bytes]]:
    return [(f.can_id, f.data) for f in frames]


def flip(data: bytes, index: int, mask: int = 1) -> bytes:
    out = bytearray(data)
    out[index] ^= mask
    return bytes(out)


def test_reject_bad_crc() -> None:
    esc = pairs(ESC_FRAMES)
    esc[1] = (esc[1][0], flip(esc[1][1], 3))
    rejected(esc, "bad_crc")


def test_reject_wrong_toggle_and_missing_frames() -> None:
    esc = pairs(ESC_FRAMES)
    dec = rejected([esc[0], esc[2]], "wrong_toggle")  # middle frame lost
    assert dec.pending == 1
    rejected([esc[1], esc[2]], "missing_start")  # first frame lost
    rejected([(CMD_FRAMES[0].can_id, flip(CMD_FRAMES[0].data, 7, 0x20))], "wrong_toggle")


def test_reordered_frames_are_rejected_and_the_next_transfer_survives() -> None:
    esc = pairs(ESC_FRAMES)
    dec = rejected([esc[0], esc[2], esc[1]], "wrong_toggle")
    assert dec.rejections == {"wrong_toggle": 1}  # frame 3 came early: frame 2 ends nothing
    nxt = encode_esc_status(status(rpm=1), node_id=10, transfer_id=4)
    assert [tr.message for tr in feed_all(dec, nxt, t0=0.01)] == [status(rpm=1)]
    assert dec.rejections == {"wrong_toggle": 1, "incomplete": 1}
    assert dec.pending == 0


def test_reject_out_of_order_transfer_id_and_id_mismatch() -> None:
    other = encode_esc_status(status(), node_id=10, transfer_id=4)
    rejected([pairs(ESC_FRAMES)[0], pairs(other)[1]], "out_of_order")
    moved = ESC_FRAMES[1].can_id ^ (1 << 24)  # same node and type, another priority
    rejected([pairs(ESC_FRAMES)[0], (moved, ESC_FRAMES[1].data)], "id_mismatch")


def test_duplicated_frames_are_dropped_and_the_transfer_survives() -> None:
    esc = pairs(ESC_FRAMES)
    decoder = Decoder()
    out = [
        decoder.feed(c, d, t=1e-4 * i)
        for i, (c, d) in enumerate([esc[0], esc[0], esc[1], esc[1], esc[2], esc[2]])
    ]
    assert [tr.message for tr in out if tr] == [status()]
    assert decoder.rejections == {"duplicate": 1, "wrong_toggle": 1, "missing_start": 1}
    cmd = pairs(CMD_FRAMES)
    dec = Decoder()
    assert dec.feed(*cmd[0], t=0.0) is not None
    assert dec.feed(*cmd[0], t=0.001) is None
    assert dec.rejections == {"duplicate": 1}
    assert dec.feed(*cmd[0], t=0.2) is not None  # a repeat after the timeout is a new transfer


def test_reject_stale_transfer() -> None:
    decoder = Decoder()
    new = encode_raw_command(RawCommand((5,)), node_id=1, transfer_id=10)
    old = encode_raw_command(RawCommand((4,)), node_id=1, transfer_id=9)
    assert decoder.feed(new[0].can_id, new[0].data, t=0.0) is not None
    assert decoder.feed(old[0].can_id, old[0].data, t=0.005) is None
    assert decoder.rejections == {"stale": 1}
    # A delayed first frame of an older transfer does not abandon the one in progress.
    decoder = Decoder()
    a = encode_esc_status(status(rpm=1), node_id=10, transfer_id=7)
    b = encode_esc_status(status(rpm=2), node_id=10, transfer_id=8)
    seq = [a[0], a[1], a[2], b[0], a[0], b[1], b[2]]
    assert [tr.message for tr in feed_all(decoder, seq)] == [status(rpm=1), status(rpm=2)]
    assert decoder.rejections == {"duplicate": 1}


def test_reject_timeout_lazily_and_by_sweep() -> None:
    esc = pairs(ESC_FRAMES)
    decoder = Decoder(transfer_timeout_s=0.05)
    decoder.feed(*esc[0], t=0.0)
    decoder.feed(*esc[1], t=0.01)
    assert decoder.feed(*esc[2], t=0.2) is None
    assert decoder.rejections == {"timeout": 1, "missing_start": 1}
    # A node that falls silent mid-transfer: other traffic sweeps its transfer out.
    decoder = Decoder(transfer_timeout_s=0.05)
    decoder.feed(*esc[0], t=0.0)
    for i, frame in enumerate(encode_raw_command(RawCommand((1,)), node_id=1, transfer_id=0)):
        decoder.feed(frame.can_id, frame.data, t=0.3 + i)
    assert decoder.rejections == {"timeout": 1}
    assert decoder.pending == 0


@pytest.mark.parametrize(
    ("feed", "reason"),
    [
        ({"is_error_frame": True}, "error_frame"),
        ({"is_remote": True}, "remote_frame"),
        ({"extended": False}, "standard_id"),
        ({"dlc": 7}, "bad_dlc"),
        ({"is_fd": True}, "fd_frame"),
    ],
)
def test_reject_frame_kinds(feed: dict[str, Any], reason: str) -> None:
    rejected(pairs(CMD_FRAMES), reason, **feed)


def test_reject_bad_lengths_ids_and_types() -> None:
    cmd_id = CMD_FRAMES[0].can_id
    rejected([(cmd_id, b"")], "bad_dlc")
    rejected([(cmd_id, bytes(9))], "bad_dlc")
    rejected([(1 << 29, CMD_FRAMES[0].data), (-1, CMD_FRAMES[0].data)], "bad_id")
    rejected([(cmd_id | 0x80, CMD_FRAMES[0].data)], "service_frame")
    rejected([(cmd_id & ~0x7F, CMD_FRAMES[0].data)], "anonymous")
    rejected([(message_id(priority=8, type_id=1031, node_id=1), CMD_FRAMES[0].data)],
             "unknown_type")  # fmt: skip
    short = pairs(ESC_FRAMES)
    short[1] = (short[1][0], short[1][1][:5] + short[1][1][-1:])
    rejected(short, "short_frame")


def test_reject_oversize() -> None:
    decoder = Decoder(max_transfer_bytes=10)
    assert feed_all(decoder, ESC_FRAMES) == []
    assert decoder.rejections["oversize"] == 1
    # A transfer that never ends grows only up to the limit.
    decoder = Decoder()
    first, middle = ESC_FRAMES[0], ESC_FRAMES[1]
    frames = [first] + [
        Frame(middle.can_id, middle.data[:7] + bytes((middle.data[7] ^ (0x20 * (i % 2)),)))
        for i in range(12)
    ]
    feed_all(decoder, frames)
    assert decoder.rejections["oversize"] == 1


def frames_of(payload: bytes, type_id: int, signature: int) -> list[tuple[int, bytes]]:
    return pairs(transfer_frames(payload, type_id=type_id, signature=signature, node_id=9,
                                 transfer_id=1, priority=16))  # fmt: skip


def test_reject_bad_payloads() -> None:
    good = esc_status_payload(status())
    rejected(frames_of(good[:13], ESC_STATUS_ID, ESC_STATUS_SIGNATURE), "bad_payload")
    rejected(frames_of(good + b"\0", ESC_STATUS_ID, ESC_STATUS_SIGNATURE), "bad_payload")
    rejected(frames_of(flip(good, 13, 0x01), ESC_STATUS_ID, ESC_STATUS_SIGNATURE), "bad_payload")
    rejected(frames_of(b"\0\0\0", RAW_COMMAND_ID, RAW_COMMAND_SIGNATURE), "bad_payload")
    rejected(frames_of(b"\0\x01", RAW_COMMAND_ID, RAW_COMMAND_SIGNATURE), "bad_payload")  # pad
    rejected(frames_of(bytes(6), NODE_STATUS_ID, NODE_STATUS_SIGNATURE), "bad_payload")
    # A multi-frame transfer of a payload that fits one frame: no sender makes one.
    frames = [(f[0], f[1]) for f in frames_of(bytes(9), RAW_COMMAND_ID, RAW_COMMAND_SIGNATURE)]
    crc = crc16(bytes(6), signature_crc(RAW_COMMAND_SIGNATURE))
    assert len(frames) == 2
    forged = [(frames[0][0], bytes((crc & 0xFF, crc >> 8)) + bytes(5) + b"\x81"),
              (frames[1][0], bytes(1) + b"\x61")]  # fmt: skip
    rejected(forged, "bad_payload")


def test_every_reason_is_a_documented_one() -> None:
    from companion.io.dronecan import decoder as module  # noqa: PLC0415

    doc = module.__doc__ or ""
    for reason in ("bad_crc", "wrong_toggle", "missing_start", "out_of_order", "timeout",
                   "bad_dlc", "standard_id", "error_frame", "remote_frame", "oversize",
                   "unknown_type", "service_frame", "bad_payload", "nonfinite", "duplicate",
                   "stale", "incomplete", "id_mismatch", "short_frame", "anonymous", "bad_id",
                   "fd_frame"):  # fmt: skip
        assert f"``{reason}``" in doc, reason


# --- non-finite ESC values -----------------------------------------------------------------


@pytest.mark.parametrize("field", ["voltage", "current", "temperature_k"])
@pytest.mark.parametrize("bits", [0x7C00, 0xFC00, 0x7E00, 0x7FFF])  # +inf, -inf, NaNs
def test_nonfinite_status_is_flagged_invalid(field: str, bits: int) -> None:
    payload = bytearray(esc_status_payload(status()))
    offset = {"voltage": 4, "current": 6, "temperature_k": 8}[field]
    payload[offset : offset + 2] = bits.to_bytes(2, "little")
    decoder = Decoder()
    tr = decode_one(pairs_to_frames(frames_of(bytes(payload), ESC_STATUS_ID,
                                              ESC_STATUS_SIGNATURE)), decoder)  # fmt: skip
    assert not tr.valid
    assert tr.invalid_reason == "nonfinite"
    assert decoder.rejections == {"nonfinite": 1}
    assert decoder.accepted == 0
    assert not math.isfinite(getattr(tr.message, field))  # as received, for diagnosis
    reading = esc_reading(tr)
    assert all(math.isnan(x) for x in (reading.rpm, reading.voltage, reading.current,
                                       reading.temperature))  # fmt: skip
    assert (reading.esc_index, reading.error_count, reading.power_rating_pct) == (2, 3, 40)


def test_nan_from_dronecan_is_flagged_invalid() -> None:
    ref = DC_STATUS(error_count=1, voltage=15.0, current=NAN, temperature=300.0, rpm=5,
                    power_rating_pct=1, esc_index=0)  # fmt: skip
    tr = decode_one(dc_frames(dc_transfer(ref, node=4, tid=0, priority=16)))
    assert not tr.valid
    assert math.isnan(esc_reading(tr).current)


def pairs_to_frames(items: Iterable[tuple[int, bytes]]) -> list[Frame]:
    return [Frame(c, d) for c, d in items]


# --- records -------------------------------------------------------------------------------


def test_esc_reading_converts_units() -> None:
    tr = decode_one(encode_esc_status(status(rpm=-1234, temperature_k=300.0), node_id=10,
                                      transfer_id=0))  # fmt: skip
    reading = esc_reading(tr)
    assert reading.t == tr.t
    assert reading.rpm == -1234.0
    assert isinstance(reading.rpm, float)
    assert reading.temperature == pytest.approx(celsius_from_kelvin(300.0))
    assert (reading.voltage, reading.current) == (15.5, 4.25)
    assert (reading.esc_index, reading.error_count, reading.power_rating_pct) == (2, 3, 40)
    assert (reading.motor, reading.node) == (2, 10)  # no mapping: the motor is the index
    assert math.isnan(reading.source_t)
    mapped = esc_reading(tr, motor=0, source_t=1.5)
    assert (mapped.motor, mapped.esc_index, mapped.node, mapped.source_t) == (0, 2, 10, 1.5)
    assert mapped.rpm == reading.rpm
    with pytest.raises(DroneCanError):
        esc_reading(decode_one(CMD_FRAMES))


def test_setpoints_map_and_clip_throttle() -> None:
    frames = encode_raw_command(RawCommand((8191, 0, -8192, 4096, 100, 8191)), node_id=1,
                                transfer_id=0)  # fmt: skip
    tr = decode_one(frames)
    sps = setpoints(tr)
    assert [s.motor for s in sps] == list(range(6))
    assert [s.throttle for s in sps] == [1.0, 0.0, 0.0, 4096 / 8191, 100 / 8191, 1.0]
    assert all(s.t == tr.t for s in sps)
    assert [s.motor for s in setpoints(tr, n_motors=4)] == [0, 1, 2, 3]
    assert len(setpoints(tr, n_motors=10)) == 6
    with pytest.raises(DroneCanError):
        setpoints(tr, n_motors=-1)
    with pytest.raises(DroneCanError):
        setpoints(decode_one(ESC_FRAMES))


def test_decoder_arguments() -> None:
    for kwargs in ({"transfer_timeout_s": 0.0}, {"transfer_timeout_s": NAN},
                   {"max_transfer_bytes": 0}):  # fmt: skip
        with pytest.raises(DroneCanError):
            Decoder(**kwargs)


# --- python-can ----------------------------------------------------------------------------


def test_feed_message_passes_flags_on() -> None:
    frame = CMD_FRAMES[0]
    decoder = Decoder()
    assert feed_message(decoder, frame_to_message(frame, timestamp=2.5)) is not None
    bad = [
        can.Message(arbitration_id=frame.can_id, data=frame.data, is_error_frame=True),
        can.Message(arbitration_id=frame.can_id, is_remote_frame=True, dlc=8),
        can.Message(arbitration_id=0x123, data=frame.data, is_extended_id=False),
        can.Message(arbitration_id=frame.can_id, data=frame.data, is_fd=True),
        can.Message(arbitration_id=frame.can_id, data=frame.data, dlc=5),
    ]
    for msg in bad:
        assert feed_message(decoder, msg) is None
    assert decoder.rejections == {"error_frame": 1, "remote_frame": 1, "standard_id": 1,
                                  "fd_frame": 1, "bad_dlc": 1}  # fmt: skip
    broken = can.Message(arbitration_id=frame.can_id, data=frame.data)
    broken.data = None  # type: ignore[assignment]
    assert feed_message(decoder, broken) is None
    assert decoder.rejections["internal_error"] == 1
    assert decoder.internal_errors == 1
    assert decoder.last_internal_error.startswith("feed_message: TypeError: ")


def test_internal_errors_are_counted_kept_and_logged_rate_limited(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    def broken(*args: object) -> None:
        raise RuntimeError("boom")

    clock = [100.0]
    monkeypatch.setattr(decoder_module, "time", SimpleNamespace(monotonic=lambda: clock[0]))
    decoder = Decoder()
    assert (decoder.internal_errors, decoder.last_internal_error) == (0, "")
    monkeypatch.setattr(decoder, "_transfer", broken)
    caplog.set_level(logging.ERROR, logger="companion.io.dronecan")
    for _ in range(6):  # no exception escapes
        assert decoder.feed(CMD_FRAMES[0].can_id, CMD_FRAMES[0].data, t=0.0) is None
    assert decoder.internal_errors == 6
    assert decoder.last_internal_error == "feed: RuntimeError: boom"
    # the first of a kind is logged with its traceback, the next five are held back
    assert len(caplog.records) == 1
    assert caplog.records[0].exc_info is not None
    assert "feed: RuntimeError: boom" in caplog.records[0].getMessage()
    # another kind is logged at once
    bad_msg = can.Message(arbitration_id=CMD_FRAMES[0].can_id, data=CMD_FRAMES[0].data)
    bad_msg.data = None  # type: ignore[assignment]
    assert feed_message(decoder, bad_msg) is None
    assert len(caplog.records) == 2
    assert decoder.last_internal_error.startswith("feed_message: TypeError")
    # a minute later the first kind is logged again, with what was held back
    clock[0] += decoder_module.INTERNAL_ERROR_LOG_INTERVAL_S
    decoder.feed(CMD_FRAMES[0].can_id, CMD_FRAMES[0].data, t=0.0)
    assert len(caplog.records) == 3
    assert "(6 more since the last report)" in caplog.records[2].getMessage()
    assert decoder.internal_errors == 8


def test_virtual_bus_round_trip() -> None:
    """Four ESCs and a flight controller over python-can's in-process virtual bus."""
    channel = "companion-test-dronecan-codec"
    with (can.Bus(interface="virtual", channel=channel) as tx,
          can.Bus(interface="virtual", channel=channel) as rx):  # fmt: skip
        sent = []
        for tid in range(3):
            for esc in range(4):
                esc_msg = status(esc_index=esc, rpm=1000 * tid + esc)
                sent.append(esc_msg)
                for frame in encode_esc_status(esc_msg, node_id=20 + esc, transfer_id=tid):
                    tx.send(frame_to_message(frame))
            for frame in encode_raw_command(RawCommand((tid, tid, tid, tid)), node_id=1,
                                            transfer_id=tid):  # fmt: skip
                tx.send(frame_to_message(frame))
        decoder = Decoder()
        got: list[Transfer] = []
        while (msg := rx.recv(timeout=0.2)) is not None:
            if (tr := feed_message(decoder, msg)) is not None:
                got.append(tr)
    assert [tr.message for tr in got if tr.type_id == ESC_STATUS_ID] == sent
    assert [setpoints(tr)[0].throttle for tr in got if tr.type_id == RAW_COMMAND_ID] == [
        0.0, 1 / 8191, 2 / 8191]  # fmt: skip
    assert not decoder.rejections
