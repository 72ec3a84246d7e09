"""The load signature (companion/detect/load.py): a propeller's torque from ESC telemetry."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from companion.detect.batch import _moving_mean, _trailing_mean
from companion.detect.config import Channel, DetectorConfig
from companion.detect.load import (
    LoadConstants,
    LoadModel,
    emf_error,
    emf_errors,
    load_error,
    load_errors,
)
from companion.detect.thermal import ThermalModel
from companion.errors import ConfigError
from companion.sim.physics import simulate
from companion.sim.vehicle_params import X500
from companion.train.adapt_command import AdaptCommandError, load_model_file, thermal_model_file


def test_the_default_constants_are_the_x500s() -> None:
    m, p, esc = X500.motor, X500.propeller, X500.esc
    lm = LoadModel()
    assert lm.ke_v_s == pytest.approx(m.ke_v_s)
    assert lm.friction_nm == pytest.approx(m.friction_torque_nm)
    assert lm.resistance_ohm == m.resistance_ohm
    assert lm.viscous_friction_nm_s == m.viscous_friction_nm_s
    assert lm.esc_efficiency == esc.efficiency
    assert lm.inertia_kg_m2 == pytest.approx(m.rotor_inertia_kg_m2 + p.inertia_kg_m2)
    assert lm.cp_static == p.cp_static
    assert lm.diameter_m == p.diameter_m
    assert lm.air_density_kg_m3 == pytest.approx(X500.air.density_kg_m3)


def _rpm(condition: str, throttle: np.ndarray) -> np.ndarray:
    """The simulated rotor's speed (rpm) that :func:`_run` reads."""
    return simulate(X500, throttle.reshape(-1, 1, 1), [[condition]], seed=3).rpm[:, 0, 0]


def _run(
    condition: str,
    throttle: np.ndarray,
    model: LoadModel | None = None,
    signal: str = "torque",
) -> np.ndarray:
    """The noise-free state of one motor on the X500's battery, as the load errors (signal
    ``torque``) or the back-EMF errors (``emf``) see it."""
    s = simulate(X500, throttle.reshape(-1, 1, 1), [[condition]], seed=3)
    rpm, volt, amp = s.rpm[:, 0, 0], s.voltage[:, 0, 0], s.current[:, 0, 0]
    model = model or LoadModel()
    if signal == "emf":
        return emf_errors(rpm, volt, amp, throttle, model, idle_throttle=0.1)
    t = np.arange(len(throttle)) / 100.0
    return load_errors(t, rpm, volt, amp, throttle, model, idle_throttle=0.1)


def test_the_adaptation_studys_datasheet_constants_are_the_airframes() -> None:
    # the study's third row adapts with what a user would write in --load-model
    from companion.analysis.detection_adaptation import (  # noqa: PLC0415
        OTHER_AIRFRAME,
        datasheet_load,
    )

    x500 = datasheet_load(LoadModel(), X500)
    assert x500.inertia_kg_m2 == pytest.approx(LoadModel().inertia_kg_m2)
    assert dataclasses.replace(x500, inertia_kg_m2=LoadModel().inertia_kg_m2) == LoadModel()
    other = datasheet_load(LoadModel(), OTHER_AIRFRAME)
    assert (other.kv_rpm_per_v, other.resistance_ohm, other.cp_static) == (920.0, 0.095, 0.050)


@pytest.mark.parametrize(
    ("condition", "torque_factor"),
    [("T", 1.0), ("D2", 0.5 * (1 + (117.0 / 127.0) ** 5)), ("prop_loss", 0.5)],
)
def test_a_steady_rotor_shows_its_propellers_torque_coefficient(
    condition: str, torque_factor: float
) -> None:
    # hover throttle, still air: the error is the torque factor the simulator applied
    e = _run(condition, np.full(600, 0.5))
    assert np.isnan(e[0])  # no previous reading
    mean = float(np.mean(e[300:]))
    if condition == "prop_loss":
        # the other blade's mass, unbalanced, pulls on the bearings with m r w^2 (a drag the
        # motor pays for too), and its shaking modulates the sampled rpm and current: less
        # than the half that is gone, still far beyond any healthy spread (measured -0.43)
        assert -0.5 < mean < -0.35
    else:
        assert mean == pytest.approx(torque_factor - 1.0, abs=0.01)


def test_the_acceleration_is_accounted_for() -> None:
    # throttle steps up and down every 0.5 s: the rotor's kinetic energy changes, the
    # propeller's torque coefficient does not; the error stays near zero once the motor runs
    u = np.where((np.arange(2000) // 50) % 2 == 0, 0.4, 0.6)
    e = _run("T", u)
    windowed = np.convolve(e[200:], np.ones(50) / 50, mode="valid")
    assert np.max(np.abs(windowed)) < 0.03
    # without the acceleration term the same rotor looks damaged and healthy in turn
    naive = _run("T", u, LoadModel(inertia_kg_m2=0.0))
    assert np.max(np.abs(naive[200:])) > 0.3


def test_one_reading_equals_the_arrays() -> None:
    rng = np.random.default_rng(0)
    n = 200
    t = np.cumsum(rng.uniform(0.008, 0.012, n))
    rpm = 6000 + rng.normal(0, 300, n)
    volt = 16 + rng.normal(0, 0.2, n)
    amp = 4 + rng.normal(0, 2, n)  # some negative: braking
    u = rng.uniform(0.0, 0.8, n)  # some below idle
    rpm[50] = np.nan
    lm = LoadModel()
    k = LoadConstants.of(lm)
    arr = load_errors(t, rpm, volt, amp, u, lm, idle_throttle=0.1)
    one = [math.nan] + [
        load_error(t[i] - t[i - 1], rpm[i - 1], rpm[i], volt[i], amp[i], u[i], k, 0.1)
        for i in range(1, n)
    ]
    np.testing.assert_allclose(np.array(one), arr, rtol=1e-12, atol=1e-12, equal_nan=True)
    assert (arr[amp * volt <= 0][1:] == 0.0).all() or np.isnan(arr[amp * volt <= 0]).any()
    assert np.isnan(arr[u < 0.1][1:]).all()
    assert np.isnan(arr[50])
    assert np.isnan(arr[51])


def test_braking_is_no_evidence() -> None:
    lm = LoadConstants.of(LoadModel())
    assert load_error(0.01, 6000.0, 5000.0, 16.0, -2.0, 0.3, lm, 0.1) == 0.0
    assert math.isnan(load_error(0.0, 6000.0, 6000.0, 16.0, 4.0, 0.5, lm, 0.1))
    assert math.isnan(load_error(0.01, 6000.0, 6000.0, 16.0, 4.0, 0.05, lm, 0.1))


def test_bad_constants_and_channels_are_refused() -> None:
    with pytest.raises(ConfigError, match="esc_efficiency"):
        LoadModel(esc_efficiency=1.5)
    with pytest.raises(ConfigError, match="kv_rpm_per_v"):
        LoadModel(kv_rpm_per_v=0.0)
    with pytest.raises(ConfigError, match="torque and emf"):
        Channel("load", "power", 10, signed=True).check()
    with pytest.raises(ConfigError, match="torque and emf"):
        Channel("one_step", "emf", 10, signed=True).check()
    Channel("load", "emf", 50, signed=True, common_mode=True).check()
    with pytest.raises(ConfigError, match="kv_tolerance"):
        LoadModel(kv_tolerance=-0.01)
    with pytest.raises(ConfigError, match="torque"):
        Channel("free_run", "torque", 10, signed=True).check()
    with pytest.raises(ConfigError, match="signed"):
        Channel("load", "torque", 10).check()
    # the constants travel with the detector's config (the calibration file)
    cfg = DetectorConfig(load=LoadModel(kv_rpm_per_v=920.0))
    assert DetectorConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ConfigError, match="resistance_ohm"):
        DetectorConfig.from_json({**cfg.to_json(), "load": {"resistance_ohm": -1.0}})


def test_stamp_jitter_and_lost_frames_do_not_read_as_acceleration() -> None:
    # a spooling rotor's readings stamped with up to 2.4 ms of jitter (within half an ESC
    # period): counted in ESC periods, the error is the one of the evenly stamped readings;
    # taken as stamped, the same rotor swings far beyond any healthy 0.1 s value
    throttle = np.where((np.arange(1000) // 50) % 2 == 0, 0.4, 0.6)
    s = simulate(X500, throttle.reshape(-1, 1, 1), [["T"]], seed=3)
    t = np.arange(1000) / 100.0
    jittered = t + np.random.default_rng(1).uniform(-0.0024, 0.0024, 1000)
    cols = (s.rpm[:, 0, 0], s.voltage[:, 0, 0], s.current[:, 0, 0], throttle)
    even = load_errors(t, *cols, LoadModel(), idle_throttle=0.1)
    rounded = load_errors(jittered, *cols, LoadModel(), idle_throttle=0.1)
    stamped = load_errors(jittered, *cols, LoadModel(telemetry_period_s=0.0), idle_throttle=0.1)
    np.testing.assert_allclose(rounded[1:], even[1:], rtol=1e-12, atol=1e-12)
    # lost frames count as the periods they span: one lost (20 ms) as two, two lost (30 ms) as
    # three, at readings where the rotor still accelerates (just after a step up); counted as
    # one period, the lost frame's reading would carry twice the acceleration (measured: it set
    # the 0.1 s window's threshold five times higher in random set-points)
    keep = np.ones(1000, bool)
    keep[[552, 654, 655]] = False
    idx = np.flatnonzero(keep)
    rpm, volt, amp = cols[0], cols[1], cols[2]
    kept = (rpm[keep], volt[keep], amp[keep], throttle[keep])
    lost = load_errors(t[keep] + jittered[keep] - t[keep], *kept, LoadModel(), idle_throttle=0.1)
    k = LoadConstants.of(LoadModel())
    for gone, periods in ((552, 2), (654, 3)):
        j = int(np.searchsorted(idx, gone + periods - 1))
        now, before = idx[j], idx[j - 1]
        assert now - before == periods
        args = (rpm[before], rpm[now], volt[now], amp[now], throttle[now])
        assert amp[now] > 0
        assert lost[j] == pytest.approx(load_error(0.01 * periods, *args, k, 0.1), rel=1e-12)
        assert lost[j] != pytest.approx(load_error(0.01, *args, k, 0.1), rel=1e-3)
        # the scalar form counts the same from the stamps themselves
        stamped_dt = jittered[now] - jittered[before]
        assert load_error(stamped_dt, *args, k, 0.1) == pytest.approx(lost[j], rel=1e-12)

    def window(e: np.ndarray) -> np.ndarray:
        return np.convolve(e[100:], np.ones(10) / 10, mode="valid")

    assert np.max(np.abs(window(even))) < 0.05
    assert np.max(np.abs(window(np.nan_to_num(lost)))) < 0.05
    assert np.max(np.abs(window(stamped))) > 0.12  # healthy flights reach about 0.07


def test_the_load_model_file_for_adapt(tmp_path: Path) -> None:
    shipped = load_model_file(Path(__file__).parent.parent / "params" / "x500_load.toml")
    for f in dataclasses.fields(LoadModel):
        assert getattr(shipped, f.name) == pytest.approx(getattr(LoadModel(), f.name), rel=1e-4)
    mine = tmp_path / "x8.toml"
    mine.write_text("[load]\nkv_rpm_per_v = 920\ninertia_kg_m2 = 9e-5\n")
    got = load_model_file(mine)
    assert (got.kv_rpm_per_v, got.inertia_kg_m2, got.resistance_ohm) == (920.0, 9e-5, 0.105)
    for text, why in (
        ("[load]\nkv = 920\n", "unknown key.*kv.*known: kv_rpm_per_v"),
        ("[load]\nkv_rpm_per_v = 'fast'\n", "must be numbers"),
        ("[load]\nesc_efficiency = 2.0\n", "esc_efficiency must be in"),
        ("[motor]\nkv_rpm_per_v = 920\n", r"no \[load\] table"),
        ("[load\n", "not a TOML file"),
    ):
        mine.write_text(text)
        with pytest.raises(AdaptCommandError, match=why):
            load_model_file(mine)
    with pytest.raises(AdaptCommandError, match="no such file"):
        load_model_file(tmp_path / "missing.toml")


def test_the_thermal_table_of_the_load_model_file(tmp_path: Path) -> None:
    shipped = thermal_model_file(Path(__file__).parent.parent / "params" / "x500_load.toml")
    assert shipped == ThermalModel()
    mine = tmp_path / "x8.toml"
    mine.write_text("[load]\nkv_rpm_per_v = 920\n")
    assert thermal_model_file(mine) is None  # the base calibration's constants stay
    mine.write_text("[load]\n[thermal]\nresistance_k_per_w = 4\n")
    got = thermal_model_file(mine)
    assert got is not None
    assert (got.resistance_k_per_w, got.capacity_j_per_k) == (4.0, 15.0)
    for text, why in (
        ("[thermal]\nr_th = 4\n", r"unknown key.*\[thermal\] r_th.*known: loss_fraction"),
        ("[thermal]\nloss_fraction = 0.9\n", "thermal model: loss_fraction must be in"),
        ("thermal = 3\n", r"no \[thermal\] table"),
    ):
        mine.write_text(text)
        with pytest.raises(AdaptCommandError, match=why):
            thermal_model_file(mine)


@pytest.mark.parametrize(
    ("condition", "expected"),
    [("T", 0.0), ("D2", 0.0), ("bearing_wear", 0.0), ("magnet_weakening", 1.0 / 1.1 - 1.0)],
)
def test_the_back_emf_constant_is_the_motors_own(condition: str, expected: float) -> None:
    """Weakened magnets (KV up 10 %) read Ke / 1.1; a shorter blade or more friction change
    the load, not the motor's constant: the same number whether the rotor holds or steps."""
    u = np.where((np.arange(1500) // 50) % 2 == 0, 0.4, 0.6)
    e = _run(condition, u, signal="emf")
    assert np.isnan(e[u < 0.1]).all()
    # a step down brakes the rotor for a few readings: no evidence (0), not a reading
    braked = e[300:] == 0.0
    assert 0 < braked.sum() < 0.1 * braked.size
    evidence = e[300:][~braked]
    # per reading a blade's ripple torque moves it by up to 2 %; on the whole, not at all
    assert np.abs(evidence - expected).max() < 0.03
    assert abs(float(np.mean(evidence)) - expected) < 0.002
    # the torque error hardly sees the magnets: the shaft power is the same whatever Ke, and
    # only the larger current's copper loss, which the nominal Ke misplaces, shows (+3 %)
    if condition == "magnet_weakening":
        torque = _run(condition, u)[300:]
        assert 0.0 < float(np.mean(torque)) < 0.05


def test_one_back_emf_reading_equals_the_arrays() -> None:
    rng = np.random.default_rng(1)
    n = 300
    rpm = 6000 + rng.normal(0, 2000, n)  # some below the rpm floor
    volt = 16 + rng.normal(0, 0.2, n)
    amp = 4 + rng.normal(0, 2, n)  # some negative: braking
    u = rng.uniform(0.0, 0.8, n)  # some below idle and below min_throttle
    rpm[10], volt[20], amp[30], u[40] = math.nan, math.nan, math.nan, math.nan
    lm = LoadModel()
    k = LoadConstants.of(lm)
    arr = emf_errors(rpm, volt, amp, u, lm, idle_throttle=0.1)
    one = [emf_error(rpm[i], volt[i], amp[i], u[i], k, 0.1) for i in range(n)]
    np.testing.assert_allclose(np.array(one), arr, rtol=1e-12, atol=1e-12, equal_nan=True)
    assert np.isnan(arr[[10, 20, 30, 40]]).all()
    assert np.isnan(arr[u < 0.1]).all()
    no_evidence = (u >= 0.1) & ((amp * volt <= 0) | (u < 0.2) | (rpm < 3000))
    no_evidence[[10, 20, 30, 40]] = False
    assert no_evidence.sum() > 20
    assert (arr[no_evidence] == 0.0).all()


@pytest.mark.parametrize(("throttle", "swing_rpm"), [(0.3, 80.0), (0.6, 600.0)])
def test_a_shaking_rotor_reads_its_lost_blade_and_its_window_its_mean_speed_at_the_ends(
    throttle: float, swing_rpm: float
) -> None:
    # a lost blade (half the torque coefficient): its imbalance modulates the measured speed
    # at the rotor's phase, by about a hundred rpm from reading to reading at 0.3 throttle
    # (about 4,200 rpm) and by over a thousand at 0.6 (8,000 rpm, nearly alternating). The
    # acceleration term, divided by the drag at the interval's two speeds, telescopes: the
    # error is the propeller's -0.5 at both (divided by the newest speed squared it read
    # -0.43 and -0.03); and the mean over four readings first (the torque channels'
    # smoothing) leaves that where it is and the 0.25 s window far steadier
    u = np.full(1000, throttle)
    e = _run("prop_loss", u)[200:]
    assert np.std(np.diff(_rpm("prop_loss", u)[200:])) > swing_rpm
    assert np.mean(e) == pytest.approx(-0.5, abs=0.03)
    active = np.ones(len(e), bool)
    plain = _moving_mean(e, active, 25)[25:]
    smoothed = _moving_mean(_trailing_mean(e, active, 4), active, 25)[25:]
    assert np.mean(smoothed) == pytest.approx(np.mean(plain), abs=0.005)
    assert np.std(smoothed) < 0.3 * np.std(plain)


def test_the_torque_smoothing_stays_inside_a_windows_run() -> None:
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0])
    run = np.array([True, True, True, True, True, False, True, True])
    got = _trailing_mean(x, run, 3)
    # fewer at a run's start (the window fills as fast as without), none across a break
    np.testing.assert_allclose(got, [1.0, 1.5, 2.0, 3.0, 4.0, np.nan, 7.0, 7.5])
    np.testing.assert_array_equal(_trailing_mean(x, run, 1)[run], x[run])


def test_a_calibration_without_the_torque_smoothing_keeps_the_plain_windows() -> None:
    cfg = DetectorConfig()
    assert cfg.torque_smoothing == 4
    old = {k: v for k, v in cfg.to_json().items() if k != "torque_smoothing"}
    # its thresholds were fitted to plain windows: it must not read smoothed ones
    assert DetectorConfig.from_json(old).torque_smoothing == 1
    assert DetectorConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ConfigError, match=r"torque_smoothing = 0 is outside 1\.\.10 readings"):
        DetectorConfig(torque_smoothing=0)
