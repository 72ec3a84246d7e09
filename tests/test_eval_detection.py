"""The detection benchmark's parts: the Poisson bound, PX4's check, the static model, scoring,
the report, and the command end to end on a tiny plan."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.analysis.baselines import Px4Check, StaticModel, tuned_c2t
from companion.analysis.detection_report import bench_sweep_table, sensitivity_table
from companion.analysis.detection_score import poisson_upper, score
from companion.analysis.detection_worker import Verdict
from companion.analysis.scenarios import SWEEP_ONSET, Scenario, bench_sweep_suite, simulate_batch
from companion.analysis.sensitivity import bench_sweep_score
from companion.cli import main
from companion.detect.arrays import MotorArrays


def test_poisson_upper_bound_known_values() -> None:
    # the exact one-sided 95 % bounds: -ln(0.05) = 2.9957 for no event, 4.7439 for one
    assert poisson_upper(0, 100.0) == pytest.approx(2.9957 / 100.0, rel=1e-4)
    assert poisson_upper(1, 10.0) == pytest.approx(0.47439, rel=1e-4)
    assert poisson_upper(5, 1.0) > poisson_upper(4, 1.0)
    assert math.isinf(poisson_upper(0, 0.0))


def _arrays(
    t: NDArray[np.float64], u: NDArray[np.float64], current: NDArray[np.float64]
) -> MotorArrays:
    meas = np.column_stack(
        [np.full_like(t, 5000.0), np.full_like(t, 16.0), current, np.full_like(t, 30.0)]
    )
    return MotorArrays(t, u, meas)


def test_px4_check_needs_100_ms_of_under_current() -> None:
    t = np.asarray(np.arange(300) * 0.01, np.float64)
    u = np.full(300, 0.5)
    current = np.full(300, 6.0)
    current[100:109] = 0.2  # 80 ms: not enough
    current[200:250] = 0.2  # from t = 2.00 s: declared at 2.10 s
    check = Px4Check()
    k = check.fault_index(_arrays(t, u, current))
    assert t[k] == pytest.approx(2.10)
    # below FD_ACT_MOT_THR the check does not run at all
    assert check.fault_index(_arrays(t, np.full(300, 0.15), current)) == -1
    # a tuned slope flags a motor drawing less than half of what it should
    assert tuned_c2t(np.array([10.0, 12.0, 14.0])) == pytest.approx(6.0)
    assert Px4Check(c2t=6.0).fault_index(_arrays(t, u, np.full(300, 2.9))) >= 0


def test_static_model_recovers_a_polynomial() -> None:
    rng = np.random.default_rng(0)
    u = rng.uniform(0.2, 0.8, 5000)
    v = rng.uniform(14.0, 16.8, 5000)
    rpm = 1000 + 9000 * u + 100 * (v - 15.5)
    power = 300 * u**3 + 5 * u * (v - 15.5)
    meas = np.column_stack([rpm, v, power / v, np.full_like(u, 30.0)])
    m = MotorArrays(
        np.asarray(np.arange(5000) * 0.01, np.float64),
        np.asarray(u, np.float64),
        meas.astype(np.float64),
    )
    model = StaticModel.empty()
    model.add(m, np.ones(5000, bool))
    model.solve()
    y = model.predict(m)
    np.testing.assert_allclose(y[:, 0], rpm, rtol=1e-4)
    np.testing.assert_allclose(y[:, 2] * v, power, rtol=1e-3, atol=1e-2)


def _verdict(
    cond: str, faulty: bool, fault_t: float | None, onset: float | None, **kw: object
) -> Verdict:
    base = {
        "scenario": kw.get("scenario", f"{cond}-{fault_t}-{onset}"),
        "kind": kw.get("kind", "flight"),
        "condition": cond,
        "mid_run": onset is not None and onset > 0,
        "motor": 0,
        "faulty": faulty,
        "label": cond,
        "onset_t": onset,
        "t0": 0.0,
        "duration_s": 3600.0,
        "active_s": 3000.0,
        "fault_t": dict.fromkeys(("companion", "thesis", "static", "px4", "px4_tuned"), fault_t),
        "channel": dict.fromkeys(("companion", "thesis", "static", "px4", "px4_tuned"), "x"),
    }
    return Verdict(**base)  # type: ignore[arg-type]


def test_score_counts_detections_delays_and_false_faults() -> None:
    verdicts = [
        _verdict("healthy", False, None, None, scenario="h1"),
        _verdict("healthy", False, 12.0, None, scenario="h2"),
        _verdict("D2", True, 30.2, 30.0),
        _verdict("D2", True, 30.6, 30.0),
        _verdict("D2", True, None, 30.0),
        _verdict("D2", True, 10.0, 30.0),  # before the onset: a false fault, not a detection
        _verdict("D2", True, 31.0, 30.0, kind="random"),
    ]
    s = score(verdicts)
    ff = s["false_faults"]["vehicle"]
    assert ff["hours"] == pytest.approx(2.0)
    assert ff["detectors"]["companion"]["false_faults"] == 1
    assert ff["detectors"]["companion"]["upper95_per_hour"] == pytest.approx(4.7439 / 2, rel=1e-3)
    row = s["detection"]["D2"]["companion"]
    assert (row["detected"], row["runs"], row["before_onset"]) == (3, 5, 1)
    assert row["delay_median_s"] == pytest.approx(0.6)
    # each kind's own delays beside the pool (the issue's delay targets are the missions')
    flight, random = row["delay_by_kind"]["flight"], row["delay_by_kind"]["random"]
    assert (flight["n"], flight["max_s"]) == (2, pytest.approx(0.6))
    assert flight["median_s"] == pytest.approx(0.4)
    assert (random["n"], random["max_s"]) == (1, pytest.approx(1.0))
    assert row["delay_by_kind"]["bench"]["n"] == 0


def test_the_bench_sweep_runs_each_thesis_profile_with_an_onset_inside_it() -> None:
    suite = bench_sweep_suite(("D2",), 2, seed0=100)
    profiles = {s.profile for s in suite}
    assert {"constant_0.2", "ramp_0.1", "step_0.4"} <= profiles
    assert len(suite) == len(profiles) * 2 * 2  # healthy and D2, two seeds each
    assert len({s.seed for s in suite}) == len(suite)
    d2 = [s for s in suite if s.condition == "D2"]
    assert all(s.onset_s == pytest.approx(SWEEP_ONSET * s.duration_s, abs=0.01) for s in d2)
    assert all(s.onset_s is None for s in suite if s.healthy)
    # the run is the profile's own set-points, its whole length
    run = simulate_batch([s for s in suite if s.profile == "constant_0.7"][:1])[0]
    assert run.arrays.t[-1] - run.arrays.t[0] == pytest.approx(30.0, abs=0.1)
    spinning = run.arrays.throttle[run.arrays.t > 1.0]
    assert np.allclose(spinning, 0.7)
    assert "bench-constant_0.7_healthy" in run.scenario.name
    with pytest.raises(ValueError, match="has no profile of its own"):
        Scenario("flight", "D2", 1, 30.0, profile="ramp_0.1")
    with pytest.raises(ValueError, match="unknown bench profile 'ramp_9'"):
        simulate_batch([Scenario("bench", "D2", 1, 30.0, profile="ramp_9")])


def test_the_bench_sweep_and_the_louder_damage_are_scored_and_tabled() -> None:
    verdicts = [
        _verdict("healthy", False, None, None, scenario="a", kind="bench"),
        _verdict("healthy", False, 3.0, None, scenario="b", kind="bench"),
        _verdict("D2", True, 12.5, 12.0, scenario="c", kind="bench"),
        _verdict("D2", True, None, 12.0, scenario="d", kind="bench"),
    ]
    sweep = bench_sweep_score(verdicts, dict.fromkeys("abcd", "constant_0.2"))
    cell = sweep["constant_0.2"]
    assert (cell["healthy"]["companion"]["detected"], cell["healthy"]["companion"]["runs"]) == (
        1,
        2,
    )
    assert cell["D2"]["companion"]["detected"] == 1
    assert cell["D2"]["companion"]["delay_median_s"] == pytest.approx(0.5)
    table = bench_sweep_table(sweep)
    assert "| constant_0.2 | 1/2 ; 1/2 | 1/2 0.50 ; 1/2 0.50 |" in table
    base = score([_verdict("D2", True, 30.5, 30.0)])
    loud = score([_verdict("D2*4", True, 30.2, 30.0)])
    table = sensitivity_table(loud, base)
    rows = [line for line in table.splitlines() if line.startswith("| D2")]
    assert [r.split(" |")[0] for r in rows] == ["| D2", "| D2*4"]
    assert "0.20 / 0.20" in rows[1]


def test_command_end_to_end_on_a_tiny_plan(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    md = tmp_path / "eval.md"
    code = main(
        [
            "evaluate",
            "detection",
            "--healthy-hours",
            "0.1",  # one healthy run of each setup: the false-fault tables are filled
            "--bench-hours",
            "0.1",
            "--fault-seeds",
            "1",
            "--calibration-hours",
            "0.8",  # the stand's 100 blocks at least (calibration.fit's minimum)
            "--fit-hours",
            "0.25",  # one run of each kind (bench, random, flight) for the static model
            "--fault-seed0",
            "8000000",  # held apart from the evaluation's own range
            "--no-adaptation",
            "--no-sensitivity",  # tested on its own below, on a plan of its own size
            # the open loop: the closed loop's suites are tested in tests/test_closed_loop.py,
            # and its simulation of a whole plan, small as it is, would double this test's time
            "--loop",
            "open",
            "--quiet",
            "--workers",
            "2",
            "--json",
            str(out),
            "--markdown",
            str(md),
        ]
    )
    assert code == 0
    report = json.loads(out.read_text())
    assert set(report["scored"]["detection"]) >= {"D2", "prop_loss", "motor_stop"}
    assert report["calibration_source"].endswith("(shipped)")
    assert "| motor_stop |" in md.read_text()
    assert "from seed 8000000 (held apart" in md.read_text()
    faulty = [v for v in report["verdicts"] if v["faulty"]]
    assert faulty
    assert all(int(v["scenario"].rsplit("_s", 1)[1]) >= 8_000_000 for v in faulty)
    # a motor that stops in flight is found by ours, from the shipped thresholds
    assert report["scored"]["detection"]["motor_stop"]["companion"]["detected"] >= 4


def test_the_extra_studies_run_louder_damage_and_the_bench_sweep() -> None:
    from companion.analysis import detection as det  # noqa: PLC0415
    from companion.analysis import sensitivity  # noqa: PLC0415
    from companion.detect.calibration import load_calibration  # noqa: PLC0415
    from companion.model.default import default_model_path  # noqa: PLC0415

    model = Path(default_model_path())
    shipped = load_calibration(model.with_name(model.stem + ".calibration.json"))
    # the shipped thresholds for both setups (the benchmark fits the stand's own: plumbing
    # here), the stand's said to be a stand's (one motor: the engine refuses a vehicle's
    # common-mode thresholds on one motor, as the live service does)
    stand = replace(shipped, config=replace(shipped.config, n_motors=1))
    fitted = det.Fitted(
        StaticModel.empty(), 2.0, {"vehicle": {"companion": shipped}, "bench": {"companion": stand}}
    )
    splan = sensitivity.SensitivityPlan(
        loudness=(4.0,), fault_seeds=1, sweep_seeds=1, conditions=("D2",)
    )
    plan = det.Plan(loop="open")
    out = sensitivity.extra_studies(model, plan, fitted, splan, workers=1)
    loud = out["sensitivity"]["detection"]
    assert set(loud) == {"D2*4"}
    assert loud["D2*4"]["companion"]["runs"] == 6  # three kinds, from the start and mid-run
    assert loud["D2*4"]["companion"]["detected"] >= 5  # four times D2: found
    sweep = out["bench_sweep"]
    assert len(sweep) == 10  # the thesis' profiles
    assert all(set(cells) == {"healthy", "D2"} for cells in sweep.values())
    assert sum(c["healthy"]["companion"]["detected"] for c in sweep.values()) == 0
    assert "| D2*4 |" in sensitivity_table(out["sensitivity"], out["sensitivity"])
    assert "| step_0.4 |" in bench_sweep_table(sweep)


def test_command_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "detection", "--model", str(tmp_path / "none.npz")]) == 1
    err = capsys.readouterr().err
    assert "no such model file" in err
    assert err.count("\n") == 1
