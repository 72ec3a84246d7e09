"""The engine's binding (cext/engine_module.c, ``companion._rnn.Engine``) on its error paths:
what it refuses, with which exception, and that a refused call leaves the engine as it was.

scripts/sanitize_binding.sh runs this file under ASan + UBSan, where a reference count or a
buffer gone wrong on any of these paths aborts the run. The decisions themselves are held to
the Python Pipeline by the C golden test (tests/test_c_golden.py) and to the oracle by the
parity tests.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import pytest

from companion import _rnn
from companion.detect import engine as eng
from companion.detect.calibration import Calibration, ChannelCalibration, model_fingerprint
from companion.detect.config import DetectorConfig
from companion.model.predictor import Predictor
from companion.model.randomize import random_model

N_MOTORS = 4
Params = dict[str, object]
Channels = list[tuple[object, ...]]


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return Predictor(random_model("rnn", (16,), n_hist=3, seed=3))


@pytest.fixture(scope="module")
def config(predictor: Predictor) -> tuple[Params, Channels]:
    cfg = DetectorConfig()
    chans = tuple(
        ChannelCalibration(c.name, 0.0, 0.1, 0.0, 1.0, 0.0, 100, 0.1, 1e-7) for c in cfg.channels
    )
    cal = Calibration(model_fingerprint(predictor.model), cfg, chans)
    params, channels = eng.engine_config(predictor, cal, N_MOTORS)
    return params, list(channels)


def _new(predictor: Predictor, params: object, channels: object) -> _rnn.Engine:
    """The binding itself (Predictor.engine copies its arguments into a dict and a list)."""
    new: Any = _rnn.Engine
    engine: _rnn.Engine = new(predictor._kernel, params, channels)
    return engine


@pytest.fixture
def engine(predictor: Predictor, config: tuple[Params, Channels]) -> _rnn.Engine:
    return _new(predictor, *config)


def _inputs(n: int = 400) -> np.ndarray[Any, np.dtype[np.void]]:
    """Paired readings of every motor at 100 Hz, a tick every tenth."""
    x = np.zeros(n, eng.INPUT_DTYPE)
    k = np.arange(n)
    x["t"] = 0.0025 * k
    x["kind"] = np.where(k % 10 == 9, eng.TICK, eng.SAMPLE)
    x["motor"] = k % N_MOTORS
    x["throttle"] = 0.5
    x["age"] = 0.001
    x["rpm"], x["voltage"], x["current"], x["temperature"] = 5000.0, 15.5, 6.0, 30.0
    x["node"] = -1
    return x


def _buffers(
    inputs: np.ndarray[Any, np.dtype[np.void]], n_chan: int
) -> tuple[np.ndarray[Any, np.dtype[np.void]], np.ndarray[Any, np.dtype[np.float64]]]:
    n = int(np.count_nonzero(inputs["kind"] != eng.TICK))
    return np.zeros(n, eng.ASSESSMENT_DTYPE), np.zeros((n, n_chan), np.float64)


def _reading(motor: int = 0, t: float = 1.0) -> tuple[object, ...]:
    return (True, motor, t, 0.5, 0.001, 5000.0, 15.5, 6.0, 30.0, None, 0, -1)


# -- construction --------------------------------------------------------------------------


def test_params_round_trip(engine: _rnn.Engine, config: tuple[Params, Channels]) -> None:
    params, channels = config
    assert tuple(params) == _rnn.ENGINE_PARAMS
    assert engine.params() == params
    assert engine.channels() == channels


def test_params_not_a_dict(predictor: Predictor, config: tuple[Params, Channels]) -> None:
    params, channels = config
    with pytest.raises(TypeError, match="params must be a dict"):
        _new(predictor, list(params.items()), channels)


def test_kernel_not_a_kernel(config: tuple[Params, Channels]) -> None:
    new: Any = _rnn.Engine
    with pytest.raises(TypeError):
        new(object(), *config)


@pytest.mark.parametrize("key", ["n_motors", "range_lo", "error_history", "th_settle"])
def test_params_missing_key(
    predictor: Predictor, config: tuple[Params, Channels], key: str
) -> None:
    params, channels = config
    bad = {k: v for k, v in params.items() if k != key}
    with pytest.raises(KeyError, match=f"params has no {key}"):
        _new(predictor, bad, channels)


def test_params_extra_key(predictor: Predictor, config: tuple[Params, Channels]) -> None:
    params, channels = config
    with pytest.raises(KeyError, match="names the engine does not know"):
        _new(predictor, {**params, "idle_throttle_typo": 0.1}, channels)


@pytest.mark.parametrize(
    ("key", "value", "error", "match"),
    [
        ("idle_throttle", "0.1", TypeError, "must be real number"),
        ("idle_throttle", None, TypeError, "must be real number"),
        ("confirm_samples", 2.5, TypeError, "integer"),
        ("confirm_samples", "10", TypeError, "integer"),
        ("confirm_samples", 2**40, ValueError, r"params\[confirm_samples\] out of range"),
        ("confirm_samples", 2**80, OverflowError, None),
        ("range_lo", 0.0, ValueError, r"params\[range_lo\] must hold 4 values"),
        ("range_lo", (0.0, 1.0, 2.0), ValueError, r"params\[range_lo\] must hold 4 values"),
        ("range_lo", (0.0, 1.0, "x", 2.0), TypeError, "must be real number"),
        ("env_col", (0, 1.5), TypeError, "integer"),
        ("env_col", "ab", TypeError, "integer"),
        ("n_motors", 0, ValueError, "a count out of range"),
        ("n_motors", _rnn.ENGINE_MAX_MOTORS + 1, ValueError, "a count out of range"),
        ("torque_smoothing", 11, ValueError, "a count out of range"),
        ("error_history", 0, ValueError, "a count out of range"),
        ("sample_period_s", 0.0, ValueError, "a count out of range"),
        ("max_gap_s", math.nan, ValueError, "a count out of range"),
        ("free_run_outputs", 16, ValueError, "a count out of range"),
        ("free_run_horizon", 3, ValueError, "Engine: a stream option is out of range"),
        ("idle_throttle", math.nan, ValueError, "Engine: a stream option is out of range"),
    ],
)
def test_params_bad_value(
    predictor: Predictor,
    config: tuple[Params, Channels],
    key: str,
    value: object,
    error: type[Exception],
    match: str | None,
) -> None:
    params, channels = config
    with pytest.raises(error, match=match):
        _new(predictor, {**params, key: value}, channels)


@pytest.mark.parametrize("env_col", [(7, 1), (-1, 4), (-2, 1)])
def test_params_envelope_column_out_of_range(
    predictor: Predictor, config: tuple[Params, Channels], env_col: tuple[int, int]
) -> None:
    params, channels = config
    bad = {**params, "n_env": 2, "env_col": env_col}
    with pytest.raises(ValueError, match="out of range"):
        _new(predictor, bad, channels)  # never stepped: the read past the end is not made


def test_params_refused_keep_their_references(
    predictor: Predictor, config: tuple[Params, Channels]
) -> None:
    params, channels = config
    item = 1e300 * 10.0  # a float object of this test's own
    bad = {**params, "range_lo": (0.0, item, "x", 2.0)}
    before = sys.getrefcount(item)
    for _ in range(200):
        with pytest.raises(TypeError):
            _new(predictor, bad, channels)
    assert sys.getrefcount(item) == before


@pytest.mark.parametrize(
    ("channels", "error", "match"),
    [
        (None, TypeError, "channels must be a sequence"),
        (42, TypeError, "channels must be a sequence"),
        ([(0, 0, 10, True, False, 0.0)], TypeError, "a channel is"),
        ([(0, 0, 10, True, False, 0.0, 0.1, 9)], TypeError, "a channel is"),
        ([(0, 0, "10", True, False, 0.0, 0.1)], TypeError, None),
        ([(0, 0, 10, True, False, "0", 0.1)], TypeError, None),
        ([42], TypeError, "channel 0 is not a sequence"),
        ([(0, 0, 10, True, False, 0.0, 0.1)] * 33, ValueError, "at most 32 channels"),
        ([(4, 0, 10, True, False, 0.0, 0.1)], ValueError, "a count out of range"),
        ([(0, 3, 10, True, False, 0.0, 0.1)], ValueError, "a count out of range"),
        ([(0, 0, 0, True, False, 0.0, 0.1)], ValueError, "a count out of range"),
        ([(0, 0, 1001, True, False, 0.0, 0.1)], ValueError, "a count out of range"),
    ],
)
def test_channels_bad(
    predictor: Predictor,
    config: tuple[Params, Channels],
    channels: object,
    error: type[Exception],
    match: str | None,
) -> None:
    with pytest.raises(error, match=match):
        _new(predictor, config[0], channels)


def test_no_channels(predictor: Predictor, config: tuple[Params, Channels]) -> None:
    e = _new(predictor, config[0], [])
    reading: Any = e.reading
    out = reading(*_reading())
    assert out[7] == ()
    inputs = _inputs(40)
    a, s = _buffers(inputs, 0)
    assert e.run(inputs, a, s)[0] == len(a)


# -- run -----------------------------------------------------------------------------------


def _run_ok(e: _rnn.Engine, n_chan: int) -> tuple[bytes, bytes, bytes]:
    inputs = _inputs()
    a, s = _buffers(inputs, n_chan)
    read, events = e.run(inputs, a, s)
    assert read == len(a)
    return a.tobytes(), s.tobytes(), events


def test_run_refusals_take_nothing(
    engine: _rnn.Engine, predictor: Predictor, config: tuple[Params, Channels]
) -> None:
    """Every refused run leaves the engine untouched: the run after them decides as a fresh
    engine's."""
    n_chan = len(config[1])
    inputs = _inputs()
    a, s = _buffers(inputs, n_chan)
    ends, devs = np.zeros(len(inputs), np.int64), np.zeros_like(s)
    run: Any = engine.run
    refused: list[tuple[Callable[[], object], type[Exception], str | None]] = [
        (lambda: run(inputs, a), TypeError, r"run\(inputs, assessments, stats, event_ends"),
        (lambda: run(inputs, a, s, None, None, None), TypeError, r"run\(inputs"),
        (lambda: run(inputs, a, s, ends[:-1]), ValueError, "need 400 event_ends"),
        (lambda: run(inputs, a, s, ends[::2]), TypeError, "event_ends must be a C-contiguous"),
        (lambda: run(inputs, a, s, ends.tobytes()), TypeError, "event_ends must be a C-cont"),
        (lambda: run(inputs, a, s, ends.astype(np.float64)), TypeError, "must hold int64"),
        (lambda: run(inputs, a, s.astype(np.int64)), TypeError, "stats must hold float64"),
        (lambda: run(inputs, a, s, np.zeros(3, np.uint8)), TypeError, "must hold int64"),
        (lambda: run(inputs, a, s, None, devs[:-1]), ValueError, "need 3600 deviations"),
        (lambda: run(inputs, a, s, None, devs.T), TypeError, "deviations must be a C-contig"),
        (lambda: run(inputs, a, s, ends, devs.tobytes()), TypeError, "deviations must be a C-"),
        (lambda: engine.run(None, a, s), TypeError, "inputs must be a C-contiguous buffer"),
        (lambda: engine.run(inputs[::2], a, s), TypeError, "inputs must be a C-contiguous"),
        (lambda: engine.run(inputs.tobytes()[:-1], a, s), ValueError, "not whole records"),
        (lambda: engine.run(inputs, a[::2], s), TypeError, "assessments must be a C-contig"),
        (lambda: engine.run(inputs, a.tobytes(), s), TypeError, "assessments must be a C-con"),
        (lambda: engine.run(inputs, a[:-1], s), ValueError, "need"),
        (lambda: engine.run(inputs, a, s[:-1]), ValueError, "need"),
        (lambda: engine.run(inputs, a, s.T), TypeError, "stats must be a C-contiguous writable"),
        (lambda: engine.run(inputs, a, s.astype(np.float32)[:, :1]), TypeError, None),
        (lambda: engine.run(inputs, a, np.zeros(3, np.uint8)), TypeError, "must hold float64"),
    ]
    ro_a = a.copy()
    ro_a.flags.writeable = False
    ro_s = s.copy()
    ro_s.flags.writeable = False
    refused += [
        (lambda: engine.run(inputs, ro_a, s), TypeError, "assessments must be a C-contiguous wr"),
        (lambda: engine.run(inputs, a, ro_s), TypeError, "stats must be a C-contiguous writable"),
    ]
    for value, field, why in (
        (5, "kind", r"inputs\[7\].kind is 5, not an input kind"),
        (-1, "kind", r"inputs\[7\].kind is -1"),
        (N_MOTORS, "motor", rf"inputs\[7\].motor is {N_MOTORS}, outside 0..{N_MOTORS - 1}"),
        (-3, "motor", r"inputs\[7\].motor is -3"),
    ):
        bad = inputs.copy()
        bad[field][7] = value
        refused.append((partial(engine.run, bad, a, s), ValueError, why))
    for call, error, match in refused:
        with pytest.raises(error, match=match):
            call()
    assert a.tobytes() == bytes(a.nbytes), "a refused run wrote its assessments"
    assert not s.any(), "a refused run wrote its statistics"
    assert not ends.any(), "a refused run wrote its event ends"
    assert not devs.any(), "a refused run wrote its deviations"
    assert engine.counters() == dict.fromkeys(engine.counters(), 0)
    assert _run_ok(engine, n_chan) == _run_ok(_new(predictor, *config), n_chan)


def test_run_event_ends_and_deviations(
    engine: _rnn.Engine, predictor: Predictor, config: tuple[Params, Channels]
) -> None:
    """Asked for, the event ends and the deviations change nothing else; the statistics are
    the deviations' magnitudes; ``None`` for either is the same as leaving it out."""
    n_chan = len(config[1])
    inputs = _inputs()
    inputs["rpm"][inputs["motor"] == 2] *= 1.5  # a motor unlike the others: events
    a, s = _buffers(inputs, n_chan)
    ends, devs = np.full(len(inputs), -1, np.int64), np.zeros_like(s)
    read, raw = engine.run(inputs, a, s, ends, devs)
    a0, s0 = _buffers(inputs, n_chan)
    read0, raw0 = _new(predictor, *config).run(inputs, a0, s0, None, None)
    assert (read, raw) == (read0, raw0)
    assert a.tobytes() == a0.tobytes()
    assert s.tobytes() == s0.tobytes()
    n_ev = len(np.frombuffer(raw, eng.EVENT_DTYPE))
    assert n_ev > 0
    assert ends[-1] == n_ev
    assert (np.diff(ends) >= 0).all()
    assert ends[0] >= 0
    np.testing.assert_array_equal(np.abs(devs), s)


def test_run_tick_motor_is_not_checked(
    engine: _rnn.Engine, config: tuple[Params, Channels]
) -> None:
    inputs = _inputs()
    inputs["motor"][inputs["kind"] == eng.TICK] = 1000
    a, s = _buffers(inputs, len(config[1]))
    assert engine.run(inputs, a, s)[0] == len(a)


def test_run_empty_and_oversized(engine: _rnn.Engine, config: tuple[Params, Channels]) -> None:
    none = np.zeros(0, eng.INPUT_DTYPE)
    assert engine.run(none, np.zeros(0, eng.ASSESSMENT_DTYPE), np.zeros(0)) == (0, b"")
    inputs = _inputs()
    a, s = _buffers(inputs, len(config[1]))
    big_a, big_s = np.zeros(len(a) + 5, a.dtype), np.full((len(a) + 5, s.shape[1]), 7.0)
    read, _ = engine.run(inputs, big_a, big_s)
    assert read == len(a)
    assert big_a[len(a) :].tobytes() == bytes(5 * big_a.itemsize)
    assert (big_s[len(a) :] == 7.0).all()


def test_run_events_grow_past_a_chunk(
    predictor: Predictor, config: tuple[Params, Channels]
) -> None:
    """More events than the binding's first event buffer (4,096): it grows, none is lost."""
    params = {**config[0], "telemetry_timeout_s": 0.001}
    e = _new(predictor, params, config[1])
    n = 12_000
    x = np.zeros(n, eng.INPUT_DTYPE)
    x["t"] = 0.01 * np.arange(n)
    x["kind"] = eng.SAMPLE
    x["motor"] = np.arange(n) % N_MOTORS
    x["throttle"], x["age"] = 0.5, 0.0
    x["rpm"] = np.where(np.arange(n) % 2, 5000.0, math.nan)  # valid, invalid, valid, ...
    x["voltage"], x["current"], x["temperature"] = 15.5, 6.0, 30.0
    a, s = _buffers(x, len(config[1]))
    read, raw = e.run(x, a, s)
    events = np.frombuffer(raw, eng.EVENT_DTYPE)
    assert read == n
    assert len(events) > 4096
    assert int(a["n_events"].sum()) == len(events)


# -- one input at a time -------------------------------------------------------------------


class _Falsy:
    def __bool__(self) -> bool:
        raise ZeroDivisionError("no truth here")


@pytest.mark.parametrize(
    ("args", "error", "match"),
    [
        (_reading()[:11], TypeError, r"reading\(paired, motor"),
        ((*_reading(), 0), TypeError, r"reading\(paired, motor"),
        ((), TypeError, r"reading\(paired"),
        ((_Falsy(), *_reading()[1:]), ZeroDivisionError, "no truth"),
        ((True, "0", *_reading()[2:]), TypeError, None),
        ((True, 0.0, *_reading()[2:]), TypeError, None),
        ((True, 0, "1.0", *_reading()[3:]), TypeError, "must be real number"),
        ((*_reading()[:8], None, *_reading()[9:]), TypeError, "must be real number"),
        ((*_reading()[:9], "3", *_reading()[10:]), TypeError, None),
        ((*_reading()[:10], "0", -1), TypeError, None),
        ((*_reading()[:11], 1.5), TypeError, None),
        ((True, N_MOTORS, *_reading()[2:]), IndexError, f"motor {N_MOTORS} out of range"),
        ((True, -1, *_reading()[2:]), IndexError, "motor -1 out of range"),
        ((True, 2**40, *_reading()[2:]), IndexError, "out of range"),
        ((True, 2**80, *_reading()[2:]), OverflowError, None),
    ],
)
def test_reading_refused(
    engine: _rnn.Engine, args: tuple[object, ...], error: type[Exception], match: str | None
) -> None:
    reading: Any = engine.reading
    with pytest.raises(error, match=match):
        reading(*args)
    assert engine.states() == [(0, 0)] * N_MOTORS
    assert all(math.isnan(engine.reading_period(i)) for i in range(N_MOTORS))


def test_reading_odd_but_taken(engine: _rnn.Engine) -> None:
    """An error counter beyond int64 is no counter, a node beyond int32 none; both taken."""
    r = _reading()
    reading: Any = engine.reading
    out = reading(*r[:9], 2**70, 0, 2**40)
    assert len(out) == 9
    assert len(out[7]) == len(engine.channels())
    out = reading(False, 1, 1.01, math.nan, math.nan, *r[5:9], -(2**70), 0xFFFF, -1)
    assert math.isnan(out[2])  # an unpaired reading without a set-point: none to pair with
    assert out[3] == math.inf


@pytest.mark.parametrize(
    ("args", "error", "match"),
    [
        ((0, 1.0, 0.5), TypeError, r"setpoint\(motor, t, throttle, timeouts\)"),
        ((0, 1.0, 0.5, True, 1), TypeError, r"setpoint\(motor"),
        (("0", 1.0, 0.5, True), TypeError, None),
        ((0, "1.0", 0.5, True), TypeError, "must be real number"),
        ((0, 1.0, None, True), TypeError, "must be real number"),
        ((0, 1.0, 0.5, _Falsy()), ZeroDivisionError, "no truth"),
        ((N_MOTORS, 1.0, 0.5, True), IndexError, "out of range"),
        ((-1, 1.0, 0.5, False), IndexError, "out of range"),
    ],
)
def test_setpoint_refused(
    engine: _rnn.Engine, args: tuple[object, ...], error: type[Exception], match: str | None
) -> None:
    setpoint: Any = engine.setpoint
    with pytest.raises(error, match=match):
        setpoint(*args)
    assert engine.counters()["late_setpoints"] == 0


def test_tick_and_queries_refused(engine: _rnn.Engine) -> None:
    tick: Any = engine.tick
    with pytest.raises(TypeError, match="must be real number"):
        tick("1.0")
    with pytest.raises(TypeError):
        tick()
    queries: tuple[Any, ...] = (engine.fault_detail, engine.reading_period)
    for query in queries:
        with pytest.raises(TypeError):
            query("0")
        with pytest.raises(OverflowError):
            query(2**80)
    assert engine.fault_detail(-1) is None
    assert engine.fault_detail(N_MOTORS) is None
    assert engine.fault_detail(2**40) is None
    assert math.isnan(engine.reading_period(-1))
    assert math.isnan(engine.reading_period(N_MOTORS))
    assert math.isnan(engine.reading_period(2**40))
    assert engine.tick(math.nan) == []
    assert engine.states() == [(0, 0)] * N_MOTORS


def test_a_channel_given_as_a_list_is_taken_as_its_tuple(
    predictor: Predictor, config: tuple[Params, Channels]
) -> None:
    params, channels = config
    engine = _new(predictor, params, [list(c) for c in channels])
    assert engine.channels() == [tuple(c) for c in channels]
