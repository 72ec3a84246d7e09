"""Training checkpoints: everything needed to continue a run exactly where it stopped.

A checkpoint is written at an epoch boundary, to a temporary file beside the target and then
renamed over it, so a crash (or a kill) while writing leaves the previous checkpoint whole.
It holds the network, Adam's moments, the best weights so far, the early-stopping counters
and the history; the shuffle of every epoch is derived from (seed, epoch), so nothing else
is needed for the continued run to compute what the uninterrupted one would have.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Final

import torch

from companion.train.config import TrainError

FORMAT: Final = "companion-train-checkpoint/1"


def checkpoint_path(output: str | os.PathLike[str]) -> Path:
    """``MODEL.ckpt`` beside ``MODEL.npz``."""
    return Path(output).with_suffix(".ckpt")


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` (tensors, numbers, strings, lists and dicts of them) atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save({"format": FORMAT, **state}, name)
        os.replace(name, path)
    finally:
        if os.path.exists(name):
            os.unlink(name)


def load_checkpoint(path: Path, key: dict[str, Any], dataset_sha256: str) -> dict[str, Any]:
    """Read a checkpoint and check that it belongs to this run.

    Args:
        path: the ``.ckpt`` file.
        key: :meth:`TrainConfig.result_key` of the run that wants to continue it.
        dataset_sha256: the windows it trains on.

    Raises:
        TrainError: unreadable, of another format, or made with other options or data.
    """
    try:
        # weights_only: a checkpoint is data, never code to run
        state: dict[str, Any] = torch.load(path, weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError) as exc:
        raise TrainError(
            f"{path}: cannot read the checkpoint ({exc}); delete it to start over"
        ) from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise TrainError(f"{path}: not a {FORMAT} checkpoint")
    if state.get("dataset_sha256") != dataset_sha256:
        raise TrainError(f"{path}: made from other training windows; delete it to start over")
    if state.get("key") != key:
        theirs = state.get("key") or {}
        diff = [
            f"{k}: {theirs.get(k)!r} there, {v!r} now" for k, v in key.items() if theirs.get(k) != v
        ]
        raise TrainError(
            f"{path}: made with other options ({'; '.join(diff)}); use the same "
            "options to resume, or delete it to start over"
        )
    return state
