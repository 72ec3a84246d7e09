"""companion.respond.safety and ``companion safety``: the thesis' section 5.3 numbers to its stated
precision, the closed forms against the integration, limits, bad input, the params file and
the CLI."""

from __future__ import annotations

import itertools
import json
import math
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import require

from companion.analysis import detector_response as dr
from companion.analysis.safety_plots import PlotError
from companion.cli import main
from companion.config import airframe
from companion.config.params import load_airframe_safety
from companion.errors import CompanionError, ConfigError, InputError
from companion.respond import safety as sf

AF = airframe.X500_V1
REPO = Path(__file__).resolve().parent.parent

# --- the thesis' worked numbers (section 5.3) ---------------------------------------------------


def test_eq21_eq18_worked_example() -> None:
    # "E^s = 0.05, E^f = 0.1, E_t = 0.12, n_inpf = 10 ... d^filter = 8 ... 0.01 * 8 = 0.08 s"
    d = sf.d_filter(0.05, 0.1, 0.12, 10)
    assert d == 8
    assert sf.response_time(0.01, d) == pytest.approx(0.08, abs=1e-12)


def test_eq24_terminal_velocity_from_the_thesis_constants() -> None:
    # eq. 23 with eq. 24's c_w = 2.2, A_d = 0.058487 m^2, rho = 1.225: k = 0.078811
    assert sf.drag_constant(AF) == pytest.approx(2.2 * 1.225 * 0.058487 / 2, rel=1e-12)
    assert sf.terminal_velocity(AF) == pytest.approx(math.sqrt(1.9 * 9.81 / 0.0788112), rel=1e-6)


def test_figure23_threshold_crossings() -> None:
    # "after only slightly more than 0.4 seconds of free fall, the threshold at which skull
    # fractures start occurring has already been passed, and after around 1.2 seconds ...
    # lethal impacts": stated to 0.1 s.
    t_skull = sf.time_to_energy(AF, sf.SKULL_FRACTURE_J)
    t_fatal = sf.time_to_energy(AF, sf.FATAL_J)
    assert 0.4 < t_skull < 0.5
    assert abs(t_fatal - 1.2) < 0.1
    # the introduction: "crosses the skull fracture threshold after only 0.4 seconds and
    # becomes a fatal impact after only 1.2 seconds": the same numbers from eq. 22 itself
    tr = sf.simulate(AF, 3.0, 0.01, None, method="euler")
    assert 0.4 < tr.t[np.argmax(tr.energy > sf.SKULL_FRACTURE_J)] < 0.5
    assert abs(tr.t[np.argmax(tr.energy > sf.FATAL_J)] - 1.2) < 0.1


def test_figure24_parachute_numbers() -> None:
    # "reaches a terminal velocity below the thresholds ... after approximately 2.1 seconds";
    # "the UAV has been falling for at least 13.5 meters"; "a minimum flying height of 20
    # meters ... the maximum response time ... is increased to 0.6 seconds".
    t_safe = sf.parachute_safe_time(AF, sf.THESIS_RESPONSE_S)
    h_min = sf.parachute_min_height(AF, sf.THESIS_RESPONSE_S)
    budget = sf.response_budget(AF, 20.0)
    assert round(t_safe, 1) == 2.1
    assert round(h_min, 1) == 13.5
    assert budget is not None
    assert round(budget, 1) == 0.6
    # below the skull-fracture threshold under the open canopy (the thesis' premise)
    assert sf.impact_energy(AF, sf.terminal_velocity(AF, parachute=True)) < sf.SKULL_FRACTURE_J


def test_eq26_area_matches_the_thesis_piecewise() -> None:
    # eq. 26 with the command at 0.1 s: 0 before 1.5 s, linear to 0.8938319931 at 1.6 s
    def thesis(t: float) -> float:
        if t < 1.5:
            return 0.0
        if t <= 1.6:
            return (t - 1.5) * 0.8938319931 / (1.6 - 1.5)
        return 0.89383199312

    for t in np.linspace(0.0, 3.0, 301):
        assert sf.parachute_area(AF, float(t), 0.1) == pytest.approx(thesis(float(t)), abs=1e-9)


# --- the closed forms against the integration ------------------------------------------------


def test_closed_forms_match_rk4() -> None:
    tr = sf.simulate(AF, 5.0, 0.001)
    for i in (100, 1000, 3000, 5000):
        t = float(tr.t[i])
        assert tr.v[i] == pytest.approx(sf.free_fall_velocity(AF, t), abs=1e-8)
        assert tr.h[i] == pytest.approx(sf.free_fall_height(AF, t), abs=1e-8)
        assert sf.free_fall_time(AF, float(tr.h[i])) == pytest.approx(t, abs=1e-8)
        assert sf.free_fall_impact_speed(AF, float(tr.h[i])) == pytest.approx(tr.v[i], abs=1e-7)


def test_euler_converges_to_rk4() -> None:
    fine = sf.simulate(AF, 3.0, 0.0005, 0.1, method="euler")
    rk = sf.simulate(AF, 3.0, 0.0005, 0.1)
    assert np.max(np.abs(fine.v - rk.v)) < 0.02


def test_parachute_height_answers_match_the_integration() -> None:
    tr = sf.simulate(AF, 6.0, 0.0005, 0.1)
    for h in (5.0, 11.0, 11.2, 13.0, 20.0):
        v = float(np.interp(h, tr.h, tr.v))
        assert sf.parachute_impact_speed(AF, h, 0.1) == pytest.approx(v, abs=2e-3)
    # the safe point: from there on the speed stays under both limits
    t_safe = sf.parachute_safe_time(AF, 0.1)
    v_lim = min(
        sf.speed_for_energy(AF, sf.SKULL_FRACTURE_J),
        (1 + sf.SETTLE_TOLERANCE) * sf.terminal_velocity(AF, parachute=True),
    )
    after = tr.t >= t_safe + 1e-3
    before = (tr.t > 1.6) & (tr.t <= t_safe - 1e-3)
    assert np.all(tr.v[after] <= v_lim)
    assert np.all(tr.v[before] > v_lim)
    assert float(np.interp(t_safe, tr.t, tr.h)) == pytest.approx(
        sf.parachute_min_height(AF, 0.1), abs=2e-3
    )


# --- limits and monotonicity -----------------------------------------------------------------


def test_zero_height_and_terminal_limits() -> None:
    assert sf.free_fall_impact_speed(AF, 0.0) == 0.0
    assert sf.free_fall_height(AF, 0.0) == 0.0
    assert sf.free_fall_time(AF, 0.0) == 0.0
    vt = sf.terminal_velocity(AF)
    assert sf.free_fall_impact_speed(AF, 1e4) == pytest.approx(vt, rel=1e-12)
    assert sf.free_fall_velocity(AF, 1e3) == pytest.approx(vt, rel=1e-12)
    assert np.isfinite(sf.free_fall_height(AF, 1e4))  # no overflow in ln cosh
    # very high: under the canopy at its terminal velocity
    v_open = sf.terminal_velocity(AF, parachute=True)
    assert sf.parachute_impact_speed(AF, 500.0, 0.1) == pytest.approx(v_open, rel=1e-9)


def test_monotone_in_height_and_response() -> None:
    hs = np.linspace(0.0, 60.0, 61)
    e = [sf.free_fall_impact_energy(AF, float(h)) for h in hs]
    assert all(b > a for a, b in itertools.pairwise(e))
    mins = [sf.parachute_min_height(AF, r) for r in (0.0, 0.1, 0.3, 0.6, 1.0)]
    assert all(b > a for a, b in itertools.pairwise(mins))
    budgets = [sf.response_budget(AF, h) for h in (15.0, 20.0, 30.0, 60.0)]
    assert all(b is not None for b in budgets)
    assert all(b > a for a, b in itertools.pairwise(budgets))  # type: ignore[operator]


def test_max_termination_height_is_where_the_energy_is_reached() -> None:
    for j in (sf.SKULL_FRACTURE_J, sf.FATAL_J, 200.0):
        h = sf.max_termination_height(AF, j)
        assert sf.free_fall_impact_energy(AF, h) == pytest.approx(j, rel=1e-9)
    # above the terminal energy (225 J) no height reaches it
    assert sf.max_termination_height(AF, 300.0) == math.inf
    assert sf.time_to_energy(AF, 300.0) == math.inf


def test_budget_bands() -> None:
    h_term = sf.max_termination_height(AF)
    assert sf.response_budget(AF, h_term * 0.9) == math.inf  # free fall is safe
    assert sf.response_budget(AF, 5.0) is None  # too low for any parachute, too high to drop
    # the budget is the response at which the minimum height is the flight height
    b = sf.response_budget(AF, 30.0)
    assert b is not None
    assert sf.parachute_min_height(AF, b) == pytest.approx(30.0, abs=0.01)


def test_heavy_aircraft_canopy_too_small() -> None:
    heavy = replace(AF, mass_kg=3.0)  # 34 J under the canopy
    assert sf.parachute_min_height(heavy, 0.1) == math.inf
    assert sf.parachute_safe_time(heavy, 0.1) == math.inf
    assert sf.response_budget(heavy, 100.0) is None


def test_no_parachute() -> None:
    bare = replace(AF, canopy_area_m2=0.0)
    assert sf.response_budget(bare, 20.0) is None
    with pytest.raises(InputError, match="no parachute"):
        sf.parachute_min_height(bare, 0.1)
    a = sf.assess_height(bare, 20.0)
    assert a.parachute_energy_j is None
    assert a.parachute_min_height_m is None
    assert not a.termination_safe


def test_instant_unfolding_and_early_opening() -> None:
    # a canopy that snaps open at once, at the start or at the end of eq. 26's unfolding,
    # brackets the linear unfolding
    late = replace(AF, unfold_time_s=0.0)
    early = replace(AF, deploy_time_s=1.4, unfold_time_s=0.0)
    h = sf.parachute_min_height(AF, 0.1)
    assert sf.parachute_min_height(early, 0.1) < h < sf.parachute_min_height(late, 0.1)
    # a canopy open before the fall gets dangerous: safe from any height
    quick = replace(AF, deploy_time_s=0.2, unfold_time_s=0.1)
    assert sf.parachute_min_height(quick, 0.0) == 0.0
    assert sf.response_budget(quick, 3.0) is not None


def test_d_filter_cases() -> None:
    assert sf.d_filter(0.0, 0.5, 1.0, 10) == 5  # exactly 5 in exact arithmetic: not 6
    assert sf.d_filter(0.05, 0.1, 0.1, 10) is None  # never above the threshold
    assert sf.d_filter(0.05, 0.1, 100.0, 10) == 1
    assert sf.response_time(0.01, 8, confirm_samples=10) == pytest.approx(0.17)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((0.1, 0.1, 0.2, 10), "above the healthy level"),
        ((0.0, 0.1, 0.2, 0), "n_inpf"),
        ((0.0, 0.1, math.nan, 10), "finite"),
    ],
)
def test_d_filter_refuses(args: tuple[float, float, float, int], match: str) -> None:
    with pytest.raises(InputError, match=match):
        sf.d_filter(*args)


def test_bad_values_refused() -> None:
    with pytest.raises(InputError, match="height"):
        sf.free_fall_impact_speed(AF, -1.0)
    with pytest.raises(InputError, match="dt"):
        sf.simulate(AF, 1.0, 0.0)
    with pytest.raises(ConfigError, match=r"^safety\.mass_kg = 0\.0 is outside 0\.05\.\.50 kg$"):
        airframe.AirframeSafety(mass_kg=0.0)
    with pytest.raises(ConfigError, match="unfold_time_s"):
        airframe.AirframeSafety(deploy_time_s=0.1, unfold_time_s=0.2)
    with pytest.raises(ConfigError, match="number"):
        airframe.AirframeSafety(mass_kg="2")  # type: ignore[arg-type]


# --- params files --------------------------------------------------------------------------


def test_shipped_params_are_the_thesis_defaults() -> None:
    path = airframe.shipped_params_path()
    assert path.name == "x500_v1.toml"
    assert load_airframe_safety(path) == AF


def test_params_partial_table_keeps_defaults(tmp_path: Path) -> None:
    p = tmp_path / "v.toml"
    p.write_text("[safety]\nmass_kg = 2.5\n[other]\nx = 1\n")
    assert load_airframe_safety(p) == replace(AF, mass_kg=2.5)  # other tables: not looked at


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("[safety]\nmass = 2.0\n", r"unknown key safety\.mass \(known: mass_kg"),
        ('[safety]\nmass_kg = "2"\n', r"mass_kg must be a number in 0.05..50 kg"),
        ("[safety]\nmass_kg = true\n", r"mass_kg must be a number"),
        (
            "[safety]\ndrag_coefficient = 9.0\n",
            r"safety\.drag_coefficient = 9\.0 is outside 0\.1\.\.3$",
        ),
        ("[safety]\ndeploy_time_s = 0.05\n", r"unfold_time_s .* cannot exceed"),
        ("[vehicle]\nmass_kg = 2.0\n", r"no \[safety\] table"),
        ("[safety\n", r"not valid TOML"),
    ],
)
def test_params_refused_naming_file_and_key(tmp_path: Path, body: str, match: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(body)
    with pytest.raises(ConfigError, match=match) as info:
        load_airframe_safety(p)
    assert str(info.value).startswith(f"{p}: ")


def test_params_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_airframe_safety(tmp_path / "none.toml")


def test_shipped_params_document_every_field() -> None:
    text = airframe.shipped_params_path().read_text()
    for name, spec in airframe.AIRFRAME_FIELDS.items():
        assert re.search(rf"^{name} = ", text, re.M), name
        assert f"Range {spec.low:g}..{spec.high:g}" in text, name


# --- the shipped detector (eq. 21 from the calibration and the benchmark) -------------------


def _report_rows(kind: str) -> dict[str, dict[str, float]]:
    """The closed-loop benchmark report's separability rows of ``kind`` ("-" left out)."""
    text = (REPO / "docs" / "evaluation-detection-closed.md").read_text()
    header = next(ln for ln in text.splitlines() if ln.startswith("| kind | channel | threshold"))
    classes = [c.strip() for c in header.strip("|").split("|")][4:]
    out = {}
    for ln in text.splitlines():
        if ln.startswith(f"| {kind} | "):
            cells = [c.strip() for c in ln.strip("|").split("|")]
            out[cells[1]] = {
                c: float(v) for c, v in zip(classes, cells[4:], strict=True) if v != "-"
            }
    return out


def test_class_medians_are_the_benchmark_report() -> None:
    flight = _report_rows("flight")
    assert flight == dr.FLIGHT_CLASS_MEDIANS
    # every channel of the shipped detector has its statistics
    cal = json.loads(sf_calibration_path().read_text())
    assert {c["name"] for c in cal["channels"]} == set(flight)
    # a stopped motor has none in closed-loop flight: the random set-points' rows
    assert all("motor_stop" not in m for m in flight.values())
    random = _report_rows("random")
    assert {ch: m["motor_stop"] for ch, m in random.items()} == dr.STOPPED_MOTOR_MEDIANS


def test_detector_response_from_the_shipped_calibration() -> None:
    det = dr.detector_response(None)
    assert det.confirm_samples == 10
    by = {(r.channel, r.fault): r for r in det.channels}
    r = by[("one_step.power.50", "motor_stop")]
    expect = math.ceil(50 * (r.e_f - r.e_s) / (r.e_t - r.e_s))
    assert r.d_filter == expect
    assert r.response_s == pytest.approx(0.01 * (expect + 9))
    assert r.response_bound_s is not None
    assert r.response_s is not None
    assert r.response_bound_s >= r.response_s  # E_s = 0 is the slower bound
    # the load signature finds damaged propellers; a 2 mm chip stays below every threshold
    assert det.fastest["D1"] is None
    d2 = det.fastest["D2"]
    assert d2 is not None
    assert d2.channel.startswith("load.torque.")
    for fault in dr.FALLING_CLASSES:
        best = det.fastest[fault]
        assert best is not None
        assert best.response_s is not None
        assert best.response_s < 0.25, fault  # the benchmark measures 0.11 / 0.15 s medians


def test_a_falling_class_the_detector_misses_is_named_not_dropped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # thresholds above every prop_loss median (<= 0.51) but below a stopped motor's (>= 0.86
    # on the model channels): eq. 21 finds the stopped motor only
    cal = json.loads(sf_calibration_path().read_text())
    for c in cal["channels"]:
        c["threshold"] = 0.6
    path = tmp_path / "c.json"
    path.write_text(json.dumps(cal))
    assert main(["safety", "--calibration", str(path), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["detector"]["classes"]["prop_loss"] is None
    assert r["falling_classes_not_covered"] == ["prop_loss"]
    assert "prop_loss" not in r["response_source"]
    assert main(["safety", "--calibration", str(path)]) == 0
    out = capsys.readouterr().out
    assert "WARNING: eq. 21 finds no channel of this detector for prop_loss" in out
    # a measured delay given by the user covers every class
    assert main(["safety", "--calibration", str(path), "--response-time", "0.3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["falling_classes_not_covered"] == []


def sf_calibration_path() -> Path:
    return REPO / "models" / "default" / "rnn-1x72.calibration.json"


# --- the CLI -------------------------------------------------------------------------------


def test_cli_report(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["safety"]) == 0
    out = capsys.readouterr().out
    assert "answer:" in out
    assert "fly at least" in out
    assert "motor_stop" in out


def test_cli_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["safety", "--height", "20", "--response-time", "0.1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["at_height"]["response_budget_s"] == pytest.approx(0.6, abs=0.05)
    assert r["parachute"]["min_height_at_response_m"] == pytest.approx(13.5, abs=0.05)
    assert r["thesis_check"]["d_filter_example"] == 8
    assert r["at_height"]["termination_safe"] is False
    assert r["at_height"]["parachute_safe"] is True
    assert r["detector"]["classes"]["D1"] is None
    assert r["free_fall"]["max_termination_height_m"] == pytest.approx(
        sf.max_termination_height(AF), rel=1e-12
    )


def test_cli_json_inf_is_a_string(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["safety", "--mass", "3", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["parachute"]["min_height_at_response_m"] == "inf"
    assert r["at_height"]["response_budget_s"] is None


def test_cli_params_and_override(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "v.toml"
    p.write_text("[safety]\nmass_kg = 1.5\n")
    assert main(["safety", "--params", str(p), "--area", "0.07", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["airframe"]["mass_kg"] == 1.5
    assert r["airframe"]["frontal_area_m2"] == 0.07
    assert str(p) in r["airframe_source"]


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--mass", "-1"], r"--mass: safety\.mass_kg = -1\.0 is outside 0\.05\.\.50 kg"),
        (["--unfold-time", "3"], "cannot exceed deploy_time_s"),
        (["--params", "/nonexistent/x.toml"], "cannot read"),
        (["--calibration", "/nonexistent/c.json"], "c.json"),
    ],
)
def test_cli_bad_values_one_line(
    argv: list[str], match: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["safety", *argv]) == 1
    err = capsys.readouterr().err
    assert re.search(match, err)
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_cli_argparse_refuses_negative_height(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["safety", "--height", "-3"])
    assert info.value.code == 2
    assert "--height" in capsys.readouterr().err


def test_cli_plots(tmp_path: Path) -> None:
    require("matplotlib", "plots are the plot extra")
    assert main(["safety", "--plots", str(tmp_path / "img")]) == 0
    names = sorted(p.name for p in (tmp_path / "img").iterdir())
    assert names == ["safety_budget.png", "safety_energy_height.png", "safety_fall.png"]


def test_cli_plots_without_matplotlib(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # a None entry in sys.modules makes `import matplotlib` raise ImportError
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", None)
    assert main(["safety", "--plots", str(tmp_path)]) == 1
    assert "companion[plot]" in capsys.readouterr().err


def test_errors_are_companion_errors() -> None:
    assert issubclass(PlotError, CompanionError)


def test_safety_is_a_low_floor_module() -> None:
    # the response stage and the mock vehicle import it: it must not pull in the detector,
    # the model or matplotlib (only the airframe's parameters, which it computes with)
    import subprocess  # noqa: PLC0415

    code = (
        "import sys, companion.respond.safety; "
        "bad = [m for m in sys.modules if m.startswith(('companion.', 'matplotlib')) "
        "and m not in ('companion.respond', 'companion.respond.safety', 'companion.config', "
        "'companion.config.airframe', 'companion.config.spec', 'companion.errors')]; print(bad)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"
