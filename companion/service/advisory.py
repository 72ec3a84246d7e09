"""The advisory record kept across restarts (issue 27, finding 6; docs/response.md "The
advisory record"): the confirmed motor faults an ``advisory`` policy withheld, written to the
state directory as the stage reports them and reported by the next run (log, STATUSTEXT,
the MQTT status' ``previous_faults``), so a crash never makes a confirmed fault vanish from
the ground's picture. A report only: the stage never reads it, so it makes no run act and
blocks none.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.core import payloads
from companion.core.latch_store import save_advisory
from companion.errors import CompanionError
from companion.respond.latch import AdvisoryFault
from companion.respond.stage import ResponseStage

log = logging.getLogger("companion.service")


class AdvisoryKeeper:
    """Persists ``stage.advisory_faults`` and reports the previous runs' record.

    Args:
        stage: the response stage whose ``advisory_faults`` grow as it withholds faults.
        path: the record file (None: not kept, a stage without a state directory).
        previous: what previous runs left there. error: why it could not be read ("").
    """

    def __init__(
        self,
        stage: ResponseStage,
        path: Path | None,
        previous: tuple[AdvisoryFault, ...],
        error: str = "",
    ) -> None:
        self.stage, self.path, self.previous, self.error = stage, path, previous, error
        self._saved = stage.advisory_faults
        self._stamped: tuple[AdvisoryFault, ...] = ()  # this run's, with their wall time
        self.save_errors = 0

    def report(self, policy: str) -> str | None:
        """Log the previous runs' faults (and an unreadable record); the STATUSTEXT for the
        pilot, or None when there is nothing to say."""
        if self.error:
            log.error("%s (starting without it: it only reports, it never acts)", self.error)
        for fault in self.previous:
            log.warning(
                "a previous run (policy advisory: nothing was sent) confirmed %s; this run "
                "judges afresh with policy %s; remove %s after inspecting",
                fault.describe(),
                policy,
                self.path,
            )
        if not self.previous:
            return None
        motors = ", ".join(map(str, self.previous[-1].motors))
        return f"previous run: fault on motor {motors} (advisory)"

    def check(self) -> None:
        """Write the record if the stage withheld another fault (cheap otherwise: an identity
        comparison, called after every core call)."""
        faults = self.stage.advisory_faults
        if faults is self._saved:
            return
        new = faults[len(self._saved) :]
        self._stamped += tuple(replace(f, time_utc=payloads.wall_time()) for f in new)
        self._saved = faults
        if self.path is None:
            return
        try:
            save_advisory(self.path, self.previous + self._stamped)
        except CompanionError as exc:
            self.save_errors += 1
            log.error("%s (the fault is reported all the same)", exc)

    def status(self) -> list[dict[str, Any]]:
        """The status payload's ``previous_faults``."""
        return [
            {"motors": list(f.motors), "reason": f.reason, "time": f.time_utc or None}
            for f in self.previous
        ]
