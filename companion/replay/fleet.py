"""``companion replay DIR --scheduler tcp://host:8786``: the batch on a Dask distributed cluster.

Dask is imported only here and only when asked for (the ``fleet`` extra); each worker runs
:func:`companion.replay.run.replay_job` on one path, so the workers must see the same files
(a shared file system) and have companion installed. Reports come back as they finish.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from companion.errors import CompanionError
from companion.replay.run import Options, replay_job


class FleetError(CompanionError, RuntimeError):
    """The Dask path cannot run: dask.distributed is missing, or the scheduler is unreachable."""


def dask_reports(paths: list[str], opts: Options, scheduler: str) -> Iterator[dict[str, Any]]:
    """Reports of ``paths`` replayed on the cluster at ``scheduler``, in completion order.

    Raises:
        FleetError: dask.distributed is not installed, or no scheduler answers at the address.
    """
    try:
        import distributed  # type: ignore[import-not-found, unused-ignore]  # noqa: PLC0415

    except ImportError as exc:
        raise FleetError(
            "--scheduler needs dask.distributed (pip install 'companion[fleet]')"
        ) from exc
    dist: Any = distributed  # partly typed: used through Any
    try:
        client = dist.Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise FleetError(f"{scheduler}: no Dask scheduler answers ({exc})") from exc
    try:
        futures = client.map(replay_job, paths, opts=opts, pure=False)
        for future in dist.as_completed(futures):
            yield future.result()
    finally:
        client.close()
