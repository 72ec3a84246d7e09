"""Random-weight models and windows with realistic scales, for tests and benchmarks.

Weights follow what training produces for each architecture: LeCun-normal for SELU layers
(std 1/sqrt(fan_in), which keeps activations near unit variance), PyTorch's uniform
(-1/sqrt(n), 1/sqrt(n)) for the LSTM. Standardization constants are those of an X500 motor
(2216 KV880, 1045 propeller, 4S) sampled at 100 Hz, so physical windows drawn from them look
like ESC telemetry. None of this is a trained model: files made from it say so in their meta.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion.model.format import Activation, Arch, Layer, Model

# throttle, dt (s), rpm, voltage (V), current (A), temperature (degC)
X500_X_MEAN = np.array([0.5, 0.01, 5500.0, 15.4, 6.0, 35.0], np.float32)
X500_X_STD = np.array([0.17, 0.0005, 1800.0, 0.6, 4.0, 5.0], np.float32)


def random_model(
    arch: Arch = "rnn",
    hidden: tuple[int, ...] = (72,),
    *,
    n_hist: int = 5,
    seed: int = 0,
    activation: Activation = "selu",
    output_activation: Activation = "linear",
    input_filter: int = 0,
) -> Model:
    """A model with random weights at realistic scales (not trained: for tests and benches)."""
    rng = np.random.default_rng(seed)
    layers: list[Layer] = []
    n_in = 1 + 5 * n_hist if arch == "nn" else 6

    def normal(shape: tuple[int, ...], std: float) -> NDArray[np.float32]:
        return (rng.standard_normal(shape) * std).astype(np.float32)

    def uniform(shape: tuple[int, ...], bound: float) -> NDArray[np.float32]:
        return rng.uniform(-bound, bound, shape).astype(np.float32)

    for n in hidden:
        if arch == "lstm":
            k = 1.0 / np.sqrt(n)
            layers.append(
                Layer(
                    W_in=uniform((4 * n, n_in), k),
                    W_rec=uniform((4 * n, n), k),
                    b=uniform((4 * n,), k) + uniform((4 * n,), k),
                )
            )
        elif arch == "rnn":
            # fan-in of an Elman unit is input plus recurrent
            std = 1.0 / np.sqrt(n_in + n)
            layers.append(
                Layer(
                    W_in=normal((n, n_in), std),
                    W_rec=normal((n, n), std),
                    b=normal((n,), 0.1),
                )
            )
        else:
            layers.append(Layer(W_in=normal((n, n_in), 1.0 / np.sqrt(n_in)), b=normal((n,), 0.1)))
        n_in = n
    return Model(
        arch=arch,
        n_hist=n_hist,
        hidden=tuple(hidden),
        layers=tuple(layers),
        out_W=normal((4, hidden[-1]), 1.0 / np.sqrt(hidden[-1])),
        out_b=normal((4,), 0.1),
        x_mean=X500_X_MEAN.copy(),
        x_std=X500_X_STD.copy(),
        y_mean=X500_X_MEAN[2:].copy(),
        y_std=X500_X_STD[2:].copy(),
        activation=activation,
        output_activation=output_activation,
        input_filter=input_filter,
        envelope={
            "throttle": (0.2, 0.8),
            "voltage": (14.0, 16.8),
            "rpm": (1500.0, 9500.0),
            "temperature": (0.0, 80.0),
        },
        provenance={
            "trained": False,
            "description": f"random weights (seed {seed}) for tests and benchmarks; not trained",
            "seed": seed,
        },
    )


def random_windows(
    model: Model,
    batch: int,
    *,
    seed: int = 0,
    scale: float = 1.0,
    units: Literal["physical", "standardized"] = "physical",
) -> NDArray[np.float32]:
    """Windows (batch, n_hist, 6) drawn as mean + scale * std * N(0, 1) of the model's inputs."""
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((batch, model.n_hist, 6)) * scale
    if units == "standardized":
        return np.ascontiguousarray(z, dtype=np.float32)
    return np.ascontiguousarray(z * model.x_std + model.x_mean, dtype=np.float32)
