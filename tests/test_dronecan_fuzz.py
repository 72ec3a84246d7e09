"""The DroneCAN decoder under hostile input: arbitrary frames (hypothesis), legal interleaving of
many nodes, exhaustive bit flips of a transfer, and a seeded run of more than 100,000 frames
mutated from the valid traffic of ten nodes, where no mutated multi-frame transfer may come out
as a reading that was never sent."""

from __future__ import annotations

import itertools
import math
import random
import struct
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import astuple, dataclass, field

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.io.dronecan import (
    ESC_STATUS_ID,
    ESC_STATUS_SIGNATURE,
    NODE_STATUS_ID,
    RAW_COMMAND_ID,
    Decoder,
    EscStatus,
    Frame,
    Message,
    NodeStatus,
    RawCommand,
    Transfer,
    encode_esc_status,
    encode_node_status,
    encode_raw_command,
    esc_status_payload,
    parse_esc_status,
    transfer_frames,
)

KNOWN_TYPES = (ESC_STATUS_ID, RAW_COMMAND_ID, NODE_STATUS_ID)
ESC_NODES = range(10, 18)
FC_NODE = 1


def fingerprint(node: int, type_id: int, tid: int, msg: Message) -> tuple[object, ...]:
    """What identifies a sent transfer; NaN made comparable (NaN != NaN)."""
    values = tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in astuple(msg))
    return (node, type_id, tid, type(msg).__name__, values)


def is_multi_frame(msg: Message) -> bool:
    return isinstance(msg, EscStatus) or (isinstance(msg, RawCommand) and len(msg.cmd) > 4)


# --- hypothesis: anything at all -------------------------------------------------------------

known_ids = st.builds(
    lambda prio, type_id, node: (prio << 24) | (type_id << 8) | node,
    st.integers(0, 31),
    st.sampled_from(KNOWN_TYPES),
    st.integers(0, 127),
)
frames_st = st.tuples(
    st.one_of(known_ids, st.integers(-(2**31), 2**40)),
    st.binary(max_size=12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.one_of(st.none(), st.integers(-2, 16)),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(frames_st, max_size=60))
def test_arbitrary_frames_never_raise(
    frames: list[tuple[int, bytes, float, bool, bool, bool, int | None]],
) -> None:
    decoder = Decoder()
    for can_id, data, t, extended, error, remote, dlc in frames:
        tr = decoder.feed(can_id, data, t=t, extended=extended, is_error_frame=error,
                          is_remote=remote, dlc=dlc)  # fmt: skip
        if tr is not None:
            assert 1 <= tr.source_node <= 127
            assert tr.type_id in KNOWN_TYPES
            assert 0 <= tr.transfer_id <= 31
    assert decoder.rejections["internal_error"] == 0
    assert decoder.frames == len(frames)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(known_ids, st.binary(min_size=1, max_size=8)), max_size=80))
def test_random_frames_of_known_types_never_raise(frames: list[tuple[int, bytes]]) -> None:
    decoder = Decoder(transfer_timeout_s=0.05, max_transfer_bytes=16)
    for i, (can_id, data) in enumerate(frames):
        decoder.feed(can_id, data, t=0.001 * i)
    assert decoder.rejections["internal_error"] == 0


# --- hypothesis: valid traffic, legally interleaved -----------------------------------------

float16ish = st.floats(-1000.0, 1000.0).map(
    lambda x: float(struct.unpack("<e", struct.pack("<e", x))[0])
)
statuses = st.builds(
    EscStatus,
    error_count=st.integers(0, 2**32 - 1),
    voltage=float16ish,
    current=float16ish,
    temperature_k=float16ish,
    rpm=st.integers(-(2**17), 2**17 - 1),
    power_rating_pct=st.integers(0, 127),
    esc_index=st.integers(0, 31),
)
commands = st.builds(RawCommand, st.lists(st.integers(-8192, 8191), max_size=20).map(tuple))


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.lists(statuses, min_size=1, max_size=6), min_size=8, max_size=8),
    st.lists(commands, max_size=6),
    st.randoms(use_true_random=False),
)
def test_legal_interleaving_of_nine_nodes_reassembles_everything(
    per_node: list[list[EscStatus]], fc: list[RawCommand], rng: random.Random
) -> None:
    queues: list[list[tuple[int, Frame]]] = []
    for k, msgs in enumerate(per_node):
        node = 10 + k
        queues.append([(node, f) for tid, m in enumerate(msgs)
                       for f in encode_esc_status(m, node_id=node, transfer_id=tid)])  # fmt: skip
    queues.append([(FC_NODE, f) for tid, m in enumerate(fc)
                   for f in encode_raw_command(m, node_id=FC_NODE, transfer_id=tid)])  # fmt: skip
    queues = [q for q in queues if q]
    decoder = Decoder()
    got: dict[int, list[Message]] = {}
    i = 0
    while queues:  # any interleaving that keeps each node's frames in order is legal
        queue = rng.choice(queues)
        node, frame = queue.pop(0)
        if not queue:
            queues.remove(queue)
        tr = decoder.feed(frame.can_id, frame.data, t=1e-4 * i)
        i += 1
        if tr is not None:
            assert tr.source_node == node
            got.setdefault(node, []).append(tr.message)
    assert not decoder.rejections
    for k, msgs in enumerate(per_node):
        assert got[10 + k] == msgs
    assert got.get(FC_NODE, []) == fc


@settings(max_examples=200, deadline=None)
@given(statuses, commands, st.integers(1, 127), st.integers(0, 1000), st.integers(0, 31))
def test_round_trip(status: EscStatus, command: RawCommand, node: int, tid: int, prio: int) -> None:
    for msg, frames in (
        (status, encode_esc_status(status, node_id=node, transfer_id=tid, priority=prio)),
        (command, encode_raw_command(command, node_id=node, transfer_id=tid, priority=prio)),
    ):
        decoder = Decoder()
        out = [decoder.feed(f.can_id, f.data, t=0.0) for f in frames]
        tr = out[-1]
        assert tr is not None
        assert out[:-1] == [None] * (len(frames) - 1)
        assert (tr.message, tr.source_node, tr.transfer_id, tr.priority) == (msg, node, tid % 32,
                                                                            prio)  # fmt: skip


# --- exhaustive bit flips of one transfer ---------------------------------------------------


def flipped(frames: Sequence[Frame], bits: Sequence[int]) -> list[Frame]:
    """``frames`` with the given bit positions of their concatenated data inverted."""
    data = [bytearray(f.data) for f in frames]
    for bit in bits:
        index, pos = divmod(bit, 8)
        for d in data:
            if index < len(d):
                d[index] ^= 1 << pos
                break
            index -= len(d)
    return [Frame(f.can_id, bytes(d)) for f, d in zip(frames, data, strict=True)]


def test_no_one_or_two_bit_error_passes_as_a_reading() -> None:
    """CRC-16-CCITT has Hamming distance 4 at this length, and the tail bytes are checked on
    their own: every 1- and 2-bit error in the data of the three frames (tail bytes included)
    and 5,000 random 3-bit errors are all rejected; none comes out as a reading."""
    rng = random.Random(2)
    msg = EscStatus(12, 15.25, 3.5, 305.0, 7000, 60, 3)
    frames = encode_esc_status(msg, node_id=12, transfer_id=9)
    nbits = 8 * sum(len(f.data) for f in frames)
    patterns: Iterator[Sequence[int]] = itertools.chain(
        ((b,) for b in range(nbits)),
        itertools.combinations(range(nbits), 2),
        (rng.sample(range(nbits), 3) for _ in range(5000)),
    )
    tried = 0
    for bits in patterns:
        decoder = Decoder()
        for f in flipped(frames, bits):
            assert decoder.feed(f.can_id, f.data, t=0.0) is None
        tried += 1
    assert tried == nbits + nbits * (nbits - 1) // 2 + 5000
    # And every one-bit error of each frame's id: another node's, type's or priority's frame.
    for k, bit in itertools.product(range(3), range(29)):
        decoder = Decoder()
        ids = [f.can_id ^ ((1 << bit) if j == k else 0) for j, f in enumerate(frames)]
        for can_id, f in zip(ids, frames, strict=True):
            assert decoder.feed(can_id, f.data, t=0.0) is None


# --- the seeded mutation run ------------------------------------------------------------------


@dataclass
class Traffic:
    """Valid bus traffic and what was sent."""

    frames: list[tuple[int, bytes, float]] = field(default_factory=list)
    sent: set[tuple[object, ...]] = field(default_factory=set)
    transfers: int = 0
    oversize_sent: int = 0


def valid_traffic(rng: random.Random, steps: int) -> Traffic:
    """``steps`` periods of 10 ms: 8 ESCs (esc.Status), a flight controller (RawCommand for 4
    motors in one frame, for 8 in three, now and then for 12 in four: too long for the decoder
    under test), NodeStatus from all nine once a second, now and then an ESC reporting inf or
    NaN; every node with its own transfer-id phase, frames interleaved across nodes."""
    traffic = Traffic()
    phase = {node: rng.randrange(32) for node in (FC_NODE, *ESC_NODES)}
    for step in range(steps):
        t = 0.01 * step
        per_node: list[list[Frame]] = []

        def send(node: int, type_id: int, msg: Message, frames: list[Frame],
                 per_node: list[list[Frame]] = per_node) -> None:  # fmt: skip
            tid = frames[0].data[-1] & 0x1F
            if isinstance(msg, EscStatus) and math.isfinite(msg.voltage + msg.current
                                                            + msg.temperature_k):  # fmt: skip
                # What the wire carries: float16 (a non-finite one is decoded already).
                parsed = parse_esc_status(esc_status_payload(msg))
                assert isinstance(parsed, EscStatus)
                msg = parsed
            traffic.sent.add(fingerprint(node, type_id, tid, msg))
            traffic.transfers += 1
            per_node.append(frames)

        n = 12 if step % 97 == 0 else 8 if step % 3 == 0 else 4
        cmd = RawCommand(tuple(rng.randrange(-100, 8192) for _ in range(n)))
        fc_tid = step + phase[FC_NODE]
        frames = encode_raw_command(cmd, node_id=FC_NODE, transfer_id=fc_tid)
        if n == 12:
            traffic.oversize_sent += 1
            traffic.transfers += 1
            per_node.append(frames)  # never in `sent`: it must not be accepted
        else:
            send(FC_NODE, RAW_COMMAND_ID, cmd, frames)
        for node in ESC_NODES:
            msg = EscStatus(step // 50, rng.uniform(14, 17), rng.uniform(-1, 40),
                            rng.uniform(290, 350), rng.randrange(-200, 12000),
                            rng.randrange(128), node - 10)  # fmt: skip
            tid = step + phase[node]
            if rng.random() < 0.002:  # an ESC with a broken sensor: inf or NaN on the wire
                payload = bytearray(esc_status_payload(msg))
                offset = rng.choice((4, 6, 8))
                payload[offset : offset + 2] = rng.choice((b"\x00\x7c", b"\x00\x7e", b"\xff\xfc"))
                frames = transfer_frames(bytes(payload), type_id=ESC_STATUS_ID,
                                         signature=ESC_STATUS_SIGNATURE, node_id=node,
                                         transfer_id=tid, priority=16)  # fmt: skip
                decoded = Decoder()
                out = [decoded.feed(f.can_id, f.data, t=0.0) for f in frames][-1]
                assert out is not None
                assert not out.valid
                send(node, ESC_STATUS_ID, out.message, frames)
            else:
                send(node, ESC_STATUS_ID, msg, encode_esc_status(msg, node_id=node,
                                                                transfer_id=tid))  # fmt: skip
        if step % 100 == 0:
            for node in (FC_NODE, *ESC_NODES):
                status = NodeStatus(step // 100, 0, 0, 0, node)
                frames = encode_node_status(status, node_id=node, transfer_id=step // 100)
                send(node, NODE_STATUS_ID, status, frames)
        queues = [list(q) for q in per_node]
        k = 0
        while queues:
            queue = rng.choice(queues)
            f = queue.pop(0)
            traffic.frames.append((f.can_id, f.data, t + 1.3e-4 * k))
            k += 1
            if not queue:
                queues.remove(queue)
    return traffic


Fed = tuple[int, bytes, float, bool, bool, bool, int | None]


def mutate(rng: random.Random, frames: Sequence[tuple[int, bytes, float]], rate: float,
           stats: Counter[str]) -> list[Fed]:  # fmt: skip
    """The stream with a fraction ``rate`` of its frames mutated, one mutation each."""
    out: list[Fed] = []
    held: list[tuple[int, Fed]] = []  # delayed frames: (release position, frame)
    kinds = ("bit_flips", "tail_flip", "drop", "duplicate", "swap", "delay", "truncate",
             "extend", "byte", "id_bit", "random_id", "known_id", "flags", "garbage",
             "time_jump")  # fmt: skip
    swap: Fed | None = None
    for can_id, data, t in frames:
        frame: Fed = (can_id, data, t, True, False, False, None)
        emit = [frame]
        if rng.random() < rate:
            kind = rng.choice(kinds)
            stats[kind] += 1
            buf = bytearray(data)
            if kind == "bit_flips":
                for _ in range(rng.randint(1, 3)):
                    buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
                emit = [(can_id, bytes(buf), t, True, False, False, None)]
            elif kind == "tail_flip":
                buf[-1] ^= 1 << rng.randrange(8)
                emit = [(can_id, bytes(buf), t, True, False, False, None)]
            elif kind == "drop":
                emit = []
            elif kind == "duplicate":
                emit = [frame, frame]
            elif kind == "swap":
                swap, emit = frame, []
            elif kind == "delay":
                held.append((len(out) + rng.randint(2, 60), frame))
                emit = []
            elif kind == "truncate":
                emit = [(can_id, data[: rng.randrange(len(data))], t, True, False, False, None)]
            elif kind == "extend":
                extra = rng.randbytes(rng.randint(1, 9 - len(data)))
                emit = [(can_id, data + extra, t, True, False, False, None)]
            elif kind == "byte":
                buf[rng.randrange(len(buf))] = rng.randrange(256)
                emit = [(can_id, bytes(buf), t, True, False, False, None)]
            elif kind == "id_bit":
                emit = [(can_id ^ (1 << rng.randrange(29)), data, t, True, False, False, None)]
            elif kind == "random_id":
                emit = [(rng.randrange(1 << 29), data, t, True, False, False, None)]
            elif kind == "known_id":
                new_id = (rng.randrange(32) << 24) | (rng.choice(KNOWN_TYPES) << 8)
                emit = [(new_id | rng.randrange(128), data, t, True, False, False, None)]
            elif kind == "flags":
                which = rng.randrange(4)
                emit = [(can_id, data, t, which != 0, which == 1, which == 2,
                         len(data) + 1 if which == 3 else None)]  # fmt: skip
            elif kind == "garbage":
                junk_id = (rng.randrange(32) << 24) | (rng.choice(KNOWN_TYPES) << 8)
                junk_id |= rng.choice((FC_NODE, *ESC_NODES))
                junk = rng.randbytes(rng.randint(1, 8))
                emit = [(junk_id, junk, t, True, False, False, None), frame]
            else:  # time_jump: the frame is stamped late (a stalled driver)
                emit = [(can_id, data, t + rng.uniform(0.05, 0.5), True, False, False, None)]
        elif swap is not None:
            emit = [frame, swap]
            swap = None
        out.extend(emit)
        while held and held[0][0] <= len(out):
            out.append(held.pop(0)[1])
        held.sort(key=lambda item: item[0])
    out.extend(frame for _, frame in held)
    return out


def test_mutation_run_no_wrong_reading() -> None:
    """At least 100,000 mutated frames; every accepted multi-frame transfer is one that was
    sent. Single-frame RawCommands have no CRC: how many corrupted ones got through is counted
    and printed (run with -s), as the reason the consumer checks plausibility."""
    rng = random.Random(20261214)
    traffic = valid_traffic(rng, steps=4200)
    mutations: Counter[str] = Counter()
    fed = mutate(rng, traffic.frames, rate=0.08, stats=mutations)
    assert len(fed) >= 100_000

    decoder = Decoder(max_transfer_bytes=16)  # 8 motors fit, 12 are oversize
    feed = decoder.feed
    accepted: list[Transfer] = []
    for can_id, data, t, extended, error, remote, dlc in fed:
        tr = feed(can_id, data, t=t, extended=extended, is_error_frame=error, is_remote=remote,
                  dlc=dlc)  # fmt: skip
        if tr is not None:
            accepted.append(tr)

    wrong_multi = wrong_single = repeats = invalid = 0
    seen: set[tuple[object, ...]] = set()
    for tr in accepted:
        key = fingerprint(tr.source_node, tr.type_id, tr.transfer_id, tr.message)
        invalid += not tr.valid
        if key not in traffic.sent:
            if is_multi_frame(tr.message):
                wrong_multi += 1
            else:
                wrong_single += 1
        elif key in seen:
            repeats += 1
        seen.add(key)
    multi_ok = sum(is_multi_frame(tr.message) for tr in accepted) - wrong_multi
    print(
        f"\nmutation run: {len(fed):,} frames fed ({len(traffic.frames):,} valid, "
        f"{sum(mutations.values()):,} mutated), {traffic.transfers:,} transfers sent; "
        f"{len(accepted):,} returned ({decoder.accepted:,} valid, {invalid} nonfinite), "
        f"{multi_ok:,} multi-frame all correct; wrong multi-frame {wrong_multi}, "
        f"wrong single-frame {wrong_single}, repeated {repeats}\n"
        f"mutations: {dict(sorted(mutations.items()))}\n"
        f"rejections: {dict(decoder.rejections.most_common())}"
    )
    assert wrong_multi == 0
    assert repeats == 0
    assert decoder.rejections["internal_error"] == 0
    assert decoder.rejections["oversize"] >= traffic.oversize_sent // 2
    assert invalid > 0
    # Most transfers survive: the checks reject what is broken, not everything.
    assert len(accepted) > 0.6 * traffic.transfers
    for reason in ("bad_crc", "wrong_toggle", "missing_start", "out_of_order", "timeout",
                   "bad_dlc", "standard_id", "error_frame", "remote_frame", "unknown_type",
                   "service_frame", "duplicate", "stale", "short_frame", "bad_payload",
                   "nonfinite", "incomplete", "id_mismatch", "oversize"):  # fmt: skip
        assert decoder.rejections[reason] > 0, reason
