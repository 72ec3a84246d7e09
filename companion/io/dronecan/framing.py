"""Classic-CAN frames of DroneCAN message transfers: the 29-bit id, the tail byte, the split.

- Id (message frames): ``priority (5) | type id (16) | service flag 0 (1) | source node (7)``.
- Tail byte, the last data byte of every frame: ``start (1) | end (1) | toggle (1) |
  transfer id (5)``; the toggle is 0 in a transfer's first frame and alternates.
- A payload of up to 7 bytes goes in one frame (no CRC). A longer one is prefixed with the
  transfer CRC (little-endian, :mod:`.crc`) and cut into 7-byte pieces, so every frame but the
  last carries 8 bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from companion.io.dronecan.crc import crc16, signature_crc
from companion.io.dronecan.messages import (
    ESC_STATUS_ID,
    ESC_STATUS_SIGNATURE,
    NODE_STATUS_ID,
    NODE_STATUS_SIGNATURE,
    RAW_COMMAND_ID,
    RAW_COMMAND_SIGNATURE,
    DroneCanError,
    EscStatus,
    NodeStatus,
    RawCommand,
    esc_status_payload,
    node_status_payload,
    raw_command_payload,
)

TAIL_START: Final = 0x80
TAIL_END: Final = 0x40
TAIL_TOGGLE: Final = 0x20
SERVICE_FLAG: Final = 0x80


@dataclass(frozen=True, slots=True)
class Frame:
    """One classic CAN frame.

    Attributes:
        can_id: the 29-bit identifier (11-bit when ``extended`` is false: not DroneCAN).
        data: 0 to 8 data bytes, the tail byte last.
        extended: whether the id is a 29-bit extended id (DroneCAN uses only those).
    """

    can_id: int
    data: bytes
    extended: bool = True


def message_id(*, priority: int, type_id: int, node_id: int) -> int:
    """The 29-bit id of a message frame.

    Raises:
        DroneCanError: priority not 0-31, type id not 0-65535, node id not 1-127 (0 is the
            anonymous node, whose frames have another layout and are not sent here).
    """
    if not 0 <= priority <= 31:
        raise DroneCanError(f"priority must be 0-31, not {priority}")
    if not 0 <= type_id <= 0xFFFF:
        raise DroneCanError(f"message type id must be 0-65535, not {type_id}")
    if not 1 <= node_id <= 127:
        raise DroneCanError(f"node id must be 1-127, not {node_id}")
    return (priority << 24) | (type_id << 8) | node_id


def transfer_frames(
    payload: bytes, *, type_id: int, signature: int, node_id: int, transfer_id: int, priority: int
) -> list[Frame]:
    """The frames of one message transfer of ``payload`` (any bytes, e.g. a malformed payload).

    Args:
        payload: the serialized message.
        type_id: the data type id.
        signature: the data type signature (seeds the CRC of a multi-frame transfer).
        node_id: the source node, 1-127.
        transfer_id: the transfer id; taken modulo 32, so a running counter can be passed.
        priority: 0 (highest) to 31.

    Raises:
        DroneCanError: an id field out of range (:func:`message_id`).
    """
    can_id = message_id(priority=priority, type_id=type_id, node_id=node_id)
    tid = transfer_id & 0x1F
    if len(payload) <= 7:
        return [Frame(can_id, bytes(payload) + bytes((TAIL_START | TAIL_END | tid,)))]
    crc = crc16(payload, signature_crc(signature))
    stream = bytes((crc & 0xFF, crc >> 8)) + bytes(payload)
    frames = []
    toggle = 0
    for offset in range(0, len(stream), 7):
        tail = toggle | tid
        if offset == 0:
            tail |= TAIL_START
        if offset + 7 >= len(stream):
            tail |= TAIL_END
        frames.append(Frame(can_id, stream[offset : offset + 7] + bytes((tail,))))
        toggle ^= TAIL_TOGGLE
    return frames


def encode_esc_status(
    msg: EscStatus, *, node_id: int, transfer_id: int, priority: int = 16
) -> list[Frame]:
    """The three frames of an ``esc.Status`` transfer (see :func:`transfer_frames`).

    Raises:
        DroneCanError: an id field out of range, or a non-integer integer field.
    """
    return transfer_frames(
        esc_status_payload(msg),
        type_id=ESC_STATUS_ID,
        signature=ESC_STATUS_SIGNATURE,
        node_id=node_id,
        transfer_id=transfer_id,
        priority=priority,
    )


def encode_raw_command(
    msg: RawCommand, *, node_id: int, transfer_id: int, priority: int = 8
) -> list[Frame]:
    """The frames of an ``esc.RawCommand`` transfer: one for up to 4 commands, else several.

    Raises:
        DroneCanError: an id field out of range, more than 20 commands, a non-integer command.
    """
    return transfer_frames(
        raw_command_payload(msg),
        type_id=RAW_COMMAND_ID,
        signature=RAW_COMMAND_SIGNATURE,
        node_id=node_id,
        transfer_id=transfer_id,
        priority=priority,
    )


def encode_node_status(
    msg: NodeStatus, *, node_id: int, transfer_id: int, priority: int = 24
) -> list[Frame]:
    """The single frame of a ``NodeStatus`` transfer.

    Raises:
        DroneCanError: an id field out of range, or a non-integer field.
    """
    return transfer_frames(
        node_status_payload(msg),
        type_id=NODE_STATUS_ID,
        signature=NODE_STATUS_SIGNATURE,
        node_id=node_id,
        transfer_id=transfer_id,
        priority=priority,
    )
