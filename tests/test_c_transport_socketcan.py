"""The C path's SocketCAN reader (``_rnn.socketcan_read``, ``c_transport.open_socketcan``).

The recvmmsg path is exercised here on a loopback UDP socket, which delivers datagrams laid
out as ``struct can_frame`` with the same kernel stamps and drop count. The tests that need a
real ``vcan0`` carry the ``needs_vcan`` marker: they skip without one, under ``CI=true`` too
(CI machines have no vcan module: the exemption tests/conftest.py grants by name), and
``deploy/check-vcan.sh`` brings vcan0 up and runs them on the Pi.
"""

from __future__ import annotations

import errno
import os
import select
import shutil
import socket
import struct
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from conftest import require_tool
from numpy.typing import NDArray

from companion import _rnn
from companion.errors import CanBusError
from companion.io.dronecan import ESC_STATUS_ID, NODE_STATUS_ID, c_transport
from companion.io.dronecan.c_transport import open_socketcan
from companion.io.dronecan.can_bus import open_bus, telemetry_filters
from companion.io.dronecan.frame_array import ERROR, EXTENDED, FD, FRAME_DTYPE, REMOTE

VCAN = "vcan0"
CHECK = Path(__file__).resolve().parents[1] / "deploy" / "check-vcan.sh"
Record = tuple[float, int, int, int, int, bytes]
SO_TIMESTAMPNS = 35
"""asm-generic/socket.h (x86-64 and arm64 alike); Python's socket module lacks it."""


def records(frames: NDArray[np.void]) -> list[Record]:
    """t, can_id, flags, dlc, n and the 8 data bytes of each record (no hypothesis import:
    the Pi runs this file with pytest alone)."""
    return [
        (float(f["t"]), int(f["can_id"]), int(f["flags"]), int(f["dlc"]), int(f["n"]),
         bytes(f["data"]))
        for f in frames
    ]  # fmt: skip


def _wait(what: Callable[[], bool], timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not what():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.01)


def test_the_deploy_check_is_shellcheck_clean_and_dry_runs() -> None:
    shellcheck = shutil.which("shellcheck")
    require_tool(shellcheck is not None, "shellcheck", "apt-get install -y shellcheck")
    assert shellcheck is not None
    lint = subprocess.run([shellcheck, str(CHECK)], capture_output=True, text=True, timeout=60,
                          check=False)  # fmt: skip
    assert lint.returncode == 0, lint.stdout + lint.stderr
    dry = subprocess.run(["bash", str(CHECK), "--dry-run"], capture_output=True, text=True,
                         timeout=60, check=False)  # fmt: skip
    assert dry.returncode == 0, dry.stderr
    for step in ("+ modprobe vcan", "type vcan", "-m needs_vcan", "nothing was checked"):
        assert step in dry.stdout, step


def test_a_missing_interface_is_open_buss_error() -> None:
    with pytest.raises(CanBusError) as ours:
        open_socketcan("nonexistent0")
    with pytest.raises(CanBusError) as theirs:
        open_bus("socketcan:nonexistent0")
    assert str(ours.value) == str(theirs.value)
    assert "no network interface 'nonexistent0'" in str(ours.value)


def test_no_socketcan_in_the_kernel_is_said(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(c_transport, "_check_socketcan", lambda channel: None)
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        match = "no network interface"  # this kernel has AF_CAN: the bind fails
    except OSError:
        match = r"this kernel has no SocketCAN support \(modprobe can can_raw"
    with pytest.raises(CanBusError, match=match):
        open_socketcan("nonexistent0")


CAN_FRAME = struct.Struct("=IB3x8s")
CANFD_FRAME = struct.Struct("=IBB2x64s")


@pytest.fixture
def udp() -> Iterator[tuple[socket.socket, socket.socket]]:
    """A loopback datagram pair: struct can_frame layouts through recvmmsg, kernel-stamped."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with rx, tx:
        rx.bind(("127.0.0.1", 0))
        _rnn.socketcan_setup(rx.fileno())
        rx.setblocking(False)
        tx.connect(rx.getsockname())
        yield rx, tx


def _ready(sock: socket.socket) -> None:
    assert select.select([sock], [], [], 5.0)[0], "nothing arrived"


def test_recvmmsg_reads_frames_flags_and_stamps(udp: tuple[socket.socket, socket.socket]) -> None:
    rx, tx = udp
    out = np.zeros(8, FRAME_DTYPE)
    assert _rnn.socketcan_read(rx.fileno(), out) == 0  # nothing waiting
    cases = [
        (0x80000000 | 0x1040A7, 8, bytes(range(8)), (0x1040A7, EXTENDED)),
        (0x123, 3, b"\x01\x02\x03", (0x123, 0)),
        (0x40000000 | 0x7FF, 0, b"", (0x7FF, REMOTE)),
        (0x20000000 | 0x004, 8, b"\x00" * 8, (0x004, ERROR)),
        (0xFFFFFFFF, 8, b"\xff" * 8, (0x1FFFFFFF, EXTENDED | REMOTE | ERROR)),
    ]
    before = time.time()
    for raw_id, dlc, data, _ in cases:
        tx.send(CAN_FRAME.pack(raw_id, dlc, data))
    tx.send(CANFD_FRAME.pack(0x80000000 | 0x42, 12, 0, bytes(range(12))))
    tx.send(b"\x00" * 8)  # shorter than a can_frame: no frame
    after = time.time()
    _ready(rx)
    peeked = rx.recvmsg(72, socket.CMSG_SPACE(16), socket.MSG_PEEK)[1]
    sec, nsec = struct.unpack("@ll", peeked[0][2][:16])
    _wait(lambda: len(select.select([rx], [], [], 0)[0]) == 1)
    n = 0
    deadline = time.monotonic() + 5.0
    while n < len(cases) + 1 and time.monotonic() < deadline:
        n += _rnn.socketcan_read(rx.fileno(), out[n:])
    got = records(out[:n])
    assert [(g[1], g[2]) for g in got[:-1]] == [c[3] for c in cases]
    assert [g[5][: g[4]] for g in got[:-1]] == [c[2] for c in cases]
    assert got[-1][1:5] == (0x42, EXTENDED | FD, 12, 12)
    assert got[-1][5] == bytes(range(8))
    assert got[0][0] == sec + nsec * 1e-9  # python-can's rule, bit for bit
    assert all(before - 1e-3 <= g[0] <= after + 1e-3 for g in got)


def test_recvmmsg_takes_a_batch_of_64(udp: tuple[socket.socket, socket.socket]) -> None:
    rx, tx = udp
    for k in range(100):
        tx.send(CAN_FRAME.pack(0x80000000 | k, 1, bytes([k])))
    out = np.zeros(200, FRAME_DTYPE)
    got: list[int] = []
    reads = []
    deadline = time.monotonic() + 5.0
    while len(got) < 100 and time.monotonic() < deadline:
        select.select([rx], [], [], 0.1)
        n = _rnn.socketcan_read(rx.fileno(), out)
        reads.append(n)
        got += [int(i) for i in out["can_id"][:n]]
    assert got == list(range(100))
    assert max(reads) == _rnn.SOCKETCAN_BATCH == 64


def test_the_kernels_drop_count_comes_with_the_frames(
    udp: tuple[socket.socket, socket.socket],
) -> None:
    rx, tx = udp
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # the smallest: frames drop
    for k in range(200):
        tx.send(CAN_FRAME.pack(k, 0, b""))
    drops = np.zeros(1, np.uint32)
    out = np.zeros(64, FRAME_DTYPE)
    first = 0
    while (n := _rnn.socketcan_read(rx.fileno(), out, drops)) > 0:
        first += n
    assert 0 < first < 200
    tx.send(CAN_FRAME.pack(999, 0, b""))  # a frame queued after the drops carries their count
    _ready(rx)
    assert _rnn.socketcan_read(rx.fileno(), out, drops) == 1
    assert int(drops[0]) == 200 - first


def test_socketcan_read_errors_are_oserrors() -> None:
    out = np.zeros(4, FRAME_DTYPE)
    r, w = os.pipe()
    os.close(w)
    with pytest.raises(OSError, match=os.strerror(errno.ENOTSOCK)) as not_socket:
        _rnn.socketcan_read(r, out)
    assert not_socket.value.errno == errno.ENOTSOCK
    os.close(r)
    with pytest.raises(OSError, match=os.strerror(errno.EBADF)) as closed:
        _rnn.socketcan_read(r, out)
    assert closed.value.errno == errno.EBADF
    with pytest.raises(ValueError, match="not a file descriptor"):
        _rnn.socketcan_read(-1, out)
    with pytest.raises(TypeError, match="uint32"):
        _rnn.socketcan_read(0, out, np.zeros(1, np.float32))


@pytest.fixture
def vcan() -> Iterator[tuple[socket.socket, can.BusABC]]:
    """Our socket (the telemetry filters) and a python-can bus that sends on vcan0."""
    sock = open_socketcan(VCAN, telemetry_filters())
    with sock, can.Bus(interface="socketcan", channel=VCAN) as bus:
        yield sock, bus


def _status_id(node: int) -> int:
    return (16 << 24) | (ESC_STATUS_ID << 8) | node


def _read(sock: socket.socket, count: int, cap: int = 256) -> list[Record]:
    out = np.zeros(cap, FRAME_DTYPE)
    got: list[Record] = []
    deadline = time.monotonic() + 5.0
    while len(got) < count and time.monotonic() < deadline:
        select.select([sock], [], [], 0.1)
        got += records(out[: _rnn.socketcan_read(sock.fileno(), out)])
    return got


@pytest.mark.needs_vcan
def test_vcan_a_frame_python_can_sent_with_the_kernels_stamp(
    vcan: tuple[socket.socket, can.BusABC],
) -> None:
    sock, bus = vcan
    assert sock.getsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS) == 1
    with can.Bus(interface="socketcan", channel=VCAN) as listener:  # python-can's own reader
        before = time.time()
        bus.send(can.Message(arbitration_id=_status_id(42), data=bytes(range(8))))
        got = _read(sock, 1)
        theirs = listener.recv(2.0)
        after = time.time()
    assert theirs is not None
    assert [g[1:] for g in got] == [(_status_id(42), EXTENDED, 8, 8, bytes(range(8)))]
    # one skb, stamped once at netif_rx: the two sockets see the same kernel stamp
    assert got[0][0] == theirs.timestamp
    assert before <= got[0][0] <= after


@pytest.mark.needs_vcan
def test_vcan_the_filters_drop_foreign_ids(vcan: tuple[socket.socket, can.BusABC]) -> None:
    sock, bus = vcan
    bus.send(can.Message(arbitration_id=(1063 << 8) | 5, data=b"\x01"))  # another type
    bus.send(can.Message(arbitration_id=(ESC_STATUS_ID << 8) | 5, is_extended_id=False, data=b""))
    bus.send(can.Message(arbitration_id=(ESC_STATUS_ID << 8) | 0x80 | 5, data=b"\x02"))  # service
    bus.send(can.Message(arbitration_id=(NODE_STATUS_ID << 8) | 7, data=b"\x03"))
    # frames arrive in order: a foreign one the filters let through would come first
    got = _read(sock, 1)
    assert [g[1] for g in got] == [(NODE_STATUS_ID << 8) | 7]
    assert _rnn.socketcan_read(sock.fileno(), np.zeros(8, FRAME_DTYPE)) == 0


@pytest.mark.needs_vcan
def test_vcan_recvmmsg_takes_a_batch_of_64(vcan: tuple[socket.socket, can.BusABC]) -> None:
    sock, bus = vcan
    with can.Bus(interface="socketcan", channel=VCAN) as listener:
        for k in range(100):
            bus.send(can.Message(arbitration_id=_status_id(k % 128), data=bytes([k])))
        # each frame reaches every socket in one pass: once python-can's reader has all 100,
        # ours holds them too
        heard = [m for _ in range(100) if (m := listener.recv(2.0)) is not None]
        assert len(heard) == 100
    out = np.zeros(200, FRAME_DTYPE)
    reads = [_rnn.socketcan_read(sock.fileno(), out)]
    data = [int(b) for b in out["data"][: reads[0], 0]]
    while (n := _rnn.socketcan_read(sock.fileno(), out)) > 0:
        reads.append(n)
        data += [int(b) for b in out["data"][:n, 0]]
    assert reads[:2] == [64, 36]
    assert data == list(range(100))


@pytest.mark.needs_vcan
def test_vcan_interface_down_is_an_error(vcan: tuple[socket.socket, can.BusABC]) -> None:
    if os.geteuid() != 0:
        pytest.skip("taking vcan0 down needs root (deploy/check-vcan.sh runs as root)")
    sock, _ = vcan
    subprocess.run(["ip", "link", "set", VCAN, "down"], check=True, timeout=10)
    try:
        with pytest.raises(OSError, match=os.strerror(errno.ENETDOWN)) as down:
            _read(sock, 10**6)
        assert down.value.errno == errno.ENETDOWN
    finally:
        subprocess.run(["ip", "link", "set", VCAN, "up"], check=True, timeout=10)
