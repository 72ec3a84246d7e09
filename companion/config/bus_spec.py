"""Where the DroneCAN bus is: the ``can.bus`` parameter's syntax, ``INTERFACE:CHANNEL[@BITRATE]``
(parsed, never opened: loading the params must not touch the bus;
:mod:`companion.io.dronecan.can_bus`
opens it)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Final, Literal

from companion.errors import CanBusError

Interface = Literal["virtual", "socketcan", "slcan", "socketcand"]
INTERFACES: Final[tuple[Interface, ...]] = ("virtual", "socketcan", "slcan", "socketcand")
SOCKETCAND = re.compile(
    r"(?P<host>\[[0-9a-fA-F:]+\]|[^:/\[\]]+):(?P<port>\d{1,5})/(?P<channel>\S+)\Z"
)
DEFAULT_BITRATE: Final = 1_000_000
"""DroneCAN's usual bit rate, and the Myxa ESC's default (bit/s)."""
_BITRATE = re.compile(r"(\d+(?:\.\d+)?)([kKmM]?)\Z")


@dataclass(frozen=True, slots=True)
class BusSpec:
    """Where the DroneCAN bus is.

    Attributes:
        interface: ``virtual``, ``socketcan``, ``slcan`` or ``socketcand``.
        channel: the virtual channel name, the network interface (``can0``), the serial
            device (``/dev/ttyACM0``), or for socketcand ``HOST:PORT/CHANNEL`` (a CAN bus
            served over TCP by a socketcand daemon: another machine's bus, or another
            process's on this one, as the service benchmark does over loopback).
        bitrate: bit/s; slcan only (a SocketCAN interface gets its bit rate from ``ip link``,
            a virtual bus has none).
    """

    interface: Interface
    channel: str
    bitrate: int | None = None

    def __str__(self) -> str:
        tail = f"@{self.bitrate}" if self.bitrate is not None else ""
        return f"{self.interface}:{self.channel}{tail}"


def parse_bus_spec(text: str) -> BusSpec:
    """The :class:`BusSpec` of ``INTERFACE:CHANNEL[@BITRATE]``.

    Examples: ``virtual:bench``, ``socketcan:can0``, ``slcan:/dev/ttyACM0`` (1 Mbit/s),
    ``slcan:/dev/ttyACM0@500k``, ``socketcand:127.0.0.1:29536/can0``. Bit rates may be
    written ``1000000``, ``1000k`` or ``1M``.

    Raises:
        CanBusError: an unknown interface, no channel, or a bit rate where none applies.
    """
    interface, colon, rest = text.strip().partition(":")
    if not colon or interface not in INTERFACES:
        raise CanBusError(
            f"CAN bus {text!r}: expected INTERFACE:CHANNEL with INTERFACE one of "
            f"{', '.join(INTERFACES)} (e.g. socketcan:can0, slcan:/dev/ttyACM0@1M, virtual:bench)"
        )
    channel, at, rate_text = rest.rpartition("@") if "@" in rest else (rest, "", "")
    if not channel:
        raise CanBusError(f"CAN bus {text!r}: no channel after {interface}:")
    if interface == "slcan":
        bitrate = _bitrate(rate_text, text) if at else DEFAULT_BITRATE
        return BusSpec("slcan", channel, bitrate)
    if interface == "socketcand":
        match = SOCKETCAND.match(rest)
        if match is None or not 0 < int(match["port"]) < 65536:
            raise CanBusError(
                f"CAN bus {text!r}: expected socketcand:HOST:PORT/CHANNEL, e.g. "
                "socketcand:127.0.0.1:29536/can0"
            )
        return BusSpec("socketcand", rest)
    if at:
        why = (
            "set it with 'ip link set CHANNEL up type can bitrate 1000000'"
            if interface == "socketcan"
            else "a virtual bus has none"
        )
        raise CanBusError(f"CAN bus {text!r}: no bit rate for {interface} ({why})")
    return BusSpec(interface, channel)


def _bitrate(rate_text: str, text: str) -> int:
    match = _BITRATE.match(rate_text)
    if not match:
        raise CanBusError(f"CAN bus {text!r}: bit rate {rate_text!r} is not a number like 1M")
    scale = {"": 1, "k": 1_000, "m": 1_000_000}[match.group(2).lower()]
    value = round(float(match.group(1)) * scale)
    if not 10_000 <= value <= 1_000_000:
        raise CanBusError(f"CAN bus {text!r}: bit rate {value} outside 10 kbit/s to 1 Mbit/s")
    return value
