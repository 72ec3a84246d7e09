"""The model file: round trips, and every way a file can be wrong gives a ModelError that
names the problem."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.errors import CompanionError, ModelError
from companion.model import (
    MODEL_FORMAT,
    Model,
    Predictor,
    load_model,
    random_model,
    save_model,
)
from companion.model.fixtures import fixture_models, fixture_path
from companion.model.format import model_from_parts


def _write_raw(path: Path, meta: dict[str, Any] | str | None, arrays: dict[str, Any]) -> Path:
    payload = dict(arrays)
    if meta is not None:
        payload["meta"] = np.array(meta if isinstance(meta, str) else json.dumps(meta))
    np.savez(path, **payload)
    return path


def _parts(model: Model) -> tuple[dict[str, Any], dict[str, Any]]:
    return model.meta(), dict(model.arrays())


@pytest.mark.parametrize(("arch", "hidden"), [("rnn", (72,)), ("lstm", (48, 48)), ("nn", (96,))])
def test_round_trip_keeps_every_field(tmp_path: Path, arch: str, hidden: tuple[int, ...]) -> None:
    model = random_model(arch, hidden, seed=3, output_activation="selu", input_filter=10)  # type: ignore[arg-type]
    path = save_model(tmp_path / "m.npz", model)
    loaded = load_model(path)
    assert loaded.arch == arch
    assert loaded.hidden == hidden
    assert loaded.input_filter == 10
    assert loaded.output_activation == "selu"
    assert loaded.envelope == model.envelope
    assert loaded.provenance["trained"] is False
    for name, arr in model.arrays().items():
        np.testing.assert_array_equal(loaded.arrays()[name], arr, err_msg=name)


def test_meta_is_the_documented_json(tmp_path: Path) -> None:
    path = save_model(tmp_path / "m.npz", random_model())
    with np.load(path) as npz:
        meta = json.loads(str(npz["meta"]))
        names = set(npz.files)
    assert meta["format"] == MODEL_FORMAT
    assert meta["inputs"] == ["throttle", "dt", "rpm", "voltage", "current", "temperature"]
    assert meta["outputs"] == ["rpm", "voltage", "current", "temperature"]
    assert {"layers.0.W_in", "layers.0.W_rec", "layers.0.b", "out.W", "out.b"} <= names
    assert {"x_mean", "x_std", "y_mean", "y_std"} <= names


def test_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"model file not found: .*nope\.npz"):
        load_model(tmp_path / "nope.npz")


def test_a_directory_is_not_a_model(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="not a file"):
        load_model(tmp_path)


@pytest.mark.parametrize("keep", [0, 10, 100, 1000, 5000])
def test_truncated_file(tmp_path: Path, keep: int) -> None:
    good = save_model(tmp_path / "good.npz", random_model())
    bad = tmp_path / "bad.npz"
    bad.write_bytes(good.read_bytes()[:keep])
    with pytest.raises(ModelError, match=r"bad\.npz"):
        load_model(bad)


def test_not_an_npz(tmp_path: Path) -> None:
    bad = tmp_path / "model.npz"
    bad.write_text("this is a CSV recording,not a model\n")
    with pytest.raises(ModelError, match="cannot read the model file"):
        load_model(bad)


def test_corrupted_member(tmp_path: Path) -> None:
    good = save_model(tmp_path / "good.npz", random_model())
    data = bytearray(good.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)  # zip CRC no longer matches
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(data))
    with pytest.raises(ModelError):
        load_model(bad)


def test_other_format_version(tmp_path: Path) -> None:
    meta, arrays = _parts(random_model())
    meta["format"] = "companion-model/2"
    path = _write_raw(tmp_path / "v2.npz", meta, arrays)
    with pytest.raises(ModelError, match=r"'companion-model/2' is not supported"):
        load_model(path)


def test_no_meta(tmp_path: Path) -> None:
    _, arrays = _parts(random_model())
    with pytest.raises(ModelError, match="no 'meta'"):
        load_model(_write_raw(tmp_path / "m.npz", None, arrays))


def test_meta_not_json(tmp_path: Path) -> None:
    _, arrays = _parts(random_model())
    with pytest.raises(ModelError, match="not valid JSON"):
        load_model(_write_raw(tmp_path / "m.npz", "{arch: rnn", arrays))


def test_pickled_arrays_are_refused(tmp_path: Path) -> None:
    meta, arrays = _parts(random_model())
    arrays["out.b"] = np.array([object()], dtype=object)
    path = tmp_path / "m.npz"
    np.savez(path, meta=np.array(json.dumps(meta)), **arrays)
    with pytest.raises(ModelError):
        load_model(path)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m, a: m.update(arch="gru"), "arch 'gru'"),
        (lambda m, a: m.update(n_hist=0), "n_hist"),
        (lambda m, a: m.update(n_hist=True), "n_hist"),
        (lambda m, a: m.update(hidden=[]), "hidden"),
        (lambda m, a: m.update(hidden=[72, 0]), "hidden"),
        (lambda m, a: m.update(activation="relu"), "activation"),
        (lambda m, a: m.update(inputs=["throttle", "rpm"]), "inputs"),
        (lambda m, a: m.update(envelope={"rpm": [5, 1]}), "envelope 'rpm'"),
        (lambda m, a: m.update(envelope={"rpm": "wide"}), "envelope 'rpm'"),
        (lambda m, a: a.pop("layers.0.W_rec"), "'layers.0.W_rec' is missing"),
        (
            lambda m, a: a.update({"layers.0.W_in": np.zeros((72, 5), np.float32)}),
            r"layers.0.W_in has shape \(72, 5\), expected \(72, 6\)",
        ),
        (lambda m, a: a.update({"out.W": np.zeros((4, 48), np.float32)}), "out.W has shape"),
        (lambda m, a: m.update(hidden=[48]), "layers.0.W_in has shape"),
        (lambda m, a: a.update({"layers.1.b": np.zeros(72, np.float32)}), "'layers.1.b' present"),
        (
            lambda m, a: a.update({"x_std": np.array([1, 1, 0, 1, 1, 1], np.float32)}),
            "x_std must be positive",
        ),
        (lambda m, a: a.update({"y_mean": np.array(["a", "b", "c", "d"])}), "dtype"),
    ],
)
def test_inconsistent_files_name_the_problem(tmp_path: Path, edit: Any, message: str) -> None:
    meta, arrays = _parts(random_model())
    edit(meta, arrays)
    path = _write_raw(tmp_path / "m.npz", meta, arrays)
    with pytest.raises(ModelError, match=message):
        load_model(path)


@pytest.mark.parametrize("name", ["layers.0.W_rec", "layers.0.b", "out.W", "x_mean", "y_std"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_weights(tmp_path: Path, name: str, bad: float) -> None:
    meta, arrays = _parts(random_model())
    arr = np.array(arrays[name], copy=True)
    arr.flat[0] = bad
    arrays[name] = arr
    path = _write_raw(tmp_path / "m.npz", meta, arrays)
    with pytest.raises(ModelError, match=f"{name} contains NaN or infinite"):
        load_model(path)


def test_model_error_is_a_companion_and_value_error() -> None:
    assert issubclass(ModelError, CompanionError)
    assert issubclass(ModelError, ValueError)


def test_save_refuses_a_bad_model(tmp_path: Path) -> None:
    model = random_model()
    bad = Model(**{**model.__dict__, "out_b": np.zeros(3, np.float32)})
    with pytest.raises(ModelError, match=r"out\.b has shape"):
        save_model(tmp_path / "m.npz", bad)
    assert not list(tmp_path.iterdir()), "a refused save leaves no file behind"


def test_save_is_atomic_over_an_existing_file(tmp_path: Path) -> None:
    path = save_model(tmp_path / "m.npz", random_model(seed=1))
    save_model(path, random_model(seed=2))
    assert load_model(path).provenance["seed"] == 2
    assert [p.name for p in tmp_path.iterdir()] == ["m.npz"]


def test_shipped_fixtures_are_what_the_code_makes() -> None:
    for name, model in fixture_models().items():
        shipped = load_model(fixture_path(name))
        assert shipped.provenance["trained"] is False, "fixtures are labelled untrained"
        for key, arr in model.arrays().items():
            np.testing.assert_array_equal(shipped.arrays()[key], arr, err_msg=key)


def test_predictor_from_file_and_parts_agree(tmp_path: Path) -> None:
    model = random_model("lstm", (48,), seed=5)
    path = save_model(tmp_path / "m.npz", model)
    window = np.ones((1, 5, 6), np.float32) * model.x_mean
    a = Predictor.from_file(path).predict(window)
    b = Predictor(model_from_parts(model.meta(), model.arrays())).predict(window)
    np.testing.assert_array_equal(a, b)


def test_zip_with_meta_only(tmp_path: Path) -> None:
    path = tmp_path / "m.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("meta.npy", b"garbage")
    with pytest.raises(ModelError):
        load_model(path)


def test_a_single_npy_array_is_not_a_model(tmp_path: Path) -> None:
    path = tmp_path / "m.npz"
    with path.open("wb") as fh:
        np.save(fh, np.zeros(3))
    with pytest.raises(ModelError, match="single array"):
        load_model(path)
