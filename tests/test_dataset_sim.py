"""``companion dataset sim`` end to end: recordings a reader can read, labels around a fault
onset, the windows file in the same go, plots, and clear errors for bad arguments."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import require

from companion.cli import main
from companion.dataset.sim_command import PRESETS, parse_conditions, plan, recording_name
from companion.io.logs.recording import read_recording
from companion.train.windows import load_windows


def test_bench_recordings_and_windows(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    code = main(
        [
            "dataset",
            "sim",
            "--profile",
            "accuracy:step_0.2",
            "--conditions",
            "T,D2",
            "--seeds",
            "0,1",
            "-o",
            str(out),
            "--windows",
            str(tmp_path / "w.npz"),
            "--quiet",
        ]
    )
    assert code == 0
    files = sorted(p.name for p in out.glob("*.csv"))
    assert files == [f"step_0.2_bench_{c}_s{s}.csv" for c in ("D2", "T") for s in (0, 1)]
    rec = read_recording(out / "step_0.2_bench_D2_s0.csv")
    assert rec.metadata["condition"] == "D2"
    assert rec.metadata["vehicle"] == "X500 test stand"
    assert set(rec["label"]) == {"D2"}
    assert rec.motors == (0,)
    t = rec["t"]
    assert (np.diff(t) > 0).all()
    assert 0.99 * 100 * (t[-1] - t[0]) < len(rec) <= 100 * (t[-1] - t[0]) + 1  # ~0.1 % lost
    # the same throttle gives a damaged propeller more rpm and less power than a healthy one
    healthy = read_recording(out / "step_0.2_bench_T_s0.csv")
    assert rec["rpm"].mean() > healthy["rpm"].mean()
    power = rec["voltage"] * rec["current"]
    assert power.mean() < (healthy["voltage"] * healthy["current"]).mean()
    ws = load_windows(tmp_path / "w.npz")
    assert ws.windows.shape[1:] == (5, 6)
    assert set(ws.label) == {"T", "D2"}
    assert len(ws.recordings) == 4


def test_vehicle_fault_appears_at_onset(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    code = main(
        [
            "dataset",
            "sim",
            "--profile",
            "flight",
            "--duration",
            "20",
            "--conditions",
            "prop_loss",
            "--onset",
            "8",
            "--faulty-motor",
            "2",
            "-o",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    rec = read_recording(out / "flight_random_m2_prop_loss_s0.csv")
    assert rec.motors == (0, 1, 2, 3)
    assert rec.metadata["fault_onset_s"] == 8.0
    m2 = rec.motor(2)
    before, after = m2["label"][m2["t"] < 7.9], m2["label"][m2["t"] > 8.1]
    assert set(before) == {"T"}
    assert set(after) == {"prop_loss"}
    for other in (0, 1, 3):
        assert set(rec.motor(other)["label"]) == {"T"}


def test_plots_are_written(tmp_path: Path) -> None:
    require("matplotlib", "plots are the plot extra")
    out = tmp_path / "rec"
    code = main(
        [
            "dataset",
            "sim",
            "--profile",
            "constant:0.6",
            "--duration",
            "5",
            "--conditions",
            "damaged",
            "-o",
            str(out),
            "--plot",
            "--quiet",
        ]
    )
    assert code == 0
    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert len(pngs) == 5
    assert all(p.startswith("constant_0.6_s0_") for p in pngs)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--conditions", "T,D9"], "unknown 'D9'"),
        (["--profile", "nope"], "--profile 'nope': unknown"),
        (["--profile", "accuracy:ramp_9"], "no such set"),
        (["--profile", "constant:1.5"], "must be in"),
        (["--profile", "constant:0.5", "--mode", "vehicle"], "needs a 4-motor profile"),
        (["--seeds", "a,b"], "comma-separated integers"),
        (["--profile", "ulog:/nonexistent.ulg"], "nonexistent.ulg"),
        (["--profile", "flight", "--initial-soc", "0"], "--initial-soc: must be in (0, 1]"),
        (["--profile", "flight", "--initial-soc", "1.2"], "--initial-soc: must be in (0, 1]"),
        (["--profile", "constant:0.5", "--initial-soc", "0.5"], "bench supply"),
    ],
)
def test_bad_arguments_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    code = main(["dataset", "sim", "--duration", "2", "-o", str(tmp_path), "--quiet", *argv])
    err = capsys.readouterr().err
    assert code == 1
    assert message in err
    assert "Traceback" not in err


def test_existing_recordings_are_not_overwritten_silently(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [
        "dataset",
        "sim",
        "--profile",
        "constant:0.5",
        "--duration",
        "1",
        "--conditions",
        "T",
        "-o",
        str(tmp_path),
        "--quiet",
    ]
    assert main(argv) == 0
    assert main(argv) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert main([*argv, "--overwrite"]) == 0


def test_initial_soc_starts_a_flight_part_discharged(tmp_path: Path) -> None:
    argv = ["dataset", "sim", "--profile", "flight", "--duration", "3", "--conditions", "T"]
    assert main([*argv, "-o", str(tmp_path), "--quiet"]) == 0
    assert main([*argv, "--initial-soc", "0.5", "-o", str(tmp_path), "--quiet"]) == 0
    full = read_recording(tmp_path / "flight_random_m0_T_s0.csv")
    half = read_recording(tmp_path / "flight_random_m0_T_soc50_s0.csv")
    assert half["voltage"].max() < full["voltage"].min()  # 15.5 V at most, 15.9 V at least
    assert half["voltage"].mean() < full["voltage"].mean() - 1.0


def test_training_preset_covers_the_discharge() -> None:
    """The default model's data: the bench and full-battery flights as before, and flights
    from 75, 50 and 25 % charge with seeds of their own, each named by its charge."""
    import argparse  # noqa: PLC0415

    entries = PRESETS["training"]
    assert entries[:2] == (
        ("training", "healthy", (0, 1, 2), 1.0),
        ("flight", "healthy", (0, 1, 2, 3), 1.0),
    )
    assert sorted({e[3] for e in entries}) == [0.25, 0.5, 0.75, 1.0]
    flight_seeds = [s for e in entries if e[0] == "flight" for s in e[2]]
    assert len(flight_seeds) == len(set(flight_seeds))
    args = argparse.Namespace(preset="training", mode=None, duration=120.0, initial_soc=1.0)
    names = [recording_name(job, c, 0) for job in plan(args) for c in job.conditions]
    assert len(names) == len(set(names)) == 30
    assert "flight_random_m0_S1_soc75_s10.csv" in names
    assert "flight_random_m0_T_soc25_s12.csv" in names
    assert sum("_soc" in n for n in names) == 9
    assert "flight_random_m0_T_s0.csv" in names  # the full-battery names are unchanged


def test_condition_groups() -> None:
    assert parse_conditions("healthy") == ("T", "S1", "S2")
    assert parse_conditions("D2,damaged") == ("D2", "D1", "D3", "D4")
    assert len(parse_conditions("all")) == 12


def test_sim_help_teaches(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["dataset", "sim", "--help"])
    text = capsys.readouterr().out
    for word in (
        "thesis-sweep",
        "accuracy:NAME",
        "ulog:PATH",
        "--onset",
        "faults =",
        "--initial-soc",
    ):
        assert word in text
