"""Golden vectors: the C kernels against the NumPy reference (float64) and torch, for all
three architectures at the thesis' sizes, batch and streaming, on every instruction set this
CPU has. Tolerance: max absolute error <= 1e-5 in standardized output units."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from conftest import require

from companion.model import Predictor, random_model, random_windows
from companion.model import reference as ref
from companion.model.format import Activation, Arch, Model
from companion.model.predictor import isa_available

TOL = 1e-5
SIZES = [(48,), (72,), (72, 72), (128,) * 6]
ARCHS: list[Arch] = ["rnn", "lstm", "nn"]
ISAS = [isa for isa in ("baseline", "avx2", "avx512") if isa_available(isa)]


def _std_err(model: Model, a: Any, b: Any) -> float:
    return float(np.max(np.abs((np.asarray(a, np.float64) - b) / model.y_std)))


def _label(hidden: tuple[int, ...]) -> str:
    return f"{len(hidden)}x{hidden[0]}"


@pytest.fixture(
    params=[(a, h) for a in ARCHS for h in SIZES], ids=lambda p: f"{p[0]}-{_label(p[1])}"
)
def model(request: pytest.FixtureRequest) -> Model:
    arch, hidden = request.param
    out_act: Activation = "selu" if len(hidden) > 1 else "linear"  # both covered
    return random_model(arch, hidden, seed=len(hidden) * 7 + hidden[0], output_activation=out_act)


@pytest.mark.parametrize("isa", ISAS)
def test_batch_matches_numpy(model: Model, isa: str) -> None:
    pred = Predictor(model, isa=isa)  # type: ignore[arg-type]
    assert pred.isa == isa
    windows = random_windows(model, 200, seed=11)
    assert _std_err(model, pred.predict(windows), ref.predict(model, windows)) <= TOL
    xs = random_windows(model, 200, seed=12, units="standardized", scale=2.0)
    got = pred.predict(xs, standardized=True)
    want = ref.forward_standardized(model, xs)
    assert float(np.max(np.abs(got - want))) <= TOL


def test_batch_matches_torch(model: Model) -> None:
    torch = require("torch", "torch is in the train extra")
    from companion.train.torch_nets import PredictionNet  # noqa: PLC0415 (train extra)

    xs = random_windows(model, 128, seed=13, units="standardized")
    with torch.no_grad():
        y_torch = PredictionNet(model)(torch.from_numpy(xs)).numpy()
    y_c = Predictor(model).predict(xs, standardized=True)
    y_np = ref.forward_standardized(model, xs)
    assert float(np.max(np.abs(y_c - y_torch))) <= TOL
    assert float(np.max(np.abs(y_np - y_torch))) <= TOL


def test_torch_lstm_is_torch_nn_lstm() -> None:
    require("torch", "torch is in the train extra")
    from companion.train.torch_nets import PredictionNet  # noqa: PLC0415 (train extra)

    net = PredictionNet(random_model("lstm", (72, 72)))
    assert net.lstm is not None
    assert net.lstm.num_layers == 2


def test_batch_of_one_equals_row_of_batch(model: Model) -> None:
    pred = Predictor(model)
    windows = random_windows(model, 17, seed=5)
    whole = pred.predict(windows)
    for i in (0, 8, 16):
        np.testing.assert_array_equal(pred.predict(windows[i : i + 1]), whole[i : i + 1])


@pytest.mark.parametrize("hidden", [(48,), (72,), (128,)], ids=_label)
def test_thesis_kernel_matches(hidden: tuple[int, ...]) -> None:
    model = random_model("rnn", hidden, seed=hidden[0], output_activation="selu")
    windows = random_windows(model, 64, seed=3)
    pred = Predictor(model)
    assert _std_err(model, pred.predict_thesis(windows), ref.predict(model, windows)) <= TOL


def test_mac_counts_of_the_thesis_model() -> None:
    pred = Predictor(random_model("rnn", (72,)))
    assert pred.macs_eq20 == 29_520  # thesis eq. 20 with n_n 72, n_i 6, n_o 4, n_l 1, n_h 5
    assert pred.macs_performed == 5 * 72 * 6 + 4 * 72 * 72 + 4 * 72  # 23,184


def _recording(n: int, seed: int) -> tuple[Any, Any, Any]:
    """A motor-like recording: throttle steps and ramps, 100 Hz with jitter."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(0.01 + rng.normal(0, 0.0005, n))
    u = np.clip(0.5 + 0.2 * np.sin(np.arange(n) / 40.0) + rng.normal(0, 0.01, n), 0, 1)
    rpm = 1000 + 9000 * u + rng.normal(0, 30, n)
    volt = 15.8 - 1.2 * u + rng.normal(0, 0.02, n)
    cur = 0.5 + 14 * u**2 + rng.normal(0, 0.1, n)
    temp = 30 + np.cumsum(np.full(n, 0.001))
    meas = np.column_stack([rpm, volt, cur, temp])
    # round everything to float32 first: the stream takes float32 readings
    return t, u.astype(np.float32).astype(np.float64), meas.astype(np.float32).astype(np.float64)


def _stream_all(pred: Predictor, t: Any, u: Any, meas: Any) -> Any:
    stream = pred.stream(1, max_gap_s=0.03)
    return np.array([stream.push(0, t[i], u[i], *meas[i]) for i in range(len(t))])


@pytest.mark.parametrize("input_filter", [0, 10])
def test_streaming_matches_batch_windows(model: Model, input_filter: int) -> None:
    m = Model(**{**model.__dict__, "input_filter": input_filter})
    t, u, meas = _recording(300, seed=input_filter)
    meas[120] = np.nan  # a bad reading restarts the history
    t[200:] += 0.2  # so does a gap of 0.2 s
    pred = Predictor(m)
    streamed = _stream_all(pred, t, u, meas)
    windows, _, index = ref.build_windows(t, u, meas, m.n_hist, input_filter, max_gap_s=0.03)
    assert len(windows) == 300 - 3 * (m.n_hist + 1) - 1  # three segments, one bad sample
    expected = np.full((300, 4), np.nan)
    expected[index] = ref.predict(m, windows)
    assert np.array_equal(np.isnan(streamed), np.isnan(expected)), "no prediction where none is due"
    ok = ~np.isnan(expected)
    assert float(np.max(np.abs((streamed - expected)[ok].reshape(-1, 4) / m.y_std))) <= TOL
