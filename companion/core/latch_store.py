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
from companion.respond.latch import AdvisoryFault, Latch, advisory_from_json, advisory_to_json

LATCH_FILE = "latch.json"
ADVISORY_FILE = "advisory.json"
"""Beside the latch: the confirmed faults an advisory policy withheld (a report, never a
gate; docs/response.md "The advisory record")."""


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


def advisory_path(state_directory: Path) -> Path:
    return Path(state_directory) / ADVISORY_FILE


def load_advisory(path: Path) -> tuple[AdvisoryFault, ...]:
    """The faults an advisory run withheld, as a previous run left them (() for none).

    Raises:
        LatchStoreError: the file is there but unreadable or corrupt. The caller reports it
            and starts all the same: the record is a report, not a gate.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return ()
    except (OSError, UnicodeDecodeError) as exc:
        raise LatchStoreError(f"{path}: cannot read the advisory record: {exc}") from exc
    try:
        return advisory_from_json(text)
    except CompanionError as exc:
        raise LatchStoreError(f"{path}: the advisory record is corrupt ({exc})") from exc


def save_advisory(path: Path, faults: tuple[AdvisoryFault, ...]) -> None:
    """Write the advisory record atomically (as :func:`save_latch`).

    Raises:
        LatchStoreError: the directory cannot be written.
    """
    _write_atomically(path, advisory_to_json(faults), "the advisory record")


def save_latch(path: Path, latch: Latch) -> None:
    """Write ``latch`` atomically.

    Raises:
        LatchStoreError: the directory cannot be written.
    """
    _write_atomically(path, latch.to_json(), "the response latch")


def _write_atomically(path: Path, text: str, what: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tmp.open("w", encoding="utf-8") as f:
            f.write(text)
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
        raise LatchStoreError(f"{path}: cannot write {what}: {exc}") from exc
