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
from companion.detect.adapt import AdaptMotor, AdaptRefused, adapt, healthy_check
from companion.detect.batch import MotorArrays, motor_stats, predictions, remove_common_mode
from companion.detect.calibration import (
    Calibration,
    CalibrationData,
    CalibrationError,
    calibration_path_for,
    load_calibration,
)
from companion.detect.config import Channel, DetectorConfig
from companion.io.recording import RecordingWriter
from companion.model.default import default_model_path
from companion.model.format import load_model
from companion.model.predictor import Predictor
from companion.sim.vehicle_params import X500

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


def test_new_airframe_accepted(
    pred: Predictor, sim: dict[str, list[MotorRun]], base: Calibration
) -> None:
    result = adapt(pred, _healthy(sim), base, base_file="base.json")
    cal = result.calibration
    assert result.check.ok
    assert not result.overridden
    cal.check_model(pred.model)
    assert cal.config == base.config
    # thresholds never tighter than the base's, and the fit is recorded
    for new, old in zip(cal.channels, base.channels, strict=True):
        assert new.threshold >= old.threshold
        assert new.threshold == max(old.threshold, result.threshold_fit[new.name])
    # the one-step power error is larger on the new airframe: its threshold rises
    e1p = cal.config.channels[2].name
    assert result.threshold_fit[e1p] > base.channels[2].threshold
    assert cal.data["adapted_from"]["model_sha256"] == base.model_sha256
    assert cal.data["recordings"] == ["other1.csv", "other2.csv"]
    assert cal.data["motor_minutes_active"] > 16.0
    Calibration.from_json(json.loads(json.dumps(cal.to_json())))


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
    # one motor of the airframe the base was made on (one motor of another airframe cannot
    # be told from a faulty one: nothing to compare it with)
    check = healthy_check(pred, _motors(sim["base"][:1], "bench.csv"), base)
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
    cal = load_calibration(calibration_path_for(out))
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
