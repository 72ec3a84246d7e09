"""The three DroneCAN messages the companion reads, and their payloads (DSDL serialization).

DSDL packs fields back to back in a bit stream, most significant bit of each byte first; a
field of 8 bits or more goes in little-endian byte order, its last partial byte's bits in the
top of the next stream byte. The payload is zero-padded to a whole byte.

- ``uavcan.equipment.esc.Status`` (1034), 110 bits in 14 bytes: ``uint32 error_count``,
  ``float16 voltage, current, temperature`` (kelvin), ``int18 rpm``, ``uint7 power_rating_pct``,
  ``uint5 esc_index``.
- ``uavcan.equipment.esc.RawCommand`` (1030): ``int14[<=20] cmd``, the last field, so with the
  tail-array optimisation: no length prefix, the element count is what fits in the payload.
- ``uavcan.protocol.NodeStatus`` (341), 56 bits: ``uint32 uptime_sec``, ``uint2 health``,
  ``uint3 mode``, ``uint3 sub_mode``, ``uint16 vendor_specific_status_code``.

Encoding follows the ``dronecan`` package bit for bit (the tests compare them): out-of-range
values saturate to the field's range (DSDL's default cast mode), and float16 uses libuavcan's
rounding, which is not IEEE round-half-even. Decoding is strict: a payload of the wrong length or
with non-zero padding bits is rejected (a sender that follows DSDL never produces one, and for a
single-frame RawCommand, which carries no CRC, these are the only integrity checks there are).
"""

from __future__ import annotations

import math
import operator
import struct
from dataclasses import dataclass
from typing import Final, SupportsIndex

from companion.errors import CompanionError

ESC_STATUS_ID: Final = 1034
ESC_STATUS_SIGNATURE: Final = 0xA9AF28AEA2FBB254
RAW_COMMAND_ID: Final = 1030
RAW_COMMAND_SIGNATURE: Final = 0x217F5C87D7EC951D
NODE_STATUS_ID: Final = 341
NODE_STATUS_SIGNATURE: Final = 0x0F0868D0C1A7C6F1

ESC_STATUS_SIZE: Final = 14
NODE_STATUS_SIZE: Final = 7
#: RawCommand's array capacity and the int14 range of each element.
RAW_COMMAND_MAX: Final = 20
CMD_MIN: Final = -8192
CMD_MAX: Final = 8191
#: The largest finite float16; DSDL's saturated cast clamps to it (so even inf is sent as it).
FLOAT16_MAX: Final = 65504.0


class DroneCanError(CompanionError, ValueError):
    """A DroneCAN message or frame that cannot be encoded, or a payload that cannot be decoded."""


@dataclass(frozen=True, slots=True)
class EscStatus:
    """``uavcan.equipment.esc.Status``, in the message's own units (volts, amperes, kelvin, rpm).

    Attributes:
        error_count: the ESC's error counter (uint32).
        voltage: bus voltage in volts (float16).
        current: current in amperes (float16; negative in regenerative braking).
        temperature_k: ESC temperature in kelvin (float16).
        rpm: shaft speed (int18, negative in reverse).
        power_rating_pct: instant demand factor, percent of maximum power (uint7, 0-127).
        esc_index: the ESC's index, matching RawCommand's ``cmd[]`` (uint5, 0-31).
    """

    error_count: int
    voltage: float
    current: float
    temperature_k: float
    rpm: int
    power_rating_pct: int
    esc_index: int


@dataclass(frozen=True, slots=True)
class RawCommand:
    """``uavcan.equipment.esc.RawCommand``: one int14 command per ESC, -8192..8191.

    Attributes:
        cmd: the commands, index ``i`` for ESC ``i``; up to 20. Positive is forward, negative
            reverse, 0 stop; 8191 is full throttle.
    """

    cmd: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class NodeStatus:
    """``uavcan.protocol.NodeStatus``: every node's heartbeat.

    Attributes:
        uptime_sec: seconds since the node started (uint32).
        health: 0 ok, 1 warning, 2 error, 3 critical (uint2).
        mode: 0 operational, 1 initialization, 2 maintenance, 3 software update, 7 offline
            (uint3).
        sub_mode: reserved, 0 (uint3).
        vendor_specific_status_code: vendor-defined (uint16).
    """

    uptime_sec: int
    health: int
    mode: int
    sub_mode: int = 0
    vendor_specific_status_code: int = 0


Message = EscStatus | RawCommand | NodeStatus

_U32: Final = struct.Struct("<I")
_F32: Final = struct.Struct("<f")
_ESC_HEAD: Final = struct.Struct("<IHHH")
_ESC_HEAD_FLOAT: Final = struct.Struct("<Ieee")
_NODE: Final = struct.Struct("<IBH")
# libuavcan's float16 constants as float32 bit patterns (transport.py of the dronecan package).
_F32_INF_BITS: Final = 255 << 23
_F16_INF_BITS: Final = 31 << 23
_MAGIC: Final = 2.0**-112  # float32 bits 15 << 23
_ROUND_MASK: Final = 0xFFFFF000


def _saturate(value: SupportsIndex, lo: int, hi: int, name: str) -> int:
    """``value`` clamped to [lo, hi], as DSDL's saturated cast does; only integers pass."""
    try:
        number = operator.index(value)
    except TypeError:
        raise DroneCanError(f"{name} must be an integer, not {value!r}") from None
    return lo if number < lo else hi if number > hi else number


def float16_bits(value: float) -> int:
    """The float16 bit pattern DSDL sends for ``value``, exactly as the ``dronecan`` package.

    Saturated to +-65504 first (so infinities are sent as the largest finite value, a NaN as
    NaN), rounded to float32, then libuavcan's conversion: it rounds half away from zero in
    magnitude, unlike ``struct``'s ``'e'`` format.
    """
    value = float(value)
    if value > FLOAT16_MAX:
        value = FLOAT16_MAX
    elif value < -FLOAT16_MAX:
        value = -FLOAT16_MAX
    bits = int(_U32.unpack(_F32.pack(value))[0])
    sign = bits & 0x80000000
    bits ^= sign
    if bits >= _F32_INF_BITS:  # NaN (infinities were saturated above)
        out = 0x7FFF if bits > _F32_INF_BITS else 0x7C00
    else:
        bits &= _ROUND_MASK
        (scaled,) = _F32.unpack(_U32.pack(bits))
        # The product is exact in double precision; packing rounds it to float32 like libuavcan.
        bits = int(_U32.unpack(_F32.pack(scaled * _MAGIC))[0]) + 0x1000
        out = (min(bits, _F16_INF_BITS) >> 13) & 0xFFFF
    return out | (sign >> 16)


def esc_status_payload(msg: EscStatus) -> bytes:
    """The 14-byte payload of ``msg`` (integers saturated, floats as :func:`float16_bits`).

    Raises:
        DroneCanError: an integer field holds something that is not an integer.
    """
    rpm = _saturate(msg.rpm, -(1 << 17), (1 << 17) - 1, "rpm") & 0x3FFFF
    power = _saturate(msg.power_rating_pct, 0, 127, "power_rating_pct")
    index = _saturate(msg.esc_index, 0, 31, "esc_index")
    head = _ESC_HEAD.pack(
        _saturate(msg.error_count, 0, 0xFFFFFFFF, "error_count"),
        float16_bits(msg.voltage),
        float16_bits(msg.current),
        float16_bits(msg.temperature_k),
    )
    tail = bytes(
        (
            rpm & 0xFF,
            (rpm >> 8) & 0xFF,
            ((rpm >> 16) << 6) | (power >> 1),
            ((power & 1) << 7) | (index << 2),
        )
    )
    return head + tail


def parse_esc_status(payload: bytes | bytearray) -> EscStatus | str:
    """The message in ``payload``, or the rejection reason ``"bad_payload"``.

    Non-finite floats are decoded as they are (inf, NaN): the caller flags them.
    """
    if len(payload) != ESC_STATUS_SIZE or payload[13] & 0x03:
        return "bad_payload"
    error_count, voltage, current, temperature = _ESC_HEAD_FLOAT.unpack_from(payload)
    b12 = payload[12]
    b13 = payload[13]
    rpm = payload[10] | (payload[11] << 8) | ((b12 >> 6) << 16)
    if rpm & 0x20000:  # int18: sign-extend from bit 17
        rpm -= 0x40000
    return EscStatus(
        error_count,
        voltage,
        current,
        temperature,
        rpm,
        ((b12 & 0x3F) << 1) | (b13 >> 7),
        (b13 >> 2) & 0x1F,
    )


def raw_command_payload(msg: RawCommand) -> bytes:
    """The payload of ``msg``: 14 bits per command, no length prefix, zero-padded to a byte.

    Raises:
        DroneCanError: more than 20 commands, or a command that is not an integer (an
            out-of-range integer saturates to -8192..8191, as the ``dronecan`` package does).
    """
    if len(msg.cmd) > RAW_COMMAND_MAX:
        raise DroneCanError(
            f"RawCommand holds at most {RAW_COMMAND_MAX} commands, not {len(msg.cmd)}"
        )
    stream = 0
    for value in msg.cmd:
        u = _saturate(value, CMD_MIN, CMD_MAX, "cmd") & 0x3FFF
        # A 14-bit field in the stream: its low byte first, then its top 6 bits.
        stream = (stream << 14) | ((u & 0xFF) << 6) | (u >> 8)
    nbits = 14 * len(msg.cmd)
    nbytes = (nbits + 7) // 8
    return (stream << (8 * nbytes - nbits)).to_bytes(nbytes, "big")


def raw_command_count(size: int) -> int:
    """How many commands a RawCommand payload of ``size`` bytes holds; -1 if none fits exactly.

    With the tail-array optimisation the count is ``8 * size // 14``; a sender pads with fewer
    than 8 bits, so a size that leaves a whole spare byte (1, 3, 5, 8, ...) is malformed.
    """
    count = 8 * size // 14
    if count > RAW_COMMAND_MAX or (14 * count + 7) // 8 != size:
        return -1
    return count


def parse_raw_command(payload: bytes | bytearray) -> RawCommand | str:
    """The message in ``payload``, or ``"bad_payload"`` (a size no sender produces, more than
    20 commands, non-zero padding)."""
    count = raw_command_count(len(payload))
    if count < 0:
        return "bad_payload"
    pad = 8 * len(payload) - 14 * count
    stream = int.from_bytes(payload, "big")
    if stream & ((1 << pad) - 1):
        return "bad_payload"
    stream >>= pad
    cmd = []
    for shift in range(14 * (count - 1), -1, -14):
        chunk = (stream >> shift) & 0x3FFF
        u = (chunk >> 6) | ((chunk & 0x3F) << 8)
        cmd.append(u - 0x4000 if u & 0x2000 else u)
    return RawCommand(tuple(cmd))


def node_status_payload(msg: NodeStatus) -> bytes:
    """The 7-byte payload of ``msg`` (fields saturated to their widths).

    Raises:
        DroneCanError: a field holds something that is not an integer.
    """
    flags = (
        (_saturate(msg.health, 0, 3, "health") << 6)
        | (_saturate(msg.mode, 0, 7, "mode") << 3)
        | _saturate(msg.sub_mode, 0, 7, "sub_mode")
    )
    return _NODE.pack(
        _saturate(msg.uptime_sec, 0, 0xFFFFFFFF, "uptime_sec"),
        flags,
        _saturate(msg.vendor_specific_status_code, 0, 0xFFFF, "vendor_specific_status_code"),
    )


def parse_node_status(payload: bytes | bytearray) -> NodeStatus | str:
    """The message in ``payload``, or ``"bad_payload"`` (not 7 bytes)."""
    if len(payload) != NODE_STATUS_SIZE:
        return "bad_payload"
    uptime, flags, vendor = _NODE.unpack(payload)
    return NodeStatus(uptime, flags >> 6, (flags >> 3) & 7, flags & 7, vendor)


def is_finite_status(msg: EscStatus) -> bool:
    """Whether the three float fields are all finite (an ESC may send inf or NaN)."""
    return (
        math.isfinite(msg.voltage)
        and math.isfinite(msg.current)
        and math.isfinite(msg.temperature_k)
    )
