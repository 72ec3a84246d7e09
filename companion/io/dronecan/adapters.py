"""From transfers to the package's records, and between frames and python-can messages.

python-can is imported only by :func:`frame_to_message`, so the codec itself runs (and is
tested, and replays logs) without it; :func:`feed_message` needs only the message's attributes.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from companion.io.dronecan.decoder import Decoder, Transfer
from companion.io.dronecan.framing import Frame
from companion.io.dronecan.messages import CMD_MAX, DroneCanError, EscStatus, RawCommand
from companion.telemetry import EscReading, Setpoint, celsius_from_kelvin

if TYPE_CHECKING:
    import can


def esc_reading(
    tr: Transfer, *, motor: int | None = None, source_t: float = math.nan, source_check: str = ""
) -> EscReading:
    """The :class:`EscReading` of an ``esc.Status`` transfer (kelvin to Celsius, ``t = tr.t``).

    An invalid transfer (``tr.valid`` false) gives NaN rpm, voltage, current and temperature,
    never numbers made from its inf/NaN fields; its counters and index are kept.

    Args:
        tr: the transfer; its ``esc_index`` and source node become the reading's ``esc_index``
            and ``node``.
        motor: the motor after the caller's mapping (None: the ESC index itself). Given here
            rather than replaced afterwards: the live reader builds one record per frame.
        source_t: the source's own stamp (NaN: the same as ``t``).
        source_check: what the reader found of the sending node
            (:class:`~companion.io.dronecan.esc_sources.EscSources`; "" by default).

    Raises:
        DroneCanError: ``tr`` does not carry an ``esc.Status``.
    """
    msg = tr.message
    if not isinstance(msg, EscStatus):
        raise DroneCanError(f"esc_reading needs an esc.Status transfer, not {type(msg).__name__}")
    if tr.valid:
        rpm = float(msg.rpm)
        voltage, current = msg.voltage, msg.current
        temperature = celsius_from_kelvin(msg.temperature_k)
    else:
        rpm = voltage = current = temperature = math.nan
    return EscReading(
        t=tr.t,
        motor=msg.esc_index if motor is None else motor,
        rpm=rpm,
        voltage=voltage,
        current=current,
        temperature=temperature,
        error_count=msg.error_count,
        power_rating_pct=msg.power_rating_pct,
        source_t=source_t,
        esc_index=msg.esc_index,
        node=tr.source_node,
        source_check=source_check,
    )


def setpoints(tr: Transfer, *, n_motors: int | None = None) -> list[Setpoint]:
    """One :class:`Setpoint` per command of an ``esc.RawCommand`` transfer, motor ``i`` = cmd[i].

    The throttle is ``cmd / 8191`` clipped to [0, 1]: reverse (negative) commands give 0, the
    companion's motors do not reverse.

    Args:
        tr: the transfer.
        n_motors: keep only the first ``n_motors`` commands (the vehicle's motors; the others
            drive servos or nothing). None keeps all.

    Raises:
        DroneCanError: ``tr`` does not carry a RawCommand, or ``n_motors`` is negative.
    """
    msg = tr.message
    if not isinstance(msg, RawCommand):
        raise DroneCanError(f"setpoints needs an esc.RawCommand transfer, not {type(msg).__name__}")
    if n_motors is not None and n_motors < 0:
        raise DroneCanError(f"n_motors must be >= 0, not {n_motors}")
    cmd = msg.cmd if n_motors is None else msg.cmd[:n_motors]
    if not tr.valid:
        return [Setpoint(tr.t, motor, math.nan) for motor in range(len(cmd))]
    return [
        Setpoint(tr.t, motor, min(max(value / CMD_MAX, 0.0), 1.0))
        for motor, value in enumerate(cmd)
    ]


def frame_to_message(frame: Frame, *, timestamp: float = 0.0) -> can.Message:
    """The python-can message of ``frame`` (to send on a bus)."""
    import can  # noqa: PLC0415 (python-can only for those who put frames on a bus)

    return can.Message(
        timestamp=timestamp,
        arbitration_id=frame.can_id,
        is_extended_id=frame.extended,
        data=frame.data,
    )


def feed_message(decoder: Decoder, msg: can.Message) -> Transfer | None:
    """Feed one python-can message (as a bus or a log reader yields it) to ``decoder``.

    Uses ``msg.timestamp`` as the time, and passes the id kind, error, remote and FD flags and
    the DLC on, so the decoder rejects what is not a DroneCAN frame. Never raises.
    """
    try:
        return decoder.feed(
            msg.arbitration_id,
            bytes(msg.data),
            t=msg.timestamp,
            extended=msg.is_extended_id,
            is_error_frame=msg.is_error_frame,
            is_remote=msg.is_remote_frame,
            dlc=msg.dlc,
            is_fd=msg.is_fd,
        )
    except Exception as exc:  # e.g. data=None from a broken driver: counted, not raised
        decoder.note_internal_error("feed_message", exc)
        return None
