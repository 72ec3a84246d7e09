"""Reassembly and checking of DroneCAN message transfers from raw CAN frames.

:class:`Decoder` takes frames one at a time, as a CAN interface delivers them, and returns a
:class:`Transfer` when one is complete and passes every check. It never raises: whatever
arrives, a frame is either used or rejected and counted in :attr:`Decoder.rejections` by
reason. A reason counts an event: a rejected frame, or an abandoned transfer (``timeout``,
``incomplete``, ``oversize``).

Frame checks, in order: ``error_frame``, ``remote_frame``, ``standard_id`` (DroneCAN uses only
29-bit ids), ``fd_frame`` (classic CAN only), ``bad_dlc`` (no tail byte, more than 8 bytes, or a
DLC that disagrees with the data), ``bad_id`` (not a 29-bit value), ``service_frame``,
``anonymous`` (node 0), ``unknown_type`` (only the three types of
:mod:`.messages` are kept: the state is then bounded by 127 nodes x 3 types).

Transfer checks, per (source node, type id), following libuavcan's receiver:

- a first frame (start bit) must have toggle 0 (``wrong_toggle``); one that repeats the
  transfer id of the previous transfer within the timeout is a ``duplicate``, as is a repeat of
  the first frame of the transfer in progress; one whose transfer id is behind the previous
  transfer's (16 to 31 steps forward, modulo 32) within the timeout is ``stale`` (a delayed
  frame of an old transfer: an old set-point must not come back). Any other first frame
  abandons a transfer in progress (``incomplete``) and starts a new one. At 100 Hz a sender
  needs 160 ms to move 16 ids on, longer than the timeout, so a sender that lost transfers is
  never taken for a stale one (at 400 Hz only after 16 lost in a row);
- a later frame needs a transfer in progress (``missing_start``) with the same transfer id
  (``out_of_order``), the same id including priority (``id_mismatch``) and the expected,
  alternating toggle (``wrong_toggle``). A rejected frame is dropped and the transfer goes on,
  so a duplicated frame costs nothing and a lost one costs that transfer only;
- every frame but the last must carry 8 bytes (``short_frame``); a transfer longer than
  ``max_transfer_bytes`` is abandoned (``oversize``), as is one whose first frame is older than
  ``transfer_timeout_s`` (``timeout``);
- the transfer CRC of a multi-frame transfer (``bad_crc``), then the payload: its exact size,
  zero padding, and a multi-frame transfer that would have fitted one frame (``bad_payload``).

An exception inside the decoder (or in :func:`~companion.io.dronecan.adapters.feed_message`) is
a bug, never the bus's fault: it is swallowed so that the reader of a flight bus never dies,
counted under ``internal_error``, kept as :attr:`Decoder.last_internal_error` and logged on the
``companion.io.dronecan`` logger, once per kind (where, and the exception's type) with its
traceback, then at most once per :data:`INTERNAL_ERROR_LOG_INTERVAL_S` with the count since. A
reader publishes it as a health alarm
(:meth:`companion.io.dronecan.can_bus.ReaderStats.health_alarms`).

An ``esc.Status`` with an infinite or NaN voltage, current or temperature is returned with
``valid=False`` and ``invalid_reason="nonfinite"`` (counted under ``nonfinite``, not in
:attr:`Decoder.accepted`): the ESC spoke, but the reading is not a measurement.

What protects a single-frame RawCommand, which has no CRC: the CAN frame's own CRC-15 (checked
by the controller: a frame that fails it never reaches software), the DLC matching the data, a
tail byte with start and end set and toggle 0, a payload size that a sender can produce (2, 4,
6 or 7 bytes for 1-4 commands: 8 * size // 14 commands with less than a byte of padding), zero
padding bits, and the duplicate check. Every int14 bit pattern is a legal command, so a
corrupted command that passes these is indistinguishable from a real one: the consumer must add
plausibility checks (throttle within the vehicle's range, a bounded change per period compared
with the previous commands, agreement with the flight controller's own actuator outputs).
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable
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
    Message,
    is_finite_status,
    parse_esc_status,
    parse_node_status,
    parse_raw_command,
)

_log = logging.getLogger("companion.io.dronecan")

INTERNAL_ERROR_LOG_INTERVAL_S: Final = 60.0
"""After the first report of a kind of internal error, at most one log line per this long."""


@dataclass(frozen=True, slots=True)
class Transfer:
    """One complete message transfer.

    Attributes:
        t: the reception time of its first frame, in seconds (the caller's clock).
        source_node: the sending node, 1-127.
        type_id: the data type id (1034, 1030 or 341).
        transfer_id: the 5-bit transfer id.
        priority: the 5-bit priority (0 highest).
        message: the decoded message; when ``valid`` is false, the fields as received (inf,
            NaN), not to be used as measurements.
        valid: false when the message arrived intact but does not hold usable values.
        invalid_reason: why it is invalid (``"nonfinite"``), None when valid.
    """

    t: float
    source_node: int
    type_id: int
    transfer_id: int
    priority: int
    message: Message
    valid: bool = True
    invalid_reason: str | None = None


Parser = Callable[[bytes | bytearray], Message | str]

#: The known message types: the CRC seed and the payload parser.
_TYPES: Final[dict[int, tuple[int, Parser]]] = {
    ESC_STATUS_ID: (signature_crc(ESC_STATUS_SIGNATURE), parse_esc_status),
    RAW_COMMAND_ID: (signature_crc(RAW_COMMAND_SIGNATURE), parse_raw_command),
    NODE_STATUS_ID: (signature_crc(NODE_STATUS_SIGNATURE), parse_node_status),
}


class _Receiver:
    """The reassembly state of one (source node, type id)."""

    __slots__ = ("active", "buf", "can_id", "last_t", "last_tid", "t_start", "tid", "toggle")

    def __init__(self) -> None:
        self.active = False
        self.buf = bytearray()  # reused: CRC + payload bytes so far, tail bytes removed
        self.can_id = 0
        self.tid = -1
        self.toggle = 0  # the toggle bit (0x20 or 0) the next frame must carry
        self.t_start = 0.0
        self.last_tid = -1  # transfer id of the last transfer returned
        self.last_t = -math.inf


class Decoder:
    """Frames in, checked transfers out; see the module docstring for every check.

    Attributes:
        rejections: counts by reason (module docstring); ``internal_error`` counts a bug
            (an exception inside the decoder, swallowed so the reader never dies): it stays 0.
        last_internal_error: the latest of those, as ``where: Type: message`` ("" if none).
        accepted: valid transfers returned.
        frames: frames fed.
    """

    def __init__(self, *, transfer_timeout_s: float = 0.1, max_transfer_bytes: int = 64) -> None:
        """A decoder with no transfer in progress.

        Args:
            transfer_timeout_s: a transfer whose first frame is older than this when the next
                frame of it arrives is abandoned; also the window of the duplicate check.
            max_transfer_bytes: the largest payload accepted (the three known types need at
                most 35).

        Raises:
            DroneCanError: a timeout that is not a positive finite number, a size below 1.
        """
        if not (math.isfinite(transfer_timeout_s) and transfer_timeout_s > 0):
            raise DroneCanError(f"transfer_timeout_s must be > 0, not {transfer_timeout_s}")
        if max_transfer_bytes < 1:
            raise DroneCanError(f"max_transfer_bytes must be >= 1, not {max_transfer_bytes}")
        self.transfer_timeout_s = float(transfer_timeout_s)
        self.max_transfer_bytes = int(max_transfer_bytes)
        self.rejections: collections.Counter[str] = collections.Counter()
        self.accepted = 0
        self.frames = 0
        self.last_internal_error = ""
        self._log_next: dict[str, float] = {}
        self._log_held: collections.Counter[str] = collections.Counter()
        self._rx: dict[int, _Receiver] = {}
        self._next_sweep = -math.inf

    @property
    def internal_errors(self) -> int:
        """Exceptions swallowed so far (``rejections["internal_error"]``): bugs, 0 normally."""
        return self.rejections["internal_error"]

    def note_internal_error(self, where: str, exc: Exception) -> None:
        """Count a swallowed exception, keep its text, and log it (rate-limited, never raises).

        Args:
            where: the code that caught it (``feed``, ``feed_message``).
            exc: the exception.
        """
        self.rejections["internal_error"] += 1
        kind = f"{where}: {type(exc).__name__}"
        self.last_internal_error = f"{kind}: {exc}"
        now = time.monotonic()
        due = self._log_next.get(kind)
        if due is None:
            _log.error(
                "DroneCAN decoder internal error (a bug; the frame is dropped, the reader goes "
                "on): %s",
                self.last_internal_error,
                exc_info=exc,
            )
        elif now >= due:
            _log.error(
                "DroneCAN decoder internal error again: %s (%d more since the last report)",
                self.last_internal_error,
                self._log_held.pop(kind, 0) + 1,
            )
        else:
            self._log_held[kind] += 1
            return
        self._log_next[kind] = now + INTERNAL_ERROR_LOG_INTERVAL_S

    @property
    def pending(self) -> int:
        """Transfers in progress."""
        return sum(rx.active for rx in self._rx.values())

    def expire(self, now: float) -> None:
        """Abandon every transfer whose first frame is older than the timeout at ``now``.

        :meth:`feed` calls this once per timeout period, so a node that falls silent in the
        middle of a transfer is counted as a ``timeout`` even if it never sends again.
        """
        timeout = self.transfer_timeout_s
        for rx in self._rx.values():
            if rx.active and now - rx.t_start > timeout:
                rx.active = False
                self.rejections["timeout"] += 1
        self._next_sweep = now + timeout

    def feed(
        self,
        can_id: int,
        data: bytes,
        *,
        t: float,
        extended: bool = True,
        is_error_frame: bool = False,
        is_remote: bool = False,
        dlc: int | None = None,
        is_fd: bool = False,
    ) -> Transfer | None:
        """Take one frame; the transfer it completes, if any. Never raises.

        Args:
            can_id: the CAN identifier.
            data: the data bytes, the tail byte last.
            t: reception time in seconds (monotonic).
            extended: whether ``can_id`` is a 29-bit id.
            is_error_frame: the interface reported an error frame.
            is_remote: a remote-transmission-request frame.
            dlc: the frame's DLC as the interface reported it (None: trust ``data``).
            is_fd: a CAN FD frame (not supported: DroneCAN over classic CAN only).

        Returns:
            The completed transfer (check ``valid``), or None.
        """
        self.frames += 1
        rejections = self.rejections
        try:
            n = len(data)
            if is_error_frame:
                reason = "error_frame"
            elif is_remote:
                reason = "remote_frame"
            elif not extended:
                reason = "standard_id"
            elif is_fd:
                reason = "fd_frame"
            elif not 0 < n <= 8 or (dlc is not None and dlc != n):
                reason = "bad_dlc"
            elif not 0 <= can_id < 0x20000000:
                reason = "bad_id"
            elif can_id & 0x80:
                reason = "service_frame"
            elif not can_id & 0x7F:
                reason = "anonymous"
            else:
                spec = _TYPES.get((can_id >> 8) & 0xFFFF)
                if spec is None:
                    reason = "unknown_type"
                else:
                    return self._transfer(can_id, data, n, t, spec)
            rejections[reason] += 1
        except Exception as exc:  # the reader of a flight bus must not die on a frame
            self.note_internal_error("feed", exc)
        return None

    def _transfer(  # noqa: PLR0911 (one return per outcome of the state machine reads best)
        self, can_id: int, data: bytes, n: int, t: float, spec: tuple[int, Parser]
    ) -> Transfer | None:
        """The transfer checks of one frame of a known message type."""
        rejections = self.rejections
        timeout = self.transfer_timeout_s
        if t >= self._next_sweep:
            self.expire(t)
        key = can_id & 0xFFFF7F  # type id and source node: priority is checked per frame
        rx = self._rx.get(key)
        if rx is None:
            rx = self._rx[key] = _Receiver()
        tail = data[n - 1]
        tid = tail & 0x1F
        if rx.active and t - rx.t_start > timeout:
            rx.active = False
            rejections["timeout"] += 1

        if tail & 0x80:  # start of transfer
            # Checked before a transfer in progress is abandoned: a stray first frame (a
            # duplicate, or one delayed from an older transfer) must not cost the current one.
            recent = t - rx.last_t < timeout
            if tail & 0x20:
                reason = "wrong_toggle"
            elif n != 8 and not tail & 0x40:
                reason = "short_frame"
            elif (rx.active and tid == rx.tid) or (recent and tid == rx.last_tid):
                reason = "duplicate"
            elif recent and (tid - rx.last_tid) & 0x1F >= 16:
                # Behind the last transfer: transfer ids only go forward. Not compared with the
                # transfer in progress: that one has passed no CRC yet, and a corrupted first
                # frame must not lock the node's real transfers out until it times out.
                reason = "stale"
            else:
                if rx.active:
                    rx.active = False
                    rejections["incomplete"] += 1
                if tail & 0x40:  # single frame: no CRC
                    return self._complete(rx, can_id, tid, t, data[: n - 1], spec)
                buf = rx.buf
                buf.clear()
                buf += data
                buf.pop()  # the tail byte
                rx.active = True
                rx.can_id = can_id
                rx.tid = tid
                rx.toggle = 0x20
                rx.t_start = t
                return None
            rejections[reason] += 1
            return None

        if not rx.active:
            reason = "missing_start"
        elif tid != rx.tid:
            reason = "out_of_order"
        elif can_id != rx.can_id:
            reason = "id_mismatch"
        elif tail & 0x20 != rx.toggle:
            reason = "wrong_toggle"
        elif n != 8 and not tail & 0x40:
            reason = "short_frame"
        else:
            buf = rx.buf
            if len(buf) + n - 1 > self.max_transfer_bytes + 2:
                rx.active = False
                rejections["oversize"] += 1
                return None
            buf += data
            buf.pop()
            if not tail & 0x40:
                rx.toggle ^= 0x20
                return None
            rx.active = False
            payload = buf[2:]
            if crc16(payload, spec[0]) != buf[0] | (buf[1] << 8):
                rejections["bad_crc"] += 1
                return None
            if len(payload) <= 7:  # a sender puts a payload that fits one frame in one frame
                rejections["bad_payload"] += 1
                return None
            return self._complete(rx, can_id, tid, rx.t_start, payload, spec)
        rejections[reason] += 1
        return None

    def _complete(
        self,
        rx: _Receiver,
        can_id: int,
        tid: int,
        t: float,
        payload: bytes | bytearray,
        spec: tuple[int, Parser],
    ) -> Transfer | None:
        """The transfer of a reassembled, CRC-checked payload, or None if it does not parse."""
        message = spec[1](payload)
        if isinstance(message, str):
            self.rejections[message] += 1
            return None
        rx.last_tid = tid
        rx.last_t = t
        source, type_id = can_id & 0x7F, (can_id >> 8) & 0xFFFF
        if type(message) is EscStatus and not is_finite_status(message):
            self.rejections["nonfinite"] += 1
            return Transfer(t, source, type_id, tid, can_id >> 24, message, False, "nonfinite")
        self.accepted += 1
        return Transfer(t, source, type_id, tid, can_id >> 24, message)
