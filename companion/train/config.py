"""What a training run is asked to do: :class:`TrainConfig`, its checks, ``--hidden`` parsing.

No torch here: ``companion --help`` and the search's bookkeeping read these without the
``train`` extra. The defaults are the thesis' (3.2, 4.2): batch 128, Adam at lr 0.001 decaying
by exp(-0.001 epoch), at most 3000 epochs, loss weights (0.3, 0.3, 0.3, 0.1).
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field
from typing import Any, Final

from companion.errors import CompanionError
from companion.model.format import ARCHS, MAX_LAYERS, MAX_WIDTH, Arch

LOSS_WEIGHTS: Final = (0.3, 0.3, 0.3, 0.1)
"""rpm, voltage, current, temperature (thesis 3.2): power matters, temperature barely moves."""

_LAYERS_X_CELLS = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


class TrainError(CompanionError, ValueError):
    """A training run that cannot start or whose result cannot be trusted: bad options, data
    that does not fit, a checkpoint of another run, a model that fails the parity check."""


@dataclass(frozen=True)
class TrainConfig:
    """The options of one training run (``companion train``).

    Attributes:
        arch: ``rnn``, ``lstm`` or ``nn``.
        hidden: the width of every hidden layer.
        epochs: the most epochs to run (thesis: 3000).
        patience: stop after this many epochs without a significant validation improvement.
        min_rel_improvement: a validation loss counts as an improvement when it is below
            ``best * (1 - min_rel_improvement)``.
        batch: windows per Adam step (thesis: 128).
        lr: initial learning rate (thesis: 0.001).
        lr_decay: ``lr(epoch) = lr * exp(-lr_decay * epoch)`` (thesis eq. 14: 0.001).
        input_filter: the input moving average (thesis eq. 19); None = the windows file's.
        val_fraction: share of the windows held out for validation, by whole recordings.
        val_recordings: names of the recordings to hold out instead of ``val_fraction``.
        seed: initial weights, the split, the subsample and every epoch's shuffle.
        max_windows: subsample the windows (train and validation alike) to about this many.
        time_limit_min: stop after the epoch that would pass this many minutes of this run.
        threads: torch intra-op threads (1: see ``companion train --help``).
        checkpoint_every: write the checkpoint every this many epochs.
    """

    arch: Arch = "rnn"
    hidden: tuple[int, ...] = (72,)
    epochs: int = 3000
    patience: int = 50
    min_rel_improvement: float = 1e-4
    batch: int = 128
    lr: float = 1e-3
    lr_decay: float = 1e-3
    input_filter: int | None = None
    val_fraction: float = 0.2
    val_recordings: tuple[str, ...] = field(default_factory=tuple)
    seed: int = 0
    max_windows: int | None = None
    time_limit_min: float | None = None
    threads: int = 1
    checkpoint_every: int = 1

    def __post_init__(self) -> None:
        check_config(self)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (tuples as lists)."""
        out = asdict(self)
        out["hidden"] = list(self.hidden)
        out["val_recordings"] = list(self.val_recordings)
        return out

    def result_key(self) -> dict[str, Any]:
        """The options that change what an epoch computes: a checkpoint made with other values
        of these cannot be resumed (epochs, patience, time limit and threads can change)."""
        keep = ("arch", "hidden", "batch", "lr", "lr_decay", "input_filter", "val_fraction")
        out = {k: v for k, v in self.as_dict().items() if k in keep}
        out.update(
            val_recordings=list(self.val_recordings),
            seed=self.seed,
            max_windows=self.max_windows,
        )
        return out


def check_config(c: TrainConfig) -> None:
    """Raise :class:`TrainError` naming the first option out of range."""
    if c.arch not in ARCHS:
        raise TrainError(f"--arch must be one of {', '.join(ARCHS)}, got {c.arch!r}")
    check_hidden(c.hidden, c.arch)
    for name, value, lo in (
        ("--epochs", c.epochs, 1),
        ("--patience", c.patience, 1),
        ("--batch", c.batch, 1),
        ("--threads", c.threads, 1),
        ("--checkpoint-every", c.checkpoint_every, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < lo:
            raise TrainError(f"{name} must be an integer >= {lo}, got {value!r}")
    _finite(c.lr, "--lr", positive=True)
    _finite(c.lr_decay, "--lr-decay", positive=False)
    _finite(c.min_rel_improvement, "--min-rel-improvement", positive=False)
    if c.min_rel_improvement >= 1:
        raise TrainError(f"--min-rel-improvement must be below 1, got {c.min_rel_improvement}")
    if c.input_filter is not None and not (
        isinstance(c.input_filter, int) and not isinstance(c.input_filter, bool)
    ):
        raise TrainError(f"--input-filter must be an integer >= 0, got {c.input_filter!r}")
    if c.input_filter is not None and not 0 <= c.input_filter <= 1000:
        raise TrainError(f"--input-filter must be in 0..1000, got {c.input_filter}")
    if not c.val_recordings and not 0 < c.val_fraction < 1:
        raise TrainError(f"--val-fraction must be between 0 and 1, got {c.val_fraction}")
    if c.max_windows is not None and c.max_windows < 2:
        raise TrainError(f"--max-windows must be at least 2, got {c.max_windows}")
    if c.time_limit_min is not None:
        _finite(c.time_limit_min, "--time-limit", positive=True)


def _finite(value: float, name: str, *, positive: bool) -> None:
    ok = isinstance(value, int | float) and math.isfinite(value)
    ok = ok and (value > 0 if positive else value >= 0)
    if not ok:
        raise TrainError(
            f"{name} must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}"
        )


def parse_hidden(text: str) -> tuple[int, ...]:
    """``72`` (one layer), ``2x72`` (two layers of 72) or ``72,72`` (a list of widths).

    Raises:
        TrainError: anything else, or a width or layer count out of range.
    """
    match = _LAYERS_X_CELLS.match(text)
    try:
        layers, cells = (int(match.group(1)), int(match.group(2))) if match else (0, 0)
        widths = () if match else tuple(int(part) for part in text.split(","))
    except ValueError:  # before any range check: TrainError is a ValueError too
        raise TrainError(
            f"--hidden: expected N (one layer), LxN (L layers of N) or N,N,... (widths), "
            f"got {text!r}"
        ) from None
    if match and not 1 <= layers <= MAX_LAYERS:
        raise TrainError(f"--hidden {text!r}: 1..{MAX_LAYERS} layers, got {layers}")
    hidden = (cells,) * layers if match else widths
    check_hidden(hidden)
    return hidden


def check_hidden(hidden: tuple[int, ...], arch: str | None = None) -> None:
    """Raise :class:`TrainError` for a layer list the model file (or torch's LSTM) cannot hold."""
    if not 1 <= len(hidden) <= MAX_LAYERS:
        raise TrainError(f"--hidden: 1..{MAX_LAYERS} layers, got {len(hidden)}")
    for n in hidden:
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_WIDTH:
            raise TrainError(f"--hidden: every width must be in 1..{MAX_WIDTH}, got {n!r}")
    if arch == "lstm" and len(set(hidden)) != 1:
        # torch.nn.LSTM stacks layers of one width only
        raise TrainError(f"--hidden: an LSTM needs every layer the same width, got {hidden}")


def hidden_label(hidden: tuple[int, ...]) -> str:
    """``2x72`` for equal widths, else ``72,48`` (the syntax :func:`parse_hidden` reads)."""
    if len(set(hidden)) == 1:
        return f"{len(hidden)}x{hidden[0]}"
    return ",".join(map(str, hidden))
