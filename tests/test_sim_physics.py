"""The simulator against what the thesis measured (2.4) and what physics demands."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.sim import physics
from companion.sim.conditions import (
    BLADE_CUTS,
    CONDITIONS,
    PROPELLERS,
    effect,
    is_condition,
    louder,
    parse_condition,
)
from companion.sim.physics import MotorState, simulate
from companion.sim.sensors import KELVIN, sense
from companion.sim.vehicle_params import X500

G = 9.81


def _steady(u: float, conditions: list[str], n: int = 600, **kw: object) -> MotorState:
    throttle = np.full((n, 1, len(conditions)), u)
    return simulate(X500.with_bench_supply(15.2), throttle, [conditions], **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("u", [0.3, 0.5, 0.7])
def test_more_damage_turns_faster_and_draws_less_power(u: float) -> None:
    st = _steady(u, ["T", "D1", "D3", "D2", "D4"])
    rpm = st.rpm[300:, 0].mean(axis=0)
    power = (st.voltage * st.current)[300:, 0].mean(axis=0)
    # D1 < D3 < D2 ~ D4 in blade removed: rpm rises and power falls with it
    assert rpm[0] < rpm[1] < rpm[2] < rpm[3]
    assert power[0] > power[1] > power[2] > power[3]
    assert rpm[4] > rpm[2]
    assert power[4] < power[2]
    assert 0.10 < (power[0] - power[4]) / power[0] < 0.20  # D4: 5 mm off both, of 127 mm


@pytest.mark.parametrize("u", [0.5, 0.6, 0.75])
def test_d2_varies_most_as_reported(u: float) -> None:
    """Thesis 2.4/5.2: D2 (one-sided) has a much larger variance in the reported telemetry,
    clearly so "when the motor speed set-points are in the higher part of the spectrum"."""
    st = _steady(u, ["T", "D1", "D2", "D3", "D4"], n=1500)
    tel = sense(st, X500, seed=2)
    var = (tel.voltage * tel.current)[300:, 0].var(axis=0)
    assert var[2] == var.max()
    assert var[2] > 2.0 * max(var[0], var[1], var[4])
    rpm_var = tel.rpm[300:, 0].var(axis=0)
    assert rpm_var[2] > 2.0 * max(rpm_var[0], rpm_var[1], rpm_var[4])


def test_x500_hovers_near_half_throttle() -> None:
    us = np.linspace(0.3, 0.7, 41)  # 41 single-motor stands at a mid-discharge 15.2 V
    throttle = np.broadcast_to(us[None, :, None], (400, len(us), 1))
    st = simulate(X500.with_bench_supply(15.2), throttle, [["T"]] * len(us))
    thrust = st.thrust[-1, :, 0]
    hover = float(np.interp(X500.mass_kg * G / 4, thrust, us))
    assert 0.42 < hover < 0.55


def test_climb_and_descent_change_rpm_and_current_at_fixed_throttle() -> None:
    n = 600
    throttle = np.full((n, 3, 1), 0.5)
    axial = np.broadcast_to(np.array([0.0, 4.0, -4.0])[None, :, None], (n, 3, 1))
    st = simulate(X500.with_bench_supply(15.2), throttle, [["T"]] * 3, axial_speed=axial)
    rpm, cur = st.rpm[-1, :, 0], st.current[-1, :, 0]
    assert rpm[1] > rpm[0] > rpm[2]  # climbing unloads the propeller
    assert cur[1] < cur[0] < cur[2]


def test_battery_sags_under_load_and_discharges() -> None:
    n = 3000
    throttle = np.full((n, 1, 4), 0.7)
    throttle[:50] = 0.0  # half a second at rest: the open-circuit voltage of a full pack
    st = simulate(X500, throttle, [["T"] * 4])
    v = st.voltage[:, 0, 0]
    assert v[10] > 16.7
    assert v[-1] < v[100]  # discharge over 30 s
    assert v[100] < X500.battery.v_full - 0.1  # sag under ~45 A


def test_initial_soc_starts_the_battery_part_discharged() -> None:
    """``BatteryParams.initial_soc``: a pack at 30 % starts at its open-circuit voltage there
    and sags from it, well below a full one; the default (1.0) is a full pack."""
    n = 300
    throttle = np.full((n, 1, 4), 0.5)
    throttle[:50] = 0.0
    low = replace(X500, battery=replace(X500.battery, initial_soc=0.3))
    full = simulate(X500, throttle, [["T"] * 4]).voltage[:, 0, 0]
    part = simulate(low, throttle, [["T"] * 4]).voltage[:, 0, 0]
    assert X500.battery.initial_soc == 1.0
    assert part[10] == pytest.approx(low.battery.open_circuit_v(0.3), abs=0.01)
    assert part[10] < full[10] - 1.0  # 14.9 against 16.8 V at rest
    assert (part[60:] < full[60:] - 1.0).all()  # and under load
    # a bench supply ignores the battery's charge
    bench = simulate(low.with_bench_supply(15.2), throttle[:, :, :1], [["T"]]).voltage
    assert bench[10, 0, 0] == pytest.approx(15.2, abs=0.05)


@pytest.mark.parametrize("soc", [0.0, -0.1, 1.5, float("nan")])
def test_initial_soc_out_of_range_is_a_clear_error(soc: float) -> None:
    bad = replace(X500, battery=replace(X500.battery, initial_soc=soc))
    with pytest.raises(ValueError, match=r"initial_soc must be in \(0, 1\]"):
        simulate(bad, np.zeros((2, 1, 4)), [["T"] * 4])


def test_motor_stop_and_prop_loss_at_onset() -> None:
    n = 800
    st = simulate(
        X500.with_bench_supply(15.2),
        np.full((n, 1, 3), 0.5),
        [["T", "motor_stop", "prop_loss"]],
        onset_s=np.array([[np.nan, 4.0, 4.0]]),
    )
    before, after = slice(300, 400), slice(700, 800)
    assert not st.faulted[350, 0, 1]
    assert st.faulted[750, 0, 1]
    assert st.rpm[after, 0, 1].max() < 50 < st.rpm[before, 0, 1].min()
    assert st.current[after, 0, 2].mean() < 0.7 * st.current[before, 0, 2].mean()
    assert st.rpm[after, 0, 2].mean() > st.rpm[before, 0, 2].mean()


def test_hot_esc_runs_hotter() -> None:
    st = _steady(0.7, ["T", "hot_esc"], n=6000)
    assert st.temperature[-1, 0, 1] > st.temperature[-1, 0, 0] + 2.0


def test_damage_sizes_are_the_thesis_ones() -> None:
    assert BLADE_CUTS["D2"].blade_a_mm == 10.0
    assert BLADE_CUTS["D2"].blade_b_mm == 0.0
    assert (BLADE_CUTS["D4"].blade_a_mm, BLADE_CUTS["D4"].blade_b_mm) == (5.0, 5.0)
    assert X500.propeller.diameter_m == pytest.approx(0.254)


def test_every_condition_has_an_effect_and_unknown_is_named() -> None:
    for c in CONDITIONS:
        effect(c, X500.propeller, X500.arm_blockage)
    with pytest.raises(ValueError, match="unknown condition 'D9'"):
        effect("D9", X500.propeller, X500.arm_blockage)
    assert set(PROPELLERS) == {"T", "S1", "S2", "D1", "D2", "D3", "D4"}


def test_a_louder_damage_scales_every_departure_from_healthy() -> None:
    d2 = effect("D2", X500.propeller, X500.arm_blockage)
    loud = effect(louder("D2", 4.0), X500.propeller, X500.arm_blockage)
    assert louder("D2", 4.0) == "D2*4"
    assert louder("D2", 1.0) == "D2"
    assert 1.0 - loud.thrust_factor == pytest.approx(4.0 * (1.0 - d2.thrust_factor))
    assert 1.0 - loud.torque_factor == pytest.approx(4.0 * (1.0 - d2.torque_factor))
    assert loud.ripple_torque_frac == pytest.approx(4.0 * d2.ripple_torque_frac)
    assert loud.imbalance_kg_m == pytest.approx(4.0 * d2.imbalance_kg_m)
    assert parse_condition("D3*2.5") == ("D3", 2.5)
    assert parse_condition("T") == ("T", 1.0)
    assert is_condition("D1*2")
    assert not is_condition("D9*2")


@pytest.mark.parametrize(
    ("label", "message"),
    [
        ("prop_loss*2", "only blade damage"),
        ("D2*x", "not a number"),
        ("D2*0", "finite and > 0"),
        ("D2*inf", "finite and > 0"),
        ("D2*5", "is a lost blade, not a damaged one"),  # torque 0.16 of a healthy blade's
        ("D9*2", "unknown condition 'D9'"),
    ],
)
def test_a_louder_damage_that_cannot_be_is_refused(label: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        effect(label, X500.propeller, X500.arm_blockage)


def test_averaged_ripple_matches_a_fine_integration(monkeypatch: pytest.MonkeyPatch) -> None:
    """The averaged ripple at 100 Hz steps against 40 kHz steps with the ripple torque in the
    dynamics: the sampled mean and spread of rpm and current agree. The vibration term is the
    same in both and would hide the ripple, so it is off here."""
    monkeypatch.setattr(physics, "VIBRATION_COUPLING_PER_N", 0.0)
    monkeypatch.setattr(physics, "VIBRATION_RPM_COUPLING_PER_N", 0.0)
    n = 400
    throttle = np.full((n, 1, 2), 0.6)
    params = X500.with_bench_supply(15.2)
    fast = simulate(params, throttle, [["D2", "prop_loss"]], seed=4)
    fine = simulate(
        params, throttle, [["D2", "prop_loss"]], seed=4, substeps=400, ripple_in_dynamics=True
    )
    late = slice(200, None)
    for a, b in ((fast.rpm, fine.rpm), (fast.current, fine.current)):
        np.testing.assert_allclose(a[late].mean(axis=0), b[late].mean(axis=0), rtol=2e-3)
        assert (a[late].std(axis=0) > 0).all()
        np.testing.assert_allclose(a[late].std(axis=0), b[late].std(axis=0), rtol=0.02)


def test_sensor_effects() -> None:
    st = _steady(0.5, ["T", "D2"], n=3000)
    tel = sense(st, X500, seed=1)
    # rpm is an integer (int18); V, A and kelvin are float16 values
    assert np.array_equal(tel.rpm, np.rint(tel.rpm))
    for x in (tel.voltage, tel.current, tel.temperature + KELVIN):
        assert np.array_equal(x, x.astype(np.float16).astype(np.float64))
    # times increase per ESC with jitter around 10 ms
    dt = np.diff(tel.t, axis=0)
    assert (dt > 0).all()
    assert 0.0002 < dt.std() < 0.002
    assert abs(dt.mean() - 0.01) < 1e-4
    # a stopped rotor reads exactly 0
    still = _steady(0.0, ["T"], n=50)
    assert (sense(still, X500, seed=1).rpm == 0).all()
    # some frames are lost, not many
    assert 0 < (~tel.present).sum() < 0.01 * tel.present.size
    assert (np.diff(tel.error_count, axis=0) >= 0).all()


def test_sensors_are_deterministic_per_seed() -> None:
    st = _steady(0.5, ["T"], n=200)
    a, b, c = sense(st, X500, seed=3), sense(st, X500, seed=3), sense(st, X500, seed=4)
    np.testing.assert_array_equal(a.rpm, b.rpm)
    assert not np.array_equal(a.rpm, c.rpm)


def test_stepping_the_bank_is_simulate() -> None:
    """Live ESC nodes step a MotorBank; recorded runs call simulate: one physics."""
    n = 300
    rng = np.random.default_rng(0)
    throttle = np.clip(0.5 + 0.1 * rng.standard_normal((n, 2, 1)), 0, 1)
    onset = np.array([[np.nan], [1.0]])
    whole = simulate(X500, throttle, [["T"], ["D2"]], onset_s=onset, seed=7)
    bank = physics.MotorBank(X500, [["T"], ["D2"]], onset_s=onset, seed=7)
    for k in range(n):
        s = bank.step(throttle[k])
        assert s.t == pytest.approx(k / 100)
        np.testing.assert_array_equal(s.rpm, whole.rpm[k])
        np.testing.assert_array_equal(s.current, whole.current[k])
        np.testing.assert_array_equal(s.faulted, whole.faulted[k])


@pytest.mark.parametrize("control", ["duty", "speed"])
def test_one_motor_on_floats_is_the_bank_bit_for_bit(control: str) -> None:
    """A simulated ESC node steps its one motor with MotorBank.step_one (floats, for speed):
    every condition, out-of-range throttles, a fault striking mid-run, the same bits as step."""
    params = X500.with_bench_supply(15.2)
    params = replace(params, esc=replace(params.esc, control=control))
    rng = np.random.default_rng(5)
    u = np.concatenate([np.zeros(20), np.linspace(0.0, 1.0, 60), rng.uniform(-0.2, 1.2, 140)])
    for i, condition in enumerate(CONDITIONS):
        onset = np.array([[0.5]]) if i % 2 else None
        arrays = physics.MotorBank(params, [[condition]], onset_s=onset, seed=i)
        floats = physics.MotorBank(params, [[condition]], onset_s=onset, seed=i)
        for k, uk in enumerate(u):
            if k == 150:
                for bank in (arrays, floats):
                    bank.set_condition(0, "motor_stop" if i % 3 else "prop_loss", 1.6)
            a, b = arrays.step(np.array([[uk]])), floats.step_one(float(uk))
            assert a.t == b.t
            for name in ("rpm", "voltage", "current", "temperature", "thrust", "faulted", "torque"):
                x, y = getattr(a, name), getattr(b, name)
                assert (x.dtype, x.shape, x.tobytes()) == (y.dtype, y.shape, y.tobytes()), (
                    condition,
                    k,
                    name,
                    x,
                    y,
                )
        for name in ("w", "phase", "temp", "i_m", "_speed_integ"):
            assert getattr(arrays, name).tobytes() == getattr(floats, name).tobytes(), name


def test_sensor_bank_reads_like_sense() -> None:
    from companion.sim.sensors import SensorBank  # noqa: PLC0415 (beside its test)

    bank = physics.MotorBank(X500, [["T", "D2"]], seed=3)
    sensors = SensorBank(X500, (1, 2), seed=3)
    rows = [sensors.read(bank.step(np.full((1, 2), 0.6))) for _ in range(500)]
    rpm = np.array([r[0] for r in rows])[250:, 0]
    assert np.array_equal(rpm, np.rint(rpm))
    volts = np.array([r[1] for r in rows])
    assert np.array_equal(volts, volts.astype(np.float16).astype(np.float64))
    assert rpm[:, 1].mean() > rpm[:, 0].mean()  # D2 turns faster
    assert rpm[:, 1].std() > 2 * rpm[:, 0].std()


def test_one_esc_read_on_floats_is_the_bank_read(monkeypatch: pytest.MonkeyPatch) -> None:
    """A simulated ESC node reads its motor with SensorBank.read_one (floats, for speed): the
    same noise draws, quantizations (rpm below MIN_RPM, float16 saturation) and error counter
    as read."""
    from companion.sim import sensors  # noqa: PLC0415
    from companion.sim.physics import Sample  # noqa: PLC0415

    monkeypatch.setattr(sensors, "ERROR_RATE_PER_SAMPLE", 0.01)  # the counter moves
    arrays, floats = (
        sensors.SensorBank(X500, (1, 1), seed=4),
        sensors.SensorBank(X500, (1, 1), seed=4),
    )
    rng = np.random.default_rng(0)
    for k in range(6_000):
        values = (rng.uniform(0, 120) if k % 2 else rng.uniform(0, 2e5),
                  rng.uniform(10, 17) if k % 5 else rng.uniform(0, 7e4),
                  rng.uniform(-1e5, 1e5) if k % 3 == 0 else rng.uniform(-5, 40),
                  rng.uniform(-20, 150))  # fmt: skip
        rpm, volts, amps, temp = (np.array([[v]]) for v in values)
        s = Sample(0.0, rpm, volts, amps, temp, np.zeros((1, 1)), np.zeros((1, 1), bool))
        a, b = arrays.read(s), floats.read_one(s)
        got = tuple(float(x[0, 0]) for x in a[:4])
        assert np.array(got).tobytes() == np.array(b[:4]).tobytes(), (k, got, b)
        assert int(a[4][0, 0]) == b[4]
    assert b[4] > 20
    with pytest.raises(ValueError, match="one ESC"):
        sensors.SensorBank(X500, (1, 2)).read_one(s)


def test_closed_loop_esc_holds_speed_and_damage_shows_in_current() -> None:
    from dataclasses import replace  # noqa: PLC0415

    params = X500.with_bench_supply(16.0)
    params = replace(params, esc=replace(params.esc, control="speed"))
    st = simulate(params, np.full((400, 1, 2), 0.5), [["T", "D4"]])
    target = 0.5 * params.esc.max_rpm
    np.testing.assert_allclose(st.rpm[300:, 0].mean(axis=0), target, rtol=2e-3)
    cur = st.current[300:, 0].mean(axis=0)
    assert cur[1] < 0.9 * cur[0]  # same speed, less load: less current
    with pytest.raises(ValueError, match=r"esc\.control"):
        physics.MotorBank(replace(X500, esc=replace(X500.esc, control="foc")), [["T"]])
