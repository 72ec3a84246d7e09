"""Where the service's ESC telemetry comes from: one small interface, sources by name.

A telemetry source reads one transport and hands every record it makes (an
:class:`~companion.telemetry.EscReading`, and a :class:`~companion.telemetry.Setpoint` where the
transport carries the commands too) to the sink it was made with, on the event loop, in
arrival order, until it is cancelled. The service (:mod:`companion.service.app`) makes its
source with :func:`open_source` from its params, runs it under its reconnect loop (a
:class:`~companion.errors.SourceError` is logged and the source made anew after a backoff) and
puts the source's :meth:`TelemetrySource.stats` in the status payload.

Today there is one source, ``"dronecan"`` (:func:`companion.io.dronecan.source.dronecan_source`),
and no params field chooses: :func:`open_source` opens :data:`DEFAULT_SOURCE`. A new source
(MAVLink ESC_STATUS, say) is a module in ``io/`` with a factory of the :class:`SourceFactory`
shape and its tests, its line in :data:`SOURCES`, and the params field that names the source
to open (a choice of these names: config cannot import io, so the choices are written there,
and a test should hold them equal to :data:`SOURCES`), which :func:`open_source` then reads.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Final, Protocol

from companion.errors import ConfigError
from companion.io.dronecan.source import dronecan_source
from companion.telemetry import EscReading, Setpoint, SourceStats

if TYPE_CHECKING:
    from companion.config.params import Settings

Sink = Callable[[EscReading | Setpoint], None]
"""Where a source hands its records; it must not raise (the service's catches and counts its
own errors)."""


class TelemetrySource(Protocol):
    """One open transport delivering ESC telemetry."""

    async def run(self) -> None:
        """Deliver records to the sink until cancelled, then close what the source opened.

        Raises:
            SourceError: the transport failed (adapter unplugged, link gone).
        """
        ...

    def stats(self) -> SourceStats:
        """The counters so far (from the loop's thread, at any time)."""
        ...


class SourceFactory(Protocol):
    """Makes a source from the params (and opens its transport)."""

    def __call__(
        self,
        settings: Settings,
        *,
        clock: Callable[[], float],
        sink: Sink,
        connection: object | None = None,
    ) -> TelemetrySource:
        """A new source.

        Args:
            settings: the params; each source reads its own table.
            clock: the monotonic clock every record is stamped on.
            sink: where the records go.
            connection: an open transport to use instead of opening the params' one (tests,
                the demo); the source leaves it open.

        Raises:
            SourceError: the transport cannot be opened.
        """
        ...


SOURCES: Final[Mapping[str, SourceFactory]] = {
    "dronecan": dronecan_source,
}
"""The telemetry sources by the name the params give them."""

DEFAULT_SOURCE: Final = "dronecan"
"""The source the service opens: the only one so far (no params field chooses yet)."""


def source_factory(name: str) -> SourceFactory:
    """The factory of the source called ``name``.

    Raises:
        ConfigError: no source has that name (the message lists the known ones).
    """
    try:
        return SOURCES[name]
    except KeyError:
        known = ", ".join(sorted(SOURCES))
        raise ConfigError(f"telemetry source {name!r}: no such source (known: {known})") from None


def open_source(
    settings: Settings,
    *,
    clock: Callable[[], float],
    sink: Sink,
    connection: object | None = None,
    name: str = DEFAULT_SOURCE,
) -> TelemetrySource:
    """Make (and open) the source ``name`` from the params: what the service calls, each time
    it (re)connects.

    Raises:
        ConfigError: an unknown ``name``.
        SourceError: the transport cannot be opened.
    """
    return source_factory(name)(settings, clock=clock, sink=sink, connection=connection)
