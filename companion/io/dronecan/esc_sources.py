"""One ESC index, one node: which DroneCAN node reports each ESC index (issue 27, finding 2).

``esc.Status`` says which ESC it reports by its ``esc_index``; the node that sent it is in the
CAN id. Keyed by the index alone, a second node reporting an index already in use (a
misconfigured ESC, a bench node left on the bus, a rogue device) has its readings interleaved
with the motor's, and the detector sees a motor whose rpm, current and temperature jump between
two machines: a confident, false fault. :class:`EscSources` learns which node owns each index
and marks every reading with what it found (:attr:`companion.telemetry.EscReading.
source_check`):

- ``""``: the index's one node;
- ``"conflicting_sources"``: another node has claimed the index within ``change_after_s``, the
  node is not the one the params expect (``can.esc_nodes``), or two devices share the node id
  (their transfer ids run as two counters, and the decoder refuses one sender's transfers as
  stale or duplicate: :data:`TID_CLASH_COUNT` refusals within ``change_after_s``, told by
  :meth:`EscSources.clash`). The detector takes none of the values of such a reading, of
  either node: which of the two is the motor cannot be told from the frames, so the motor is
  not monitored
  (``sensor_invalid``, then ``not_monitoring``, reason ``conflicting_sources``) until one node
  has had the index to itself for ``change_after_s``;
- ``"node_changed"``: the first reading of a node taking over an index whose owner has been
  silent for ``change_after_s`` (an ESC rebooted onto a new dynamic node id). With expected
  node ids no change is accepted: another node is always a conflict.

Pure and synchronous: time comes with each call (the reader's monotonic stamps).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Final

from companion.io.dronecan.messages import ESC_STATUS_ID
from companion.kinds import CONFLICTING_SOURCES, NODE_CHANGED

DEFAULT_CHANGE_AFTER_S: Final = 3.0
"""DroneCAN's ``uavcan.protocol.NodeStatus.OFFLINE_TIMEOUT_MS``: a node silent this long is
offline by the standard (docs/configuration.md, ``can.node_change_s``)."""
TID_CLASH_COUNT: Final = 5
"""``esc.Status`` transfers of one node refused as ``stale`` or ``duplicate`` (the DroneCAN
decoder's transfer-id checks) within ``change_after_s`` that make it two devices with one node
id. Two senders' counters under one id give one such refusal per transfer pair, about 100 a
second; one sender gives none (lost frames only skip ids forward), and a frame the CAN
controller retransmits after an error is one duplicate now and then: five in 3 s is a bus too
broken to trust, and costs 50 ms against a real twin."""


@dataclass(slots=True)
class _Index:
    """What is known of one ESC index."""

    owner: int | None = None
    heard: dict[int, float] = field(default_factory=dict)
    """node -> when its last reading of this index arrived (within the window)."""


class EscSources:
    """Which node reports each ESC index (see the module docstring).

    Args:
        expected: ESC index -> the node id the params expect (``can.esc_nodes``); an index
            it does not name is learnt from its first node. Empty or None: learn every index.
        change_after_s: how long an index's node must have been silent before another node
            is accepted for it, and how long a conflict outlives the last reading that showed
            it (s).
    """

    def __init__(
        self,
        expected: Mapping[int, int] | None = None,
        change_after_s: float = DEFAULT_CHANGE_AFTER_S,
    ) -> None:
        if not change_after_s > 0:
            raise ValueError(f"change_after_s must be > 0, got {change_after_s}")
        self.expected = dict(expected or {})
        self.change_after_s = float(change_after_s)
        self._index: dict[int, _Index] = {}
        self._clashes: dict[int, deque[float]] = {}
        """node -> when the decoder refused one of its esc.Status transfers by transfer id."""
        self.conflicting_readings = 0
        """Readings marked ``conflicting_sources`` (none of them reached the detector)."""
        self.node_changes = 0
        """Changes of an index's node accepted after the old node's silence."""
        self.last_conflict = ""
        """The latest conflict, in words ("" if none yet)."""
        self.last_change = ""
        """The latest accepted change, in words ("" if none yet)."""

    def owners(self) -> dict[int, int]:
        """ESC index -> the node that owns it (indices with no owner yet left out)."""
        return {i: s.owner for i, s in self._index.items() if s.owner is not None}

    def refused(self, can_id: int, t: float) -> None:
        """The decoder refused a transfer's frame (``can_id``) at ``t`` by its transfer id
        (stale or duplicate): a clash if it is an ``esc.Status`` message frame."""
        if (can_id >> 7) & 0x1FFFF == ESC_STATUS_ID << 1:  # the type id, service flag clear
            self.clash(can_id & 0x7F, t)

    def clash(self, node: int, t: float) -> None:
        """The decoder refused an ``esc.Status`` transfer of ``node`` at ``t`` as stale or
        duplicate: its transfer id went back or repeated, as a second sender's does."""
        times = self._clashes.get(node)
        if times is None:
            times = self._clashes[node] = deque()
        times.append(t)
        while len(times) > TID_CLASH_COUNT:
            times.popleft()

    def check(self, esc_index: int, node: int, t: float) -> str:
        """What a reading of ``esc_index`` from ``node`` at ``t`` (s) is: ``""``,
        ``"conflicting_sources"`` or ``"node_changed"``."""
        s = self._index.get(esc_index)
        # the usual case, once per reading at 100 Hz per ESC: the owner, alone, no clash
        if s is not None and s.owner == node and len(s.heard) == 1 and node not in self._clashes:
            s.heard[node] = t
            return ""
        if s is None:
            s = self._index[esc_index] = _Index()
        window = self.change_after_s
        times = self._clashes.get(node)
        clash = times is not None and len(times) >= TID_CLASH_COUNT and t - times[0] < window
        if times is not None and t - times[-1] >= window:
            del self._clashes[node]  # long past: the fast path again
        for n in [n for n, heard in s.heard.items() if t - heard >= window]:
            del s.heard[n]  # silent for the window: no longer a claimant
        others = [n for n in s.heard if n != node]
        s.heard[node] = t
        expected = self.expected.get(esc_index)
        why = ""
        if expected is not None and node != expected:
            why = f"node {node} reports ESC {esc_index}, expected node {expected}"
        elif clash:
            why = f"two devices with node id {node} report ESC {esc_index}"
        elif others:
            why = f"nodes {', '.join(map(str, sorted([*others, node])))} report ESC {esc_index}"
        elif expected is None and s.owner is not None and s.owner != node:
            old = s.owner
            s.owner = node
            self.node_changes += 1
            self.last_change = f"ESC {esc_index}: node {node} in place of node {old}"
            return NODE_CHANGED
        else:
            s.owner = node
            return ""
        self.conflicting_readings += 1
        self.last_conflict = why
        return CONFLICTING_SOURCES
