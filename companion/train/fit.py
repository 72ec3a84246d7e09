"""The training loop: Adam on the weighted Euclidean loss, the decaying learning rate, early
stopping on the validation split, checkpoints at epoch boundaries, and resuming from them.

Deterministic for a seed: the initial weights come from the seed (numpy, and torch's generator
for the LSTM's own init), each epoch's shuffle from ``(seed, epoch)``, and nothing else draws
random numbers; so a run resumed from a checkpoint ends with the weights the uninterrupted run
would have had (on the same machine and thread count: float sums are not reordered).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from companion.model.format import Model
from companion.model.randomize import random_model
from companion.train.checkpoint import load_checkpoint, save_checkpoint
from companion.train.config import TrainConfig, TrainError
from companion.train.data import TrainingData
from companion.train.objective import learning_rate, weighted_euclidean
from companion.train.torch_nets import PredictionNet
from companion.util.progress import Progress

EVAL_BATCH = 16_384
PROGRESS_EVERY = 64  # batches between two updates of the bar's loss (a redraw costs little)


@dataclass
class EpochRecord:
    """One epoch: its learning rate, mean training loss, validation loss, wall seconds."""

    epoch: int
    lr: float
    train_loss: float
    val_loss: float
    seconds: float


@dataclass
class FitResult:
    """A finished run. ``net`` holds the best weights (lowest validation loss)."""

    net: PredictionNet
    initial: Model
    history: list[EpochRecord]
    best_epoch: int
    best_val_loss: float
    train_loss: float
    stopped: str
    seconds: float
    resumed_at: int | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def epochs_run(self) -> int:
        return len(self.history)


def initial_model(config: TrainConfig, data: TrainingData) -> Model:
    """The starting weights (LeCun-normal for SELU layers, PyTorch's uniform for the LSTM, as
    :func:`companion.model.randomize.random_model`) with the data's standardization."""
    base = random_model(
        config.arch,
        config.hidden,
        n_hist=data.n_hist,
        seed=config.seed,
        activation="selu",
        output_activation="linear",  # the thesis' winner: SELU hidden layer, linear output
        input_filter=data.input_filter,
    )
    s = data.stats
    return replace(
        base,
        x_mean=s.x_mean,
        x_std=s.x_std,
        y_mean=s.y_mean,
        y_std=s.y_std,
        envelope=data.envelope,
        provenance={},
    )


def evaluate(net: PredictionNet, x: torch.Tensor, y: torch.Tensor) -> float:
    """The mean loss over all windows of ``x`` (forward only, in large batches)."""
    total = 0.0
    with torch.no_grad():
        for i in range(0, len(x), EVAL_BATCH):
            pred = net(x[i : i + EVAL_BATCH])
            total += float(weighted_euclidean(pred, y[i : i + EVAL_BATCH])) * len(pred)
    return total / max(len(x), 1)


def _adam(net: PredictionNet, lr: float) -> torch.optim.Adam:
    try:  # fused: one kernel for all parameters, about 10 % faster here
        return torch.optim.Adam(net.parameters(), lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(net.parameters(), lr=lr)


class _Run:
    """The mutable state of one run, as it goes into and out of a checkpoint."""

    def __init__(self, net: PredictionNet, opt: torch.optim.Adam) -> None:
        self.net = net
        self.opt = opt
        self.history: list[EpochRecord] = []
        self.best_val = math.inf
        self.best_epoch = -1
        self.best_state = copy.deepcopy(net.state_dict())
        self.ref_val = math.inf  # best loss at the last significant improvement
        self.ref_epoch = -1
        self.seconds = 0.0

    def snapshot(self, key: dict[str, Any], sha: str) -> dict[str, Any]:
        return {
            "key": key,
            "dataset_sha256": sha,
            "net": copy.deepcopy(self.net.state_dict()),
            "opt": copy.deepcopy(self.opt.state_dict()),
            "best_net": copy.deepcopy(self.best_state),
            "best_val": self.best_val,
            "best_epoch": self.best_epoch,
            "ref_val": self.ref_val,
            "ref_epoch": self.ref_epoch,
            "seconds": self.seconds,
            "history": [vars(r).copy() for r in self.history],
        }

    def restore(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.opt.load_state_dict(state["opt"])
        self.best_state = state["best_net"]
        self.best_val = float(state["best_val"])
        self.best_epoch = int(state["best_epoch"])
        self.ref_val = float(state["ref_val"])
        self.ref_epoch = int(state["ref_epoch"])
        self.seconds = float(state["seconds"])
        self.history = [EpochRecord(**r) for r in state["history"]]

    def end_epoch(self, record: EpochRecord, min_rel_improvement: float) -> None:
        """Note a finished epoch: its record, the best weights, the last significant
        improvement (what early stopping counts from)."""
        self.seconds += record.seconds
        self.history.append(record)
        if record.val_loss < self.best_val:
            self.best_val, self.best_epoch = record.val_loss, record.epoch
            self.best_state = copy.deepcopy(self.net.state_dict())
        if record.val_loss < self.ref_val * (1.0 - min_rel_improvement):
            self.ref_val, self.ref_epoch = record.val_loss, record.epoch


def fit(
    data: TrainingData,
    config: TrainConfig,
    *,
    checkpoint: Path | None = None,
    resume: bool = False,
    quiet: bool = False,
    label: str = "train",
    clock: Callable[[], float] = time.monotonic,
    initial: Model | None = None,
) -> FitResult:
    """Train one network on ``data``.

    Args:
        data: standardized training and validation windows.
        config: the options (``TrainConfig``).
        checkpoint: where to keep the checkpoint (None: no checkpoint, nothing resumable).
        resume: continue from ``checkpoint`` if it exists.
        quiet: no progress bar.
        label: shown before the progress bar.
        clock: monotonic seconds (the time limit; injected by tests).
        initial: start from this model's weights (fine-tuning: ``data`` must be standardized
            with its statistics) instead of :func:`initial_model`.

    Returns:
        The best network and the run's history.

    Raises:
        TrainError: a checkpoint exists and ``resume`` is not set, or it belongs to another
            run; the loss became NaN.
        KeyboardInterrupt: after the last finished epoch has been checkpointed.
    """
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    initial = initial_model(config, data) if initial is None else initial
    net = PredictionNet(initial)
    run = _Run(net, _adam(net, config.lr))
    key = config.result_key()
    resumed_at, notes = _resume(run, checkpoint, resume, key, data.dataset_sha256)
    x_train, y_train = torch.from_numpy(data.x_train), torch.from_numpy(data.y_train)
    x_val, y_val = torch.from_numpy(data.x_val), torch.from_numpy(data.y_val)
    n = len(x_train)
    steps = math.ceil(n / config.batch)
    start = len(run.history)
    stopped = _stop_reason(run, config, start)
    last_saved = run.snapshot(key, data.dataset_sha256)
    t0 = clock()
    bar = Progress(steps * max(config.epochs - start, 0), label, quiet=quiet or bool(stopped))
    try:
        epoch = start
        while not stopped:
            e0 = clock()
            lr = learning_rate(epoch, config.lr, config.lr_decay)
            for group in run.opt.param_groups:
                group["lr"] = lr
            train_loss = _train_epoch(run, x_train, y_train, config, epoch, bar, label)
            val_loss = evaluate(run.net, x_val, y_val)
            if not math.isfinite(val_loss) or not math.isfinite(train_loss):
                raise TrainError(
                    f"epoch {epoch + 1}: the loss is {train_loss} (validation "
                    f"{val_loss}); lower --lr"
                )
            seconds = clock() - e0
            run.end_epoch(
                EpochRecord(epoch + 1, lr, train_loss, val_loss, seconds),
                config.min_rel_improvement,
            )
            epoch += 1
            stopped = _stop_reason(run, config, epoch)
            limit = config.time_limit_min
            # stop before an epoch like the last one would pass the limit
            if not stopped and limit is not None and clock() - t0 + seconds > limit * 60.0:
                stopped = "time_limit"
            last_saved = run.snapshot(key, data.dataset_sha256)
            if checkpoint is not None and (stopped or epoch % config.checkpoint_every == 0):
                save_checkpoint(checkpoint, last_saved)
    except BaseException:
        # a crash or ^C mid-epoch: keep the last finished epoch (nothing earlier is lost)
        if checkpoint is not None:
            save_checkpoint(checkpoint, last_saved)
        raise
    finally:
        bar.close()
    if not run.history:
        raise TrainError(
            "no epoch was run (--epochs is already reached by the checkpoint "
            "and it holds no history)"
        )
    run.net.load_state_dict(run.best_state)
    run.net.eval()
    best = run.history[run.best_epoch - 1]
    return FitResult(
        net=run.net,
        initial=initial,
        history=run.history,
        best_epoch=run.best_epoch,
        best_val_loss=run.best_val,
        train_loss=best.train_loss,
        stopped=stopped or "max_epochs",
        seconds=run.seconds,
        resumed_at=resumed_at,
        notes=notes,
    )


def _resume(
    run: _Run, checkpoint: Path | None, resume: bool, key: dict[str, Any], sha: str
) -> tuple[int | None, list[str]]:
    """Restore ``run`` from ``checkpoint`` when there is one and ``resume`` asks for it.

    Returns:
        The epochs the checkpoint had done (None: starting afresh), and notes for the report.

    Raises:
        TrainError: a checkpoint exists and ``resume`` is not set, or it belongs to another
            run.
    """
    if checkpoint is not None and checkpoint.exists():
        if not resume:
            raise TrainError(
                f"{checkpoint} exists (an earlier run of this model): pass --resume "
                "to continue it, or delete it to start over"
            )
        run.restore(load_checkpoint(checkpoint, key, sha))
        resumed_at = len(run.history)
        return resumed_at, [f"resumed from {checkpoint} after epoch {resumed_at}"]
    if resume and checkpoint is not None:
        return None, [f"no checkpoint at {checkpoint}: starting from epoch 1"]
    return None, []


def _train_epoch(
    run: _Run,
    x_train: torch.Tensor,
    y_train: torch.Tensor,
    config: TrainConfig,
    epoch: int,
    bar: Progress,
    label: str,
) -> float:
    """One pass over the training windows in the epoch's own shuffled order (from ``(seed,
    epoch)``, so a resumed run draws what the uninterrupted one would); the mean loss."""
    n = len(x_train)
    steps = math.ceil(n / config.batch)
    order = torch.from_numpy(np.random.default_rng([config.seed, 2, epoch]).permutation(n))
    run.net.train()
    total = 0.0
    for k in range(steps):
        idx = order[k * config.batch : (k + 1) * config.batch]
        loss = weighted_euclidean(run.net(x_train[idx]), y_train[idx])
        run.opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        run.opt.step()
        total += float(loss.detach()) * len(idx)
        if k % PROGRESS_EVERY == PROGRESS_EVERY - 1 or k == steps - 1:
            bar.label = _bar_label(
                label, epoch, config.epochs, total / min(n, (k + 1) * config.batch), run.best_val
            )
            bar.update(min(PROGRESS_EVERY, k % PROGRESS_EVERY + 1))
    run.net.eval()
    return total / n


def _stop_reason(run: _Run, config: TrainConfig, epochs_done: int) -> str:
    if epochs_done >= config.epochs:
        return "max_epochs"
    if run.ref_epoch >= 0 and epochs_done - run.ref_epoch >= config.patience:
        return "converged"
    return ""


def _bar_label(label: str, epoch: int, epochs: int, loss: float, best: float) -> str:
    best_text = f" best val {best:.4f}" if math.isfinite(best) else ""
    return f"{label} epoch {epoch + 1}/{epochs} loss {loss:.4f}{best_text}"
