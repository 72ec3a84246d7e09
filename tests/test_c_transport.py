"""The C path's CAN transports: the socketcand rawmode parser (``_rnn.ScdParser``) held to
python-can's own conversion, socketcand end to end over loopback against the relay, and the
SocketCAN reader (``_rnn.socketcan_read``).

The SocketCAN tests that need a real ``vcan0`` carry the ``needs_vcan`` marker: they skip
without one, under ``CI=true`` too (CI machines have no vcan module; ``deploy/check-vcan.sh``
runs them on the Pi). The recvmmsg path itself is also exercised here on a loopback UDP socket,
which delivers datagrams laid out as ``struct can_frame`` with the same kernel stamps.
"""

from __future__ import annotations

import contextlib
import itertools
import random
import select
import socket
import threading
import time
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest
from can.interfaces.socketcand.socketcand import (
    convert_ascii_message_to_can_message,
    convert_can_message_to_ascii_message,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from companion import _rnn
from companion.errors import CanBusError
from companion.io.dronecan.c_transport import SocketcandStream, open_socketcand
from companion.io.dronecan.frame_array import ERROR, EXTENDED, FD, FRAME_DTYPE, REMOTE
from companion.sitl.socketcand_relay import SocketcandRelay

Record = tuple[float, int, int, int, int, bytes]
"""A frame record as a tuple: t, can_id, flags, dlc, n, the 8 data bytes."""


def records(frames: NDArray[np.void]) -> list[Record]:
    return [
        (float(f["t"]), int(f["can_id"]), int(f["flags"]), int(f["dlc"]), int(f["n"]),
         bytes(f["data"]))
        for f in frames
    ]  # fmt: skip


def expected(msg: can.Message) -> Record:
    """The record a python-can message stands for (frame_array's layout). An id beyond 32 bits
    becomes 0xFFFFFFFF: the decoder refuses it as bad_id, as it refuses the message's."""
    data = bytes(msg.data)
    flags = (EXTENDED if msg.is_extended_id else 0) | (ERROR if msg.is_error_frame else 0)
    can_id = msg.arbitration_id if msg.arbitration_id <= 0xFFFFFFFF else 0xFFFFFFFF
    return (msg.timestamp, can_id, flags, min(msg.dlc, 255), min(len(data), 255),
            data[:8].ljust(8, b"\0"))  # fmt: skip


def python_can(text: str) -> can.Message | None:
    """python-can's conversion; None where it gives none or raises (its receive then fails)."""
    try:
        return convert_ascii_message_to_can_message(text)
    except (ValueError, IndexError):
        return None


def parse(
    stream: bytes, chunks: list[int] | None = None, cap: int = 4096
) -> tuple[list[Record], dict[str, int]]:
    """Feed ``stream`` to a new parser, cut at ``chunks`` (offsets), the frames and counts."""
    parser = _rnn.ScdParser()
    out = np.zeros(cap, FRAME_DTYPE)
    got: list[Record] = []
    cuts = [0, *(chunks or []), len(stream)]
    for a, b in itertools.pairwise(cuts):
        n = parser.feed(stream[a:b], out)
        got += records(out[:n])
    return got, parser.counts()


def rawmode(can_id: int, ext: bool, data: bytes, sec: int, usec: int) -> str:
    """A frame as socketcand's rawmode writes it: '< frame %08X (or %03X) %ld.%06ld ', '%02X'
    per byte, ' >'."""
    ident = f"{can_id:08X}" if ext else f"{can_id:03X}"
    return f"< frame {ident} {sec}.{usec:06d} {data.hex().upper()} >"


def _relay_lines() -> list[str]:
    rng = random.Random(29)
    lines = [
        SocketcandRelay.encode(
            can.Message(arbitration_id=0x1040A7, data=bytes(range(8)), is_extended_id=True),
            1_766_000_000.123456,
        ).decode(),
        SocketcandRelay.encode(
            can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False), 12.5
        ).decode(),
        SocketcandRelay.encode(
            can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False), 0.0
        ).decode(),
    ]
    lines += [SocketcandRelay._unrelated(rng).decode() for _ in range(5)]
    return lines


FRAMES = [
    *_relay_lines(),
    rawmode(0x1E0406, True, b"", 1_766_000_001, 7),
    rawmode(0x0040A7F5 & 0x1FFFFFFF, True, bytes([0xFF] * 8), 1_766_000_001, 999_999),
    rawmode(0x5A, False, b"\x00", 3, 0),
    "< error 004 1766000002.000100 >",  # socketcand's error frame: the class, %03X
    "< error 20000004 1766000002.000200 >",  # a newer socketcand's: the class | CAN_ERR_FLAG
    "< frame 1fffffff 1.5 0a0b >",  # lowercase hex
    "< frame 123 2.0 000102030405060708090A0B >",  # 12 bytes: n 12, the first 8 kept
    "< frame FFF 3.0 01 >",  # 3 digits: standard, whatever the value
    "< frame 5 4.0 02 >",  # any other length: extended
    "< frame 0000123 5.0 03 >",
    "< frame FFFFFFFF 6.0 04 >",  # beyond 29 bits: kept, the decoder's bad_id
    "< frame 1FFFFFFF00 7.0 05 >",  # beyond 32 bits
    "< frame 123 1766000003.123456789 06 >",  # nanoseconds: strtod's path
    "< frame 123 00000000000000000000001766000003.5 07 >",
    "< frame 123 5. 08 >",
    "< frame 123 .25 09 >",
    "< frame 123 7 0A >",
    "< frame 123 8.0 01\t02 >",  # fromhex skips whitespace between pairs
    "< frame 123 9.0 0102 extra words >",  # python-can ignores what follows the data field
]
OTHER = [
    "< hi >",
    "< ok >",
    "< echo >",
    "< error unknown command >",
    "< error 123 >",
    "< fdframe 123 00 1.0 01 >",
    convert_can_message_to_ascii_message(
        can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False)
    ),
]
BAD = [
    "< frame 12G 1.0 00 >",  # python-can raises on these: its receive fails
    "< frame 123 1.0 0 >",
    "< frame 123 1.0 0G >",
    "< frame 123 abc 00 >",
    "< frame 123 1.0 >",  # no data field (socketcand writes an empty one: "1.0  >")
    "< frame  >",
    "< frame 123  00 >",
    "< frame 123 1.0 00>",  # python-can: no " >" ending
    "<frame 123 1.0 00 >",
    "<>",
]
STRICTER = [  # spellings python's int() and float() take and no server writes: bad here
    "< frame 0x123 1.0 00 >",
    "< frame 1_23 1.0 00 >",
    "< frame -123 1.0 00 >",
    "< frame 123 1e3 00 >",
    "< frame 123 inf 00 >",
    "< frame 123 -1.0 00 >",
]


def test_frame_records_are_the_c_layout() -> None:
    assert FRAME_DTYPE.itemsize == _rnn.CAN_FRAME_SIZE == 24
    assert (EXTENDED, ERROR, REMOTE, FD) == (1, 2, 4, 8)


@pytest.mark.parametrize("text", FRAMES + OTHER + BAD)
def test_each_message_as_python_can_converts_it(text: str) -> None:
    msg = python_can(text)
    got, counts = parse(text.encode())
    if msg is None:
        assert got == []
        assert counts["bad"] + counts["other"] == 1, counts
    else:
        assert got == [expected(msg)]
        assert counts == {"frames": 1, "bad": 0, "other": 0, "overflow": 0, "lost": 0, "held": 0}


def test_refusals_are_counted_by_kind() -> None:
    for kind, texts in (("other", OTHER), ("bad", BAD + STRICTER)):
        for text in texts:
            got, counts = parse(text.encode())
            assert got == [], text
            assert counts[kind] == 1, (text, counts)


def test_stamps_are_pythons_float_bit_for_bit() -> None:
    rng = random.Random(7)
    texts = [f"{rng.randrange(2**34)}.{rng.randrange(10**6):06d}" for _ in range(2000)]
    texts += [f"{rng.random() * 1e9:.{rng.randrange(1, 12)}f}" for _ in range(2000)]
    texts += ["0.1", "0.3", "9007199254740993", "1766000000.9999995", "1" * 30 + ".5"]
    stream = "".join(f"< frame 123 {t} 00 >" for t in texts).encode()
    got, _ = parse(stream)
    assert [r[0] for r in got] == [float(t) for t in texts]


def corpus_stream(garbage: bool = False) -> bytes:
    rng = random.Random(3)
    parts = []
    for text in FRAMES + OTHER + BAD:
        parts.append(text)
        if garbage and rng.random() < 0.5:
            parts.append("".join(rng.choice("xyz 0123\r\n!#") for _ in range(rng.randrange(1, 12))))
    return "".join(parts).encode()


def test_a_stream_split_at_every_byte_parses_as_whole() -> None:
    stream = corpus_stream(garbage=True)
    whole = parse(stream)
    assert whole[0] == [expected(m) for t in FRAMES if (m := python_can(t)) is not None]
    for k in range(len(stream) + 1):
        assert parse(stream, [k]) == whole, k


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 10_000), max_size=40))
def test_a_stream_cut_anywhere_parses_as_whole(cuts: list[int]) -> None:
    stream = corpus_stream(garbage=True)
    assert parse(stream, sorted(c % (len(stream) + 1) for c in cuts)) == parse(stream)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=8))
def test_arbitrary_bytes_never_crash_the_parser(data: bytes, cuts: list[int]) -> None:
    got, counts = parse(data, sorted(c % (len(data) + 1) for c in cuts))
    assert len(got) == counts["frames"] <= len(data) // _rnn.SCD_MIN_MSG + 1
    assert 0 <= counts["held"] < _rnn.SCD_BUF


def test_garbage_between_messages_is_counted_and_skipped() -> None:
    clean, _ = parse(corpus_stream())
    got, counts = parse(corpus_stream(garbage=True))
    assert got == clean
    assert counts["bad"] > len(BAD)  # each run of stray bytes is one more
    assert parse(b"x< ok >yy< ok >z")[1]["bad"] == 2  # the last run awaits its end
    assert parse(b"  \r\n< ok >\n\n< ok >\t")[1]["bad"] == 0  # whitespace is no stray


def test_a_new_message_before_the_end_abandons_the_old_one() -> None:
    got, counts = parse(b"< frame 123 1.0 00 < frame 124 2.0 01 >")
    assert [(r[1], r[0]) for r in got] == [(0x124, 2.0)]
    assert counts["bad"] == 1


def test_overlong_messages_are_dropped_to_their_end() -> None:
    head = b"< frame 123 1.0 "
    fits = head + b"AB" * ((_rnn.SCD_BUF - len(head) - 2) // 2) + b" >"
    assert len(fits) == _rnn.SCD_BUF
    longer = head + b"AB" * ((_rnn.SCD_BUF - len(head)) // 2) + b" >"
    after = b"< frame 7FF 2.0 01 >"
    stream = fits + longer + b"< frame 1 1.0 " + b"0" * 20_000 + b" >" + after
    whole = parse(stream)
    assert [(r[1], r[3], r[4]) for r in whole[0]] == [(0x123, 255, 255), (0x7FF, 1, 1)]
    assert whole[1]["overflow"] == 2
    assert parse(stream, list(range(0, len(stream), 97))) == whole
    assert parse(stream, [len(fits) + 5, len(fits) + len(longer) + 3]) == whole


def test_frames_beyond_max_are_counted_lost() -> None:
    parser = _rnn.ScdParser()
    out = np.zeros(3, FRAME_DTYPE)
    stream = b"".join(rawmode(k, True, b"", 1, k).encode() for k in range(10))
    assert parser.feed(stream, out) == 3
    assert [int(i) for i in out["can_id"]] == [0, 1, 2]
    assert parser.counts()["lost"] == 7


def test_the_binding_refuses_bad_buffers() -> None:
    parser = _rnn.ScdParser()
    with pytest.raises(TypeError, match="frames_out"):
        parser.feed(b"", [0] * 24)
    with pytest.raises(TypeError, match="frame records"):
        parser.feed(b"", np.zeros(6, np.float64))
    with pytest.raises(ValueError, match="whole records"):
        parser.feed(b"", bytearray(25))
    with pytest.raises(TypeError, match="frames_out"):
        parser.feed(b"", bytes(24))  # read-only
    with pytest.raises(TypeError, match="bytes-like"):
        parser.feed("< ok >", np.zeros(2, FRAME_DTYPE))
    with pytest.raises(TypeError):
        _rnn.ScdParser(1)  # type: ignore[call-arg]
    raw = bytearray(48)
    assert parser.feed(b"< frame 123 1.0 01 >", raw) == 1
    assert np.frombuffer(raw, FRAME_DTYPE)[0]["can_id"] == 0x123


# ---- socketcand end to end over loopback ----------------------------------------------------


def _python_can_reads(stream: bytes, count: int) -> list[can.Message]:
    """What python-can's socketcand bus reads of ``stream`` from a loopback server."""
    server = socket.create_server(("127.0.0.1", 0))
    ready = threading.Event()

    def serve() -> None:
        conn, _ = server.accept()
        with conn:
            conn.sendall(b"< hi >")
            conn.recv(256)
            conn.sendall(b"< ok >")
            conn.recv(256)
            conn.sendall(b"< ok >")
            ready.wait(5.0)  # the handshake read its replies: the stream comes alone
            conn.sendall(stream)
            ready.clear()
            ready.wait(5.0)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    port = server.getsockname()[1]
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
    try:
        ready.set()
        got: list[can.Message] = []
        deadline = time.monotonic() + 10.0
        while len(got) < count and time.monotonic() < deadline:
            msg = bus.recv(0.2)
            if msg is not None:
                got.append(msg)
        return got
    finally:
        ready.set()
        bus.shutdown()
        thread.join(5.0)
        server.close()


def test_the_stream_reads_as_python_cans_bus_reads_it() -> None:
    # python-can's own receive loop on the same bytes (it fails on the BAD ones and on a
    # server's "< error TEXT >", so they stay out; its buffer is a string, so only ASCII;
    # stray bytes hold no '<' or '>')
    rng = random.Random(11)
    texts = FRAMES * 3 + [t for t in OTHER if not t.startswith("< error")]
    rng.shuffle(texts)
    stream = "".join(t + rng.choice(["", " ", "\n", "zz"]) for t in texts).encode()
    want = sum(python_can(t) is not None for t in texts)
    from_python_can = _python_can_reads(stream, want)
    assert len(from_python_can) == want
    assert parse(stream)[0] == [expected(m) for m in from_python_can]


def _wait(what: Callable[[], bool], timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not what():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.01)


def _read_stream(stream: SocketcandStream, count: int, cap: int = 256) -> list[Record]:
    out = np.zeros(cap, FRAME_DTYPE)
    got: list[Record] = []
    deadline = time.monotonic() + 10.0
    while len(got) < count and time.monotonic() < deadline:
        select.select([stream], [], [], 0.2)
        got += records(out[: stream.read(out)])
    return got


@pytest.fixture
def relay(request: pytest.FixtureRequest) -> Iterator[tuple[SocketcandRelay, can.BusABC]]:
    channel = f"c_transport_{request.node.name}"
    with (
        can.Bus(interface="virtual", channel=channel) as served,
        can.Bus(interface="virtual", channel=channel) as sender,
        SocketcandRelay(served) as r,
    ):
        yield r, sender


def test_frames_arrive_as_a_python_can_socketcand_bus_reads_them(
    relay: tuple[SocketcandRelay, can.BusABC],
) -> None:
    r, sender = relay
    ours = SocketcandStream.open("127.0.0.1", r.port, "can0", timeout_s=5.0)
    theirs = can.Bus(interface="socketcand", host="127.0.0.1", port=r.port, channel="can0",
                     tcp_tune=True)  # fmt: skip
    try:
        _wait(lambda: r.clients == 2)
        rng = random.Random(1)
        sent = []
        for k in range(300):
            ext = k % 5 != 0
            msg = can.Message(
                arbitration_id=rng.getrandbits(29 if ext else 11),
                data=rng.randbytes(k % 9),
                is_extended_id=ext,
            )
            sent.append(msg)
            sender.send(msg)
        from_python_can: list[can.Message] = []
        deadline = time.monotonic() + 10.0
        while len(from_python_can) < len(sent) and time.monotonic() < deadline:
            if (m := theirs.recv(0.2)) is not None:
                from_python_can.append(m)
        got = _read_stream(ours, len(sent))
        assert got == [expected(m) for m in from_python_can]
        assert [(g[1], g[2], g[5][: g[4]]) for g in got] == [
            (m.arbitration_id, EXTENDED if m.is_extended_id else 0, bytes(m.data)) for m in sent
        ]
        stamps = [g[0] for g in got]
        assert stamps == sorted(stamps)  # the relay's time.time() at its send, to the us
        assert all(abs(t - time.time()) < 60 and round(t, 6) == t for t in stamps)
        assert ours.counts()["bad"] == 0
        assert r.client_sends == 0
    finally:
        theirs.shutdown()
        ours.close()


def test_a_small_frames_out_loses_nothing(relay: tuple[SocketcandRelay, can.BusABC]) -> None:
    r, sender = relay
    with SocketcandStream.open("127.0.0.1", r.port, "can0") as stream:
        _wait(lambda: r.clients == 1)
        for k in range(50):
            sender.send(can.Message(arbitration_id=k, data=b"\x01" * 8, is_extended_id=True))
        got = _read_stream(stream, 50, cap=3)
        assert [g[1] for g in got] == list(range(50))
        assert stream.counts()["lost"] == 0
        with pytest.raises(ValueError, match="2 or more"):
            stream.read(np.zeros(1, FRAME_DTYPE))


def test_a_closed_connection_is_an_error(relay: tuple[SocketcandRelay, can.BusABC]) -> None:
    r, _ = relay
    with SocketcandStream.open("127.0.0.1", r.port, "can0") as stream:
        _wait(lambda: r.clients == 1)
        r.stop()
        with pytest.raises(CanBusError, match="socketcand closed the connection"):
            _read_stream(stream, 10**6)


def _fake_server(replies: list[bytes]) -> tuple[socket.socket, threading.Thread]:
    """A server that sends each reply after reading one command (the first at once)."""
    server = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        with contextlib.suppress(OSError):
            conn, _ = server.accept()
            with conn:
                for k, reply in enumerate(replies):
                    if k:
                        conn.recv(256)
                    conn.sendall(reply)
                conn.recv(256)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return server, thread


def test_frames_right_after_the_handshake_are_kept() -> None:
    server, thread = _fake_server([b"< hi >", b"< ok >", b"< ok >< frame 123 1.000000 01 >"])
    with server, SocketcandStream.open("127.0.0.1", server.getsockname()[1], "can0") as stream:
        assert [g[1] for g in _read_stream(stream, 1)] == [0x123]
    thread.join(5.0)


@pytest.mark.parametrize(
    ("replies", "match"),
    [
        ([b"< hi >", b"< error could not open bus >"],
         r"expected '< ok >' after < open can0 >, got '< error could not open bus >': does "
         r"the server serve channel 'can0'\?"),
        ([b"< hello >"], r"expected '< hi >' after connecting, got '< hello >'"),
        ([b"< hi >", b"< ok >", b"< ok"], r"no '< ok >' after < rawmode > in time"),
        ([b"x" * 300], r"expected '< hi >' after connecting, got b'xxx"),
    ],
)  # fmt: skip
def test_unexpected_replies_are_errors(replies: list[bytes], match: str) -> None:
    server, thread = _fake_server(replies)
    with server, pytest.raises(CanBusError, match=match):
        open_socketcand("127.0.0.1", server.getsockname()[1], "can0", timeout_s=0.5)
    thread.join(5.0)


def test_connection_errors_name_the_address() -> None:
    closed = socket.socket()
    closed.bind(("127.0.0.1", 0))
    port = closed.getsockname()[1]
    closed.close()
    with pytest.raises(CanBusError, match=rf"socketcand:127.0.0.1:{port}/can0: connection refused"):
        open_socketcand("127.0.0.1", port, "can0", timeout_s=1.0)
    with socket.create_server(("127.0.0.1", 0)) as silent:  # listens, never answers
        port = silent.getsockname()[1]
        with pytest.raises(CanBusError, match=r"no '< hi >' after connecting in time"):
            open_socketcand("127.0.0.1", port, "can0", timeout_s=0.3)
    with pytest.raises(CanBusError, match="an interface name"):
        open_socketcand("127.0.0.1", port, "can 0")


def test_a_channel_the_relay_does_not_serve(relay: tuple[SocketcandRelay, can.BusABC]) -> None:
    r, _ = relay
    with pytest.raises(CanBusError, match=r"closed the connection after < open can1 >: does"):
        open_socketcand("127.0.0.1", r.port, "can1")
