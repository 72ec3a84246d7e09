"""The MQTT publisher's event outbox: two bounded queues by priority, one order, a disk spool.

Issue 27, finding 4: a single FIFO of 1,000 that drops the oldest lost 2,954 events in a 30 s
broker outage, an early fault among them. Here every event is one of two classes:

- **kept** (:func:`is_kept`): the events the operator must see after an outage: a fault, a
  common cause, a lost ESC, a motor no longer monitored (:data:`companion.kinds.KEPT_EVENTS`),
  every action payload (each decision, attempt and acknowledgement) and every judgement of one
  of those events. They wait in a queue of their own (``keep_size``), are never dropped to make
  room for another event (beyond their own bound a ``not_monitoring`` or ``telemetry_lost``
  goes before any fault, action or judgement: :data:`LAST_DROPPED`), and, with a spool file,
  are appended to it as they are queued, so a crash or a restart of the service loses none
  (the next run's outbox starts with them);
- **ordinary**: every other event (warnings, health, not-a-fault judgements, anything without
  a ``schema``), bounded by ``size``; beyond it the oldest ordinary event goes first.

Both queues share one sequence number, and :meth:`Outbox.head` merges them by it, so what
survives is sent in the order it was published. Each dropped event is counted by its kind
(:func:`event_kind`). The retained status and the motor payloads are latest-only slots of the
publisher, never queued here, so they never push an event out.

The spool is a JSON-lines file: ``{"seq": n, "event": {...}}`` when a kept event is queued,
``{"gone": n}`` when the broker acknowledged it (or it was dropped beyond ``keep_size``). It is
truncated whenever no kept event is waiting and rewritten when it grows past a few times the
bound, so it stays small; a torn last line (a crash mid-write) is skipped and counted. Writes go
to the page cache (``flush``, no ``fsync``): nothing is lost when the process dies; after a power
cut the last few seconds may be (the file system's commit interval).
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final

from companion.kinds import KEPT_EVENTS

KEEP_SIZE: Final = 1000
"""Kept events held at most (faults, actions, acks, not-monitoring): hours of a bad flight."""
LAST_DROPPED: Final = frozenset(("fault", "common_cause", "action", "judgement"))
"""Kept kinds dropped only when nothing else is left to drop (beyond ``keep_size``)."""
SPOOL_FILE: Final = "mqtt-outbox.jsonl"
"""The spool's name in the state directory (beside the response latch)."""
SPOOL_REWRITE: Final = 4
"""The spool is rewritten once it holds this many times ``keep_size`` lines."""


def event_kind(payload: Mapping[str, Any]) -> str:
    """What an event payload is, for the drop counts: ``action``, ``judgement``, the event's
    kind (``fault``, ``warning``, ...), or ``other`` (no known schema)."""
    schema = payload.get("schema")
    if isinstance(schema, str):
        if schema.startswith("companion.action/"):
            return "action"
        if schema.startswith("companion.judgement/"):
            return "judgement"
        kind = payload.get("kind")
        if schema.startswith("companion.event/") and isinstance(kind, str) and kind:
            return kind
    return "other"


def is_kept(payload: Mapping[str, Any]) -> bool:
    """True for the events the operator must not lose (see the module's docstring)."""
    kind = event_kind(payload)
    if kind == "action":
        return True
    if kind == "judgement":
        return payload.get("trigger") in KEPT_EVENTS
    return kind in KEPT_EVENTS


@dataclass(frozen=True, slots=True)
class Item:
    """One queued event: its sequence number (the publishing order) and its payload."""

    seq: int
    payload: Mapping[str, Any]
    kept: bool


class Outbox:
    """Events waiting for the broker, by priority (see the module's docstring).

    Args:
        size: ordinary events held at most (>= 1): the publisher's ``outbox_size``.
        keep_size: kept events held at most (>= 1).
        spool: the spool file (its directory must exist), or None: memory only.
        logger: where spool problems go (once each).
    """

    def __init__(
        self,
        size: int,
        keep_size: int = KEEP_SIZE,
        spool: Path | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self.size = size
        self.keep_size = keep_size
        self._ordinary: deque[Item] = deque()
        self._kept: deque[Item] = deque()
        self._seq = 0
        self.dropped_by_kind: dict[str, int] = {}
        """Events dropped, by :func:`event_kind`."""
        self.spool_recovered = 0
        """Kept events read back from the spool at the start (a previous run's)."""
        self.spool_errors = 0
        """Spool lines that could not be written or read (disk full, a torn line)."""
        self._log = logger or logging.getLogger(__name__)
        self._spool_path = spool
        self._spool: IO[str] | None = None
        self._spool_lines = 0
        if spool is not None:
            self._recover(spool)

    # -- queueing ---------------------------------------------------------------------------

    def put(self, payload: Mapping[str, Any]) -> None:
        """Queue an event; drop the oldest of its class beyond that class's bound."""
        kept = is_kept(payload)
        item = Item(self._seq, payload, kept)
        self._seq += 1
        if kept:
            if len(self._kept) >= self.keep_size:
                old = self._make_room()
                self._count_drop(old)
                self._write({"gone": old.seq})
            self._kept.append(item)
            self._write({"seq": item.seq, "event": payload})
        else:
            if len(self._ordinary) >= self.size:
                self._count_drop(self._ordinary.popleft())
            self._ordinary.append(item)

    def _make_room(self) -> Item:
        """Remove and return the kept event to lose at the bound: the oldest that is not a
        fault, a common cause, an action or a judgement (a motor flapping in and out of
        ``not_monitoring`` must not push the early fault out), else the oldest."""
        for i, item in enumerate(self._kept):
            if event_kind(item.payload) not in LAST_DROPPED:
                del self._kept[i]
                return item
        return self._kept.popleft()

    def __len__(self) -> int:
        return len(self._ordinary) + len(self._kept)

    @property
    def kept_len(self) -> int:
        """Kept events waiting."""
        return len(self._kept)

    @property
    def dropped(self) -> int:
        """Events dropped in all."""
        return sum(self.dropped_by_kind.values())

    def head(self, n: int) -> list[Item]:
        """The next ``n`` events in publishing order (the two queues merged by sequence)."""
        out: list[Item] = []
        i = j = 0
        kept, ordinary = self._kept, self._ordinary
        while len(out) < n and (i < len(kept) or j < len(ordinary)):
            if j >= len(ordinary) or (i < len(kept) and kept[i].seq < ordinary[j].seq):
                out.append(kept[i])
                i += 1
            else:
                out.append(ordinary[j])
                j += 1
        return out

    def sent(self, items: list[Item]) -> None:
        """The broker acknowledged ``items`` (from :meth:`head`): they leave the outbox. One
        dropped meanwhile (a full queue) is no longer at its queue's head and is skipped."""
        for item in items:
            queue = self._kept if item.kept else self._ordinary
            if queue and queue[0] is item:
                queue.popleft()
                if item.kept:
                    self._write({"gone": item.seq})
        if not self._kept:
            self._truncate()

    def _count_drop(self, item: Item) -> None:
        kind = event_kind(item.payload)
        self.dropped_by_kind[kind] = self.dropped_by_kind.get(kind, 0) + 1

    # -- the spool ----------------------------------------------------------------------------

    def _recover(self, path: Path) -> None:
        """Read back a previous run's kept events that the broker never acknowledged."""
        pending: dict[int, Mapping[str, Any]] = {}
        try:
            with path.open(encoding="utf-8", errors="replace") as f:
                for line in f:
                    try:
                        rec = json.loads(line)
                        if "gone" in rec:
                            pending.pop(int(rec["gone"]), None)
                        elif isinstance(rec.get("event"), dict):
                            pending[int(rec["seq"])] = rec["event"]
                        else:
                            raise ValueError("neither an event nor an acknowledgement")
                    except (ValueError, TypeError, KeyError, AttributeError):
                        self.spool_errors += 1  # a torn line from a crash mid-write
        except FileNotFoundError:
            pass
        except OSError as exc:
            self.spool_errors += 1
            self._log.error("mqtt: cannot read the event spool %s: %s", path, exc)
        for _, payload in sorted(pending.items())[-self.keep_size :]:
            self._kept.append(Item(self._seq, payload, True))
            self._seq += 1
        self.spool_recovered = len(self._kept)
        if self.spool_recovered:
            self._log.warning(
                "mqtt: %d events of a previous run were never acknowledged by the broker: "
                "they are sent first (%s)",
                self.spool_recovered,
                path,
            )
        self._rewrite()

    def _open(self, mode: str) -> IO[str] | None:
        assert self._spool_path is not None
        try:
            self._spool_path.parent.mkdir(parents=True, exist_ok=True)
            return self._spool_path.open(mode, encoding="utf-8")
        except OSError as exc:
            self._spool_failed(exc)
            return None

    def _rewrite(self) -> None:
        """The spool holds exactly the kept events waiting (at the start, when it grew)."""
        if self._spool_path is None:
            return
        if self._spool is not None:
            self._spool.close()
        self._spool = self._open("w")
        self._spool_lines = 0
        for item in self._kept:
            self._write({"seq": item.seq, "event": item.payload})

    def _truncate(self) -> None:
        if self._spool is not None and self._spool_lines:
            try:
                self._spool.seek(0)
                self._spool.truncate()
                self._spool_lines = 0
            except OSError as exc:
                self._spool_failed(exc)

    def _write(self, rec: Mapping[str, Any]) -> None:
        if self._spool_path is None:
            return
        if self._spool is None:  # a previous failure: try again (the disk may have room now)
            self._spool = self._open("a")
            if self._spool is None:
                return
        try:
            self._spool.write(json.dumps(rec, separators=(",", ":"), default=str) + "\n")
            self._spool.flush()
            self._spool_lines += 1
        except (OSError, ValueError, TypeError) as exc:
            self._spool_failed(exc)
            return
        if self._spool_lines > SPOOL_REWRITE * self.keep_size:
            self._rewrite()

    def _spool_failed(self, exc: BaseException) -> None:
        if not self.spool_errors:
            self._log.error(
                "mqtt: the event spool %s cannot be written (%s): kept events stay in memory "
                "only (counted in spool_errors)",
                self._spool_path,
                exc,
            )
        self.spool_errors += 1
        if self._spool is not None:
            with contextlib.suppress(OSError):
                self._spool.close()
        self._spool = None

    def close(self) -> None:
        """Close the spool file (what it holds stays for the next run)."""
        if self._spool is not None:
            with contextlib.suppress(OSError):
                self._spool.close()
            self._spool = None
