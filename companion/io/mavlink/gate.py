"""Only the configured flight controller is the vehicle: the MAVLink source gate.

MAVSDK listening on ``udpin://`` takes every datagram that reaches its port, from any address,
and a message with the vehicle's system id is the vehicle to it: a second sender on another
UDP port that says "disarmed" or "descending at 15 m/s" is merged into the vehicle state
(issue 27, finding 3), and MAVSDK's telemetry API does not say where a message came from. So
the service owns the UDP socket itself and MAVSDK sits behind it:

    flight controller (mavlink-router) --UDP--> [gate: the params' address]
        --only the vehicle's messages--> MAVSDK (``udpin://127.0.0.1:<private port>``)

:class:`SourceGuard` (no I/O) decides per MAVLink frame: the vehicle is one system id, one
autopilot component (set in the params, or learned from the first autopilot HEARTBEAT of that
system) plus the parachute component, heard from one source address (set in the params, fixed
by a ``udpout://`` URL, or learned: the one address that has spoken with the vehicle's ids,
an autopilot HEARTBEAT among it, for ``confirm_s`` with no other address doing so; two at once
and neither is the vehicle until one is alone). Everything else is dropped and
counted by why: bytes that are no MAVLink frame (a bad length or CRC), another system id,
another component, the vehicle's ids from another address. A source that changes (the old one
silent for ``confirm_s``, a new one speaking with the vehicle's ids: mavlink-router restarted
on a new port, or someone else) is an event; nothing of the new source reaches MAVSDK, so the
vehicle state goes stale, until the new source has spoken for ``confirm_s`` with the old one
still silent; then it is the vehicle, and that is an event too. A source pinned in the params
never changes.

:class:`UdpGate` carries the decisions out on its own thread (so a stalled event loop never
delays the vehicle's stream): one public socket where the params say, one private socket
``connect()``-ed to MAVSDK's private loopback port (the kernel then delivers to it only what
MAVSDK sends), MAVSDK's traffic relayed to the vehicle's source only.
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as _mav2
from pymavlink.generator.mavcrc import x25crc

__all__ = [
    "Frame",
    "GateEvent",
    "SourceGuard",
    "UdpGate",
    "format_address",
    "gate_addresses",
    "split_frames",
]

Address = tuple[str, int]

_V2, _V1 = 0xFD, 0xFE
_HEARTBEAT = 0
_MAV_AUTOPILOT_INVALID = 8
_MAX_HEARD = 16  # addresses remembered at once (a flood of spoofed ones evicts the oldest)
#: crc_extra of every message id pymavlink's ``common`` knows (a frame of an unknown id cannot
#: be checked: it is taken on its header alone, and only from the vehicle's own source).
_CRC_EXTRA: dict[int, int] = {i: int(c.crc_extra) for i, c in _mav2.mavlink_map.items()}


@dataclass(frozen=True, slots=True)
class Frame:
    """One MAVLink frame of a datagram: who sent it, what it is, where its bytes are."""

    sysid: int
    compid: int
    msgid: int
    start: int
    end: int
    autopilot: int = -1
    """HEARTBEAT's MAV_AUTOPILOT (-1 for any other message)."""


@dataclass(frozen=True, slots=True)
class GateEvent:
    """What the gate tells the service: ``kind`` is ``vehicle_source_changed`` or
    ``vehicle_source_confirmed`` (:data:`companion.kinds.VEHICLE_EVENTS`); ``source`` the new
    source, ``previous`` the old one ("host:port")."""

    t: float
    kind: str
    source: str
    previous: str


def format_address(addr: Address | None) -> str:
    """``host:port`` (``[host]:port`` for IPv6), "" for None."""
    if addr is None:
        return ""
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def split_frames(data: bytes) -> tuple[list[Frame], bool]:
    """The MAVLink 1/2 frames of a datagram, from its first byte; and whether bytes were left
    that are no valid frame (garbage: a wrong start byte, a length beyond the datagram, a bad
    CRC). Frames after garbage are not looked for: a datagram is whole frames or suspect."""
    frames: list[Frame] = []
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == _V2 and i + 10 <= n:
            length = data[i + 1]
            header, signed = 10, 13 if data[i + 2] & 0x01 else 0
            sysid, compid = data[i + 5], data[i + 6]
            msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        elif magic == _V1 and i + 6 <= n:
            length = data[i + 1]
            header, signed = 6, 0
            sysid, compid, msgid = data[i + 3], data[i + 4], data[i + 5]
        else:
            return frames, True
        end = i + header + length + 2 + signed
        if end > n:
            return frames, True
        extra = _CRC_EXTRA.get(msgid)
        if extra is not None:
            crc = x25crc(data[i + 1 : i + header + length])
            crc.accumulate(bytes((extra,)))
            got = data[i + header + length] | data[i + header + length + 1] << 8
            if crc.crc != got:
                return frames, True
        autopilot = -1
        if msgid == _HEARTBEAT:
            # payload: custom_mode u32, type, autopilot, ...; MAVLink 2 trims trailing zeros
            autopilot = data[i + header + 5] if length > 5 else 0
        frames.append(Frame(sysid, compid, msgid, i, end, autopilot))
        i = end
    return frames, False


class SourceGuard:
    """Which MAVLink frames are the vehicle's (no I/O; times on the caller's clock, s).

    Args:
        system_id: the vehicle's system id (params ``mavlink.system_id``).
        component_id: the autopilot's component id; 0: learned from the first HEARTBEAT of
            ``system_id`` whose autopilot is not MAV_AUTOPILOT_INVALID.
        parachute_component_id: also the vehicle's (its HEARTBEAT and its COMMAND_ACKs).
        source: the vehicle's address, pinned (never changes); None: learned, and changed,
            only as the module docstring says.
        confirm_s: how long the old source must be silent, and the new one heard, s.
        on_event: called (on the caller's thread) with each :class:`GateEvent`.
    """

    def __init__(
        self,
        *,
        system_id: int,
        component_id: int = 0,
        parachute_component_id: int = 161,
        source: Address | None = None,
        confirm_s: float = 1.0,
        on_event: Callable[[GateEvent], None] | None = None,
    ) -> None:
        if not 1 <= system_id <= 255 or not 0 <= component_id <= 255:
            raise ValueError(f"MAVLink ids {system_id}/{component_id} outside 1..255 / 0..255")
        if not confirm_s > 0.0:
            raise ValueError(f"confirm_s {confirm_s} must be above 0")
        self.system_id = system_id
        self.component_id = component_id
        self.parachute_component_id = parachute_component_id
        self.source: Address | None = source
        self.pinned = source is not None
        self.confirm_s = float(confirm_s)
        self._on_event = on_event
        self._source_t = -float("inf")  # the newest frame from the source
        self._changing = False  # the source fell silent and someone else speaks as it
        # the addresses other than the source that spoke with the vehicle's ids:
        # (first heard, last heard, an autopilot HEARTBEAT among it)
        self._heard: dict[Address, tuple[float, float, bool]] = {}
        self.rogues: set[Address] = set()
        """Addresses that spoke with the vehicle's ids and were refused (the log names each
        once)."""
        self.stats: dict[str, int] = {
            "rx_datagrams": 0,
            "rx_forwarded": 0,
            "rx_garbage": 0,
            "rx_foreign_system": 0,
            "rx_foreign_component": 0,
            "rx_other_source": 0,
            "rx_unconfirmed": 0,
            "source_changes": 0,
        }

    def datagram(self, t: float, addr: Address, data: bytes) -> bytes:
        """The bytes of ``data`` (from ``addr`` at ``t``) that MAVSDK may see: the vehicle's
        frames, in order; b"" for none."""
        st = self.stats
        st["rx_datagrams"] += 1
        frames, garbage = split_frames(data)
        if garbage or not frames:
            st["rx_garbage"] += 1
        keep: list[bytes] = []
        for f in frames:
            if f.sysid != self.system_id:
                st["rx_foreign_system"] += 1
                continue
            if self.component_id == 0:
                if not self._learns(f):
                    st["rx_unconfirmed"] += 1  # not known yet which component is the vehicle
                    continue
                self.component_id = f.compid
            if f.compid not in (self.component_id, self.parachute_component_id):
                st["rx_foreign_component"] += 1
                continue
            if self._from_vehicle(t, addr, f):
                keep.append(data[f.start : f.end])
                st["rx_forwarded"] += 1
        return b"".join(keep)

    @staticmethod
    def _learns(f: Frame) -> bool:
        return f.msgid == _HEARTBEAT and f.autopilot not in (-1, _MAV_AUTOPILOT_INVALID)

    def _from_vehicle(self, t: float, addr: Address, f: Frame) -> bool:
        """A frame with the vehicle's ids: whether ``addr`` is the vehicle (module docstring:
        learning, refusing, changing)."""
        if addr == self.source:
            self._source_t = t
            if self._changing:  # the old source is back: the newcomers were not it
                self._changing = False
                self.rogues.update(self._heard)
                self._heard.clear()
            return True
        autopilot_hb = f.msgid == _HEARTBEAT and f.compid == self.component_id
        seen = self._heard.get(addr)
        if seen is None and len(self._heard) >= _MAX_HEARD:
            del self._heard[min(self._heard, key=lambda k: self._heard[k][1])]
        if seen is None or t - seen[1] >= self.confirm_s:  # new, or back after a gap
            seen = (t, t, False)
        seen = (seen[0], t, seen[2] or autopilot_hb)
        self._heard[addr] = seen
        if self.pinned or (self.source is not None and t - self._source_t < self.confirm_s):
            self.stats["rx_other_source"] += 1
            self.rogues.add(addr)
            return False
        if self.source is not None and not self._changing:
            self._changing = True  # one event per change, however many newcomers
            self.stats["source_changes"] += 1
            # a newcomer is timed from now: one that spoke (refused) before is not older
            self._heard = {k: (t, v[1], v[2]) for k, v in self._heard.items()}
            seen = self._heard[addr]
            self._emit(GateEvent(t, "vehicle_source_changed", format_address(addr),
                                 format_address(self.source)))  # fmt: skip
        others = [k for k, v in self._heard.items() if k != addr and t - v[1] < self.confirm_s]
        if others:  # two addresses speak as the vehicle: neither is it yet
            self.stats["rx_other_source"] += 1
            self.rogues.add(addr)
            return False
        if t - seen[0] < self.confirm_s or not seen[2]:
            self.stats["rx_unconfirmed"] += 1
            return False
        previous, self.source, self._source_t = self.source, addr, t
        self._heard.clear()
        self.rogues.discard(addr)
        if self._changing:
            self._changing = False
            self._emit(GateEvent(t, "vehicle_source_confirmed", format_address(addr),
                                 format_address(previous)))  # fmt: skip
        return True

    def _emit(self, event: GateEvent) -> None:
        if self._on_event is not None:
            self._on_event(event)


class UdpGate:
    """The gate's sockets and thread (module docstring).

    Args:
        bind: the public address: where the flight controller sends (``udpin://`` URL), or
            None to bind an ephemeral port (a ``udpout://`` URL, whose address is then the
            pinned source the guard was given).
        guard: the decisions.
        clock: monotonic seconds (the guard's times).
        logger: where each refused address is named, once.
    """

    def __init__(
        self,
        bind: Address | None,
        guard: SourceGuard,
        *,
        clock: Callable[[], float] = time.monotonic,
        logger: logging.Logger | None = None,
    ) -> None:
        self.guard = guard
        self._clock = clock
        self._log = logger or logging.getLogger("companion.mavlink")
        family = socket.AF_INET6 if bind is not None and ":" in bind[0] else socket.AF_INET
        loop_host = "::1" if family == socket.AF_INET6 else "127.0.0.1"
        self._public = socket.socket(family, socket.SOCK_DGRAM)
        self._private = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._public.bind(bind if bind is not None else (loop_host, 0))
            self._private.bind(("127.0.0.1", 0))
            self.mavsdk_port = _free_udp_port()
            self._private.connect(("127.0.0.1", self.mavsdk_port))
        except OSError:
            self._public.close()
            self._private.close()
            raise
        self._public.setblocking(False)
        self._private.setblocking(False)
        self.to_vehicle = 0
        """Datagrams from MAVSDK relayed to the vehicle."""
        self._named: set[Address] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-gate", daemon=True)

    @property
    def mavsdk_url(self) -> str:
        """Where MAVSDK listens: the only address the gate forwards to."""
        return f"udpin://127.0.0.1:{self.mavsdk_port}"

    @property
    def public_address(self) -> Address:
        addr = self._public.getsockname()
        return (str(addr[0]), int(addr[1]))

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (within 0.1 s) and close both sockets. Idempotent."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._public.close()
        self._private.close()

    def _run(self) -> None:
        socks = [self._public, self._private]
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(socks, [], [], 0.1)
            except (OSError, ValueError):
                return  # closed under us: stopping
            if self._public in ready:
                self._from_vehicle_side()
            if self._private in ready:
                self._from_mavsdk()

    def _from_vehicle_side(self) -> None:
        for _ in range(256):  # bounded: a flood cannot starve MAVSDK's side
            try:
                data, addr = self._public.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue  # an ICMP error of an earlier send, surfaced here
            src = (str(addr[0]), int(addr[1]))
            out = self.guard.datagram(self._clock(), src, data)
            if out:
                with contextlib.suppress(OSError):  # MAVSDK between two sessions
                    self._private.send(out)
            rogues = self.guard.rogues - self._named
            for rogue in rogues:
                self._named.add(rogue)
                self._log.warning(
                    "mavlink: %s speaks as the vehicle (system %d) and is not its source %s: "
                    "ignored, counted in rx_other_source",
                    format_address(rogue),
                    self.guard.system_id,
                    format_address(self.guard.source) or "(none yet)",
                )

    def _from_mavsdk(self) -> None:
        for _ in range(256):
            try:
                data = self._private.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            target = self.guard.source
            if target is None:
                continue  # no vehicle yet: nobody to talk to
            with contextlib.suppress(OSError):
                self._public.sendto(data, target)
                self.to_vehicle += 1


def gate_addresses(url: str, source: str) -> tuple[Address | None, Address | None]:
    """Where the gate binds and which source it pins, for a MAVSDK URL and the params'
    ``mavlink.source`` (""). ``udpin://HOST:PORT``: bind there, pin ``source`` if given;
    ``udpout://HOST:PORT``: an ephemeral port, the URL's address pinned; any other scheme:
    (None, None), no gate.

    Raises:
        ValueError: a malformed address, or a ``source`` that is not a numeric address.
    """
    scheme, _, rest = url.partition("://")
    if scheme not in ("udpin", "udpout"):
        return None, None
    addr = _address(rest, what=f"URL {url!r}")
    pinned = _address(source, what=f"source {source!r}") if source else None
    if scheme == "udpout":
        if pinned is not None and pinned != addr:
            raise ValueError(f"source {source!r} differs from the udpout:// URL {url!r}")
        return None, addr
    return addr, pinned


def _address(text: str, *, what: str) -> Address:
    host, sep, port = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{what}: expected HOST:PORT")
    try:
        socket.inet_pton(socket.AF_INET6 if ":" in host else socket.AF_INET, host)
    except OSError as exc:
        if host != "localhost":
            raise ValueError(f"{what}: {host!r} is not a numeric address") from exc
        host = "127.0.0.1"
    return host, int(port)


def _free_udp_port() -> int:
    """A loopback UDP port nobody holds now (MAVSDK binds it next)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
