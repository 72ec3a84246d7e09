"""The detection core: residuals, the batch detector, the calibration maths and the pipeline,
which must decide exactly what the batch detector decides."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.analysis.scenarios import MotorRun, Scenario, simulate_batch
from companion.detect.arrays import MotorArrays
from companion.detect.assessment import Event
from companion.detect.batch import (
    STATE_CODE,
    MotorStats,
    decide,
    motor_stats,
    predictions,
    remove_common_mode,
    run_lengths,
)
from companion.detect.calibration import (
    OBSERVED_CAP_RATIO,
    Calibration,
    CalibrationData,
    CalibrationError,
    ChannelCalibration,
    fit_gev,
    gev_quantile,
    load_calibration,
    model_fingerprint,
)
from companion.detect.config import Channel, DetectorConfig
from companion.detect.flights import run_vehicle
from companion.detect.load import LoadModel
from companion.detect.residuals import errors, signed_errors
from companion.detect.stream import Pipeline
from companion.errors import ConfigError, InputError
from companion.kinds import STATES
from companion.model.default import default_model_path
from companion.model.predictor import Predictor
from companion.telemetry import EscReading, MotorSample, Setpoint


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return Predictor.from_file(default_model_path())


def _calibration(
    predictor: Predictor, taus: tuple[float, ...], bias: tuple[float, ...] = ()
) -> Calibration:
    cfg = DetectorConfig()
    bias = bias or (0.0,) * len(cfg.channels)
    chans = tuple(
        ChannelCalibration(c.name, b, tau, 0.0, 1.0, 0.0, 100, tau, 1e-7)
        for c, b, tau in zip(cfg.channels, bias, taus, strict=True)
    )
    return Calibration(model_fingerprint(predictor.model), cfg, chans)


def _batch_stats(
    predictor: Predictor, arrays: list[MotorArrays], cfg: DetectorConfig
) -> list[MotorStats]:
    """The batch detector's statistics of one vehicle's motors, common mode removed."""
    preds = predictions(predictor, arrays, cfg)
    per_motor = [
        motor_stats(a, p1, pf, predictor.model.envelope, cfg)
        for a, (p1, pf) in zip(arrays, preds, strict=True)
    ]
    return remove_common_mode([a.t for a in arrays], per_motor, cfg.channels)


@pytest.fixture(scope="module")
def runs() -> list[MotorRun]:
    scenarios = [
        Scenario("flight", "healthy", 3, 40.0),
        Scenario("flight", "D2", 4, 40.0, onset_s=20.0, faulty_motor=1),
        Scenario("flight", "prop_loss", 5, 40.0, onset_s=25.0, faulty_motor=2),
        Scenario("flight", "motor_stop", 6, 40.0, onset_s=22.0, faulty_motor=3),
    ]
    return simulate_batch(scenarios, seed=11)


def _corrupt(a: MotorArrays, seed: int) -> MotorArrays:
    """NaN readings, an impossible voltage, an error-counter burst, a 0.3 s gap and a stretch
    of voltage below the envelope: every reason the detector must not decide."""
    rng = np.random.default_rng(seed)
    meas = a.measured.copy()
    ec = (a.error_count if a.error_count is not None else np.zeros(len(a), np.int64)).copy()
    meas[rng.integers(500, len(a) - 500, 3), rng.integers(0, 4, 3)] = np.nan
    meas[1200, 1] = 0.0
    ec[1500:] += 6
    meas[1000:1100, 1] = 12.0  # a sagging pack, below the envelope
    keep = np.ones(len(a), bool)
    keep[1800:1830] = False
    return MotorArrays(a.t[keep], a.throttle[keep], meas[keep], ec[keep])


def _pipeline_states(
    pipeline: Pipeline, arrays: list[MotorArrays]
) -> tuple[list[list[int]], list[list[tuple[float, ...]]]]:
    """Push every motor's samples in time order, as the app would, and keep each motor's
    states and statistics."""
    order = sorted((float(a.t[i]), m, i) for m, a in enumerate(arrays) for i in range(len(a)))
    codes: list[list[int]] = [[] for _ in arrays]
    stats: list[list[tuple[float, ...]]] = [[] for _ in arrays]
    for t, m, i in order:
        a = arrays[m]
        s = MotorSample(t, m, float(a.throttle[i]), *map(float, a.measured[i]))
        ec = None if a.error_count is None else int(a.error_count[i])
        out = pipeline.push(s, error_count=ec)
        codes[m].append(STATE_CODE[out.state])
        stats[m].append(out.stats)
    return codes, stats


def test_residuals_known_values() -> None:
    e = errors([[1000, 16, 5, 30]], [[1100, 16, 4, 31]], [0.5])[0]
    assert e[0] == pytest.approx(0.1)
    assert e[1] == pytest.approx(0.2)
    assert e[2] == pytest.approx(1 / 303.15)
    # a braking motor: the predicted power is negative; its magnitude is the denominator
    s = signed_errors([[3000, 16, -2.5, 30]], [[3000, 16, -2.0, 30]], [0.3])[0]
    assert s[1] == pytest.approx(8.0 / 40.0)
    # floors: 100 rpm predicted counts as 300, 0.5 W as 2 W
    s = signed_errors([[100, 1, 0.5, 30]], [[160, 1, 1.5, 30]], [0.3])[0]
    assert s[0] == pytest.approx(0.2)
    assert s[1] == pytest.approx(0.5)
    # below idle: undefined
    assert np.isnan(errors([[1000, 16, 5, 30]], [[0, 16, 0, 30]], [0.05])).all()
    with pytest.raises(ValueError, match="must agree"):
        errors(np.zeros((2, 4)), np.zeros((3, 4)), np.zeros(2))


def test_run_lengths() -> None:
    x = np.array([0, 1, 1, 0, 1, 1, 1], bool)
    assert run_lengths(x).tolist() == [0, 1, 2, 0, 1, 2, 3]


def test_pipeline_decides_exactly_what_batch_decides(
    predictor: Predictor, runs: list[MotorRun]
) -> None:
    cal = _calibration(
        predictor,
        # the back-EMF threshold low (0.003: a lost blade's ripple reaches it) and the thermal
        # one (0.05 K) so that both detectors count and confirm them here
        (0.15, 0.03, 0.15, 0.12, 0.04, 0.3, 0.2, 0.08, 0.003, 0.05),
        (0.002, -0.001, 0.0, 0.0, 0.0, 0.0, 0.0, 0.001, 0.0005, 0.001),
    )
    cfg = cal.config
    by_vehicle: dict[str, list[MotorRun]] = {}
    for r in runs:
        by_vehicle.setdefault(r.scenario.name, []).append(r)
    seen_states: set[int] = set()
    faults = 0
    for k, (name, motors) in enumerate(by_vehicle.items()):
        arrays = [_corrupt(r.arrays, k * 10 + r.motor) for r in motors]
        pipeline = Pipeline(predictor, cal)
        per_motor = _batch_stats(predictor, arrays, cfg)
        codes, stats = _pipeline_states(pipeline, arrays)
        # the whole vehicle at once through the engine (calibration's and the evaluations'
        # path): exactly the one-at-a-time decisions and statistics
        traces = run_vehicle(Pipeline(predictor, cal), arrays)
        for tr, c_m, s_m in zip(traces, codes, stats, strict=True):
            assert tr.state.tolist() == c_m
            np.testing.assert_array_equal(tr.stats, np.array(s_m).T)
        for r, st, c_m, s_m in zip(motors, per_motor, codes, stats, strict=True):
            d = decide(st, cfg.channels, cal.bias, cal.thresholds, cfg.confirm_samples)
            first_diff = next(
                (i for i, (x, y) in enumerate(zip(c_m, d.state, strict=True)) if x != y), None
            )
            assert first_diff is None, (
                f"{name} motor {r.motor}: sample {first_diff} pipeline "
                f"{STATES[c_m[first_diff]]}, batch {STATES[d.state[first_diff]]}"
            )
            got = np.array(s_m).T
            np.testing.assert_allclose(got, d.stats, rtol=1e-9, atol=1e-12, equal_nan=True)
            # the same diagnosis from the same statistics
            found = pipeline.diagnoses()[r.motor]
            assert (found is None) == (not d.fault)
            if found is not None:
                assert (found.kind, found.basis) == (d.diagnosis.kind, d.diagnosis.basis)
                loss = d.diagnosis.thrust_loss_pct
                assert found.thrust_loss_pct == pytest.approx(loss, nan_ok=True)
            tr = traces[r.motor]
            assert (tr.fault_index, tr.fault_channel) == (d.fault_index, d.fault_channel)
            assert tr.diagnosis == pipeline.diagnoses()[r.motor] or not d.fault
            seen_states |= set(c_m)
            faults += d.fault
    # the scenarios exercise every state a sample can have, and both verdicts
    for state in ("starting", "ok", "warning", "fault", "sensor_invalid", "out_of_envelope"):
        assert STATE_CODE[state] in seen_states, state
    assert 0 < faults < len(runs)


def test_telemetry_loss_setpoints_and_bad_input(predictor: Predictor) -> None:
    cal = _calibration(predictor, (0.5,) * len(DetectorConfig().channels))
    p = Pipeline(predictor, cal)
    # an ESC reading before any set-point cannot be assessed
    out = p.push(EscReading(0.0, 0, 5000.0, 16.2, 4.0, 25.0, 0, 50))
    assert out.state == "command_lost"
    assert out.setpoint_age == math.inf
    assert math.isnan(out.throttle)
    p.push_setpoint(Setpoint(0.005, 0, 0.45))
    p.push_setpoint(Setpoint(0.012, 0, 0.47))  # newer than the next reading: not its own
    out = p.push(EscReading(0.01, 0, 5000.0, 16.2, 4.0, 25.0, 0, 50))
    assert out.throttle == 0.45
    assert out.state == "starting"
    # motors 1-3 never report: each is lost once the timeout has passed, with one event
    events: list[Event] = []
    for k in range(2, 21):
        events += p.push_setpoint(Setpoint(k * 0.01 - 0.002, 0, 0.45))
        events += p.push(EscReading(k * 0.01, 0, 5000.0, 16.2, 4.0, 25.0, 0, 50)).events
    assert sorted(e.motor for e in events) == [1, 2, 3]
    assert {e.kind for e in events} == {"telemetry_lost"}
    assert all(e.t == pytest.approx(0.108) for e in events)  # noticed at a set-point
    assert p.tick(0.3) == ()  # reported once, not on every tick
    assert p.states()[1:] == ["telemetry_lost"] * 3
    # motor 0 falls silent too: the app's tick notices it without a reading of its own
    (lost,) = p.tick(0.35)
    assert (lost.motor, lost.kind) == (0, "telemetry_lost")
    with pytest.raises(InputError, match="motor 7"):
        p.push(MotorSample(0.3, 7, 0.5, 5000.0, 16.0, 4.0, 25.0))
    assert p.rejected == 1


def test_out_of_envelope_abstains_even_when_the_errors_are_huge(predictor: Predictor) -> None:
    cal = _calibration(predictor, (1e-6,) * len(DetectorConfig().channels))  # anything: a fault
    p = Pipeline(predictor, cal)
    lo, _ = predictor.model.envelope["voltage"]
    states = set()
    for i in range(300):
        out = p.push(MotorSample(i * 0.01, 0, 0.5, 6000.0, lo - 1.5, 1.0, 25.0))
        states.add(out.state)
    assert states == {"out_of_envelope"}


def test_calibration_mismatch_and_file_errors(predictor: Predictor, tmp_path: Path) -> None:
    cal = _calibration(predictor, (0.1, 0.02, 0.1, 0.08, 0.03, 0.3, 0.2, 0.08, 0.04, 0.4))
    path = cal.save(tmp_path / "m.calibration.json")
    again = load_calibration(path)
    assert again.thresholds == cal.thresholds
    assert again.config == cal.config
    other = replace(cal, model_sha256="0" * 64)
    with pytest.raises(CalibrationError, match="recalibrate"):
        Pipeline(predictor, other)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "bad.json")
    (tmp_path / "fmt.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(CalibrationError, match="not a companion-calibration/1"):
        load_calibration(tmp_path / "fmt.json")
    d = cal.to_json()
    d["channels"][0]["threshold"] = -1.0
    (tmp_path / "neg.json").write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="threshold"):
        load_calibration(tmp_path / "neg.json")
    with pytest.raises(CalibrationError, match="no such"):
        load_calibration(tmp_path / "missing.json")
    with pytest.raises(ConfigError, match="confirm_samples"):
        DetectorConfig(confirm_samples=0)


def test_gev_fit_recovers_a_known_tail() -> None:
    rng = np.random.default_rng(0)
    # Gumbel(loc 1, scale 0.2): its 1e-4 exceedance quantile is known in closed form
    x = 1.0 - 0.2 * np.log(-np.log(rng.random(20_000)))
    k, alpha, xi = fit_gev(x)
    truth = 1.0 - 0.2 * math.log(-math.log1p(-1e-4))
    assert gev_quantile(k, alpha, xi, 1e-4) == pytest.approx(truth, rel=0.05)
    # a heavy (Frechet-like) tail is kept heavy: the quantile is above the Gumbel one
    heavy = rng.pareto(4.0, 20_000) + 1.0
    k, alpha, xi = fit_gev(heavy)
    assert k < 0
    assert gev_quantile(k, alpha, xi, 1e-4) > np.quantile(heavy, 1 - 1e-4) * 0.5


def test_calibration_needs_enough_data(predictor: Predictor, runs: list[MotorRun]) -> None:
    cfg = DetectorConfig()
    data = CalibrationData(cfg)
    r = runs[0]
    ((p1, pf),) = predictions(predictor, [r.arrays], cfg)
    data.add(r.arrays, motor_stats(r.arrays, p1, pf, predictor.model.envelope, cfg))
    with pytest.raises(CalibrationError, match="need at least 100"):
        data.fit(predictor.model)


def test_a_motor_stopped_beyond_the_envelope_is_a_stall_fault(predictor: Predictor) -> None:
    """Closed loop, the controller drives a stopped motor to full throttle within 0.1 s, above
    the model's envelope, where every channel abstains: the stall rule still confirms it, and
    the pipeline and the batch detector agree on the sample."""
    (sc,) = [Scenario("flight", "motor_stop", 21, 40.0, 20.0, 1.0, 2, loop="closed")]
    runs = simulate_batch([sc], seed=sc.seed)
    cal = _calibration(predictor, (10.0,) * len(DetectorConfig().channels))  # channels mute
    cfg = cal.config
    arrays = [r.arrays for r in runs]
    per_motor = _batch_stats(predictor, arrays, cfg)
    codes, _ = _pipeline_states(Pipeline(predictor, cal), arrays)
    a = arrays[2]
    d = decide(per_motor[2], cfg.channels, cal.bias, cal.thresholds, cfg.confirm_samples)
    assert d.fault_channel == "stall"
    delay = a.t[d.fault_index] - 20.0
    assert 0.0 < delay < 0.3
    assert codes[2] == d.state.tolist()
    # the stopped motor was out of the envelope when confirmed: no channel could have judged
    hi = predictor.model.envelope["throttle"][1]
    assert a.throttle[d.fault_index] > hi
    for k in (0, 1, 3):
        dk = decide(per_motor[k], cfg.channels, cal.bias, cal.thresholds, cfg.confirm_samples)
        assert not dk.fault, f"motor {k}"


def test_stall_rule_spares_a_spool_up_and_can_be_switched_off(predictor: Predictor) -> None:
    cal = _calibration(predictor, (10.0,) * len(DetectorConfig().channels))

    def run(cfg: DetectorConfig, rpm_of: Callable[[float], float]) -> list[str]:
        p = Pipeline(predictor, replace(cal, config=cfg))
        out = []
        for i in range(200):
            t = i * 0.01
            for k in range(4):
                out.append(p.push(MotorSample(t, k, 0.5, rpm_of(t), 16.0, 4.0, 25.0)).state)
        return out

    cfg = DetectorConfig()
    # from standstill to 6,000 rpm in 0.4 s: below 1,000 rpm only inside the grace
    assert "fault" not in run(cfg, lambda t: min(6000.0, 15000.0 * t))
    stopped = run(cfg, lambda t: 0.0)
    assert "fault" in stopped
    # first fault after the grace (0.5 s) and 10 readings: sample 59 of each motor
    assert stopped.index("fault") == 4 * (50 + 9)
    assert "fault" not in run(replace(cfg, stall_rpm=0.0), lambda t: 0.0)
    with pytest.raises(ConfigError, match="stall_throttle"):
        replace(cfg, stall_throttle=0.05)
    ev = Event(1.0, 2, "fault", "stall", 0.0, 1000.0)
    assert "stopped" in ev.describe()
    assert "motor 2" in ev.describe()


def _synthetic_stats(raw: np.ndarray, period: float = 0.01) -> tuple[MotorArrays, MotorStats]:
    n = raw.shape[1]
    t = np.arange(n, dtype=np.float64) * np.float64(period)
    ones = np.ones(n, bool)
    zeros = np.zeros(n, bool)
    a = MotorArrays(t, np.full(n, 0.5), np.tile([5000.0, 16.0, 4.0, 25.0], (n, 1)))
    s = MotorStats(
        ones, ones, ones, raw, np.zeros((n, 3)), zeros, ones, ones, zeros, zeros, t, zeros
    )
    return a, s


def test_strata_are_fitted_apart_and_the_largest_threshold_kept(predictor: Predictor) -> None:
    """Two populations of block maxima pooled are no GEV sample (the pooled fit of a calm and
    a busy kind extrapolates a heavy tail neither has); fitted apart, each stratum's own
    quantile, and the largest is the threshold. One stratum: the pooled fit, unchanged."""
    cfg = replace(DetectorConfig(), channels=(DetectorConfig().channels[2],))  # one_step.power.50
    rng = np.random.default_rng(3)
    calm = [np.abs(rng.normal(0.01, 0.002, (1, 30_000))) for _ in range(8)]
    busy = [np.abs(rng.normal(0.05, 0.004, (1, 30_000))) for _ in range(8)]
    both, single, only_busy = CalibrationData(cfg), CalibrationData(cfg), CalibrationData(cfg)
    for x in calm:
        both.add(*_synthetic_stats(x), stratum="flight")
        single.add(*_synthetic_stats(x))
    for x in busy:
        both.add(*_synthetic_stats(x), stratum="random")
        single.add(*_synthetic_stats(x))
        only_busy.add(*_synthetic_stats(x), stratum="random")
    strat = both.fit(predictor.model)
    pooled = single.fit(predictor.model)
    alone = only_busy.fit(predictor.model)
    assert set(strat.data["strata"]["one_step.power.50"]) == {"flight", "random"}
    assert strat.thresholds[0] == pytest.approx(alone.thresholds[0])
    assert "strata" not in pooled.data
    # the pooled mixture's fit is far above what either population reaches
    assert pooled.thresholds[0] > 1.5 * strat.thresholds[0]


def test_a_heavy_fitted_tail_is_capped_at_five_times_the_largest_healthy_value(
    predictor: Predictor,
) -> None:
    cfg = replace(DetectorConfig(), channels=(DetectorConfig().channels[2],))
    rng = np.random.default_rng(5)
    data = CalibrationData(cfg)
    for _ in range(20):  # calm 10 s blocks, and now and then a manoeuvre: a very heavy tail
        x = np.abs(rng.normal(0.01, 0.001, (1, 30_000)))
        for b in np.flatnonzero(rng.random(30) < 0.05):
            x[0, b * 1000 : b * 1000 + 300] += 0.02 * (1.0 + rng.pareto(1.5))
        data.add(*_synthetic_stats(x))
    free = data.fit(predictor.model)
    capped = data.fit(predictor.model, cap_ratio=OBSERVED_CAP_RATIO)
    obs = capped.channels[0].observed_max
    assert free.thresholds[0] > OBSERVED_CAP_RATIO * obs  # the fit alone: beyond the cap
    assert capped.thresholds[0] == pytest.approx(OBSERVED_CAP_RATIO * obs)
    (rec,) = capped.data["strata"]["one_step.power.50"].values()
    assert rec["capped"]
    assert rec["fitted"] == pytest.approx(free.thresholds[0])


def test_a_back_emf_threshold_is_never_below_the_airframes_kv_tolerance(
    predictor: Predictor,
) -> None:
    """Simulated motors are identical, real ones differ in KV by a few per cent: a back-EMF
    channel fitted on quiet data gets the tolerance, not the fit; with a looser tolerance the
    fit itself, and another channel on the same data its fit."""
    emf = Channel("load", "emf", n_filt=50, signed=True, common_mode=True)
    rng = np.random.default_rng(7)
    quiet = [rng.normal(0.0, 0.001, (1, 30_000)) for _ in range(8)]
    for tol, floored in ((0.04, True), (0.0, False)):
        cfg = replace(DetectorConfig(), channels=(emf,), load=LoadModel(kv_tolerance=tol))
        data = CalibrationData(cfg)
        for x in quiet:
            data.add(*_synthetic_stats(x))
        cal = data.fit(predictor.model)
        (ch,) = cal.channels
        assert ch.observed_max < 0.01
        if floored:
            assert ch.threshold == pytest.approx(0.04)
            assert cal.data["floors"]["load.emf.50"]["fitted"] < 0.02
        else:
            assert ch.observed_max < ch.threshold < 0.02
            assert "floors" not in cal.data
    torque = replace(emf, signal="torque")
    data = CalibrationData(replace(DetectorConfig(), channels=(torque,)))
    for x in quiet:
        data.add(*_synthetic_stats(x))
    assert data.fit(predictor.model).thresholds[0] < 0.02


def test_weakened_magnets_are_confirmed_by_the_back_emf_alike_in_both_detectors(
    predictor: Predictor,
) -> None:
    """A motor whose magnets weakened mid-flight (KV up 10 %), the other channels muted: the
    back-EMF channel confirms it at the same reading in the Pipeline and the batch detector,
    within a second, as weakened magnets; no other motor is flagged."""
    (sc,) = [Scenario("flight", "magnet_weakening", 23, 30.0, 15.0, 1.0, 1, loop="closed")]
    runs = simulate_batch([sc], seed=sc.seed)
    names = [c.name for c in DetectorConfig().channels]
    cal = _calibration(predictor, tuple(0.04 if c == "load.emf.50" else 10.0 for c in names))
    cfg = cal.config
    arrays = [r.arrays for r in runs]
    per_motor = _batch_stats(predictor, arrays, cfg)
    pipeline = Pipeline(predictor, cal)
    codes, _ = _pipeline_states(pipeline, arrays)
    for r, st, c_m in zip(runs, per_motor, codes, strict=True):
        d = decide(st, cfg.channels, cal.bias, cal.thresholds, cfg.confirm_samples)
        assert list(c_m) == d.state.tolist()
        assert d.fault == r.faulty, r.motor
        if r.faulty:
            assert d.fault_channel == "load.emf.50"
            assert 0.0 < r.arrays.t[d.fault_index] - 15.0 < 1.0
            assert d.diagnosis.kind == "weakened_magnets"
            found = pipeline.diagnoses()[r.motor]
            assert found is not None
            assert (found.kind, found.basis) == (d.diagnosis.kind, d.diagnosis.basis)


def test_a_hot_esc_is_confirmed_by_the_thermal_channel_alike_in_both_detectors(
    predictor: Predictor,
) -> None:
    """An ESC whose cooling is blocked from take-off (thermal resistance x3), the other channels
    muted: the thermal channel confirms it at the same reading in the Pipeline and the batch
    detector, once the ESC has warmed, as an over-temperature; no other ESC is flagged."""
    sc = Scenario("flight", "hot_esc", 31, 60.0, None, 1.0, 2, loop="closed")
    runs = simulate_batch([sc], seed=sc.seed)
    names = [c.name for c in DetectorConfig().channels]
    cal = _calibration(
        predictor, tuple(0.3 if c == "thermal.temperature.50" else 10.0 for c in names)
    )
    cfg = cal.config
    arrays = [r.arrays for r in runs]
    per_motor = _batch_stats(predictor, arrays, cfg)
    pipeline = Pipeline(predictor, cal)
    codes, _ = _pipeline_states(pipeline, arrays)
    for r, st, c_m in zip(runs, per_motor, codes, strict=True):
        d = decide(st, cfg.channels, cal.bias, cal.thresholds, cfg.confirm_samples)
        assert list(c_m) == d.state.tolist()
        assert d.fault == r.faulty, r.motor
        if r.faulty:
            assert d.fault_channel == "thermal.temperature.50"
            # the initial heating rate is the loss over the capacity, whatever the cooling:
            # it takes the ESC tens of seconds to show
            assert 10.0 < r.arrays.t[d.fault_index] < 60.0
            assert d.diagnosis.kind == "esc_over_temperature"
            found = pipeline.diagnoses()[r.motor]
            assert found is not None
            assert found.kind == "esc_over_temperature"
