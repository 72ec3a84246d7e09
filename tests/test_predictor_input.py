"""Bad input never crashes the predictor and never gives a silent wrong answer: wrong
arrays get a ValueError naming the problem, a NaN reading gives NaN for that motor only."""

from __future__ import annotations

import math
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import companion.model.predictor as predictor_module
from companion.errors import ConfigError, InputError, ModelError
from companion.model import Predictor, random_model, random_windows
from companion.model import reference as ref
from companion.model.format import Model

MODEL = random_model("rnn", (72,), seed=0)
PRED = Predictor(MODEL)
HEALTHY = (0.5, 5500.0, 15.4, 6.0, 35.0)  # throttle, rpm, V, A, degC


@pytest.mark.parametrize(
    ("windows", "message"),
    [
        (np.zeros((2, 5, 6), np.float64), "expected float32"),
        (np.zeros((2, 5, 6), np.int32), "expected float32"),
        (np.zeros((2, 4, 6), np.float32), r"expected shape \(batch, 5, 6\), got \(2, 4, 6\)"),
        (np.zeros((2, 5, 5), np.float32), r"got \(2, 5, 5\)"),
        (np.zeros((5, 6), np.float32), "expected 3 dimensions"),
        (np.zeros((2, 5, 6, 1), np.float32), "expected 3 dimensions"),
        (np.zeros((5, 2, 6), np.float32).transpose(1, 0, 2), "not C-contiguous"),
        (np.zeros((4, 5, 6), np.float32)[::2], "not C-contiguous"),
    ],
)
def test_wrong_arrays_are_named(windows: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PRED.predict(windows)


@pytest.mark.parametrize("windows", [None, 3.0, "windows", [[1.0] * 6] * 5])
def test_not_an_array(windows: object) -> None:
    with pytest.raises((InputError, TypeError), match="windows"):
        PRED.predict(windows)  # type: ignore[arg-type]


def test_empty_batch() -> None:
    assert PRED.predict(np.zeros((0, 5, 6), np.float32)).shape == (0, 4)


def test_nan_window_gives_nan_for_that_window_only() -> None:
    windows = random_windows(MODEL, 6, seed=1)
    windows[2, 3, 4] = np.nan
    windows[4, 0, 0] = np.inf
    out = PRED.predict(windows)
    assert np.isnan(out[[2, 4]]).all()
    clean = np.delete(np.arange(6), [2, 4])
    assert np.isfinite(out[clean]).all()
    np.testing.assert_allclose(out[clean], ref.predict(MODEL, windows[clean]), rtol=1e-5, atol=1e-3)


def test_thesis_kernel_refuses_other_architectures() -> None:
    pred = Predictor(random_model("lstm", (48,)))
    assert not pred.supports_thesis
    assert PRED.supports_thesis
    with pytest.raises(ModelError, match=r"^the thesis kernel runs a single-layer RNN only"):
        pred.predict_thesis(random_windows(pred.model, 1))
    with pytest.raises(ModelError, match="thesis kernel"):
        pred.time_kernel(random_windows(pred.model, 1), 1, thesis=True)


def test_nan_weights_cannot_reach_the_kernel() -> None:
    model = random_model()
    W = model.layers[0].W_rec
    assert W is not None
    W = W.copy()
    W[3, 3] = np.nan
    layer = type(model.layers[0])(W_in=model.layers[0].W_in, b=model.layers[0].b, W_rec=W)
    bad = Model(**{**model.__dict__, "layers": (layer,)})
    with pytest.raises(ModelError, match="NaN or infinite"):
        Predictor(bad)


def test_unknown_isa_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match="isa must be one of"):
        Predictor(MODEL, isa="sse9")  # type: ignore[arg-type]
    monkeypatch.setenv("COMPANION_ISA", "avx1024")
    with pytest.raises(ConfigError, match="COMPANION_ISA must be one of"):
        Predictor(MODEL)


def test_unavailable_isa_is_a_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    # pretend to be a CPU without AVX-512, so the check runs on every machine
    real = predictor_module.isa_available
    monkeypatch.setattr(
        predictor_module, "isa_available", lambda isa: isa != "avx512" and real(isa)
    )
    with pytest.raises(ConfigError, match="isa=avx512 is not available on this CPU"):
        Predictor(MODEL, isa="avx512")


def test_the_kernel_refuses_an_isa_the_cpu_lacks() -> None:
    """Below the Python check, the C dispatch refuses too (on CPUs that lack one)."""
    from companion import _rnn  # noqa: PLC0415

    for isa in (_rnn.ISA_AVX2, _rnn.ISA_AVX512):
        if not _rnn.isa_available(isa):
            with pytest.raises(RuntimeError, match="not available"):
                _rnn.Kernel(
                    0,
                    5,
                    (8,),
                    1,
                    0,
                    [np.zeros((8, 6), np.float32)],
                    [np.zeros((8, 8), np.float32)],
                    [np.zeros(8, np.float32)],
                    np.zeros((4, 8), np.float32),
                    np.zeros(4, np.float32),
                    np.zeros(6, np.float32),
                    np.ones(6, np.float32),
                    np.zeros(4, np.float32),
                    np.ones(4, np.float32),
                    isa,
                )


def test_out_array_is_filled_and_checked() -> None:
    windows = random_windows(MODEL, 3, seed=2)
    out = np.full((3, 4), np.nan, np.float32)
    assert PRED.predict(windows, out=out) is out
    np.testing.assert_array_equal(out, PRED.predict(windows))
    with pytest.raises(ValueError, match="out: expected"):
        PRED.predict(windows, out=np.zeros((2, 4), np.float32))
    with pytest.raises(ValueError, match="out: expected"):
        PRED.predict(windows, out=np.zeros((3, 4), np.float64))


@settings(max_examples=300, deadline=None)
@given(
    hnp.arrays(
        np.float32,
        hnp.array_shapes(min_dims=3, max_dims=3, max_side=7),
        elements=st.floats(width=32, allow_nan=True, allow_infinity=True),
    )
)
def test_arbitrary_arrays_never_crash(windows: np.ndarray) -> None:
    """Any float32 array: either a named ValueError or one (batch, 4) row per window, NaN
    exactly for windows that hold a NaN/inf or whose maths overflows."""
    if windows.shape[1:] != (5, 6):
        with pytest.raises(ValueError, match="windows"):
            PRED.predict(windows)
        return
    out = PRED.predict(windows)
    assert out.shape == (windows.shape[0], 4)
    bad_input = ~np.isfinite(windows).all(axis=(1, 2))
    assert np.isnan(out[bad_input]).all()


@settings(max_examples=300, deadline=None)
@given(
    hnp.arrays(
        np.float32,
        st.tuples(st.integers(0, 9), st.just(5), st.just(6)),
        elements=st.floats(width=32, allow_nan=True, allow_infinity=True),
    )
)
def test_arbitrary_values_in_the_right_shape(windows: np.ndarray) -> None:
    """Extreme finite values may overflow to inf/NaN (visible, never a plausible number);
    NaN/inf in a window always gives NaN for it; finite moderate windows stay finite."""
    out = PRED.predict(windows)
    assert out.shape == (windows.shape[0], 4)
    assert np.isnan(out[~np.isfinite(windows).all(axis=(1, 2))]).all()
    z = (windows.astype(np.float64) - MODEL.x_mean) / MODEL.x_std
    moderate = (np.abs(z) < 1e3).all(axis=(1, 2))
    assert np.isfinite(out[moderate]).all()


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4))
def test_moderate_inputs_give_finite_predictions(offset: float, scale: float) -> None:
    windows = np.full((1, 5, 6), offset, np.float32) * np.float32(max(abs(scale), 1.0) ** 0.5)
    windows = windows * MODEL.x_std + MODEL.x_mean
    assert np.isfinite(PRED.predict(windows.astype(np.float32))).all()


# ---------------------------------------------------------------- streaming


def _push_n(
    stream: object, motor: int, n: int, t0: float = 0.0, dt: float = 0.01
) -> list[tuple[float, ...]]:
    return [stream.push(motor, t0 + i * dt, *HEALTHY) for i in range(n)]  # type: ignore[attr-defined]


def test_first_prediction_after_n_hist_plus_one_samples() -> None:
    stream = PRED.stream(1)
    outs = _push_n(stream, 0, 8)
    first = [i for i, o in enumerate(outs) if not math.isnan(o[0])]
    assert first[0] == MODEL.n_hist + 1, "the 7th sample is the first predicted"
    assert all(not math.isnan(o[0]) for o in outs[MODEL.n_hist + 1 :])


def test_ready_tells_whether_the_next_push_predicts() -> None:
    stream = PRED.stream(2)
    for i in range(MODEL.n_hist + 1):
        assert not stream.ready(0)
        stream.push(0, i * 0.01, *HEALTHY)
    assert stream.ready(0)
    assert not stream.ready(1)


def test_nan_reading_restarts_that_motor_only() -> None:
    stream = PRED.stream(2)
    for i in range(20):
        stream.push(0, i * 0.01, *HEALTHY)
        stream.push(1, i * 0.01, *HEALTHY)
    t = 0.2
    assert all(math.isnan(v) for v in stream.push(0, t, 0.5, math.nan, 15.4, 6.0, 35.0))
    assert not stream.ready(0)
    assert stream.ready(1)
    assert not math.isnan(stream.push(1, t, *HEALTHY)[0])
    later = _push_n(stream, 0, MODEL.n_hist + 2, t0=t + 0.01)
    assert math.isnan(later[MODEL.n_hist][0])
    assert not math.isnan(later[MODEL.n_hist + 1][0])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("field", range(6))
def test_any_non_finite_field_restarts(bad: float, field: int) -> None:
    stream = PRED.stream(1)
    _push_n(stream, 0, 10)
    values = [0.1, *HEALTHY]
    values[field] = bad
    out = stream.push(0, *values)
    assert all(math.isnan(v) for v in out)
    assert not stream.ready(0)


def test_gap_and_backwards_time_restart() -> None:
    stream = PRED.stream(1, max_gap_s=0.03)
    _push_n(stream, 0, 10)
    assert stream.ready(0)
    stream.push(0, 0.09 + 0.031, *HEALTHY)  # gap just over the limit
    assert not stream.ready(0)
    _push_n(stream, 0, 10, t0=1.0)
    assert stream.ready(0)
    stream.push(0, 0.5, *HEALTHY)  # time went backwards
    assert not stream.ready(0)


def test_default_gap_is_three_sample_periods() -> None:
    assert PRED.stream(1).max_gap_s == pytest.approx(3 * 0.01)


def test_reset_one_or_all() -> None:
    stream = PRED.stream(3)
    for m in range(3):
        _push_n(stream, m, 10)
    stream.reset(1)
    assert [stream.ready(m) for m in range(3)] == [True, False, True]
    stream.reset()
    assert not any(stream.ready(m) for m in range(3))


def test_stream_argument_errors() -> None:
    stream = PRED.stream(4)
    with pytest.raises(IndexError, match=r"motor 4 out of range 0\.\.3"):
        stream.push(4, 0.0, *HEALTHY)
    with pytest.raises(IndexError):
        stream.push(-1, 0.0, *HEALTHY)
    with pytest.raises(TypeError):
        stream.push(0, 0.0, 0.5)  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        stream.push(0, "now", *HEALTHY)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_motors"):
        PRED.stream(0)
    with pytest.raises(ValueError, match="max_gap_s"):
        PRED.stream(1, max_gap_s=0.0)


def test_stream_outlives_its_predictor() -> None:
    stream = Predictor(random_model()).stream(1)  # the predictor is dropped at once
    outs = _push_n(stream, 0, 10)
    assert not math.isnan(outs[-1][0])


def test_inference_never_imports_torch() -> None:
    code = (
        "import sys, numpy as np\n"
        "from companion.model import Predictor, random_model\n"
        "p = Predictor(random_model()); p.predict(np.zeros((1, 5, 6), np.float32))\n"
        "s = p.stream(1); s.push(0, 0.0, 0.5, 5000.0, 15.0, 5.0, 30.0)\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_threads_share_one_predictor_safely() -> None:
    """Large batches run without the GIL; each call must still get its own scratch."""
    windows = [random_windows(MODEL, 512, seed=s) for s in range(4)]
    expected = [PRED.predict(w) for w in windows]
    with ThreadPoolExecutor(max_workers=4) as pool:
        for _ in range(5):
            results = list(pool.map(PRED.predict, windows))
            for got, want in zip(results, expected, strict=True):
                np.testing.assert_array_equal(got, want)
