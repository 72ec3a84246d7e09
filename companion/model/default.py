"""The shipped default model: the thesis' winner (a 1x72 SELU RNN, linear output) trained by
``companion train`` on the simulated healthy training set (models/default/MODEL_CARD.md).

Commands that take ``--model`` use it when none is given. Trained on simulated data only: it
has not been validated on a real motor.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Final

from companion.errors import ModelError
from companion.model.format import Model, load_model

DEFAULT_MODEL: Final = "rnn-1x72.npz"


def default_model_path() -> Path:
    """Where the installed package keeps the default model.

    Raises:
        ModelError: the package was installed without it (package data missing).
    """
    try:
        path = Path(str(resources.files("companion._models.default") / DEFAULT_MODEL))
    except ModuleNotFoundError:
        path = None
    if path is None or not path.is_file():
        raise ModelError(
            f"the default model {DEFAULT_MODEL} is not installed with this package "
            "(companion._models.default); pass a model file with --model"
        )
    return path


def load_default_model() -> Model:
    """Load the default model (see :func:`default_model_path`)."""
    return load_model(default_model_path())
