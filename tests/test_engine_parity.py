"""The compiled engine (cext/cmp_engine.c behind detect/stream.Pipeline) against the Python
oracle (detect/oracle.OraclePipeline): the records' layout and the vocabularies the two share,
the configuration as the engine holds it, the same inputs through both (the benchmark's
scenarios, a demo flight, live-shaped streams, random ones) compared exactly, the engine one
input at a time against Pipeline.run at once and in chunks, and the inputs it must refuse.

``companion evaluate parity`` is the same comparison over many more flights."""

from __future__ import annotations

import functools
import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from companion import _rnn
from companion.analysis.parity import (
    COLUMNS,
    Comparison,
    Difference,
    FlightResult,
    Limits,
    Trace,
    check_flight,
    compare,
    feed,
    for_motors,
    run,
    same_event,
    same_float,
    traces,
)
from companion.analysis.parity_inputs import (
    BENCHMARK_CLASSES,
    Command,
    Flight,
    Input,
    Reading,
    Tick,
    benchmark_scenarios,
    demo_flight,
    records,
    scenario_batches,
    scenario_flights,
)
from companion.analysis.parity_live import LIVE, live_flights
from companion.analysis.scenarios import KINDS
from companion.detect.assessment import Event
from companion.detect.calibration import (
    Calibration,
    ChannelCalibration,
    calibration_path_for,
    load_calibration,
    model_fingerprint,
)
from companion.detect.config import Channel, DetectorConfig
from companion.detect.engine import (
    ASSESSMENT_DTYPE,
    EVENT_DTYPE,
    INPUT_DTYPE,
    engine_config,
)
from companion.detect.load import LoadModel
from companion.detect.oracle import OraclePipeline
from companion.detect.stream import Pipeline
from companion.detect.thermal import ThermalModel
from companion.errors import InputError
from companion.kinds import EVENT_KINDS, REASONS, STATES
from companion.model.default import default_model_path
from companion.model.predictor import Predictor
from companion.telemetry import EscReading, MotorSample, Setpoint

DURATION_S = 12.0
"""The benchmark's runs, shortened for CI (their onsets at the same share of the run)."""


@functools.cache
def _predictor() -> Predictor:
    return Predictor.from_file(default_model_path())


@functools.cache
def _shipped() -> Calibration:
    return load_calibration(calibration_path_for(default_model_path()))


def _calibration(
    config: DetectorConfig, taus: Sequence[float], bias: Sequence[float] = ()
) -> Calibration:
    """A calibration of ``config`` (tests/test_detect_core.py's ``_calibration``)."""
    bias = bias or (0.0,) * len(config.channels)
    chans = tuple(
        ChannelCalibration(c.name, b, tau, 0.0, 1.0, 0.0, 100, tau, 1e-7)
        for c, b, tau in zip(config.channels, bias, taus, strict=True)
    )
    return Calibration(model_fingerprint(_predictor().model), config, chans)


ODD_CHANNELS = (
    Channel("free_run", "power", n_filt=7, signed=True, common_mode=True),
    Channel("free_run", "rpm", n_filt=3, signed=False, common_mode=False),
    Channel("one_step", "power", n_filt=20, signed=True),
    Channel("one_step", "rpm", n_filt=1, signed=False),
    Channel("load", "torque", n_filt=4, signed=True, common_mode=True),
    Channel("load", "emf", n_filt=6, signed=True),
    Channel("thermal", "temperature", n_filt=5, signed=True, common_mode=False),
)


@functools.cache
def _odd() -> Calibration:
    """Every setting away from its default, short windows and low thresholds so that the
    detector decides (warnings, faults, a common cause) within seconds."""
    config = DetectorConfig(
        channels=ODD_CHANNELS,
        confirm_samples=3,
        free_run_horizon=12,
        spool_up_s=0.1,
        idle_throttle=0.12,
        rpm_floor=900.0,
        power_floor_w=30.0,
        telemetry_timeout_s=0.15,
        setpoint_timeout_s=0.04,
        not_monitoring_s=0.5,
        common_cause_window_s=0.6,
        clock_step_s=0.4,
        stall_throttle=0.3,
        stall_rpm=1200.0,
        envelope_margin=0.05,
        error_jump=3,
        error_window_s=0.5,
        rpm_range=(-100.0, 20_000.0),
        voltage_range=(5.0, 30.0),
        current_range=(-50.0, 100.0),
        temperature_range=(-20.0, 120.0),
        n_motors=6,
        torque_smoothing=2,
        load=LoadModel(
            kv_rpm_per_v=900.0,
            resistance_ohm=0.12,
            no_load_current_a=0.4,
            viscous_friction_nm_s=2e-6,
            esc_efficiency=0.95,
            inertia_kg_m2=2e-5,
            cp_static=0.05,
            diameter_m=0.24,
            rpm_floor=2500.0,
            min_throttle=0.25,
            telemetry_period_s=0.0,
        ),
        thermal=ThermalModel(
            loss_fraction=0.04,
            resistance_k_per_w=5.0,
            capacity_j_per_k=12.0,
            smoothing_s=2.0,
            reset_gap_s=0.8,
            settle_s=0.5,
        ),
    )
    taus = (0.05, 0.02, 0.08, 0.05, 0.1, 0.03, 0.2)
    return _calibration(config, taus, (0.01, 0.0, -0.02, 0.0, 0.005, 0.0, 0.01))


def _names(cal: Calibration) -> list[str]:
    return [c.name for c in cal.config.channels]


def _report(c: Comparison) -> str:
    return "\n".join(str(d) for d in c.mismatch_details)


def _assert_parity(flight: Flight, cal: Calibration) -> tuple[Trace, Trace, Trace]:
    """The oracle, the engine one input at a time and Pipeline.run: identical."""
    cal = for_motors(cal, flight.n_motors)
    oracle, step, at_once = traces(flight, _predictor(), cal)
    names, limits = _names(cal), Limits.of(cal)
    for path, got in (("one at a time", step), ("Pipeline.run", at_once)):
        c = compare(oracle, got, names, limits)
        assert c.mismatches == 0, f"{flight.name}, {path}:\n{_report(c)}"
    return oracle, step, at_once


# -- (a) the records and the vocabularies ---------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "dtype"),
    [("input", INPUT_DTYPE), ("assessment", ASSESSMENT_DTYPE), ("event", EVENT_DTYPE)],
)
def test_record_dtypes_are_the_engines_structs(name: str, dtype: np.dtype[np.void]) -> None:
    size, offsets = _rnn.ENGINE_LAYOUT[name]
    assert dtype.itemsize == size
    fields = dtype.fields
    assert fields is not None
    assert set(fields) == set(offsets)
    for f, off in offsets.items():
        assert fields[f][1] == off, f"{name}.{f} at {fields[f][1]}, the engine's at {off}"
    # each field ends where the next begins: the types written in engine.py are as wide as
    # the C fields (a double where the C struct has an int32 would overlap its neighbour)
    spans = sorted((fields[f][1], fields[f][0].itemsize, f) for f in fields)
    for (o1, s1, f1), (o2, _, f2) in itertools.pairwise(spans):
        assert o1 + s1 == o2, f"{name}: {f1} ends at {o1 + s1}, {f2} begins at {o2}"
    end = spans[-1][0] + spans[-1][1]
    assert end <= size < end + 8, f"{name}: {size - end} bytes after the last field"


def test_the_engines_vocabularies_are_the_kinds() -> None:
    assert _rnn.ENGINE_STATES == STATES
    assert _rnn.ENGINE_REASONS == REASONS
    assert set(_rnn.ENGINE_EVENTS.values()) <= set(EVENT_KINDS)
    # an event code is a state entered (below len(STATES)) or one of these, never both
    assert min(_rnn.ENGINE_EVENTS) >= len(STATES)
    assert len(set(_rnn.ENGINE_EVENTS.values())) == len(_rnn.ENGINE_EVENTS)


# -- (b) the configuration as the engine holds it -------------------------------------------------


def _same_param(a: object, b: object) -> bool:
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same_param(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, float) and isinstance(b, float) and same_float(a, b)
    return type(a) is type(b) and a == b


@pytest.mark.parametrize("which", ["shipped", "odd"])
def test_engine_config_round_trips(which: str) -> None:
    cal = _shipped() if which == "shipped" else _odd()
    pipe = Pipeline(_predictor(), cal)
    params, channels = engine_config(_predictor(), cal, pipe.n_motors)
    held = pipe._engine.params()
    assert set(held) == set(params) == set(_rnn.ENGINE_PARAMS)
    bad = {k: (params[k], held[k]) for k in params if not _same_param(params[k], held[k])}
    assert not bad, f"the engine holds other values: {bad}"
    got = pipe._engine.channels()
    assert len(got) == len(channels) == len(cal.config.channels)
    for mine, theirs in zip(channels, got, strict=True):
        # the flags as ints both sides (a bool is the engine's int32)
        a = tuple(int(x) if isinstance(x, bool) else x for x in mine)
        b = tuple(int(x) if isinstance(x, bool) else x for x in theirs)
        assert _same_param(a, b), f"channel {mine} held as {theirs}"


def test_the_odd_config_is_odd() -> None:
    # the round trip above proves something only if the odd config differs from the shipped
    # one in every value the engine reads but the model's own
    a, ca = engine_config(_predictor(), _shipped(), 4)
    b, cb = engine_config(_predictor(), _odd(), 6)
    same = {k for k in a if _same_param(a[k], b[k])}
    model = {
        "sample_period_s",
        "input_filter",
        "max_gap_s",
        "n_env",
        "env_col",
        "envelope_throttle_hi",
        "free_run_outputs",
    }
    assert same == model
    assert not set(ca) & set(cb)


# -- (c) the oracle against the engine ----------------------------------------------------------


@functools.cache
def _benchmark() -> dict[str, list[Flight]]:
    """One run of each of the benchmark's classes, DURATION_S long, the kinds and onsets in
    turn (bench, random, flight; from the start, mid-run), each in both forms."""
    scenarios = benchmark_scenarios(1, duration_s=DURATION_S)
    picked = []
    for i, klass in enumerate(BENCHMARK_CLASSES):
        kind, mid = KINDS[i % len(KINDS)], i % 2 == 1
        picked.append(
            next(
                s
                for s in scenarios
                if s.condition == klass
                and s.kind == kind
                and (klass == "healthy" or (s.onset_s is not None) == mid)
            )
        )
    flights: dict[str, list[Flight]] = {}
    for batch in scenario_batches(picked):
        for f in scenario_flights(batch):
            flights.setdefault(f.klass, []).append(f)
    return flights


@functools.cache
def _traced(name: str) -> tuple[Flight, Trace, Trace, Trace]:
    """A flight by name (the benchmark's, the live streams', the demo's) and its traces: the
    oracle's, the engine's one input at a time and Pipeline.run's."""
    for f in _all_flights():
        if f.name == name:
            return (f, *traces(f, _predictor(), for_motors(_shipped(), f.n_motors)))
    raise KeyError(name)


def _checked(name: str) -> tuple[Flight, Trace, Trace, Trace]:
    """:func:`_traced`, the engine's two traces asserted equal to the oracle's."""
    flight, oracle, step, at_once = _traced(name)
    cal = for_motors(_shipped(), flight.n_motors)
    for path, got in (("one at a time", step), ("Pipeline.run", at_once)):
        c = compare(oracle, got, _names(cal), Limits.of(cal))
        assert c.mismatches == 0, f"{flight.name}, {path}:\n{_report(c)}"
    return flight, oracle, step, at_once


@functools.cache
def _live() -> tuple[Flight, ...]:
    return tuple(live_flights())


@functools.cache
def _demo() -> Flight:
    return demo_flight("prop_loss", end_s=26.0)


def _all_flights() -> list[Flight]:
    return [*(f for fs in _benchmark().values() for f in fs), *_live(), _demo()]


@pytest.mark.parametrize("klass", BENCHMARK_CLASSES)
def test_the_benchmarks_scenarios_decide_alike(klass: str) -> None:
    flights = _benchmark()[klass]
    assert {f.name.rsplit("/", 1)[1] for f in flights} == {"sample", "live"}
    for f in flights:
        _checked(f.name)


def test_the_benchmarks_faults_are_found() -> None:
    # the flights above exercise the deciding paths: most faulty runs confirm their fault
    faults = 0
    for klass, flights in _benchmark().items():
        for f in flights:
            _, oracle, _, _ = _traced(f.name)
            faults += klass != "healthy" and "fault" in oracle.states
            assert klass != "healthy" or "fault" not in oracle.states
    assert faults >= 10


@pytest.mark.parametrize("name", LIVE)
def test_live_streams_decide_alike(name: str) -> None:
    flight = next(f for f in _live() if f.name == f"live_{name}")
    _checked(flight.name)


# what each live stream must show the detectors (else it tests less than its name says)
LIVE_SHOWS: dict[str, set[str]] = {
    "setpoints_stop": {"command_lost", "not_monitoring"},
    "clock_step": {"time_step"},
    "silent_motor": {"telemetry_lost"},
    "conflicting_sources": {"sensor_invalid"},
    "node_changed": {"node_changed"},
    "error_counts": {"sensor_invalid"},
    "bad_values": {"sensor_invalid", "command_lost"},
    "slow_motors": {"rate_too_low", "rate_mismatch"},
    "common_cause": {"common_cause", "fault"},
    "envelope": {"out_of_envelope", "envelope_asymmetry"},
}


@pytest.mark.parametrize("name", sorted(LIVE_SHOWS))
def test_live_streams_show_what_they_are_for(name: str) -> None:
    # the oracle's own events (whatever the engine makes of them)
    flight = next(f for f in _live() if f.name == f"live_{name}")
    oracle = feed(OraclePipeline(_predictor(), _shipped()), flight.inputs, len(_names(_shipped())))
    kinds = {e.kind for e in oracle.events}
    assert LIVE_SHOWS[name] <= kinds, kinds


def test_late_and_overtaken_setpoints_are_what_they_say() -> None:
    by = {f.name: f for f in _live()}
    n = len(_names(_shipped()))
    late = feed(OraclePipeline(_predictor(), _shipped()), by["live_late_setpoints"].inputs, n)
    assert late.counters["late_setpoints"] > 100
    plain = feed(OraclePipeline(_predictor(), _shipped()), by["live_esc_clock"].inputs, n)
    over = feed(OraclePipeline(_predictor(), _shipped()), by["live_overtaken"].inputs, n)
    # overtaken readings find their own set-point among the older ones: the same decisions
    assert compare(plain, over, _names(_shipped()), Limits.of(_shipped())).mismatches == 0


def test_a_demo_flight_decides_alike() -> None:
    flight, oracle, _, _ = _checked(_demo().name)
    assert any(isinstance(x, Command) for x in flight.inputs)
    assert any(isinstance(x, Tick) for x in flight.inputs)
    assert "fault" in oracle.states


@pytest.mark.parametrize("name", ["esc_clock", "common_cause", "envelope", "bad_values"])
def test_an_odd_config_decides_alike(name: str) -> None:
    flight = next(f for f in _live() if f.name == f"live_{name}")
    oracle, _, _ = _assert_parity(flight, _odd())
    assert {"warning"} <= {e.kind for e in oracle.events}


def _sample(k: int, ec: int | None, dt: float = 0.01) -> Reading:
    return Reading(MotorSample(k * dt, 0, 0.5, 6000.0, 16.0, 5.0, 20.0), ec)


EDGES: dict[str, tuple[Input, ...]] = {
    # a reading's error counter beyond int64 (a Python int): the engine's binding judges the
    # reading without it, the oracle counts the jump
    "error_count_beyond_int64": (_sample(0, 0), _sample(1, 2**63)),
    # two counters within int64 whose difference is not: the engine's int64 subtraction wraps
    "error_jump_beyond_int64": (_sample(0, -(2**63)), _sample(1, 1)),
    # more readings within error_window_s than the engine's error history holds (464 with
    # the shipped model: a 1 kHz stream): its oldest entries go early, the oracle keeps all
    "faster_than_the_error_history": tuple(
        _sample(k, 0 if k == 0 else 5 if k == 464 else 3, 0.001) for k in range(465)
    ),
    # a node id beyond int32 (DroneCAN's are 7 bits): the engine reports node -1
    "node_beyond_int32": (
        Reading(
            EscReading(
                0.0, 0, 5000.0, 16.0, 3.0, 20.0, 0, 0, node=2**31, source_check="node_changed"
            )
        ),
    ),
    # these decide alike: more set-points overtaking a reading than are kept, duplicate stamps
    "setpoints_beyond_the_history": (
        *(Command(Setpoint(0.01 * k, 0, 0.5), timeouts=False) for k in range(1, 20)),
        Reading(EscReading(0.005, 0, 5000.0, 16.0, 3.0, 20.0, 0, 0)),
    ),
    "duplicate_stamps": tuple(_sample(0, k) for k in range(12)),
}


@pytest.mark.parametrize("name", list(EDGES))
def test_edge_inputs_decide_alike(name: str) -> None:
    # one motor: no other falls silent meanwhile
    _assert_parity(Flight(name, "edge", 1, EDGES[name]), _shipped())


def test_telemetry_lost_carries_the_silence_and_the_timeout() -> None:
    # the smallest stream with the event: no reading at all for 0.2 s
    for p in (OraclePipeline(_predictor(), _shipped()), Pipeline(_predictor(), _shipped())):
        assert p.tick(0.0) == ()
        (e, *_) = p.tick(0.2)
        assert (e.kind, e.motor) == ("telemetry_lost", 0)
        assert (e.value, e.threshold) == (0.2, 0.1), f"{type(p).__name__}: {e}"


# -- (d) one input at a time against Pipeline.run -------------------------------------------------


def _assert_same(a: Trace, b: Trace, what: str) -> None:
    c = compare(a, b, _names(_shipped()), Limits.of(_shipped()))
    assert c.mismatches == 0, f"{what}:\n{_report(c)}"
    assert c.ties == 0, f"{what}: {c.tie_details}"


def test_one_at_a_time_equals_run_at_once() -> None:
    # the engine's own two paths: the assessment records against the Assessment objects, the
    # events against the events (whatever the oracle says)
    names = [f.name for f in _all_flights()]
    for name in names:
        _, _, step, at_once = _traced(name)
        _assert_same(step, at_once, name)
        assert len(step.ints) > 0


@pytest.mark.parametrize("name", ["live_clock_step", "live_bad_values", "live_common_cause"])
def test_run_in_chunks_equals_run_at_once(name: str) -> None:
    flight, _, _, at_once = _traced(name)
    n = len(flight.inputs)
    rng = np.random.default_rng(len(name))
    for _ in range(3):
        # random cuts, an empty chunk and a one-input chunk among them
        sizes = [0, 1, *rng.integers(1, n // 4, 12).tolist()]
        rng.shuffle(sizes)
        chunked = run(Pipeline(_predictor(), _shipped()), flight.inputs, sizes)
        _assert_same(at_once, chunked, f"{name} in chunks {sizes}")


def test_chunks_can_differ_from_one_run() -> None:
    # the chunked comparison sees a chunk fed twice (else the test above proves nothing)
    flight, _, _, at_once = _traced("live_common_cause")
    twice = (*flight.inputs[:500], *flight.inputs)
    chunked = run(Pipeline(_predictor(), _shipped()), twice, [500])
    c = compare(at_once, chunked, _names(_shipped()), Limits.of(_shipped()))
    assert c.mismatches > 0


# -- (e) random streams -------------------------------------------------------------------------

SPECIAL = (math.nan, math.inf, -math.inf, -500.0, 0.0, -0.0, 1e12, -1e-300)
STEPS = (0.0025,) * 12 + (0.0, 0.01, 0.03, -0.001, -0.3, -5.0, 0.12, 0.5, 3.0)
"""How the stamps move from one input to the next: mostly a reading of one of four motors at
100 Hz, and duplicates, small and big reversals (beyond clock_step_s), gaps and big steps."""
ERROR_STEPS = (0,) * 12 + (1, 3, 7, -2, 2**31, -(2**40), 2**62, -(2**62))


@st.composite
def random_inputs(draw: st.DrawFn) -> list[Input]:
    """Up to 250 inputs of every kind, on motors 0..3, their values mostly a spinning motor's
    (so that the detectors get to decide) and any of them now and then NaN, infinite,
    negative or absurd; error counters that jump, wrap, go negative and reach beyond int64;
    every source check; set-point ages fresh, stale, NaN and negative."""
    n = draw(st.integers(0, 250))
    t = draw(st.sampled_from((0.0, 100.0, -5.0, 1e9)))
    counts = [0, 0, 0, 0]
    out: list[Input] = []
    odd = st.integers(0, 30)

    def value(typical: float) -> float:
        return typical if draw(odd) else draw(st.sampled_from(SPECIAL))

    for _ in range(n):
        t += draw(st.sampled_from(STEPS))
        stamp = t if draw(odd) else draw(st.sampled_from((math.nan, math.inf, -math.inf)))
        kind = draw(
            st.sampled_from(("esc",) * 5 + ("sample",) * 2 + ("sp",) * 4 + ("else", "tick"))
        )
        m = draw(st.integers(0, 3))
        if kind == "tick":
            out.append(Tick(stamp))
            continue
        u = value(draw(st.sampled_from((0.0, 0.05, 0.15, 0.3, 0.45, 0.6, 0.75, 0.95))))
        if kind in ("sp", "else"):
            out.append(Command(Setpoint(stamp, m, u), kind == "sp"))
            continue
        jitter = draw(st.floats(-0.03, 0.03))
        rpm = value(max(u, 0.0) * 11_000.0 * (1.0 + jitter) if math.isfinite(u) else 5_000.0)
        volts, amps, temp = value(16.0 + jitter), value(20.0 * u * u + jitter), value(20.0)
        counts[m] += draw(st.sampled_from(ERROR_STEPS))
        if kind == "esc":
            check = draw(st.sampled_from(("",) * 8 + ("conflicting_sources", "node_changed", "x")))
            node = draw(st.sampled_from((-1, 20 + m, 40, 127)))
            esc = EscReading(
                stamp, m, rpm, volts, amps, temp, counts[m], 0, node=node, source_check=check
            )
            out.append(Reading(esc))
        else:
            age = draw(st.sampled_from((0.0, 0.0, 0.0, 0.004, 0.06, -0.01, math.nan, math.inf)))
            ec = counts[m] if draw(st.booleans()) else None
            out.append(Reading(MotorSample(stamp, m, u, rpm, volts, amps, temp, age), ec))
    return out


def _fuzz(inputs: list[Input], cal: Calibration) -> None:
    flight = Flight("random", "fuzz", 4, tuple(inputs))
    oracle, step, at_once = traces(flight, _predictor(), cal)
    for path, got in (("one at a time", step), ("Pipeline.run", at_once)):
        c = compare(oracle, got, _names(cal), Limits.of(cal))
        assert c.mismatches == 0, f"{path}:\n{_report(c)}"


# no shrinking: a failing stream is described by its first differences, and shrinking one of
# these takes hypothesis its five minutes (EDGES holds the minimal streams found so far)
FUZZ = settings(
    max_examples=200, deadline=None, phases=(Phase.explicit, Phase.reuse, Phase.generate)
)


@FUZZ
@given(random_inputs())
def test_random_streams_decide_alike(inputs: list[Input]) -> None:
    _fuzz(inputs, _shipped())


@FUZZ
@given(random_inputs())
def test_random_streams_decide_alike_on_short_windows(inputs: list[Input]) -> None:
    # the odd config decides within a few readings: confirmations, faults, common causes
    _fuzz(inputs, _odd())


# -- (f) what the engine refuses ----------------------------------------------------------------


def _some_inputs() -> list[Input]:
    flight = next(f for f in _live() if f.name == "live_esc_clock")
    return list(flight.inputs[:1200])


def _state(p: Pipeline) -> tuple[object, ...]:
    return (p.states(), p.reasons(), p.reading_periods(), p.counters)


@pytest.mark.parametrize(("field", "value"), [("motor", 4), ("motor", -1), ("kind", 9)])
def test_run_refuses_a_bad_record_and_takes_nothing(field: str, value: int) -> None:
    inputs = _some_inputs()
    recs = records(inputs)
    p = Pipeline(_predictor(), _shipped())
    p.run(recs[:600])
    before = _state(p)
    bad = recs[600:].copy()
    k = int(np.flatnonzero(bad["kind"] == 0)[37])  # a reading, well inside
    bad[field][k] = value
    with pytest.raises(InputError, match=rf"inputs\[{k}\]\.{field} is {value}"):
        p.run(bad)
    assert _state(p) == before
    # nothing of it was taken, not even the records before the bad one: the rest decides as
    # on a pipeline that never saw the refused call
    rest = p.run(recs[600:])
    fresh = Pipeline(_predictor(), _shipped())
    fresh.run(recs[:600])
    again = fresh.run(recs[600:])
    assert rest.assessments.tobytes() == again.assessments.tobytes()
    assert len(rest.events) == len(again.events)
    assert all(same_event(a, b) for a, b in zip(rest.events, again.events, strict=True))


def test_a_ticks_motor_is_not_a_motor() -> None:
    recs = records([Tick(0.0), Tick(0.01)])
    recs["motor"] = 99
    assert len(Pipeline(_predictor(), _shipped()).run(recs).assessments) == 0


def _reordered() -> np.dtype[np.void]:
    """INPUT_DTYPE's fields in another order (another layout)."""
    fields = INPUT_DTYPE.fields
    assert fields is not None
    return np.dtype([(n, fields[n][0]) for n in reversed(list(fields))])


@pytest.mark.parametrize(
    "bad",
    [np.zeros(3, np.float64), np.zeros(3, _reordered()), np.zeros(3, ASSESSMENT_DTYPE)],
    ids=["floats", "reordered", "assessments"],
)
def test_run_refuses_another_dtype(bad: NDArray[Any]) -> None:
    p = Pipeline(_predictor(), _shipped())
    with pytest.raises(InputError, match="INPUT_DTYPE"):
        p.run(bad)
    assert p.states() == ["starting"] * 4


def test_push_refuses_a_motor_outside_the_vehicle_and_counts_it() -> None:
    esc = EscReading(0.0, 99, 5000.0, 16.0, 3.0, 20.0, 0, 0)
    sample = MotorSample(0.0, 99, 0.4, 5000.0, 16.0, 3.0, 20.0)
    for p in (Pipeline(_predictor(), _shipped()), OraclePipeline(_predictor(), _shipped())):
        with pytest.raises(InputError, match="motor 99"):
            p.push(esc)
        with pytest.raises(InputError, match="motor 99"):
            p.push(sample, error_count=3)
        with pytest.raises(InputError, match="motor 99"):
            p.push_setpoint(Setpoint(0.0, 99, 0.5))
        assert p.rejected == 3
        assert p.states() == ["starting"] * 4
        assert p.reading_periods()[0] != p.reading_periods()[0]  # NaN: nothing was taken


# -- the comparison itself ----------------------------------------------------------------------

TAU = 0.5


def _trace(states: Sequence[str], stat: Sequence[float], events: Sequence[Sequence[str]]) -> Trace:
    """One motor's readings 10 ms apart: the states, one channel's statistic (threshold
    TAU) and the kinds of the events each reading entered."""
    n = len(states)
    floats = np.zeros((n, len(COLUMNS) + 1))
    floats[:, 0] = np.arange(n) * 0.01
    floats[:, -1] = stat
    evs = [Event(k * 0.01, 0, kind, "ch", stat[k], TAU) for k in range(n) for kind in events[k]]
    ints = np.array(
        [(0, STATES.index(s), 0, len(events[k])) for k, s in enumerate(states)], np.int64
    )
    return Trace(floats, ints, evs, [0] * (n + 1), [states[-1]], [""], [None], [0.01], {})


LIMITS = Limits((TAU,), 1000.0, 3)
REF = (
    ["ok", "ok", "warning", "warning", "fault", "fault"],
    [0.1, 0.2, TAU, 0.7, 0.8, 0.8],
    [(), (), ("warning",), (), ("fault",), ()],
)


def test_equal_traces_compare_equal() -> None:
    c = compare(_trace(*REF), _trace(*REF), ["ch"], LIMITS)
    assert (c.mismatches, c.ties, c.readings) == (0, 0, 6)


@pytest.mark.parametrize(
    ("column", "value"),
    [(-1, np.nextafter(0.7, 1.0)), (-1, math.nan), (0, -0.0), (1, 1e-300)],
    ids=["one ulp", "nan", "negative zero", "throttle"],
)
def test_a_float_off_by_a_bit_is_a_mismatch(column: int, value: float) -> None:
    ref, got = _trace(*REF), _trace(*REF)
    got.floats[3 if column == -1 else 0, column] = value
    c = compare(ref, got, ["ch"], LIMITS)
    assert (c.mismatches, c.ties) == (1, 0)


def test_any_nan_equals_any_nan() -> None:
    ref, got = _trace(*REF), _trace(*REF)
    ref.floats[:, 1] = math.nan
    got.floats[:, 1] = -np.float64(np.nan)  # another payload (the sign bit)
    assert compare(ref, got, ["ch"], LIMITS).mismatches == 0


def test_an_event_off_by_a_value_is_a_mismatch() -> None:
    ref, got = _trace(*REF), _trace(*REF)
    got.events[1] = replace(got.events[1], value=0.81)
    assert compare(ref, got, ["ch"], LIMITS).mismatches == 1


def test_a_shift_at_the_threshold_is_a_tie() -> None:
    # the statistic is the threshold at reading 2: one decides warning there, the other one
    # reading later, and the fault one reading later too
    late = (
        ["ok", "ok", "ok", "warning", "warning", "fault"],
        REF[1],
        [(), (), (), ("warning",), (), ("fault",)],
    )
    c = compare(_trace(*REF), _trace(*late), ["ch"], LIMITS)
    assert (c.mismatches, c.ties) == (0, 4), c
    c = compare(_trace(*late), _trace(*REF), ["ch"], LIMITS)
    assert (c.mismatches, c.ties) == (0, 4), c


def test_a_shift_away_from_the_threshold_is_a_mismatch() -> None:
    far = [0.1, 0.2, 0.6, 0.7, 0.8, 0.8]
    late = (
        ["ok", "ok", "ok", "warning", "warning", "fault"],
        far,
        [(), (), (), ("warning",), (), ("fault",)],
    )
    c = compare(_trace(REF[0], far, REF[2]), _trace(*late), ["ch"], LIMITS)
    assert (c.mismatches, c.ties) == (4, 0)


def test_a_shift_of_two_readings_is_a_mismatch() -> None:
    later = (
        ["ok", "ok", "ok", "ok", "warning", "warning"],
        REF[1],
        [(), (), (), (), ("warning",), ()],
    )
    c = compare(_trace(*REF), _trace(*later), ["ch"], LIMITS)
    assert c.mismatches > 0


# -- the command --------------------------------------------------------------------------------


def test_the_command_runs_and_reports(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion import cli  # noqa: PLC0415
    from companion.analysis import parity_report  # noqa: PLC0415

    monkeypatch.setattr(parity_report, "LIVE", ("esc_clock", "common_cause"))
    out = tmp_path / "parity.json"
    argv = ["evaluate", "parity", "--classes", "live", "--jobs", "1", "--json", str(out)]
    assert cli.main(argv) == 0
    text, err = capsys.readouterr()
    assert "| live | 2 |" in text
    assert "the engine equals the oracle" in text
    assert "parity" in err  # the progress line
    report = json.loads(out.read_text())
    assert report["classes"]["live"]["flights"] == 2
    assert report["classes"]["live"]["readings"] > 10_000
    assert [f["name"] for f in report["flights"]] == ["live_esc_clock", "live_common_cause"]
    assert report["jobs"] == [{"kind": "live", "names": ["esc_clock", "common_cause"]}]

    # a mismatch anywhere: exit 1, the flight and the difference named
    def planted(flight: Flight, *args: Any) -> FlightResult:
        result = check_flight(flight, *args)
        result.run.mismatch(Difference(7, "planted", "1", "2"))
        return result

    monkeypatch.setattr(parity_report, "check_flight", planted)
    assert cli.main([*argv[:-2], "--quiet"]) == 1
    text, err = capsys.readouterr()
    assert "live_common_cause, run: 1 mismatches" in text
    assert "reading 7: planted: 1 against 2" in text
    assert err == ""


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--seeds", "0"], "--seeds must be at least 1"),
        (["--classes", "D2,nope"], "unknown ['nope']"),
        (["--duration", "0.5"], "--duration must be 1..3600 s"),
        (["--jobs", "0"], "--jobs must be at least 1"),
    ],
)
def test_the_command_refuses_bad_options(
    option: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion import cli  # noqa: PLC0415

    assert cli.main(["evaluate", "parity", *option]) == 1
    assert message in capsys.readouterr().err


def test_the_plan_has_every_class_and_both_seed_ranges() -> None:
    from companion.analysis.parity_report import CLASSES, plan_jobs  # noqa: PLC0415

    jobs = plan_jobs(1)
    scenarios = [s for j in jobs for s in j.scenarios]
    assert {s.condition for s in scenarios} == set(BENCHMARK_CLASSES)
    faults = [s for s in scenarios if s.condition != "healthy"]
    # per condition: 3 kinds x 2 onsets x 2 seed ranges, closed loop as the benchmark flies
    assert len(faults) == 9 * 3 * 2 * 2
    assert {s.seed // 1_000_000 for s in faults} == {4, 8}
    assert {s.loop for s in faults if s.kind == "flight"} == {"closed"}
    assert {j.kind for j in jobs} == {"scenarios", "demo", "live"}
    assert {"demo", "live"} <= set(CLASSES)
    assert len([s for j in plan_jobs(2, ("D2",)) for s in j.scenarios]) == 2 * 3 * 2 * 2
