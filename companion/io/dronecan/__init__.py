"""DroneCAN codec: ESC status, ESC raw command and node status over classic CAN (29-bit ids).

Pure Python, no dependency beyond the standard library (python-can only for
:func:`frame_to_message`). The modules, from the bottom up:

- :mod:`.crc`: the transfer CRC (CRC-16-CCITT-FALSE seeded by the data type signature);
- :mod:`.messages`: the message records and their DSDL payloads, bit-exact with the ``dronecan``
  package (the tests cross-check both directions);
- :mod:`.framing`: the 29-bit id, the tail byte, and the frames of a transfer (encoders);
- :mod:`.decoder`: frame-by-frame reassembly with every protocol check, never raising, with
  rejections counted by reason (its docstring lists them, and what protects a single-frame
  RawCommand, which carries no CRC);
- :mod:`.adapters`: transfers to :class:`~companion.telemetry.EscReading` and
  :class:`~companion.telemetry.Setpoint`, and python-can messages in and out.
"""

from companion.io.dronecan.adapters import esc_reading, feed_message, frame_to_message, setpoints
from companion.io.dronecan.crc import crc16, signature_crc
from companion.io.dronecan.decoder import Decoder, Transfer
from companion.io.dronecan.framing import (
    Frame,
    encode_esc_status,
    encode_node_status,
    encode_raw_command,
    message_id,
    transfer_frames,
)
from companion.io.dronecan.messages import (
    CMD_MAX,
    CMD_MIN,
    ESC_STATUS_ID,
    ESC_STATUS_SIGNATURE,
    NODE_STATUS_ID,
    NODE_STATUS_SIGNATURE,
    RAW_COMMAND_ID,
    RAW_COMMAND_MAX,
    RAW_COMMAND_SIGNATURE,
    DroneCanError,
    EscStatus,
    Message,
    NodeStatus,
    RawCommand,
    esc_status_payload,
    float16_bits,
    node_status_payload,
    parse_esc_status,
    parse_node_status,
    parse_raw_command,
    raw_command_payload,
)

__all__ = [
    "CMD_MAX",
    "CMD_MIN",
    "ESC_STATUS_ID",
    "ESC_STATUS_SIGNATURE",
    "NODE_STATUS_ID",
    "NODE_STATUS_SIGNATURE",
    "RAW_COMMAND_ID",
    "RAW_COMMAND_MAX",
    "RAW_COMMAND_SIGNATURE",
    "Decoder",
    "DroneCanError",
    "EscStatus",
    "Frame",
    "Message",
    "NodeStatus",
    "RawCommand",
    "Transfer",
    "crc16",
    "encode_esc_status",
    "encode_node_status",
    "encode_raw_command",
    "esc_reading",
    "esc_status_payload",
    "feed_message",
    "float16_bits",
    "frame_to_message",
    "message_id",
    "node_status_payload",
    "parse_esc_status",
    "parse_node_status",
    "parse_raw_command",
    "raw_command_payload",
    "setpoints",
    "signature_crc",
    "transfer_frames",
]
