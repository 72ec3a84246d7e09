"""The telemetry decoder in C: CAN frame records in, the detector engine's input records out.

:class:`CTelemetryDecoder` is :class:`~companion.io.dronecan.can_bus.TelemetryDecoder` (and
its :class:`~companion.io.dronecan.Decoder` and
:class:`~companion.io.dronecan.esc_sources.EscSources`) compiled (``cext/cmp_dronecan.c``):
the same checks, the same counts, the same records, without a Python object per frame. Frames
come as :data:`~companion.io.dronecan.frame_array.FRAME_DTYPE` records, one burst at a time
(:func:`~companion.io.dronecan.frame_array.frames_from_messages` packs python-can messages);
what comes out is what ``Pipeline.push`` and ``push_setpoint`` hand the engine for the
``EscReading`` and ``Setpoint`` records the Python path would make:

- an ``esc.Status`` of a mapped ESC: a ``READING`` input, ``t`` = the transfer's time (its
  first frame's), rpm, V, A, degC (NaN all four if the ESC sent inf or NaN), the error counter
  with ``INF_ERROR_COUNT``, the source check as ``INF_CONFLICT`` / ``INF_NODE_CHANGED``, the
  sending node; throttle and age NaN;
- an ``esc.RawCommand`` from the flight controller: one ``SETPOINT`` input per mapped motor
  (``cmd / 8191`` clipped to [0, 1]), node -1.

Each record's ``source_t`` is the interface's stamp of the frame that completed it
(``frames["t"]``), and its power the ``esc.Status`` power_rating_pct (-1 for a set-point). The
tests hold this class to the Python path record for record and count for count
(tests/test_c_dronecan.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import _rnn
from companion.io.dronecan.can_bus import ReaderStats
from companion.io.dronecan.esc_sources import DEFAULT_CHANGE_AFTER_S
from companion.io.dronecan.frame_array import FRAME_DTYPE
from companion.io.dronecan.messages import DroneCanError


def _input_dtype() -> np.dtype[np.void]:
    """``cmp_input`` as the engine's binding lays it out (detect/engine.py ``INPUT_DTYPE``,
    built here again: io sits below detect)."""
    size, offsets = _rnn.ENGINE_LAYOUT["input"]
    formats = {"error_count": "i8", "kind": "i4", "motor": "i4", "flags": "u4", "node": "i4"}
    names = list(offsets)
    return np.dtype(
        {
            "names": names,
            "formats": [formats.get(n, "f8") for n in names],
            "offsets": [offsets[n] for n in names],
            "itemsize": size,
        }
    )


INPUT_DTYPE: Final = _input_dtype()
"""The engine's input record (equal to ``companion.detect.engine.INPUT_DTYPE``)."""
MAX_OUT: Final[int] = _rnn.TELEM_MAX_OUT
"""Inputs one frame can complete (a RawCommand of 20 commands)."""


class CTelemetryDecoder:
    """Frames to engine inputs in C; see the module docstring.

    Args:
        esc_to_motor, n_motors, command_node, esc_nodes, node_change_s: as
            :class:`~companion.io.dronecan.can_bus.TelemetryDecoder`.
        transfer_timeout_s, max_transfer_bytes: as :class:`~companion.io.dronecan.Decoder`.

    Raises:
        DroneCanError: an argument the Python path refuses (a timeout that is not a positive
            finite number, a size below 1, ``node_change_s`` not > 0), and what it would fail
            on later (a negative ``n_motors``, a negative motor or node in a map).
    """

    def __init__(
        self,
        *,
        esc_to_motor: Mapping[int, int] | None = None,
        n_motors: int | None = None,
        command_node: int | None = None,
        esc_nodes: Mapping[int, int] | None = None,
        node_change_s: float = DEFAULT_CHANGE_AFTER_S,
        transfer_timeout_s: float = 0.1,
        max_transfer_bytes: int = 64,
    ) -> None:
        try:
            self._telem = _rnn.Telemetry(
                esc_to_motor=None if esc_to_motor is None else dict(esc_to_motor),
                n_motors=n_motors,
                command_node=command_node,
                esc_nodes=None if esc_nodes is None else dict(esc_nodes),
                node_change_s=float(node_change_s),
                transfer_timeout_s=float(transfer_timeout_s),
                max_transfer_bytes=max_transfer_bytes,
            )
        except (TypeError, ValueError) as exc:
            raise DroneCanError(str(exc)) from exc

    def feed(
        self, frames: NDArray[np.void], times: ArrayLike
    ) -> tuple[NDArray[np.void], NDArray[np.float64]]:
        """Decode a burst of frames: the inputs they complete (``INPUT_DTYPE``) and each
        input's source stamp.

        Args:
            frames: ``FRAME_DTYPE`` records, in arrival order.
            times: each frame's time on the reader's monotonic clock (the records' ``t``).

        Raises:
            DroneCanError: ``frames`` are not ``FRAME_DTYPE`` records, or ``times`` does not
                hold one float per frame.
        """
        inputs, source_t, _ = self.feed_with_power(frames, times)
        return inputs, source_t

    def feed_with_power(
        self, frames: NDArray[np.void], times: ArrayLike
    ) -> tuple[NDArray[np.void], NDArray[np.float64], NDArray[np.int32]]:
        """:meth:`feed`, and each input's power_rating_pct (-1 for a set-point)."""
        if not isinstance(frames, np.ndarray) or frames.dtype != FRAME_DTYPE:
            raise DroneCanError("frames must be FRAME_DTYPE records (frame_array)")
        frames = np.ascontiguousarray(frames)
        t = np.ascontiguousarray(times, np.float64)
        if t.shape != frames.shape or t.ndim != 1:
            raise DroneCanError(f"{len(frames)} frames need as many times, got shape {t.shape}")
        n = len(frames)
        cap = n + MAX_OUT  # a frame gives at most one input, but for a RawCommand
        inputs = np.empty(cap, INPUT_DTYPE)
        source_t = np.empty(cap, np.float64)
        power = np.empty(cap, np.int32)
        done = n_out = 0
        while True:
            got, taken = self._telem.feed(
                frames[done:], t[done:], inputs[n_out:], source_t[n_out:], power[n_out:]
            )
            n_out += got
            done += taken
            if done == n:
                break
            cap *= 2  # stopped early: RawCommands gave more inputs than frames
            inputs = np.resize(inputs, cap)
            source_t = np.resize(source_t, cap)
            power = np.resize(power, cap)
        return inputs[:n_out], source_t[:n_out], power[:n_out]

    def expire(self, t: float) -> None:
        """Abandon every transfer whose first frame is older than the timeout at ``t``
        (:meth:`companion.io.dronecan.Decoder.expire`; :meth:`feed` sweeps once per timeout
        period by itself)."""
        self._telem.expire(float(t))

    def counts(self) -> dict[str, Any]:
        """Every count of the C decoder (``cmp_telem_counts``), by name."""
        return self._telem.counts()

    @property
    def nodes_seen(self) -> set[int]:
        """Source node ids of every NodeStatus so far: the nodes alive on the bus."""
        return set(self._telem.counts()["nodes_seen"])

    def stats(self, dropped_readings: int = 0, dropped_setpoints: int = 0) -> ReaderStats:
        """A snapshot of the counts, as :meth:`TelemetryDecoder.stats` gives them (the drops
        are the queue owner's; the C decoder has no internal errors to report)."""
        c = self._telem.counts()
        return ReaderStats(
            frames=int(c["frames"]),
            accepted=int(c["accepted"]),
            readings=int(c["readings"]),
            setpoints=int(c["setpoints"]),
            node_status=int(c["node_status"]),
            unmapped=int(c["unmapped"]),
            rejections=dict(c["rejections"]),
            dropped_readings=dropped_readings,
            dropped_setpoints=dropped_setpoints,
            foreign_commands=int(c["foreign_commands"]),
            conflicting_readings=int(c["conflicting_readings"]),
            node_changes=int(c["node_changes"]),
            last_conflict=str(c["last_conflict"]),
        )
