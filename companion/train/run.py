"""One model from prepared data to a checked file: fit, export, verify, plot.

Shared by ``companion train`` and by every candidate of ``companion train search``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from companion.train.checkpoint import checkpoint_path
from companion.train.config import TrainConfig, hidden_label
from companion.train.data import TrainingData
from companion.train.export import PARITY_TOL, Exported, export, provenance
from companion.train.fit import FitResult, fit
from companion.train.plot import loss_curve_path, plot_loss_curve


@dataclass(frozen=True)
class Trained:
    """A finished run: the fit, the verified file, and the loss curve (or why there is none)."""

    config: TrainConfig
    result: FitResult
    exported: Exported
    checkpoint: Path
    loss_curve: Path | None
    note: str | None

    def report(self) -> list[str]:
        """What the command prints."""
        r, e = self.result, self.exported
        lines = [
            f"wrote {e.path}: {self.config.arch} {hidden_label(self.config.hidden)}, best "
            f"validation loss {r.best_val_loss:.5f} at epoch {r.best_epoch} of {r.epochs_run} "
            f"({r.stopped.replace('_', ' ')}), training loss then {r.train_loss:.5f}, "
            f"{_duration(r.seconds)} of training",
            f"  parity: compiled predictor vs torch on {e.parity_windows:,} validation windows: "
            f"max abs error {e.parity_max_abs:.2g} (standardized; limit {PARITY_TOL:g})",
            f"  checkpoint: {self.checkpoint} (continue with --resume, e.g. with more --epochs)",
        ]
        lines += [f"  {note}" for note in r.notes]
        if self.loss_curve is not None:
            lines.append(f"  loss curve: {self.loss_curve}")
        if self.note:
            lines.append(f"  {self.note}")
        return lines


def train_and_export(
    data: TrainingData,
    config: TrainConfig,
    output: Path,
    *,
    dataset_file: str,
    resume: bool = False,
    quiet: bool = False,
    label: str = "train",
) -> Trained:
    """Fit ``config`` on ``data`` and write the checked model to ``output``.

    Raises:
        TrainError: see :func:`companion.train.fit.fit` and :func:`companion.train.export.export`.
    """
    ckpt = checkpoint_path(output)
    result = fit(data, config, checkpoint=ckpt, resume=resume, quiet=quiet, label=label)
    exported = export(output, result, data, provenance(config, data, result, dataset_file))
    png = loss_curve_path(output)
    title = f"{config.arch.upper()} {hidden_label(config.hidden)}: loss per epoch"
    note = plot_loss_curve(result.history, png, title, result.best_epoch)
    return Trained(config, result, exported, ckpt, None if note else png, note)


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"
