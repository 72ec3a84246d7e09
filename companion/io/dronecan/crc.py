"""The transfer CRC of DroneCAN multi-frame transfers: CRC-16-CCITT-FALSE.

Polynomial 0x1021, initial value 0xFFFF, no reflection, no final XOR. A transfer's CRC is
seeded by its data type: the CRC runs over the 8-byte little-endian data type signature first,
then over the payload, so a frame stream of one type can never pass as another.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Final


def _make_table() -> tuple[int, ...]:
    """The byte-at-a-time table: the CRC register after shifting each byte value through."""
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return tuple(table)


#: ``CRC_TABLE[i]``: the register contribution of top byte ``i`` (precomputed: the hot path
#: then costs one lookup per payload byte).
CRC_TABLE: Final = _make_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16-CCITT-FALSE of ``data``, continuing from register value ``crc``."""
    table = CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ byte]
    return crc


@lru_cache(maxsize=64)
def signature_crc(signature: int) -> int:
    """The register after the data type signature: the seed of that type's transfer CRC."""
    return crc16(signature.to_bytes(8, "little"))
