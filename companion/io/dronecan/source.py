"""The DroneCAN telemetry source: the service's CAN reader, made from its params.

The first source of :data:`companion.io.sources.SOURCES` (``"dronecan"``), and the pattern for
the next: a factory that reads its own table of the params (``[can]`` here), opens its
transport and returns an object with ``run()`` and ``stats()``
(:class:`companion.io.sources.TelemetrySource`). Everything else lives where it did:
:mod:`companion.io.dronecan.can_bus` reads the bus; this module only wires it to the params.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import can

from companion.io.dronecan.can_bus import EscBusReader, open_bus, telemetry_filters
from companion.telemetry import EscReading, Setpoint

if TYPE_CHECKING:
    from companion.config.params import Settings


def dronecan_source(
    settings: Settings,
    *,
    clock: Callable[[], float],
    sink: Callable[[EscReading | Setpoint], None],
    connection: object | None = None,
) -> EscBusReader:
    """The reader of the ``[can]`` bus: ``esc.Status`` and ``esc.RawCommand`` to ``sink``.

    Args:
        settings: the params; ``can.bus`` is opened (read-only, with the acceptance filters of
            the three message types), ``can.esc_to_motor`` maps ESC indices to motors and
            bounds the RawCommand elements kept, ``can.fc_node_id`` is the only node whose
            RawCommand counts, ``can.esc_nodes`` and ``can.node_change_s`` say which node may
            report each ESC index.
        clock: the monotonic clock every record is stamped on.
        sink: gets every record on the loop, in arrival order.
        connection: an open python-can bus to read instead of opening ``can.bus`` (tests, the
            demo); the reader then leaves it open when it stops.

    Raises:
        CanBusError: the bus cannot be opened (the service retries after a backoff).
        TypeError: ``connection`` is not a python-can bus.
    """
    if connection is not None and not isinstance(connection, can.BusABC):
        raise TypeError(f"the dronecan source reads a python-can bus, not {connection!r}")
    bus = (
        open_bus(settings.can.bus, can_filters=telemetry_filters())
        if connection is None
        else connection
    )
    esc_to_motor = settings.can.esc_map
    return EscBusReader(
        bus,
        esc_to_motor=esc_to_motor,
        n_motors=len(esc_to_motor),
        clock=clock,
        sink=sink,
        shutdown_bus=connection is None,
        command_node=settings.can.fc_node_id,
        esc_nodes=settings.can.esc_node_map,
        node_change_s=settings.can.node_change_s,
    )
