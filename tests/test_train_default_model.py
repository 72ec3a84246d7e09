"""The shipped default model (models/default/): it loads without torch, is what its model card
says, predicts a freshly simulated healthy motor about as well as its validation data, and
its compiled predictions match torch's."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import require

from companion.errors import ModelError
from companion.model import Predictor, load_model
from companion.model import default as default_module
from companion.model.default import default_model_path, load_default_model
from companion.model.format import Model

REPO = Path(__file__).resolve().parents[1]
WEIGHTS = np.array([0.3, 0.3, 0.3, 0.1])


@pytest.fixture(scope="module")
def model() -> Model:
    return load_default_model()


def test_default_model_is_the_thesis_winner(model: Model) -> None:
    assert default_model_path().name == "rnn-1x72.npz"
    assert (model.arch, model.hidden, model.n_hist) == ("rnn", (72,), 5)
    assert (model.activation, model.output_activation, model.input_filter) == (
        "selu",
        "linear",
        0,
    )
    meta = model.meta()
    assert meta["trained"] is True
    assert meta["parity_max_abs_std"] <= 1e-5
    assert set(model.envelope) == {"throttle", "rpm", "voltage", "temperature"}


def test_model_card_states_the_file(model: Model) -> None:
    card = (REPO / "models" / "default" / "MODEL_CARD.md").read_text()
    meta = model.meta()
    assert f"{meta['best_val_loss']:.4f}" in card
    assert meta["dataset_sha256"][:16] in card
    assert re.search(r"simulated", card, re.IGNORECASE)
    assert "companion train" in card


def test_predicts_a_new_healthy_recording(model: Model) -> None:
    """A bench run the model never saw (another seed and profile): its loss stays near the
    validation loss, which an untrained or mis-standardized model would miss by far."""
    from companion.model.reference import build_windows  # noqa: PLC0415
    from companion.sim.profiles import random_profile  # noqa: PLC0415
    from companion.sim.scenario import simulate_recordings  # noqa: PLC0415

    rec = simulate_recordings(random_profile(77, 20.0, lo=0.2, hi=0.8), ["T"], seed=77)[0]
    rows = rec.motor(0)
    measured = np.column_stack([rows[k] for k in ("rpm", "voltage", "current", "temperature")])
    windows, targets, _ = build_windows(rows["t"], rows["throttle"], measured, model.n_hist)
    pred = Predictor(model).predict(windows)
    per_window = np.sqrt((((pred - targets) / model.y_std) ** 2 * WEIGHTS).sum(axis=1))
    assert float(per_window.mean()) < 3 * float(model.meta()["best_val_loss"])


def test_compiled_matches_torch(model: Model) -> None:
    torch = require("torch", "torch is in the train extra")
    from companion.model import random_windows  # noqa: PLC0415
    from companion.train.torch_nets import PredictionNet  # noqa: PLC0415

    xs = random_windows(model, 512, seed=3, units="standardized")
    with torch.no_grad():
        theirs = PredictionNet(model)(torch.from_numpy(xs)).numpy()
    assert float(np.max(np.abs(Predictor(model).predict(xs, standardized=True) - theirs))) <= 1e-5


def test_missing_default_model_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(default_module, "DEFAULT_MODEL", "nope.npz")
    with pytest.raises(ModelError, match="--model"):
        default_model_path()
    assert load_model(REPO / "models" / "default" / "rnn-1x72.npz").hidden == (72,)
