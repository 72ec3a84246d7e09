"""asyncio helpers every floor may use (standard library only)."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Iterable
from typing import Any

log = logging.getLogger("companion")


async def cancel_all(tasks: Iterable[asyncio.Task[Any]], *, rounds: int = 50) -> None:
    """Cancel ``tasks`` and wait for them, cancelling again while any runs on.

    One cancel is not always enough on Python 3.11: a cancellation can be absorbed where
    ``asyncio.wait_for`` sees its inner call finish at the same instant (CPython gh-86296), or
    inside aiomqtt's publish (seen: a task went back to waiting for work and a shutdown
    waited for it for ever, about one stop in three under load). Bounded: after ``rounds``
    x 0.1 s a task still running is logged and left to the loop's own teardown. The tasks'
    exceptions are retrieved (their owners report what mattered).
    """
    tasks = list(tasks)
    pending = {t for t in tasks if not t.done()}
    for _ in range(rounds):
        if not pending:
            break
        for t in pending:
            t.cancel()
        _, pending = await asyncio.wait(pending, timeout=0.1)
    for t in pending:
        log.error("task %s did not stop", t.get_name())
    for t in tasks:
        if t.done() and not t.cancelled():
            t.exception()
