"""The CAN transports of the C live path: sockets opened here, frames read and parsed in C.

The live path reads frames without a Python object per frame (issue 29): a SocketCAN ``CAN_RAW``
socket read with ``recvmmsg`` (``companion._rnn.socketcan_read``: the kernel's receive stamps
and acceptance filters), or a socketcand TCP stream in rawmode parsed by
``companion._rnn.ScdParser``, both into :data:`~companion.io.dronecan.frame_array.FRAME_DTYPE`
records (``cext/cmp_can.h``). This module opens those sockets, with the errors
:func:`~companion.io.dronecan.can_bus.open_bus` gives for the same mistakes, and
:class:`SocketcandStream` reads a socketcand stream from Python (tests, tools; the live path's
reader thread does the same in C).

- :func:`open_socketcan`: as python-can's ``socketcan`` bus opens it (error frames on, the
  acceptance filters packed as python-can packs them), plus ``socketcan_setup`` (stamps, the
  kernel's drop count, the receive buffer), non-blocking.
- :func:`open_socketcand`: the handshake python-can's ``socketcand`` bus makes (``< hi >``,
  ``< open CHANNEL >`` / ``< ok >``, ``< rawmode >`` / ``< ok >``), ``TCP_NODELAY`` as its
  ``tcp_tune`` sets, non-blocking. A socketcand server does not filter: every frame on its bus
  arrives, and the C decoder refuses the foreign types cheaply.
"""

from __future__ import annotations

import contextlib
import errno
import re
import socket
import time
from typing import Final, Self

import can
import numpy as np
from can.interfaces.socketcan.utils import pack_filters
from numpy.typing import NDArray

from companion import _rnn
from companion.errors import CanBusError
from companion.io.dronecan.can_bus import HOW_TO, _check_socketcan

CAN_RAW_ERR_FILTER: Final = 2
"""``linux/can/raw.h``: which error classes reach the socket (Python's socket module lacks it)."""
ALL_ERRORS: Final = 0x1FFFFFFF
"""``CAN_ERR_MASK``: every error class, as python-can enables them."""
MAX_REPLY: Final = 256
"""Longest handshake reply read (python-can reads one ``recv(256)``)."""
RECV_BYTES: Final = 65536
"""Most bytes :meth:`SocketcandStream.read` takes from the socket at once."""
_CHANNEL = re.compile(r"[^\s<>]+\Z")


def open_socketcan(
    channel: str, can_filters: can.typechecking.CanFilters | None = None
) -> socket.socket:
    """A bound, non-blocking ``CAN_RAW`` socket on ``channel`` for ``_rnn.socketcan_read``.

    Args:
        channel: the interface (``can0``).
        can_filters: python-can acceptance filters, applied by the kernel (pass
            :func:`~companion.io.dronecan.can_bus.telemetry_filters`); None: every frame.

    Raises:
        CanBusError: the interface is missing, down or not CAN, the kernel has no SocketCAN,
            or the socket cannot be set up (the message says what to do).
    """
    where = f"socketcan:{channel}"
    _check_socketcan(channel)
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            raise CanBusError(
                f"{where}: this kernel has no SocketCAN support (modprobe can can_raw; {HOW_TO})"
            ) from exc
        raise CanBusError(f"{where}: cannot open: {exc.strerror or exc} ({HOW_TO})") from exc
    try:
        # error frames reach the decoder (it counts them), as python-can's bus enables them
        sock.setsockopt(socket.SOL_CAN_RAW, CAN_RAW_ERR_FILTER, ALL_ERRORS)
        if can_filters:
            sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, pack_filters(can_filters))
        _rnn.socketcan_setup(sock.fileno())
        sock.bind((channel,))
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.ENODEV:
            raise CanBusError(f"{where}: no network interface {channel!r} ({HOW_TO})") from exc
        raise CanBusError(f"{where}: cannot open: {exc.strerror or exc} ({HOW_TO})") from exc
    return sock


def open_socketcand(host: str, port: int, channel: str, timeout_s: float = 5.0) -> socket.socket:
    """A connected, non-blocking socket to a socketcand server in rawmode on ``channel``.

    The handshake reads its replies a byte at a time up to each ``>``, so that frames the
    server sends right after its last ``< ok >`` stay in the socket for the parser.

    Args:
        host, port: the server (an IPv4 or IPv6 address or a name).
        channel: the interface the server serves (``can0``).
        timeout_s: for the connection and the whole handshake.

    Raises:
        CanBusError: refused, no answer within ``timeout_s``, the connection closed, or a reply
            the protocol does not give; the message names the address and what to check.
    """
    where = f"socketcand:{host}:{port}/{channel}"
    if not _CHANNEL.match(channel) or not channel.isascii():
        raise CanBusError(f"{where}: the channel must be an interface name such as can0")
    deadline = time.monotonic() + timeout_s
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except ConnectionRefusedError as exc:
        raise CanBusError(
            f"{where}: connection refused: is socketcand (or the relay) running and listening "
            f"on port {port} of {host}? ({HOW_TO})"
        ) from exc
    except TimeoutError as exc:
        raise CanBusError(
            f"{where}: no connection within {timeout_s:g} s: is {host} up and port {port} "
            f"open? ({HOW_TO})"
        ) from exc
    except OSError as exc:
        raise CanBusError(f"{where}: cannot connect: {exc.strerror or exc} ({HOW_TO})") from exc
    try:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        _expect(sock, "< hi >", "connecting", where, deadline)
        for command in (f"< open {channel} >", "< rawmode >"):
            sock.sendall(command.encode("ascii"))
            hint = f": does the server serve channel {channel!r}?" if "open" in command else ""
            _expect(sock, "< ok >", command, where, deadline, hint)
        sock.setblocking(False)
    except CanBusError:
        sock.close()
        raise
    except OSError as exc:
        sock.close()
        raise CanBusError(f"{where}: handshake failed: {exc.strerror or exc} ({HOW_TO})") from exc
    return sock


def _expect(
    sock: socket.socket, text: str, after: str, where: str, deadline: float, hint: str = ""
) -> None:
    """Read one reply, up to its ``>`` and not a byte further, and check it is ``text``."""
    got = bytearray()
    while not got.endswith(b">"):
        if len(got) >= MAX_REPLY:
            raise CanBusError(f"{where}: expected '{text}' after {after}, got {bytes(got)!r}...")
        left = deadline - time.monotonic()
        if left <= 0:
            raise CanBusError(f"{where}: no '{text}' after {after} in time: is it socketcand?")
        sock.settimeout(left)
        try:
            byte = sock.recv(1)
        except TimeoutError as exc:
            raise CanBusError(
                f"{where}: no '{text}' after {after} in time: is it socketcand?"
            ) from exc
        if not byte:
            raise CanBusError(f"{where}: the server closed the connection after {after}{hint}")
        got += byte
    reply = got.decode("ascii", "replace").strip()
    if reply != text:
        raise CanBusError(f"{where}: expected '{text}' after {after}, got '{reply}'{hint}")


class SocketcandStream:
    """A socketcand connection read into frame records: the socket and its ``ScdParser``.

    Args:
        sock: a socket :func:`open_socketcand` made (non-blocking).
        where: the address, for the errors.
    """

    def __init__(self, sock: socket.socket, where: str = "socketcand") -> None:
        self.sock = sock
        self.where = where
        self.parser = _rnn.ScdParser()
        self._buf = bytearray(RECV_BYTES)
        self._view = memoryview(self._buf)
        # python-can's tcp_tune acknowledges at once after each read, so that a server that
        # batches with Nagle's algorithm is not held by a delayed ACK
        self._quickack: int | None = getattr(socket, "TCP_QUICKACK", None)

    @classmethod
    def open(cls, host: str, port: int, channel: str, timeout_s: float = 5.0) -> Self:
        """:func:`open_socketcand`, then the stream (the same errors)."""
        return cls(
            open_socketcand(host, port, channel, timeout_s), f"socketcand:{host}:{port}/{channel}"
        )

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self, frames_out: NDArray[np.void]) -> int:
        """Parse what the socket holds now into ``frames_out`` (FRAME_DTYPE records, at
        least 2); the number of frames, 0 if nothing was waiting. Reads at most as many bytes
        as ``frames_out`` can take the frames of, so no frame is ever lost to its size.

        Raises:
            CanBusError: the server closed the connection, or the socket failed.
            ValueError: ``frames_out`` holds fewer than 2 records.
        """
        cap = frames_out.nbytes // _rnn.CAN_FRAME_SIZE
        if cap < 2:
            raise ValueError(f"read: frames_out holds {cap} frame records; it needs 2 or more")
        nbytes = min(RECV_BYTES, (cap - 1) * _rnn.SCD_MIN_MSG)
        try:
            got = self.sock.recv_into(self._view[:nbytes])
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError as exc:
            raise CanBusError(f"{self.where}: cannot read: {exc.strerror or exc}") from exc
        if got == 0:
            raise CanBusError(f"{self.where}: socketcand closed the connection")
        if self._quickack is not None:
            with contextlib.suppress(OSError):
                self.sock.setsockopt(socket.IPPROTO_TCP, self._quickack, 1)
        return self.parser.feed(self._view[:got], frames_out)

    def counts(self) -> dict[str, int]:
        """The parser's counts: frames, bad, other, overflow, lost, held."""
        return self.parser.counts()

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
