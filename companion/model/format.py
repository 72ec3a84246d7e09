"""The model file, format ``companion-model/1`` (shared/DESIGN.md, "Model file").

A NumPy ``.npz`` with a JSON ``meta`` string and float arrays; loading needs numpy only.
Every way a file can be wrong is turned into a :class:`ModelError` that names the file and
the problem, so an operator who points the app at the wrong file reads why, not a traceback.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from companion.errors import ModelError

MODEL_FORMAT = "companion-model/1"
INPUTS = ("throttle", "dt", "rpm", "voltage", "current", "temperature")
OUTPUTS = ("rpm", "voltage", "current", "temperature")
ARCHS = ("rnn", "lstm", "nn")
ACTIVATIONS = ("selu", "linear")
MAX_LAYERS = 16
MAX_WIDTH = 4096
MAX_HIST = 64

Arch = Literal["rnn", "lstm", "nn"]
Activation = Literal["selu", "linear"]
F32 = NDArray[np.float32]


@dataclass(frozen=True)
class Layer:
    """One hidden layer in the file's [out][in] layout (PyTorch's).

    RNN: W_in (n, n_in), W_rec (n, n), b (n). LSTM: the same with 4n rows, gates i, f, g, o,
    and b the sum of PyTorch's two biases. NN: W_in is the layer's W, W_rec is None.
    """

    W_in: F32
    b: F32
    W_rec: F32 | None = None


@dataclass(frozen=True)
class Model:
    """A prediction model in memory; :func:`validate` has checked every field."""

    arch: Arch
    n_hist: int
    hidden: tuple[int, ...]
    layers: tuple[Layer, ...]
    out_W: F32
    out_b: F32
    x_mean: F32
    x_std: F32
    y_mean: F32
    y_std: F32
    activation: Activation = "selu"
    output_activation: Activation = "linear"
    input_filter: int = 0
    envelope: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    provenance: Mapping[str, Any] = field(default_factory=dict)

    @property
    def gates(self) -> int:
        return 4 if self.arch == "lstm" else 1

    @property
    def sample_period_s(self) -> float:
        """The mean sample period seen in training (x_mean of dt); 0.01 s if that is unusable."""
        dt = float(self.x_mean[1])
        return dt if math.isfinite(dt) and 1e-4 <= dt <= 1.0 else 0.01

    def meta(self) -> dict[str, Any]:
        """The JSON ``meta`` of the file."""
        meta: dict[str, Any] = dict(self.provenance)
        meta.update(
            {
                "format": MODEL_FORMAT,
                "arch": self.arch,
                "n_hist": self.n_hist,
                "hidden": list(self.hidden),
                "activation": self.activation,
                "output_activation": self.output_activation,
                "input_filter": self.input_filter,
                "inputs": list(INPUTS),
                "outputs": list(OUTPUTS),
                "envelope": {k: [float(lo), float(hi)] for k, (lo, hi) in self.envelope.items()},
            }
        )
        return meta

    def arrays(self) -> dict[str, F32]:
        """The arrays of the file, by their names in it."""
        out: dict[str, F32] = {
            "x_mean": self.x_mean,
            "x_std": self.x_std,
            "y_mean": self.y_mean,
            "y_std": self.y_std,
            "out.W": self.out_W,
            "out.b": self.out_b,
        }
        for i, layer in enumerate(self.layers):
            key = "W" if self.arch == "nn" else "W_in"
            out[f"layers.{i}.{key}"] = layer.W_in
            out[f"layers.{i}.b"] = layer.b
            if layer.W_rec is not None:
                out[f"layers.{i}.W_rec"] = layer.W_rec
        return out


def _f32(name: str, value: Any, shape: tuple[int, ...], where: str) -> F32:
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise ModelError(f"{where}: {name} has dtype {arr.dtype}, expected floating point")
    if arr.shape != shape:
        raise ModelError(f"{where}: {name} has shape {arr.shape}, expected {shape}")
    arr32 = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.all(np.isfinite(arr32)):
        raise ModelError(f"{where}: {name} contains NaN or infinite values")
    return arr32


def _int(meta: Mapping[str, Any], key: str, lo: int, hi: int, where: str) -> int:
    value = meta.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ModelError(f"{where}: meta {key!r} must be an integer in {lo}..{hi}, got {value!r}")
    return value


def model_from_parts(
    meta: Mapping[str, Any], arrays: Mapping[str, Any], where: str = "model"
) -> Model:
    """Check ``meta`` and ``arrays`` (as in the file) against each other and build a Model.

    Raises:
        ModelError: naming ``where`` and the first problem found.
    """
    fmt = meta.get("format")
    if fmt != MODEL_FORMAT:
        raise ModelError(
            f"{where}: format {fmt!r} is not supported; this version of companion reads "
            f"{MODEL_FORMAT!r}"
        )
    arch = meta.get("arch")
    if arch not in ARCHS:
        raise ModelError(f"{where}: arch {arch!r} is not one of {', '.join(ARCHS)}")
    n_hist = _int(meta, "n_hist", 1, MAX_HIST, where)
    hidden_raw = meta.get("hidden")
    if (
        not isinstance(hidden_raw, list | tuple)
        or not 1 <= len(hidden_raw) <= MAX_LAYERS
        or not all(
            isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= MAX_WIDTH
            for n in hidden_raw
        )
    ):
        raise ModelError(
            f"{where}: meta 'hidden' must list 1..{MAX_LAYERS} layer widths in 1..{MAX_WIDTH}, "
            f"got {hidden_raw!r}"
        )
    hidden = tuple(int(n) for n in hidden_raw)
    activation = meta.get("activation", "selu")
    output_activation = meta.get("output_activation", "linear")
    for key, value in (("activation", activation), ("output_activation", output_activation)):
        if value not in ACTIVATIONS:
            raise ModelError(f"{where}: meta {key!r} is {value!r}, expected one of {ACTIVATIONS}")
    input_filter = _int(meta, "input_filter", 0, 1000, where) if "input_filter" in meta else 0
    for key, expected in (("inputs", INPUTS), ("outputs", OUTPUTS)):
        if key in meta and tuple(meta[key]) != expected:
            raise ModelError(f"{where}: meta {key!r} is {meta[key]!r}, expected {list(expected)}")
    envelope: dict[str, tuple[float, float]] = {}
    for key, bounds in dict(meta.get("envelope") or {}).items():
        try:
            lo, hi = (float(b) for b in bounds)
        except (TypeError, ValueError):
            raise ModelError(
                f"{where}: envelope {key!r} must be [lo, hi], got {bounds!r}"
            ) from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ModelError(f"{where}: envelope {key!r} = [{lo}, {hi}] is not a finite range")
        envelope[str(key)] = (lo, hi)

    def get(name: str) -> Any:
        if name not in arrays:
            raise ModelError(f"{where}: array {name!r} is missing")
        return arrays[name]

    gates = 4 if arch == "lstm" else 1
    layers: list[Layer] = []
    n_in = 1 + 5 * n_hist if arch == "nn" else 6
    for i, n in enumerate(hidden):
        if arch == "nn":
            W = _f32(f"layers.{i}.W", get(f"layers.{i}.W"), (n, n_in), where)
            layers.append(Layer(W_in=W, b=_f32(f"layers.{i}.b", get(f"layers.{i}.b"), (n,), where)))
        else:
            rows = gates * n
            layers.append(
                Layer(
                    W_in=_f32(f"layers.{i}.W_in", get(f"layers.{i}.W_in"), (rows, n_in), where),
                    W_rec=_f32(f"layers.{i}.W_rec", get(f"layers.{i}.W_rec"), (rows, n), where),
                    b=_f32(f"layers.{i}.b", get(f"layers.{i}.b"), (rows,), where),
                )
            )
        n_in = n
    extra_layer = f"layers.{len(hidden)}.b"
    if extra_layer in arrays:
        raise ModelError(f"{where}: {extra_layer!r} present but meta 'hidden' lists {len(hidden)}")
    x_std = _f32("x_std", get("x_std"), (6,), where)
    y_std = _f32("y_std", get("y_std"), (4,), where)
    for name, std in (("x_std", x_std), ("y_std", y_std)):
        if np.any(std <= 0):
            raise ModelError(f"{where}: {name} must be positive everywhere, got {std.tolist()}")
    provenance = {
        k: v
        for k, v in meta.items()
        if k
        not in {
            "format",
            "arch",
            "n_hist",
            "hidden",
            "activation",
            "output_activation",
            "input_filter",
            "inputs",
            "outputs",
            "envelope",
        }
    }
    return Model(
        arch=arch,
        n_hist=n_hist,
        hidden=hidden,
        layers=tuple(layers),
        out_W=_f32("out.W", get("out.W"), (4, hidden[-1]), where),
        out_b=_f32("out.b", get("out.b"), (4,), where),
        x_mean=_f32("x_mean", get("x_mean"), (6,), where),
        x_std=x_std,
        y_mean=_f32("y_mean", get("y_mean"), (4,), where),
        y_std=y_std,
        activation=activation,
        output_activation=output_activation,
        input_filter=input_filter,
        envelope=envelope,
        provenance=provenance,
    )


def load_model(path: str | os.PathLike[str]) -> Model:
    """Load and check a ``companion-model/1`` file.

    Raises:
        ModelError: the file is missing, unreadable, truncated, of another format version,
            or its arrays disagree with its meta or hold NaN/inf.
    """
    p = Path(path)
    where = str(p)
    if not p.exists():
        raise ModelError(f"model file not found: {where}")
    if not p.is_file():
        raise ModelError(f"model path is not a file: {where}")
    try:
        # our own handle: np.load(path) leaks its file when the zip turns out to be bad
        with p.open("rb") as fh:
            loaded = np.load(fh, allow_pickle=False)
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                raise ModelError(f"{where}: holds a single array (.npy), not a companion model")
            with loaded as npz:
                arrays = {name: npz[name] for name in npz.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise ModelError(
            f"{where}: cannot read the model file (truncated, or not a companion .npz): {exc}"
        ) from exc
    if "meta" not in arrays:
        raise ModelError(f"{where}: no 'meta' entry; not a companion model file")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as exc:
        raise ModelError(f"{where}: 'meta' is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise ModelError(f"{where}: 'meta' must be a JSON object")
    return model_from_parts(meta, arrays, where)


def save_model(path: str | os.PathLike[str], model: Model) -> Path:
    """Write ``model`` as ``companion-model/1``, atomically (a crash leaves the old file).

    The model is checked first, so a file written here always loads.
    """
    checked = model_from_parts(model.meta(), model.arrays(), "model to save")
    p = Path(path)
    if p.suffix != ".npz":
        raise ModelError(f"model files end in .npz, got {p.name}")
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=p.name, suffix=".tmp.npz", dir=p.parent)
    os.close(fd)
    try:
        arrays: dict[str, Any] = dict(checked.arrays())
        arrays["meta"] = np.array(json.dumps(checked.meta(), sort_keys=True))
        np.savez(tmp, **arrays)
        os.chmod(tmp, 0o644)  # mkstemp makes it owner-only; a model is meant to be read
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return p
