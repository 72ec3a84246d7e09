"""The loss (thesis eq. 13) and the learning-rate schedule (thesis eq. 14)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from companion.train.config import LOSS_WEIGHTS

_SQRT_FLOOR = 1e-12
"""sqrt has an infinite slope at 0: a window predicted exactly would give a NaN gradient."""


def weighted_euclidean(
    pred: torch.Tensor, target: torch.Tensor, weights: Sequence[float] = LOSS_WEIGHTS
) -> torch.Tensor:
    """Thesis eq. 13 as shared/DESIGN.md defines it: per window
    ``sqrt(sum_i w_i (y_i - y_hat_i)^2)`` on standardized outputs, averaged over the batch.

    Args:
        pred, target: (B, 4) standardized outputs.
        weights: one per output (rpm, voltage, current, temperature).
    """
    w = torch.as_tensor(weights, dtype=pred.dtype)
    per_window = ((pred - target) ** 2 * w).sum(dim=1)
    return per_window.clamp_min(_SQRT_FLOOR).sqrt().mean()


def learning_rate(epoch: int, lr0: float, decay: float) -> float:
    """Thesis eq. 14: ``lr0 * exp(-decay * epoch)``, epochs counted from 0."""
    return lr0 * math.exp(-decay * epoch)
