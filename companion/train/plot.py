"""The loss curve of a run as a PNG (matplotlib, the ``plot`` extra; skipped without it)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from companion.train.fit import EpochRecord


def loss_curve_path(output: Path) -> Path:
    """``MODEL.loss.png`` beside ``MODEL.npz``."""
    return output.with_name(output.stem + ".loss.png")


def plot_loss_curve(
    history: Sequence[EpochRecord], path: Path, title: str, best_epoch: int
) -> str | None:
    """Draw training and validation loss per epoch.

    Returns:
        None when written, else why not (matplotlib missing), for the command to print.
    """
    try:
        import matplotlib  # noqa: PLC0415 (optional)

        matplotlib.use("Agg")  # no display on a build machine
        import matplotlib.pyplot as plt  # noqa: PLC0415
    except ImportError:
        return "no loss curve: matplotlib is not installed (pip install companion[plot])"
    epochs = [r.epoch for r in history]
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    ax.plot(epochs, [r.train_loss for r in history], label="training (mean over the epoch)")
    ax.plot(epochs, [r.val_loss for r in history], label="validation")
    if 1 <= best_epoch <= len(history):
        ax.axvline(best_epoch, color="grey", linestyle=":", label=f"best (epoch {best_epoch})")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (eq. 13, standardized)")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return None
