"""``companion train adapt`` and :mod:`companion.detect.adapt` on simulated airframes."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import require

from companion.analysis.scenarios import MotorRun, Scenario, simulate_batch
from companion.cli import main
from companion.detect.adapt import MAX_RATIO, OFF_LEVEL, _bound, adapt, stand_config
from companion.detect.adapt_check import AdaptMotor, AdaptRefused, healthy_check
from companion.detect.adapt_kv import measured_kv
from companion.detect.arrays import MotorArrays
from companion.detect.batch import (
    motor_stats,
    predictions,
    remove_common_mode,
)
from companion.detect.calibration import (
    Calibration,
    CalibrationData,
    CalibrationError,
    ChannelCalibration,
    calibration_path_for,
    check_motor_count,
    fit_gev,
    fit_gev_shape_fixed,
    gev_quantile,
    load_calibration,
)
from companion.detect.config import DEFAULT_CHANNELS, Channel, DetectorConfig
from companion.detect.flights import run_vehicle
from companion.detect.stream import Pipeline
from companion.io.logs.recording_writer import RecordingWriter
from companion.model.default import default_model_path
from companion.model.format import load_model
from companion.model.predictor import Predictor
from companion.sim.vehicle_params import X500
from companion.train.adapt_command import report_lines

OTHER = replace(
    X500,
    motor=replace(X500.motor, kv_rpm_per_v=920.0),
    propeller=replace(X500.propeller, ct_static=0.118, cp_static=0.050),
)
"""A different airframe: other motors (kv 920 rpm/V) and propellers (ct 0.118, cp 0.050)."""
FLIGHT_S = 270.0


def _motors(runs: list[MotorRun], name: str) -> list[AdaptMotor]:
    return [AdaptMotor(name, r.motor, r.arrays) for r in runs]


def _healthy(sim: dict[str, list[MotorRun]]) -> list[AdaptMotor]:
    """Two healthy flights of the new airframe (the model's narrow voltage envelope leaves
    about half of a flight active: two 4-minute flights give the 1,000 s a fit needs)."""
    return _motors(sim["healthy"], "other1.csv") + _motors(sim["healthy2"], "other2.csv")


def _calibrate(pred: Predictor, runs: list[MotorRun], cfg: DetectorConfig) -> Calibration:
    data = CalibrationData(cfg)
    for v in range(0, len(runs), 4):
        group = runs[v : v + 4]
        preds = predictions(pred, [r.arrays for r in group], cfg)
        stats = [
            motor_stats(r.arrays, a, b, pred.model.envelope, cfg)
            for r, (a, b) in zip(group, preds, strict=True)
        ]
        stats = remove_common_mode([r.arrays.t for r in group], stats, cfg.channels)
        for r, s in zip(group, stats, strict=True):
            data.add(r.arrays, s)
    return data.fit(pred.model, {"source": "test: simulated X500"})


@pytest.fixture(scope="module")
def sim() -> dict[str, list[MotorRun]]:
    base = simulate_batch([Scenario("flight", "healthy", s, 200.0) for s in (1, 2)])
    other = simulate_batch(
        [
            Scenario("flight", "healthy", 11, FLIGHT_S),
            Scenario("flight", "healthy", 14, FLIGHT_S),
            Scenario("flight", "D2", 12, FLIGHT_S, faulty_motor=1),
            Scenario("flight", "prop_loss", 13, FLIGHT_S, faulty_motor=2),
        ],
        OTHER,
    )
    return {
        "base": base,
        "bench": simulate_batch([Scenario("bench", "healthy", 1, 200.0)]),
        "healthy": other[0:4],
        "healthy2": other[4:8],
        "D2": other[8:12],
        "prop_loss": other[12:16],
    }


@pytest.fixture(scope="module")
def pred() -> Predictor:
    return Predictor.from_file(default_model_path())


@pytest.fixture(scope="module")
def base(pred: Predictor, sim: dict[str, list[MotorRun]]) -> Calibration:
    return _calibrate(pred, sim["base"], DetectorConfig())


@pytest.fixture(scope="module")
def large(base: Calibration) -> Calibration:
    """``base`` as if its tails had been fitted on many hours with light tails: the shapes and
    block counts of the shipped file before its closed-loop recalibration (one pooled fit of
    16,000 blocks; shapes -0.03 and Gumbel), its thresholds ``base``'s."""
    shapes = {"free_run.power.50": -0.0307}
    channels = tuple(
        replace(c, gev_shape=shapes.get(c.name, 0.0), n_blocks=16_458) for c in base.channels
    )
    return replace(base, channels=channels)


def test_new_airframe_accepted(
    pred: Predictor, sim: dict[str, list[MotorRun]], base: Calibration
) -> None:
    result = adapt(pred, _healthy(sim), base, base_file="base.json")
    cal = result.calibration
    assert result.check.ok
    assert not result.overridden
    cal.check_model(pred.model)
    # the config is the base's but for the motors' KV, measured on the airframe (920 rpm/V)
    kv = cal.config.load.kv_rpm_per_v
    assert kv == pytest.approx(920.0, rel=0.02)
    assert cal.config == replace(base.config, load=replace(base.config.load, kv_rpm_per_v=kv))
    assert any("uses the measured KV" in w and "880 rpm/V" in w for w in result.warnings)
    # thresholds never tighter than the base's, and the fit is recorded
    for new, old in zip(cal.channels, base.channels, strict=True):
        assert new.threshold >= old.threshold
        capped = min(result.threshold_fit[new.name], MAX_RATIO * new.observed_max)
        assert new.threshold == max(old.threshold, capped)
        # this base was fitted on 152 blocks: its shapes are no better known than the
        # recording's, so the full fit, bounded
        record = result.channel_report[new.name]
        assert record["method"] == "full_fit"
        assert "rests on 152 blocks" in record["full_fit_reason"]
        assert record["ratio_to_observed_max"] == pytest.approx(new.threshold / new.observed_max)
        assert record["ratio_to_observed_max"] <= MAX_RATIO or record["floored_by_base"]
    assert cal.data["adapt"]["channels"] == result.channel_report
    assert not result.check.stand_shift  # a vehicle's check keeps the base thresholds
    # the one-step power error is larger on the new airframe: its threshold rises
    e1p = cal.config.channels[2].name
    assert result.threshold_fit[e1p] > base.channels[2].threshold
    assert cal.data["adapted_from"]["model_sha256"] == base.model_sha256
    assert cal.data["recordings"] == ["other1.csv", "other2.csv"]
    assert cal.data["motor_minutes_active"] > 16.0
    Calibration.from_json(json.loads(json.dumps(cal.to_json())))


def test_the_motors_kv_is_measured_and_kept_where_it_is_right(
    sim: dict[str, list[MotorRun]],
) -> None:
    # a datasheet KV that is not the airframe's moves every motor alike, hidden by the common
    # mode, but reads differently at different loads (false faults on load.emf: measured in
    # the benchmark's adaptation study); the back-EMF level gives the airframe's KV back
    cfg = DetectorConfig()
    got, note = measured_kv(cfg, _healthy(sim))
    assert got.load.kv_rpm_per_v == pytest.approx(920.0, rel=0.02)
    assert got == replace(cfg, load=replace(cfg.load, kv_rpm_per_v=got.load.kv_rpm_per_v))
    assert "880 rpm/V" in note
    assert f"{got.load.kv_rpm_per_v:.0f} rpm/V" in note
    # the X500's own motors: the load model's KV is right, kept, nothing said
    assert measured_kv(cfg, _motors(sim["base"], "x500.csv")) == (cfg, "")
    # no back-EMF channel: nothing to measure with
    no_emf = replace(cfg, channels=tuple(c for c in cfg.channels if c.signal != "emf"))
    assert measured_kv(no_emf, _healthy(sim)) == (no_emf, "")


def test_biases_move_without_common_mode(pred: Predictor, sim: dict[str, list[MotorRun]]) -> None:
    # signed channels that keep the airframe's offset: adapting moves their bias by ~+0.2
    cfg = DetectorConfig(
        channels=(
            Channel("free_run", "power", n_filt=20, signed=True),
            Channel("free_run", "rpm", n_filt=20, signed=True),
            Channel("one_step", "power", n_filt=10),
        )
    )
    base = _calibrate(pred, sim["base"], cfg)
    result = adapt(pred, _healthy(sim), base)
    shift = result.calibration.channels[0].bias - base.channels[0].bias
    assert 0.1 < shift < 0.35, shift


@pytest.mark.parametrize(("case", "motor"), [("D2", 1), ("prop_loss", 2)])
def test_damaged_motor_refused(
    pred: Predictor, sim: dict[str, list[MotorRun]], base: Calibration, case: str, motor: int
) -> None:
    motors = _motors(sim[case], f"{case}.csv")
    with pytest.raises(AdaptRefused, match="--force") as info:
        adapt(pred, motors, base)
    message = str(info.value)
    assert f"{case}.csv motor {motor}:" in message
    assert "free_run." in message
    assert "limit" in message
    assert not any(f"motor {m}:" in message for m in range(4) if m != motor)
    # forced (with a second flight, for enough data): adapted, the problems recorded
    forced = adapt(pred, motors + _motors(sim["healthy2"], "other2.csv"), base, force=True)
    assert forced.overridden
    assert forced.calibration.data["overridden"] == list(forced.overridden)


def test_single_motor_warns(
    pred: Predictor, sim: dict[str, list[MotorRun]], base: Calibration
) -> None:
    # a stand with one motor of the airframe the base was made on (one motor of another
    # airframe cannot be told from a faulty one: nothing to compare it with). A stand, not one
    # motor cut out of a flight: alone, a flying rotor's load follows the climb's inflow,
    # which the other motors' common mode removes in flight and a stand does not have
    check = healthy_check(pred, _motors(sim["bench"], "bench.csv"), base)
    assert check.ok, check.problems
    assert any("single motor" in w for w in check.warnings)


def test_too_little_data(
    pred: Predictor, sim: dict[str, list[MotorRun]], base: Calibration
) -> None:
    short = [AdaptMotor("short.csv", r.motor, _head(r, 6000)) for r in sim["healthy"]]
    with pytest.raises(CalibrationError, match=r"short\.csv.*motor-minutes.*need at least"):
        adapt(pred, short, base)


def _head(r: MotorRun, n: int) -> MotorArrays:
    a = r.arrays
    ec = None if a.error_count is None else a.error_count[:n]
    return replace(a, t=a.t[:n], throttle=a.throttle[:n], measured=a.measured[:n], error_count=ec)


def _write_csv(path: Path, runs: list[MotorRun]) -> None:
    with RecordingWriter(path, {"source": "sim"}) as w:
        for r in runs:
            a = r.arrays
            w.write_arrays(
                t=a.t,
                motor=r.motor,
                throttle=a.throttle,
                rpm=a.measured[:, 0],
                voltage=a.measured[:, 1],
                current=a.measured[:, 2],
                temperature=a.measured[:, 3],
                error_count=a.error_count if a.error_count is not None else 0,
                label=r.label,
            )


@pytest.fixture(scope="module")
def files(
    tmp_path_factory: pytest.TempPathFactory, sim: dict[str, list[MotorRun]], base: Calibration
) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("adapt")
    _write_csv(d / "other1.csv", sim["healthy"])
    _write_csv(d / "other2.csv", sim["healthy2"])
    cal = base.save(d / "base.calibration.json")
    return {"dir": d, "base": cal}


def test_command_csv_round_trip(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    out = files["dir"] / "x8.npz"
    report = files["dir"] / "report.json"
    recs = [str(files["dir"] / "other1.csv"), str(files["dir"] / "other2.csv")]
    argv = ["train", "adapt", *recs, "--calibration", str(files["base"])]
    code = main([*argv, "-o", str(out), "--json", str(report)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "other2.csv motor 3: ok" in text
    assert "free_run.power" in text
    assert "x observed max" in text
    cal = load_calibration(calibration_path_for(out))
    for name, rec in cal.data["adapt"]["channels"].items():
        row = next(line for line in text.splitlines() if line.strip().startswith(name))
        assert f"{rec['ratio_to_observed_max']:.2f} x" in row
        assert ("EFFECTIVELY OFF" in row) == rec["effectively_off"]
        if rec["effectively_off"]:
            assert f"warning: {name}: effectively OFF" in text
    cal.check_model(load_model(out))
    assert json.loads(report.read_text())["calibration"]["model_sha256"] == cal.model_sha256
    # an existing output is not replaced without --overwrite
    assert main([*argv, "-o", str(out)]) == 1


def test_command_missing_recording(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    missing = files["dir"] / "nope.csv"
    code = main(["train", "adapt", str(missing), "-o", str(files["dir"] / "n.json")])
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert err.count("\n") == 0
    assert "nope.csv" in err
    assert err.startswith("companion train adapt: error:")


def test_fine_tune(files: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    require("torch", "fine-tuning needs torch (the train extra)")
    out = files["dir"] / "tuned.npz"
    recs = [str(files["dir"] / "other1.csv"), str(files["dir"] / "other2.csv")]
    argv = ["train", "adapt", *recs, "--calibration", str(files["base"])]
    code = main([*argv, "-o", str(out), "--fine-tune", "--epochs", "1", "--quiet"])
    text = capsys.readouterr().out
    assert code == 0, text
    model = load_model(out)
    cal = load_calibration(calibration_path_for(out))
    cal.check_model(model)
    assert model.provenance["fine_tuned"]["epochs_run"] == 1
    assert cal.data["fine_tuned"]["from_model_sha256"] == cal.data["adapted_from"]["model_sha256"]
    assert np.isfinite(model.provenance["fine_tuned"]["val_loss_after"])


# -- issue 16.4: thresholds that keep the detector on ------------------------------------------


def _gev_sample(rng: np.random.Generator, k: float, alpha: float, xi: float, n: int) -> np.ndarray:
    """n draws of the GEV (Hosking's sign of k) by inversion."""
    y = -np.log(rng.uniform(size=n))
    return xi + alpha * (1 - y**k) / k if k else xi - alpha * np.log(y)


def test_shape_fixed_fit_recovers_location_and_scale() -> None:
    x = _gev_sample(np.random.default_rng(3), -0.1, 0.02, 0.1, 20_000)
    k, alpha, xi = fit_gev_shape_fixed(x, -0.1)
    assert k == -0.1
    assert alpha == pytest.approx(0.02, rel=0.03)
    assert xi == pytest.approx(0.1, rel=0.01)
    # with the fitted shape handed back, the full fit's location and scale are reproduced
    full = fit_gev(x)
    assert fit_gev_shape_fixed(x, full[0]) == pytest.approx(full)
    with pytest.raises(CalibrationError, match="outside"):
        fit_gev_shape_fixed(x, -1.5)


def test_small_sample_tail_bounded_by_base_shape() -> None:
    # 150 blocks whose sample tail looks heavy (as the user's 3 x 7 minutes did): the full
    # fit's shape runs to the estimator's limit and its 2.3e-7 quantile switches the channel
    # off; the base's shape (-0.03, the shipped free_run.power.50) keeps it near the data
    p = 2.3148148148148148e-07
    x = _gev_sample(np.random.default_rng(11), -0.45, 0.004, 0.03, 150)
    k, alpha, xi = fit_gev(x)
    old = gev_quantile(k, alpha, xi, p) / x.max()
    new = gev_quantile(*fit_gev_shape_fixed(x, -0.03), p) / x.max()
    assert k < -0.3
    assert old > 20, old
    assert new < MAX_RATIO, new


def test_shape_from_large_base(
    pred: Predictor, sim: dict[str, list[MotorRun]], large: Calibration
) -> None:
    result = adapt(pred, _healthy(sim), large)
    for new, old in zip(result.calibration.channels, large.channels, strict=True):
        rec = result.channel_report[new.name]
        assert rec["method"] == "base_shape"
        assert new.gev_shape == old.gev_shape == rec["base_gev_shape"]
        capped = min(rec["threshold_fit"], MAX_RATIO * new.observed_max)
        if new.name.startswith("load.emf."):  # the KV tolerance floors the fit itself
            tol = large.config.load.kv_tolerance
            assert rec["threshold_fit"] == pytest.approx(tol)
            assert new.threshold == max(capped, old.threshold, tol)
            continue
        assert rec["threshold_fit"] <= MAX_RATIO * new.observed_max, rec
        assert new.threshold == max(capped, old.threshold)


def test_heavy_base_shape_is_capped(
    pred: Predictor, sim: dict[str, list[MotorRun]], large: Calibration
) -> None:
    base = large
    heavy = replace(base.channels[0], gev_shape=-0.5)
    result = adapt(pred, _healthy(sim), replace(base, channels=(heavy, *base.channels[1:])))
    name = heavy.name
    rec = result.channel_report[name]
    new = result.calibration.channels[0]
    assert rec["threshold_fit"] > MAX_RATIO * new.observed_max
    assert rec["capped"]
    assert new.threshold == pytest.approx(max(MAX_RATIO * new.observed_max, heavy.threshold))
    assert any(f"{name}: the fit's threshold" in w and "capped" in w for w in result.warnings)
    lines = report_lines(
        result, result.check, Path("m.npz"), Path("b.json"), None, Path("c.json"), None, 1.0
    )
    row = next(line for line in lines if line.strip().startswith(name))
    assert f"{new.threshold / new.observed_max:.2f} x" in row
    assert "capped at" in row


def test_channel_effectively_off_is_reported(
    pred: Predictor, sim: dict[str, list[MotorRun]], large: Calibration
) -> None:
    base = large
    # a base whose one_step.power.50 threshold is above a stopped motor's error: the floor
    # keeps it there, and everything says the channel is off
    off = replace(base.channels[2], threshold=1.5)
    result = adapt(
        pred, _healthy(sim), replace(base, channels=(*base.channels[:2], off, *base.channels[3:]))
    )
    assert off.name in result.effectively_off
    rec = result.channel_report[off.name]
    assert rec["effectively_off"]
    assert rec["floored_by_base"]
    assert rec["threshold"] == 1.5 >= OFF_LEVEL
    assert any(r.startswith("threshold 1.5 >= 1") for r in rec["off_reasons"])
    assert any(f"{off.name}: effectively OFF" in w for w in result.warnings)
    data = json.loads(json.dumps(result.calibration.to_json()))["data"]
    assert off.name in data["adapt"]["effectively_off"]
    assert any("effectively OFF" in w for w in data["warnings"])
    lines = report_lines(
        result, result.check, Path("m.npz"), Path("b.json"), None, Path("c.json"), None, 1.0
    )
    text = "\n".join(lines)
    assert "EFFECTIVELY OFF" in text
    assert f"warning: {off.name}: effectively OFF" in text


def test_channel_missing_from_base_gets_full_fit(
    pred: Predictor, sim: dict[str, list[MotorRun]], large: Calibration
) -> None:
    base = large
    extra = Channel("one_step", "power", n_filt=100)
    cfg = replace(base.config, channels=(*DEFAULT_CHANNELS, extra))
    result = adapt(pred, _healthy(sim), base, config=cfg)
    rec = result.channel_report[extra.name]
    assert rec["method"] == "full_fit"
    assert rec["base_threshold"] is None
    assert rec["threshold"] <= MAX_RATIO * rec["observed_max"]
    assert any(extra.name in w and "no such channel" in w for w in result.warnings)
    assert result.channel_report[DEFAULT_CHANNELS[0].name]["method"] == "base_shape"
    lines = report_lines(
        result, result.check, Path("m.npz"), Path("b.json"), None, Path("c.json"), None, 1.0
    )
    row = next(line for line in lines if line.strip().startswith(extra.name))
    assert "full fit: no base shape" in row


def test_check_motor_count(base: Calibration) -> None:
    check_motor_count(base, 4)
    check_motor_count(base, 3)
    with pytest.raises(CalibrationError) as info:
        check_motor_count(base, 1)
    message = str(info.value)
    assert "free_run.power.50, free_run.rpm.50" in message
    assert "need at least 3 motors" in message
    assert "fitted on vehicles of 4 motors" in message
    assert "companion train adapt" in message
    with pytest.raises(CalibrationError, match="need at least 3 motors"):
        check_motor_count(base, 2)
    stand = replace(base, config=replace(base.config, n_motors=1))
    check_motor_count(stand, 1)
    with pytest.raises(CalibrationError, match="without the common-mode step on a stand"):
        check_motor_count(stand, 4)
    # no common-mode channels: any count
    plain = tuple(replace(c, common_mode=False) for c in base.config.channels)
    check_motor_count(replace(base, config=replace(base.config, channels=plain)), 1)


def _ripple(a: MotorArrays, amp: float, hz: float = 7.0) -> MotorArrays:
    """A bench supply's ripple on the current: raises the one-step E_P over the recording."""
    m = a.measured.copy()
    m[:, 2] *= 1 + amp * np.sin(2 * np.pi * hz * a.t)
    return replace(a, measured=m)


@pytest.fixture(scope="module")
def stand() -> dict[str, list[MotorRun]]:
    return {
        "healthy": simulate_batch([Scenario("bench", "healthy", 1, 120.0)]),
        "prop_loss": simulate_batch([Scenario("bench", "prop_loss", 2, 120.0, onset_s=70.0)]),
        "long": simulate_batch([Scenario("bench", "healthy", s, 300.0) for s in (5, 6, 7, 8)]),
    }


def test_stand_check_judged_by_its_own_level(
    pred: Predictor, stand: dict[str, list[MotorRun]], base: Calibration
) -> None:
    healthy = _ripple(stand["healthy"][0].arrays, 0.3)
    check = healthy_check(pred, [AdaptMotor("stand.csv", 0, healthy)], base)
    assert check.ok, check.problems
    shift = check.stand_shift["stand.csv"]
    assert shift["one_step.power.150"] > 0.05
    assert any("test stand" in w for w in check.warnings)
    # the base thresholds as they are refuse it (the user's 'anomalous' stand)
    unbiased = tuple(replace(c, bias=0.0) for c in base.channels)
    as_is = replace(base, config=replace(base.config, n_motors=1), channels=unbiased)
    assert run_vehicle(Pipeline(pred, as_is), [healthy])[0].fault
    # a propeller lost at 70 s of the same stand is still refused, after its onset
    lost = _ripple(stand["prop_loss"][0].arrays, 0.3)
    with pytest.raises(AdaptRefused, match="raised by the stand's level") as info:
        adapt(pred, [AdaptMotor("lost.csv", 0, lost)], base)
    assert info.value.check.motors[0].fault_channel.startswith("one_step.power")
    assert "t = 7" in str(info.value)


def test_stand_calibration_is_for_one_motor(
    pred: Predictor, stand: dict[str, list[MotorRun]], base: Calibration
) -> None:
    motors = [AdaptMotor(f"stand{i}.csv", 0, r.arrays) for i, r in enumerate(stand["long"])]
    result = adapt(pred, motors, base)
    cal = result.calibration
    assert cal.config.n_motors == 1
    assert cal.data["adapt"]["n_motors"] == 1
    assert cal.data["adapted_from"]["n_motors"] == 4
    check_motor_count(cal, 1)
    with pytest.raises(CalibrationError, match="stand"):
        check_motor_count(cal, 4)
    for ch in cal.config.channels:
        rec = result.channel_report[ch.name]
        assert rec["common_mode"] is False
        assert rec["threshold"] >= base.channels[cal.config.channels.index(ch)].threshold
    assert any("n_motors 1" in w and "without the common-mode step" in w for w in result.warnings)
    Calibration.from_json(json.loads(json.dumps(cal.to_json())))
    # a stand and a vehicle in one adaptation: refused
    with pytest.raises(CalibrationError, match="adapt a stand and a vehicle separately"):
        stand_config(base.config, [motors[0], *_fake_vehicle()])


def _fake_vehicle() -> list[AdaptMotor]:
    a = MotorArrays(np.zeros(2), np.zeros(2), np.zeros((2, 4)))
    return [AdaptMotor("vehicle.csv", m, a) for m in range(4)]


def test_a_back_emf_threshold_stays_at_the_kv_tolerance_and_says_why() -> None:
    """Bounded by five times a quiet airframe's maximum, a back-EMF channel would sit below
    the spread of healthy motors' KV: it stays at the tolerance, and the report says so rather
    than calling the channel off."""
    quiet = ChannelCalibration("load.emf.50", 0.0, 0.04, 0.0, 5e-4, 1e-3, 150, 0.003, 1e-7)
    tau, _, notes = _bound(quiet, quiet, None, "", True, 0.04)
    assert tau == pytest.approx(0.04)
    assert any("KV tolerance" in n for n in notes)
    assert not any("effectively OFF" in n for n in notes)
    # the same numbers on a channel without a tolerance: bounded by the data, no floor
    tau, _, _ = _bound(replace(quiet, name="load.torque.150", threshold=0.5), quiet, None, "", True)
    assert tau == pytest.approx(MAX_RATIO * 0.003)
