"""From a trained torch network to a checked ``companion-model/1`` file.

The file is written under a temporary name, loaded back, and run by the compiled predictor on
the validation windows; only when its outputs agree with torch's (max abs error <= 1e-5 in
standardized units) does it take the requested name. A model whose file would predict
something else than what was validated is never left under the name the user asked for.
"""

from __future__ import annotations

import datetime as dt
import os
import subprocess
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
from numpy.typing import NDArray

from companion.model.format import Model, load_model, save_model
from companion.model.predictor import Predictor
from companion.train.config import LOSS_WEIGHTS, TrainConfig, TrainError
from companion.train.data import TrainingData
from companion.train.fit import EVAL_BATCH, FitResult
from companion.train.torch_nets import PredictionNet

PARITY_TOL: Final = 1e-5


@dataclass(frozen=True)
class Exported:
    """The written file, its model as loaded back, and the parity it passed."""

    path: Path
    model: Model
    parity_max_abs: float
    parity_windows: int


def git_revision() -> str:
    """``git rev-parse --short HEAD`` of the source tree, or "unknown" (an installed wheel)."""
    try:
        done = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return done.stdout.strip() if done.returncode == 0 and done.stdout.strip() else "unknown"


def provenance(
    config: TrainConfig, data: TrainingData, result: FitResult, dataset_file: str
) -> dict[str, Any]:
    """The training provenance kept in the model's meta."""
    return {
        "trained": True,
        "dataset_file": dataset_file,
        **data.summary(),
        "seed": config.seed,
        "epochs_run": result.epochs_run,
        "best_epoch": result.best_epoch,
        "best_val_loss": result.best_val_loss,
        "train_loss": result.train_loss,
        "stopped": result.stopped,
        "train_seconds": round(result.seconds, 1),
        "loss": "weighted euclidean, thesis eq. 13, standardized outputs",
        "loss_weights": list(LOSS_WEIGHTS),
        "config": config.as_dict(),
        "git_revision": git_revision(),
        "torch_version": str(torch.__version__),
        "trained_at": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def to_model(net: PredictionNet, initial: Model, meta: dict[str, Any]) -> Model:
    """The network's weights in ``initial``'s shape, standardization and envelope."""
    return replace(
        initial,
        layers=net.layers(),
        out_W=net.out_W.detach().numpy().copy(),
        out_b=net.out_b.detach().numpy().copy(),
        provenance=meta,
    )


def parity(model: Model, net: PredictionNet, x_std: NDArray[np.float32]) -> float:
    """Max abs difference of the compiled predictor and torch on standardized windows."""
    predictor = Predictor(model)
    worst = 0.0
    with torch.no_grad():
        for i in range(0, len(x_std), EVAL_BATCH):
            chunk = np.ascontiguousarray(x_std[i : i + EVAL_BATCH])
            ours = predictor.predict(chunk, standardized=True)
            theirs = net(torch.from_numpy(chunk)).numpy()
            worst = max(worst, float(np.max(np.abs(ours.astype(np.float64) - theirs))))
    return worst


def export(
    path: str | os.PathLike[str],
    result: FitResult,
    data: TrainingData,
    meta: dict[str, Any],
) -> Exported:
    """Write the model, reload it, check C against torch on the validation windows.

    Raises:
        TrainError: the parity check fails (the file is left as ``*.unverified.npz``).
    """
    final = Path(path)
    if final.suffix != ".npz":
        raise TrainError(f"-o {final}: model files end in .npz")
    unverified = final.with_name(final.stem + ".unverified.npz")
    save_model(unverified, to_model(result.net, result.initial, meta))
    loaded = load_model(unverified)
    err = parity(loaded, result.net, data.x_val)
    if not err <= PARITY_TOL:
        raise TrainError(
            f"{unverified}: the compiled predictor and torch disagree by {err:.3g} (standardized "
            f"units) on the validation windows, more than {PARITY_TOL:g}: the file does not "
            "predict what was validated; it is kept under that name for inspection"
        )
    checked = replace(
        loaded,
        provenance={
            **loaded.provenance,
            "parity_max_abs_std": err,
            "parity_windows": len(data.x_val),
        },
    )
    save_model(final, checked)
    unverified.unlink()
    return Exported(final, load_model(final), err, len(data.x_val))
