"""The prediction model: file format, compiled predictor, NumPy reference, random models.

Never imports torch: a Raspberry Pi runs inference with numpy and companion._rnn alone.
"""

from companion.model.format import (
    INPUTS,
    MODEL_FORMAT,
    OUTPUTS,
    Layer,
    Model,
    load_model,
    save_model,
)
from companion.model.predictor import Predictor
from companion.model.randomize import random_model, random_windows

__all__ = [
    "INPUTS",
    "MODEL_FORMAT",
    "OUTPUTS",
    "Layer",
    "Model",
    "Predictor",
    "load_model",
    "random_model",
    "random_windows",
    "save_model",
]
