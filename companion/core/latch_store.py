"""The response latch on disk: an action, once decided, is never sent again, not even by the
service restarted after a crash, a watchdog kill or a power blip in the air.

The file is written atomically (a temporary file in the same directory, fsync, rename, fsync of
the directory), so a ``kill -9`` at any instant leaves either the old latch or the new one,
never half of one. A latch file that cannot be read is not silently ignored: the service
refuses to start with the file named (an operator deletes it after the flight, on purpose).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from companion.errors import CompanionError
from companion.respond.latch import Latch

LATCH_FILE = "latch.json"


class LatchStoreError(CompanionError):
    """The latch file exists but cannot be read or written."""


def latch_path(state_directory: Path) -> Path:
    return Path(state_directory) / LATCH_FILE


def load_latch(path: Path) -> Latch | None:
    """The latch a previous run left, or None.

    Raises:
        LatchStoreError: the file is there but unreadable or corrupt (say so; never guess).
    """
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise LatchStoreError(f"{path}: cannot read the response latch: {exc}") from exc
    try:
        return Latch.from_json(text)
    except CompanionError as exc:
        raise LatchStoreError(
            f"{path}: the response latch is corrupt ({exc}); a previous run may have "
            "commanded an action: inspect the file and the recordings, then delete it"
        ) from exc


def save_latch(path: Path, latch: Latch) -> None:
    """Write ``latch`` atomically.

    Raises:
        LatchStoreError: the directory cannot be written.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tmp.open("w", encoding="utf-8") as f:
            f.write(latch.to_json())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise LatchStoreError(f"{path}: cannot write the response latch: {exc}") from exc
