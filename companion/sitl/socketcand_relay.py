"""A tiny socketcand server: one python-can bus served over TCP, so that a process of its own
(``companion run`` with ``[can] bus = "socketcand:127.0.0.1:PORT/can0"``) reads a simulated
aircraft's CAN traffic from another process, as it reads a CAN HAT on the Pi.

It speaks the part of socketcand's ASCII protocol that python-can's ``socketcand`` interface
uses: ``< hi >`` on connect, ``< open CHANNEL >`` and ``< rawmode >`` each answered ``< ok >``,
then ``< frame ID SECONDS DATA >`` for every frame on the bus. A client's ``< send ... >`` is
counted (:attr:`SocketcandRelay.client_sends`) and never put on the bus: the service must
never transmit, and the benchmark and tests check this count.

Frames carry ``time.time()`` at the relay's send as their timestamp, as SocketCAN's kernel
stamps are wall time: the service's ``source`` latency (receive stamp to decision) is then
measured across the two processes. Loopback only (tests and benchmarks); bounded: a client that
stops reading is dropped once its buffer holds ``max_buffer`` bytes.
"""

from __future__ import annotations

import contextlib
import random
import socket
import threading
import time

import can

from companion.io.dronecan import RAW_COMMAND_ID


class SocketcandRelay:
    """Serve ``bus`` (its received frames) to socketcand clients on ``host:port``.

    Args:
        bus: the bus whose traffic is served (e.g. a python-can virtual bus end).
        host: loopback address.
        port: 0 picks a free one (:attr:`port` says which).
        channel: the channel name clients must open.
        unrelated_per_s: this many frames/s of other traffic mixed in (random 29-bit ids of
            other DroneCAN types, 8 random bytes), as a busy bus carries them: generated here,
            in the relay's own thread, so they load the service and not the simulated bus.
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        channel: str = "can0",
        unrelated_per_s: int = 0,
    ) -> None:
        self.unrelated_per_s = unrelated_per_s
        self.unrelated_sent = 0
        self.bus = bus
        self.channel = channel
        self._server = socket.create_server((host, port))
        self._server.settimeout(0.1)
        self.port: int = self._server.getsockname()[1]
        self._clients: list[socket.socket] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.frames = 0
        self.client_sends = 0
        """``< send >`` commands received from clients (a service must send none)."""
        self.dropped_clients = 0
        self._threads = [
            threading.Thread(target=self._accept, name="socketcand-accept", daemon=True),
            threading.Thread(target=self._pump, name="socketcand-pump", daemon=True),
        ]

    def start(self) -> SocketcandRelay:
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        with self._lock:
            for c in self._clients:
                with contextlib.suppress(OSError):
                    c.close()
            self._clients.clear()
        self._server.close()

    def __enter__(self) -> SocketcandRelay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=self._handshake, args=(conn,), daemon=True).start()

    def _handshake(self, conn: socket.socket) -> None:
        try:
            conn.settimeout(5.0)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.sendall(b"< hi >")
            if not self._expect(conn, f"< open {self.channel} >"):
                conn.close()
                return
            conn.sendall(b"< ok >")
            if not self._expect(conn, "< rawmode >"):
                conn.close()
                return
            conn.sendall(b"< ok >")
        except OSError:
            conn.close()
            return
        with self._lock:
            self._clients.append(conn)
        # count what the client sends from now on (it must send nothing)
        conn.settimeout(0.2)
        while not self._stop.is_set():
            try:
                data = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            self.client_sends += data.count(b"< send ")
        self._drop(conn)

    @staticmethod
    def _expect(conn: socket.socket, text: str) -> bool:
        got = b""
        while b">" not in got:
            chunk = conn.recv(256)
            if not chunk:
                return False
            got += chunk
        return got.decode("ascii", "replace").strip() == text

    def _drop(self, conn: socket.socket) -> None:
        with self._lock:
            if conn in self._clients:
                self._clients.remove(conn)
        with contextlib.suppress(OSError):
            conn.close()

    def _pump(self) -> None:
        rng = random.Random(5)
        per_tick = self.unrelated_per_s / 100.0
        owed = 0.0
        t_tick = time.monotonic() + 0.01
        while not self._stop.is_set():
            msg = self.bus.recv(0.002 if per_tick else 0.05)
            lines = []
            if msg is not None:
                lines.append(self.encode(msg, time.time()))
            now = time.monotonic()
            if per_tick and now >= t_tick:
                t_tick += 0.01
                owed += per_tick
                while owed >= 1.0:
                    owed -= 1.0
                    lines.append(self._unrelated(rng))
                    self.unrelated_sent += 1
            if not lines:
                continue
            data = b"".join(lines)
            self.frames += len(lines)
            with self._lock:
                clients = list(self._clients)
            for c in clients:
                try:
                    c.sendall(data)
                except OSError:
                    self.dropped_clients += 1
                    self._drop(c)

    @staticmethod
    def _unrelated(rng: random.Random) -> bytes:
        can_id = rng.getrandbits(29)
        if (can_id >> 8) & 0xFFFF == RAW_COMMAND_ID:
            can_id ^= 1 << 8  # another commander would be another test
        data = rng.getrandbits(64).to_bytes(8, "little")
        return f"< frame {can_id:08X} {time.time():.6f} {data.hex().upper()} >".encode()

    @staticmethod
    def encode(msg: can.Message, stamp: float) -> bytes:
        """One ``< frame >`` line: python-can's parser takes an 8-digit id as extended."""
        can_id = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        return f"< frame {can_id} {stamp:.6f} {bytes(msg.data).hex().upper()} >".encode()
