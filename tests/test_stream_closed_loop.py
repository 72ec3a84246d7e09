"""The stream's closed-loop (free-run) mode and its batch form ``push_many``.

- closed_loop=() is bit-for-bit the stream as it was (the positional three-argument form);
- push_many is bit-for-bit the same sequence of push calls, whatever the interleaving;
- the C free run against the float64 NumPy reference (reference.free_run) on simulated bench
  recordings of the shipped model over 2,000 steps. Tolerance: TOL_STD in standardized output
  units (|C - reference| / y_std). Measured: the one-step stream alone is at 6e-6 (float32
  rounding); fed back it grows to at most 2.1e-5 (rpm and current, step profile) and 3.8e-5
  (all four outputs, random profile), input filter 0 or 10 alike. Wrong substitutions (the
  measurement kept, one channel missing, voltage instead of current, the anchor ignored) move
  the predictions by 0.6 to 2 standardized units. TOL_STD = 2e-4 is 5x the largest
  divergence measured and more than 1000x below the smallest wrong substitution tried
  (test_reference_catches_a_wrong_substitution keeps a 100x margin; a C build with the
  channel off by one or the anchor ignored fails test_free_run_matches_reference).
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
import threading
import time

import numpy as np
import pytest
from numpy.typing import NDArray

from companion import _rnn
from companion.errors import ConfigError
from companion.model import Predictor, random_model
from companion.model import reference as ref
from companion.model.default import default_model_path
from companion.model.format import Model, load_model
from companion.model.predictor import OUTPUTS, closed_loop_mask, push_many
from companion.sim.profiles import random_profile, step_profile
from companion.sim.scenario import simulate_recordings

TOL_STD = 2e-4
MEASURED = ("rpm", "voltage", "current", "temperature")
FREE_RUN = ("rpm", "current")


@pytest.fixture(scope="module")
def shipped() -> Model:
    return load_model(default_model_path())


def _with_filter(model: Model, input_filter: int) -> Model:
    return dataclasses.replace(model, input_filter=input_filter)


def _messy(
    n: int, n_motors: int, seed: int
) -> tuple[NDArray[np.int32], NDArray[np.float64], NDArray[np.float32]]:
    """Interleaved motors with jitter, gaps, NaN readings, repeated or backward times and a
    throttle that dips below the anchor."""
    rng = np.random.default_rng(seed)
    motor = rng.integers(0, n_motors, n).astype(np.int32)
    per_motor_t = np.zeros(n_motors)
    t = np.empty(n)
    for i, m in enumerate(motor):
        step = 0.01 * rng.uniform(0.8, 1.2)
        r = rng.random()
        if r < 0.01:
            step = 0.2  # a gap: restart
        elif r < 0.015:
            step = 0.0  # a repeated time: restart
        elif r < 0.02:
            step = -0.01  # backwards: restart
        per_motor_t[m] += step
        t[i] = 100.0 + per_motor_t[m]
    phase = np.arange(n) / 150.0
    throttle = 0.3 + 0.3 * np.sin(phase)  # dips to 0.0..0.6: below the 0.1 anchor at times
    rpm = 300.0 + 6000.0 * throttle + rng.normal(0, 20, n)
    volt = 16.0 - 0.5 * throttle + rng.normal(0, 0.02, n)
    cur = 0.2 + 20.0 * throttle**2 + rng.normal(0, 0.1, n)
    temp = 30.0 + rng.normal(0, 0.1, n)
    values = np.column_stack([throttle, rpm, volt, cur, temp]).astype(np.float32)
    bad = rng.random(n) < 0.01
    values[bad, rng.integers(0, 5, int(bad.sum()))] = np.nan
    values[rng.random(n) < 0.002, 2] = np.inf
    t[rng.random(n) < 0.003] = np.nan
    return motor, t, values


def _pushes(
    stream: _rnn.Stream,
    motor: NDArray[np.int32],
    t: NDArray[np.float64],
    values: NDArray[np.float32],
) -> NDArray[np.float32]:
    out = np.empty((len(motor), 4), np.float32)
    for i in range(len(motor)):
        out[i] = stream.push(int(motor[i]), float(t[i]), *(float(v) for v in values[i]))
    return out


def _bits(a: NDArray[np.float32]) -> NDArray[np.uint32]:
    return np.ascontiguousarray(a, np.float32).view(np.uint32)


def _recording(
    profile_kind: str, seed: int, n: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    if profile_kind == "step":
        levels = [0.05, 0.3, 0.6, 0.08, 0.45, 0.9, 0.2, 0.7]
        profile = step_profile(levels, n / 100.0 / len(levels) + 0.1)
    else:
        profile = random_profile(seed, n / 100.0 + 1.0, lo=0.0, hi=0.95)
    rec = simulate_recordings(profile, ["T"], mode="bench", seed=seed)[0].motor(0)
    measured = np.column_stack([rec[k] for k in MEASURED])
    return rec["t"][:n], rec["throttle"][:n], measured[:n]


# ----------------------------------------------------------------- one-step unchanged


@pytest.mark.parametrize("input_filter", [0, 10])
def test_mask_zero_is_the_existing_stream(input_filter: int) -> None:
    model = random_model("rnn", (24,), seed=3, input_filter=input_filter)
    pred = Predictor(model)
    motor, t, values = _messy(3000, 4, seed=1)
    old = pred._kernel.stream(4, input_filter, 0.03)  # the positional form, as before
    new = pred.stream(4, max_gap_s=0.03, closed_loop=(), anchor_throttle=0.1)
    assert new.closed_loop == 0
    assert old.closed_loop == 0
    assert new.anchor_throttle == pytest.approx(0.1)
    want = _pushes(old, motor, t, values)
    assert np.isfinite(want).any()
    np.testing.assert_array_equal(_bits(_pushes(new, motor, t, values)), _bits(want))
    many = pred.stream(4, max_gap_s=0.03)
    np.testing.assert_array_equal(_bits(push_many(many, motor, t, values)), _bits(want))


@pytest.mark.parametrize("input_filter", [0, 10])
def test_anchor_never_reached_is_one_step(input_filter: int) -> None:
    pred = Predictor(random_model("rnn", (24,), seed=4, input_filter=input_filter))
    motor, t, values = _messy(2000, 3, seed=2)
    one = _pushes(pred.stream(3, max_gap_s=0.03), motor, t, values)
    never = pred.stream(3, max_gap_s=0.03, closed_loop=OUTPUTS, anchor_throttle=2.0)
    np.testing.assert_array_equal(_bits(_pushes(never, motor, t, values)), _bits(one))


# ----------------------------------------------------------------- push_many == push


@pytest.mark.parametrize("input_filter", [0, 10])
@pytest.mark.parametrize(
    "closed_loop", [(), FREE_RUN, OUTPUTS], ids=["one-step", "rpm+current", "all"]
)
def test_push_many_is_the_push_sequence(input_filter: int, closed_loop: tuple[str, ...]) -> None:
    pred = Predictor(random_model("rnn", (32,), seed=5, input_filter=input_filter))
    motor, t, values = _messy(4000, 4, seed=3)
    kw = {"max_gap_s": 0.03, "closed_loop": closed_loop}
    want = _pushes(pred.stream(4, **kw), motor, t, values)  # type: ignore[arg-type]
    assert np.isfinite(want).sum() > 1000
    assert np.isnan(want).sum() > 100
    s = pred.stream(4, **kw)  # type: ignore[arg-type]
    out = np.empty((len(motor), 4), np.float32)
    s.push_many(motor, t, values, out)
    np.testing.assert_array_equal(_bits(out), _bits(want))
    # in pieces, mixed with single pushes: the same again
    s = pred.stream(4, **kw)  # type: ignore[arg-type]
    got = np.empty_like(out)
    cuts = [0, 1, 777, 778, 2500, 4000]
    for k, (a, b) in enumerate(itertools.pairwise(cuts)):
        if k % 2:
            got[a:b] = _pushes(s, motor[a:b], t[a:b], values[a:b])
        else:
            got[a:b] = push_many(s, motor[a:b], t[a:b], values[a:b])
    np.testing.assert_array_equal(_bits(got), _bits(want))


def test_push_many_empty() -> None:
    s = Predictor(random_model("rnn", (8,), seed=1)).stream(2)
    out = np.empty((0, 4), np.float32)
    s.push_many(np.empty(0, np.int32), np.empty(0), np.empty((0, 5), np.float32), out)


# ----------------------------------------------------------------- C against the reference


def _std_err(model: Model, got: NDArray[np.floating], want: NDArray[np.floating]) -> float:
    assert np.array_equal(np.isnan(got), np.isnan(want)), "NaN patterns differ"
    ok = ~np.isnan(want)
    return float(np.max(np.abs((got - want) / model.y_std)[ok]))


@pytest.mark.parametrize(
    ("profile_kind", "closed_loop", "input_filter"),
    [
        ("step", FREE_RUN, 0),
        ("random", FREE_RUN, 0),
        ("random", OUTPUTS, 0),
        ("random", (), 0),
        ("step", FREE_RUN, 10),
    ],
)
def test_free_run_matches_reference(
    shipped: Model, profile_kind: str, closed_loop: tuple[str, ...], input_filter: int
) -> None:
    model = _with_filter(shipped, input_filter)
    t, u, measured = _recording(profile_kind, seed=7, n=2000)
    assert len(t) == 2000
    values = np.column_stack([u, measured]).astype(np.float32)
    s = Predictor(model).stream(1, closed_loop=closed_loop)
    got = push_many(s, np.zeros(len(t), np.int32), t, values)
    # the reference is fed what the stream saw: the readings rounded to float32
    want = ref.free_run(
        model, t, values[:, 0], values[:, 1:], closed_loop=closed_loop, anchor_throttle=0.1
    )
    assert np.isfinite(want).sum() >= 4 * 1900
    assert _std_err(model, got, want) <= TOL_STD
    if closed_loop:
        one_step = ref.free_run(model, t, values[:, 0], values[:, 1:], closed_loop=())
        assert _std_err(model, one_step, want) > 100 * TOL_STD  # the mode matters


def _substitution_bugs(
    model: Model, t: NDArray[np.float64], values: NDArray[np.float32]
) -> dict[str, float]:
    """How far the reference moves under plausible wrong substitutions (standardized units)."""
    want = ref.free_run(model, t, values[:, 0], values[:, 1:], closed_loop=FREE_RUN)
    bugs = {
        "measurement kept": ref.free_run(model, t, values[:, 0], values[:, 1:], closed_loop=()),
        "rpm only": ref.free_run(model, t, values[:, 0], values[:, 1:], closed_loop=("rpm",)),
        "current only": ref.free_run(
            model, t, values[:, 0], values[:, 1:], closed_loop=("current",)
        ),
        "voltage instead of current": ref.free_run(
            model, t, values[:, 0], values[:, 1:], closed_loop=("rpm", "voltage")
        ),
        "anchor ignored": ref.free_run(
            model, t, values[:, 0], values[:, 1:], closed_loop=FREE_RUN, anchor_throttle=-1.0
        ),
    }
    return {name: _std_err(model, b, want) for name, b in bugs.items()}


def test_reference_catches_a_wrong_substitution(shipped: Model) -> None:
    t, u, measured = _recording("step", seed=7, n=2000)
    values = np.column_stack([u, measured]).astype(np.float32)
    for name, err in _substitution_bugs(shipped, t, values).items():
        assert err > 100 * TOL_STD, f"{name}: only {err:.2e} from the right answer"


# ----------------------------------------------------------------- anchoring


def test_below_the_anchor_free_run_equals_one_step(shipped: Model) -> None:
    t, u, measured = _recording("step", seed=8, n=2400)
    values = np.column_stack([u, measured]).astype(np.float32)
    motor = np.zeros(len(t), np.int32)
    pred = Predictor(shipped)
    one = push_many(pred.stream(1), motor, t, values)
    free = push_many(pred.stream(1, closed_loop=FREE_RUN, anchor_throttle=0.1), motor, t, values)
    T = shipped.n_hist
    below = values[:, 0] < np.float32(0.1)
    # a window whose X rows all entered below the anchor holds measurements only
    anchored = np.array([i >= T and bool(below[i - T : i].all()) for i in range(len(t))])
    anchored &= np.isfinite(one[:, 0])
    assert anchored.sum() > 20
    np.testing.assert_array_equal(_bits(free[anchored]), _bits(one[anchored]))
    # the first prediction after the start comes from measurements only
    first = int(np.flatnonzero(np.isfinite(one[:, 0]))[0])
    np.testing.assert_array_equal(_bits(free[first]), _bits(one[first]))
    # and above the anchor the free run really is something else
    above = ~below & np.isfinite(one[:, 0])
    assert np.max(np.abs(free[above] - one[above]) / shipped.y_std) > 0.01


# ----------------------------------------------------------------- arguments


@pytest.fixture
def stream() -> _rnn.Stream:
    return Predictor(random_model("rnn", (8,), seed=2)).stream(3)


def _args(n: int = 6) -> list[object]:
    return [
        np.zeros(n, np.int32),
        np.arange(n) * 0.01,
        np.ones((n, 5), np.float32),
        np.empty((n, 4), np.float32),
    ]


@pytest.mark.parametrize(
    ("position", "bad", "error", "match"),
    [
        (0, np.zeros(6, np.int64), ValueError, "motor: expected int32"),
        (0, [0, 0, 0, 0, 0, 0], TypeError, "motor: expected a numpy int32 array, got list"),
        (
            0,
            np.zeros((6, 1), np.int32),
            ValueError,
            r"motor: expected shape \(n,\)|motor: expected shape",
        ),
        (1, np.zeros(6, np.float32), ValueError, "t: expected float64"),
        (1, np.zeros(5), ValueError, r"t: expected shape \(6,\) like motor, got \(5,\)"),
        (2, np.ones((6, 5)), ValueError, "values: expected float32"),
        (
            2,
            np.ones((6, 4), np.float32),
            ValueError,
            r"values: expected shape \(6, 5\), got \(6, 4\)",
        ),
        (
            2,
            np.asfortranarray(np.ones((6, 5), np.float32)),
            ValueError,
            "values: array is not C-contiguous",
        ),
        (3, np.empty((6, 4)), ValueError, "out: expected float32"),
        (
            3,
            np.empty((6, 5), np.float32),
            ValueError,
            r"out: expected shape \(6, 4\), got \(6, 5\)",
        ),
        (3, np.empty((4, 6), np.float32).T, ValueError, "out: array is not C-contiguous"),
        (3, None, TypeError, "out: expected a numpy float32 array, got NoneType"),
    ],
)
def test_push_many_bad_arrays(
    stream: _rnn.Stream, position: int, bad: object, error: type[Exception], match: str
) -> None:
    args = _args()
    args[position] = bad
    with pytest.raises(error, match=match):
        stream.push_many(*args)


def test_push_many_read_only_out(stream: _rnn.Stream) -> None:
    args = _args()
    out = args[3]
    assert isinstance(out, np.ndarray)
    out.flags.writeable = False
    with pytest.raises(ValueError, match="out: array is read-only"):
        stream.push_many(*args)


def test_push_many_bad_motor_pushes_nothing() -> None:
    pred = Predictor(random_model("rnn", (8,), seed=2))
    motor, t, values = _messy(400, 3, seed=4)
    clean = pred.stream(3)
    s = pred.stream(3)
    bad = motor.copy()
    bad[[250, 300]] = [3, -1]
    with pytest.raises(IndexError, match=r"motor\[250\] = 3 out of range 0..2; nothing pushed"):
        push_many(s, bad, t, values)
    assert not any(s.ready(k) for k in range(3))
    np.testing.assert_array_equal(
        _bits(push_many(s, motor, t, values)), _bits(push_many(clean, motor, t, values))
    )
    with pytest.raises(IndexError):
        push_many(s, np.array([2**40]), np.zeros(1), np.ones((1, 5)))


def test_stream_options_checked() -> None:
    pred = Predictor(random_model("rnn", (8,), seed=2))
    with pytest.raises(
        ConfigError, match="unknown output 'power'; known: rpm, voltage, current, temperature"
    ):
        pred.stream(1, closed_loop=("rpm", "power"))
    with pytest.raises(ConfigError, match="not a string"):
        pred.stream(1, closed_loop="rpm")
    with pytest.raises(ConfigError, match="anchor_throttle must be finite"):
        pred.stream(1, closed_loop=FREE_RUN, anchor_throttle=float("nan"))
    assert closed_loop_mask(FREE_RUN) == 0b0101
    assert closed_loop_mask(OUTPUTS) == 15
    s = pred.stream(2, closed_loop=["current", "rpm"], anchor_throttle=0.25)
    assert s.closed_loop == 5
    assert s.anchor_throttle == pytest.approx(0.25)
    kernel = pred._kernel
    for mask in (-1, 16):
        with pytest.raises(ValueError, match=r"closed_loop must be a bitmask 0\.\.15"):
            kernel.stream(1, 0, 0.03, mask)
    for anchor in (float("inf"), float("nan"), 1e39):
        with pytest.raises(ValueError, match="anchor_throttle must be a finite float32"):
            kernel.stream(1, 0, 0.03, 0, anchor)
    s = kernel.stream(1, 0, 0.03, closed_loop=8, anchor_throttle=0.3)
    assert s.closed_loop == 8
    assert s.anchor_throttle == pytest.approx(0.3)


# ----------------------------------------------------------------- one stream, two threads


def test_busy_stream_refuses_a_second_thread() -> None:
    """While push_many runs without the GIL, other calls on the stream raise RuntimeError.

    Deterministic: the worker announces it holds the stream through ``busy``; this thread
    sees it, then calls push while holding the GIL. A huge switch interval keeps the GIL
    here between the two (the worker, done, waits for it), so the push always meets the
    flag; sleeping is the only way this thread gives the GIL up."""
    pred = Predictor(random_model("rnn", (72,), seed=6))
    n = 400_000  # long enough that the worker is still in the loop when we look (about 0.1 s+)
    motor = np.zeros(n, np.int32)
    t = np.arange(n) * 0.01
    values = np.tile(np.array([0.5, 5000.0, 16.0, 5.0, 30.0], np.float32), (n, 1))
    out = np.empty((n, 4), np.float32)
    s = pred.stream(2)
    errors: list[BaseException] = []

    def work() -> None:
        try:
            s.push_many(motor, t, values, out)
        except BaseException as exc:
            errors.append(exc)

    old = sys.getswitchinterval()
    sys.setswitchinterval(100.0)
    try:
        worker = threading.Thread(target=work)
        worker.start()
        deadline = time.monotonic() + 30.0
        while not s.busy and worker.is_alive() and time.monotonic() < deadline:
            time.sleep(0.0002)
        seen_busy = s.busy
        if seen_busy:
            with pytest.raises(RuntimeError, match="stream in use by another thread"):
                s.push(1, 0.0, 0.5, 5000.0, 16.0, 5.0, 30.0)
            with pytest.raises(RuntimeError, match="stream in use by another thread"):
                s.push_many(*_args(3))
            with pytest.raises(RuntimeError, match="stream in use by another thread"):
                s.reset()
            with pytest.raises(RuntimeError, match="stream in use by another thread"):
                s.ready(0)
    finally:
        sys.setswitchinterval(old)
        worker.join()
    assert not errors
    assert seen_busy, "the worker finished before it was seen busy: make n larger"
    assert not s.busy
    want = push_many(pred.stream(2), motor, t, values)  # the refused calls changed nothing
    np.testing.assert_array_equal(_bits(out), _bits(want))
    s.push(1, 0.0, 0.5, 5000.0, 16.0, 5.0, 30.0)  # free again
