"""The live intake's detector side: CAN frames decided by the engine as they arrive, taken out in
blocks (``cext/cmp_intake.h``).

:class:`Intake` wraps ``companion._rnn.Intake`` around a :class:`~companion.detect.stream.
Pipeline`'s engine: frames go in (:meth:`Intake.feed` from the caller, or the intake's own C
thread on a socket: :mod:`companion.service.intake`), each is decoded in C (the DroneCAN decoder
and the ESC map, ``cext/cmp_dronecan.c``) and every input it completes is decided by the engine
right there, under the engine's lock; :meth:`Intake.drain` takes what was decided since the
last drain as one :class:`Drained` block for the session
(:func:`companion.core.live.take_drained`).

Overload (``cmp_intake.h``): a frame read more than ``lag_limit_s`` after it was received is
stale; nothing it completes is decided; the intake is overloaded until frames have been fresh
for :data:`HOLD_S` (dropped too, so each motor's windows start again on fresh data), and for
``resume_s`` after that its set-points judge no telemetry timeout.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion import _rnn
from companion.detect.engine import ASSESSMENT_DTYPE, EVENT_DTYPE, INPUT_DTYPE, READING
from companion.detect.stream import Pipeline, RunResult

HOLD_S: Final = 0.1
"""Overload ends once frames have been fresh this long: longer than the engine's gap limit (3
model periods, 30 ms), so every motor's windows start again on fresh data."""
CAPACITY: Final = 8192
"""Decided inputs the intake holds for Python (about 15 s of 4 ESCs at 100 Hz with RawCommand):
beyond it the oldest are dropped, counted (``ring_dropped``)."""
SOURCE_CODES: Final = {
    "auto": _rnn.SRC_AUTO,
    "raw_command": _rnn.SRC_RAW,
    "mavlink": _rnn.SRC_MAVLINK,
}
"""The throttle sources by the session's names (``companion.core.session.SOURCES``)."""

_LAYOUT_SIZE, _LAYOUT = _rnn.INTAKE_SLOT_LAYOUT
_FIELDS: Final[dict[str, Any]] = {
    "in": INPUT_DTYPE,
    "source_t": "f8",
    "decided_wall": "f8",
    "decided_mono": "f8",
    "power_pct": "i4",
    "n_events": "i4",
    "a": ASSESSMENT_DTYPE,
    "stats": ("f8", _rnn.INTAKE_MAX_CHAN),
}
SLOT_DTYPE: Final = np.dtype(
    {
        "names": list(_LAYOUT),
        "formats": [_FIELDS[name] for name in _LAYOUT],
        "offsets": list(_LAYOUT.values()),
        "itemsize": _LAYOUT_SIZE,
    }
)
"""One decided input as the intake keeps it (``cmp_intake_slot``)."""


@dataclass(frozen=True, slots=True)
class Drained:
    """What the intake decided since the previous drain.

    Attributes:
        inputs: the inputs the engine took (``INPUT_DTYPE``), in arrival order.
        result: their assessments (readings), statistics and events, with ``event_ends``.
        source_t: each input's own stamp (the interface's, wall clock).
        power_pct: each reading's esc.Status power rating (-1 for a set-point).
        decided_wall, decided_mono: when the engine decided each one (wall, monotonic).
        ignored_setpoints: set-points of a source not chosen, dropped since the last drain.
        status: the intake's state (``companion._rnn.Intake.status``) at this drain.
    """

    inputs: NDArray[np.void]
    result: RunResult
    source_t: NDArray[np.float64]
    power_pct: NDArray[np.int32]
    decided_wall: NDArray[np.float64]
    decided_mono: NDArray[np.float64]
    ignored_setpoints: int
    status: dict[str, Any]


@dataclass(frozen=True, slots=True)
class IntakeConfig:
    """What the intake is told of the bus and the service (the params' ``[can]`` table).

    Attributes:
        esc_to_motor: ESC index -> motor (the RawCommand elements kept are as many).
        esc_nodes: ESC index -> the node expected to report it ({}: learn).
        command_node: the flight controller's node (None: any).
        node_change_s: an index's node silent this long may be replaced.
        lag_limit_s: a frame older than this when read is stale (overload).
        source: the throttle source the session starts with.
        resume_s: after an overload, how long set-points judge no timeout (the detector's
            telemetry timeout).
    """

    esc_to_motor: Mapping[int, int]
    esc_nodes: Mapping[int, int]
    command_node: int | None
    node_change_s: float
    lag_limit_s: float
    source: str
    resume_s: float

    def as_dict(self) -> dict[str, object]:
        return {
            "esc_to_motor": dict(self.esc_to_motor),
            "esc_nodes": dict(self.esc_nodes),
            "n_command": len(self.esc_to_motor),
            "command_node": -1 if self.command_node is None else self.command_node,
            "node_change_s": self.node_change_s,
            "lag_limit_s": self.lag_limit_s,
            "hold_s": HOLD_S,
            "resume_s": self.resume_s,
            "source": SOURCE_CODES[self.source],
            "capacity": CAPACITY,
            "event_capacity": CAPACITY,
        }


class Intake:
    """The C intake around ``pipeline``'s engine (module docstring).

    Args:
        pipeline: the detector whose engine decides (the session's).
        config: the bus and the service's choices.
        wake_fd: an eventfd the intake writes when an input entered events, an overload
            began or ended, or it chose the throttle source (-1: none).
    """

    def __init__(self, pipeline: Pipeline, config: IntakeConfig, wake_fd: int = -1) -> None:
        self.pipeline = pipeline
        self.config = config
        self.c = _rnn.Intake(pipeline.engine, config.as_dict(), wake_fd)
        self._slots = np.zeros(CAPACITY, SLOT_DTYPE)
        self._events = np.zeros(CAPACITY, EVENT_DTYPE)
        self._n_chan = len(pipeline.channels)
        self._ignored_seen = 0

    def feed(self, frames: NDArray[np.void], now: float) -> None:
        """Frames (``companion.io.dronecan.frame_array.FRAME_DTYPE``) that arrived by ``now``
        (the monotonic clock's reading), decided in one call."""
        self.c.feed(frames, now)

    def drain(self) -> Drained:
        """Everything decided since the previous drain, as one block."""
        n, n_ev = self.c.drain(self._slots, self._events)
        slots = self._slots[:n].copy()
        status = self.c.status()
        inputs = np.ascontiguousarray(slots["in"])
        is_read = inputs["kind"] == READING
        events = self.pipeline.event_records(self._events[:n_ev]) if n_ev else ()
        result = RunResult(
            np.ascontiguousarray(slots["a"][is_read]),
            np.ascontiguousarray(slots["stats"][is_read][:, : self._n_chan]),
            events,
            np.cumsum(slots["n_events"], dtype=np.int64),
        )
        ignored = int(status["ignored_setpoints"]) - self._ignored_seen
        self._ignored_seen += ignored
        return Drained(
            inputs,
            result,
            np.ascontiguousarray(slots["source_t"]),
            np.ascontiguousarray(slots["power_pct"]),
            np.ascontiguousarray(slots["decided_wall"]),
            np.ascontiguousarray(slots["decided_mono"]),
            ignored,
            status,
        )

    def status(self) -> dict[str, Any]:
        """The overload state, the counts and the lag (``_rnn.Intake.status``)."""
        return self.c.status()

    def counts(self) -> dict[str, Any]:
        """The telemetry decoder's counts (``_rnn.Intake.counts``)."""
        return self.c.counts()

    def set_source(self, source: str) -> None:
        """The session chose the throttle source (``raw_command`` or ``mavlink``)."""
        self.c.set_source(SOURCE_CODES[source])
