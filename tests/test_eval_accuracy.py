"""``companion evaluate accuracy`` (companion/analysis/accuracy.py and accuracy_command.py):
the tables' structure, the pooling against errors computed directly, JSON, the CLI's errors
and the plots. One short study (all bench profiles, one 20 s flight) is shared by the tests."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import require

from companion.analysis import accuracy_command
from companion.analysis.accuracy import (
    BENCH_CASES,
    FLIGHT_CASE,
    STATS,
    AccuracyReport,
    run_accuracy,
    smooth,
)
from companion.analysis.accuracy_plots import plot_errors
from companion.detect.residuals import SIGNALS, errors, summary
from companion.errors import CompanionError
from companion.model import Predictor
from companion.model.default import default_model_path
from companion.model.reference import build_windows
from companion.sim.conditions import PROPELLERS
from companion.sim.profiles import accuracy_profiles
from companion.sim.scenario import simulate_recordings

FLIGHT_S = 20.0


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return Predictor.from_file(default_model_path())


@pytest.fixture(scope="module")
def report(predictor: Predictor) -> AccuracyReport:
    calls: list[tuple[int, int]] = []
    rep = run_accuracy(
        predictor,
        seeds=(0,),
        flight_seeds=(0,),
        flight_duration_s=FLIGHT_S,
        model_path=default_model_path(),
        progress=lambda done, total: calls.append((done, total)),
    )
    done = [d for d, _ in calls]
    assert done == sorted(done), "progress goes backwards"
    assert calls[-1][0] == calls[-1][1] > 0, "progress does not end at its total"
    return rep


def test_tables_have_the_thesis_layout(report: AccuracyReport) -> None:
    assert report.cases() == [*BENCH_CASES, FLIGHT_CASE]
    for case in report.cases():
        assert list(report.stats[case]) == list(PROPELLERS)
        for prop in PROPELLERS:
            assert list(report.stats[case][prop]) == list(SIGNALS)
            assert report.samples[case][prop] > 0
            for sig in SIGNALS:
                cell = report.stats[case][prop][sig]
                assert list(cell) == list(STATS)
                assert cell["max"] >= cell["mean"] >= 0.0
                assert cell["std"] >= 0.0
    md = report.markdown()
    for table in (4, 5, 6, 7):
        assert f"Table {table}" in md
    # one row per signal x propeller in every table
    assert sum(1 for line in md.splitlines() if line.startswith("| rpm | ")) == 4 * 7
    assert "sha256" in md
    assert "D2/T" in md


def test_pooling_equals_errors_computed_directly(
    predictor: Predictor, report: AccuracyReport
) -> None:
    """The constant case's cells are summary() over the errors of both constant profiles,
    computed here from the simulator, build_windows, the predictor and errors()."""
    model = predictor.model
    sets = accuracy_profiles()
    names = [n for n in sets if n.startswith("constant_")]
    assert names == ["constant_0.2", "constant_0.7"]
    per_prop: dict[str, list[np.ndarray[Any, Any]]] = {p: [] for p in PROPELLERS}
    for name in names:
        recs = simulate_recordings(sets[name], PROPELLERS, mode="bench", seed=0)
        for prop, rec in zip(PROPELLERS, recs, strict=True):
            r = rec.motor(0)
            meas = np.column_stack([r["rpm"], r["voltage"], r["current"], r["temperature"]])
            w, tgt, idx = build_windows(
                r["t"], r["throttle"], meas, model.n_hist, model.input_filter,
                3.0 * model.sample_period_s,
            )  # fmt: skip
            per_prop[prop].append(errors(predictor.predict(w), tgt, r["throttle"][idx]))
    for prop in PROPELLERS:
        e = np.concatenate(per_prop[prop])
        assert report.samples["constant"][prop] == int(np.isfinite(e[:, 1]).sum())
        for j, sig in enumerate(SIGNALS):
            assert report.stats["constant"][prop][sig] == pytest.approx(summary(e[:, j]))


def test_json_round_trips_without_nan(report: AccuracyReport) -> None:
    doc = report.to_json()
    text = json.dumps(doc, allow_nan=False)
    back = json.loads(text)
    assert back["model"]["sha256"]
    assert len(back["model"]["sha256"]) == 64
    assert back["seeds"] == [0]
    assert back["flight_seeds"] == [0]
    assert back["flight_duration_s"] == FLIGHT_S
    assert back["wall_time_s"] > 0
    for case in (*BENCH_CASES, FLIGHT_CASE):
        props = back["cases"][case]["propellers"]
        assert list(props) == list(PROPELLERS)
        cell = props["D2"]["errors"]["power"]
        assert cell["mean"] == pytest.approx(report.stats[case]["D2"]["power"]["mean"])
        series = back["series"]["cases"][case]["T"]
        assert len(series["t"]) == len(series["power"]) > 0
        assert back["cases"][case]["profiles"]
    # the smoothed series start with undefined values, which JSON carries as null
    assert back["series"]["cases"]["constant"]["T"]["rpm"][0] is None


def test_smooth_is_the_trailing_mean_of_ten() -> None:
    x = np.arange(30, dtype=np.float64).reshape(-1, 1)
    x[15] = np.nan
    s = smooth(x, 10)
    assert np.isnan(s[:9]).all()
    assert s[9, 0] == pytest.approx(4.5)
    assert s[14, 0] == pytest.approx(9.5)
    assert np.isnan(s[15:25]).all()  # any undefined sample in the window
    assert s[25, 0] == pytest.approx(np.mean(np.arange(16, 26)))


def _run_cli(argv: list[str]) -> int:
    """Through companion.cli.main when ``evaluate`` is registered there and builds, else
    through the module's run with the CLI's error handling (CompanionError -> 1)."""
    evaluate_ready = importlib.util.find_spec("companion.analysis.detection_command") is not None
    if evaluate_ready:
        from companion import cli  # noqa: PLC0415

        if "evaluate" in cli.COMMANDS:
            return cli.main(["evaluate", "accuracy", *argv])
    parser = argparse.ArgumentParser()
    accuracy_command.add_arguments(parser)
    try:
        return accuracy_command.run(parser.parse_args(argv))
    except CompanionError as exc:
        print(f"companion evaluate: error: {exc}", file=sys.stderr)
        return 1


@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        (["--model", "no/such/model.npz"], "model file not found: no/such/model.npz"),
        (["--seeds", "a,b"], "--seeds: expected comma-separated integers"),
        (["--seeds", ""], "--seeds: none given"),
        (["--flight-duration", "1"], "--flight-duration: expected 5 to 3600 seconds"),
        (["--propellers", "D2,D4"], "--propellers: T must be among them"),
        (["--propellers", "T,D9"], "--propellers: unknown condition 'D9'"),
        (["--propellers", "T,prop_loss"], "--propellers: 'prop_loss' is a fault, not a propeller"),
        (["--propellers", "T,D2*5"], "is a lost blade, not a damaged one"),
    ],
)
def test_cli_errors_are_one_clear_line(
    argv: list[str], expect: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _run_cli(argv) == 1
    err = capsys.readouterr().err.strip()
    assert expect in err
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1


def test_run_raises_companion_error_for_a_missing_model() -> None:
    parser = argparse.ArgumentParser()
    accuracy_command.add_arguments(parser)
    with pytest.raises(CompanionError, match="not found"):
        accuracy_command.run(parser.parse_args(["--model", "/nonexistent.npz", "--quiet"]))


def test_help_names_the_default_model() -> None:
    parser = argparse.ArgumentParser()
    accuracy_command.add_arguments(parser)
    assert default_model_path().name in parser.format_help()


def test_command_line_reproduces_the_run() -> None:
    cmd = accuracy_command.command_line(None, (0, 1), (), 60.0)
    assert cmd == ("companion evaluate accuracy --seeds 0,1 --flight-seeds '' --flight-duration 60")
    cmd = accuracy_command.command_line(None, (0,), (1,), 60.0, ("T", "D2*4"))
    assert cmd.endswith("--flight-duration 60 --propellers 'T,D2*4'")
    assert accuracy_command.DEFAULT_PROPELLERS == PROPELLERS


def test_a_louder_damage_raises_the_flight_power_error(predictor: Predictor) -> None:
    # the sensitivity study's loudness (companion.analysis.sensitivity.THESIS_LOUDNESS): D2 four
    # times as loud is far louder in E_P than D2 (10.1 and 1.7 times T's over three 60 s flights)
    rep = run_accuracy(
        predictor,
        seeds=(0,),
        flight_seeds=(0,),
        flight_duration_s=30.0,
        propellers=("T",),
        flight_propellers=("T", "D2", "D2*4"),
    )
    ratio = rep.comparison()["flight"]["mean_ratio_to_T"]["power"]
    assert ratio["D2*4"] > 2.0 * ratio["D2"] > 2.0


def test_plots_are_written(report: AccuracyReport, tmp_path: Path) -> None:
    require("matplotlib", "plots are the plot extra")
    pngs = plot_errors(report, tmp_path / "img")
    assert [p.name for p in pngs] == ["eval_accuracy_bench.png", "eval_accuracy_flight.png"]
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_only_run_has_no_flight_case(predictor: Predictor) -> None:
    rep = run_accuracy(predictor, seeds=(1,), flight_seeds=(), propellers=("T", "D2"))
    assert rep.cases() == list(BENCH_CASES)
    assert list(rep.stats["ramp"]) == ["T", "D2"]
    assert rep.flight_seeds == ()
    assert rep.model["sha256"] is None  # no file given
    assert "Table 7" not in rep.markdown()
    assert all(
        math.isfinite(rep.stats[c][p][s][k])
        for c in BENCH_CASES
        for p in ("T", "D2")
        for s in SIGNALS
        for k in STATS
    )
