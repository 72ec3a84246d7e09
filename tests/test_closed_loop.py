"""The closed-loop vehicle (companion.sim.closed_loop): controller stability, the allocation's
saturation and priorities, a damaged rotor's compensation, a lost rotor, the energy balance
and the injected clock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.sim.clock import ScaledClock, VirtualClock
from companion.sim.closed_loop import ClosedLoop, ClosedLoopResult, fly
from companion.sim.control import ControllerGains, Mixer, allocate
from companion.sim.flight import simulate_flight
from companion.sim.mission import Leg, Mission, Noise, random_mission
from companion.sim.vehicle import G, thrust_map
from companion.sim.vehicle_params import X500

CALM = Noise(gyro_rad_s=0.0, velocity_m_s=0.0)


def hover_mission(hold_s: float = 60.0, altitude_m: float = 10.0) -> Mission:
    return Mission(
        name="hover",
        takeoff_altitude_m=altitude_m,
        legs=(Leg("hover", hold_s, altitude_m),),
        noise=CALM,
        trims=False,
    )


def effectiveness() -> tuple[Mixer, np.ndarray]:
    tmap = thrust_map(X500)
    k = tmap.slope(tmap.throttle_for(X500.mass_kg * G / 4))
    pos = np.asarray(X500.rotor_positions_m)
    spin = np.asarray(X500.rotor_spin)
    b = np.stack([-pos[:, 1] * k, pos[:, 0] * k, spin * tmap.yaw_moment_m * k, np.full(4, k)])
    return Mixer.for_vehicle(X500, k, tmap.yaw_moment_m), b


@pytest.fixture(scope="module")
def faults() -> ClosedLoopResult:
    """Four vehicles hovering at 10 m; at 20 s motor 0 gets nothing, half a propeller, a
    stopped motor, D2."""
    conds = [["T"] * 4, ["prop_loss", "T", "T", "T"], ["motor_stop", "T", "T", "T"]]
    conds.append(["D2", "T", "T", "T"])
    onset = np.full((4, 4), np.nan)
    onset[1:, 0] = 20.0
    return fly([hover_mission()] * 4, conds, 32.0, onset_s=onset, seeds=[0] * 4)


def window(r: ClosedLoopResult, a: float, b: float) -> np.ndarray:
    t = r.motors.t[:, 0, 0]
    return (t >= a) & (t < b)


# -- allocation ---------------------------------------------------------------------------------


def test_mixer_inverts_the_effectiveness() -> None:
    mixer, b = effectiveness()
    mix = np.stack([mixer.roll, mixer.pitch, mixer.yaw, mixer.thrust], axis=1)
    np.testing.assert_allclose(b @ mix, np.eye(4), atol=1e-9)


def test_allocation_keeps_outputs_in_range_and_roll_pitch_before_yaw() -> None:
    mixer, b = effectiveness()
    rng = np.random.default_rng(0)
    torque = rng.normal(0.0, [0.6, 0.6, 0.4], (500, 3))
    thrust = rng.uniform(0.0, 60.0, 500)
    u = allocate(mixer, torque, thrust)
    assert u.min() >= 0.0
    assert u.max() <= 1.0
    got = u @ b.T  # roll, pitch, yaw, thrust delivered
    # where roll and pitch fit at the collective, they are delivered exactly even when the
    # yaw demand is cut (yaw has the lowest priority)
    rp = torque[:, :1] * mixer.roll + torque[:, 1:2] * mixer.pitch
    coll = thrust[:, None] * mixer.thrust
    fits = ((coll + rp) >= 0.0).all(axis=1) & ((coll + rp) <= 1.0).all(axis=1)
    # yaw and collective move along directions that make no roll or pitch; only the final
    # clip to [0, 1] can (PX4 lets yaw use 15 % above full output, then lowers the collective)
    inside = fits & (u > 1e-9).all(axis=1) & (u < 1.0 - 1e-9).all(axis=1)
    assert inside.sum() > 100
    np.testing.assert_allclose(got[inside, :2], torque[inside, :2], atol=1e-9)
    yaw_cut = fits & (np.abs(got[:, 2] - torque[:, 2]) > 1e-6)
    assert yaw_cut.any()
    # a cut yaw keeps its sign and is never larger than asked
    assert (np.sign(got[yaw_cut, 2]) * np.sign(torque[yaw_cut, 2]) >= 0).all()
    assert (np.abs(got[yaw_cut, 2]) <= np.abs(torque[yaw_cut, 2]) + 1e-9).all()


def test_saturated_collective_gives_way_to_attitude() -> None:
    """At full thrust a roll demand lowers the collective (air-mode off never raises it)."""
    mixer, b = effectiveness()
    full = 1.0 / mixer.thrust[0]  # the collective that puts every motor at 1
    u = allocate(mixer, np.array([[0.5, 0.0, 0.0]]), np.array([full]))
    got = u @ b.T
    assert got[0, 0] == pytest.approx(0.5, rel=1e-6)
    assert got[0, 3] < full
    assert u.max() == pytest.approx(1.0)


# -- flying -------------------------------------------------------------------------------------


def test_hover_throttle_is_the_physics_one(faults: ClosedLoopResult) -> None:
    w = window(faults, 15.0, 20.0)
    u = faults.motors.throttle[w, 0].mean()
    v = faults.motors.voltage[w, 0, 0].mean()
    # the static map at the battery's voltage under load: thrust = weight / 4
    expect = thrust_map(X500, round(float(v), 2)).throttle_for(X500.mass_kg * G / 4)
    assert u == pytest.approx(expect, abs=0.01)
    assert 0.40 < u < 0.50
    total = faults.motors.thrust[w, 0].sum(axis=1).mean()
    assert total == pytest.approx(X500.mass_kg * G, rel=0.005)


def test_attitude_step_follows_the_px4_angle_gain() -> None:
    """A 10 degree roll kick in hover: the angle loop asks MC_ROLL_P (6.5 1/s) x 10 deg =
    65 deg/s back, the rate loop delivers it, and the cascade settles. The overshoot is
    bounded, not small: the assumed rate gain sits at the rotors' bandwidth (docs)."""
    loop = ClosedLoop([hover_mission()], [["T"] * 4], duration_s=40.0, seeds=[0])
    for _ in range(2000):
        loop.step()
    kick = math.radians(10.0)
    loop.att[0, 0] = kick
    roll, rate = [], []
    for _ in range(200):
        loop.step()
        roll.append(loop.att[0, 0])
        rate.append(loop.rates[0, 0])
    r, p = np.array(roll), np.array(rate)
    asked = ControllerGains().att_p * kick
    assert -p.min() == pytest.approx(asked, rel=0.25)
    assert -r.min() < 0.5 * kick  # overshoot below 50 %
    assert np.abs(r[-50:]).max() < 0.1 * kick  # settled within 1.5 s


def test_random_missions_fly_stably() -> None:
    missions = [random_mission(s, 60.0) for s in (101, 102, 103)]
    r = fly(missions, [["T"] * 4] * 3, 60.0, seeds=[101, 102, 103])
    assert np.isnan(r.crashed_at_s).all()
    assert np.degrees(np.abs(r.attitude[:, :, :2])).max() < 40.0
    assert np.abs(r.rates).max() < 4.0
    assert (r.phase[-1] == 5).all()  # all landed and disarmed


def test_closed_and_open_loop_fly_the_same_mission() -> None:
    mission = random_mission(7, 60.0)
    closed = fly([mission], [["T"] * 4], 60.0, seeds=[7])
    opened = simulate_flight(mission, 60.0, seed=7)
    np.testing.assert_allclose(closed.altitude[:, 0], opened.altitude, atol=0.6)
    np.testing.assert_allclose(closed.position[:, 0, :2], opened.position[:, :2], atol=2.0)


def test_a_damaged_rotor_is_commanded_harder(faults: ClosedLoopResult) -> None:
    before, after = window(faults, 15.0, 20.0), window(faults, 26.0, 32.0)
    for v, least in ((1, 0.1), (3, 0.015)):  # half a propeller; D2
        u = faults.motors.throttle[:, v]
        # the damaged motor against its diagonal partner (motor 1 shares its spin)
        assert u[before, 0].mean() - u[before, 1].mean() == pytest.approx(0.0, abs=0.003)
        assert u[after, 0].mean() - u[after, 1].mean() > least
        # the vehicle holds its altitude and attitude, and its thrust is still the weight
        assert abs(faults.altitude[after, v] - 10.0).max() < 0.3
        assert np.degrees(np.abs(faults.attitude[after, v, :2])).max() < 3.0
        total = faults.motors.thrust[after, v].sum(axis=1).mean()
        assert total == pytest.approx(X500.mass_kg * G, rel=0.01)
    # the blade loss tilts the vehicle at first: a transient, then trimmed out
    w = window(faults, 20.0, 23.0)
    assert np.degrees(np.abs(faults.attitude[w, 1, :2])).max() > 2.0


def test_a_quadrotor_that_loses_a_rotor_comes_down(faults: ClosedLoopResult) -> None:
    """PX4's cascade has no failure controller: it cannot hold attitude on three rotors."""
    crash = faults.crashed_at_s[2]
    assert 20.0 < crash < 25.0
    w = window(faults, crash + 0.1, 32.0)
    assert (faults.motors.throttle[w, 2] == 0.0).all()  # disarmed where it lies
    assert np.isnan(faults.crashed_at_s[[0, 1, 3]]).all()


def test_energy_balance() -> None:
    """Thrust and drag work = kinetic + potential energy gained (the rigid body conserves
    energy), and the battery gives more than the rotors deliver: the figure of merit of
    the hover, ideal induced power over electrical power, is that of a small rotor."""
    r = fly([hover_mission(60.0, 5.0)], [["T"] * 4], 25.0, seeds=[0])
    thrust_w, drag_w, kinetic, potential = r.work[0]
    assert potential == pytest.approx(X500.mass_kg * G * r.altitude[-1, 0], rel=1e-3)
    assert thrust_w + drag_w == pytest.approx(kinetic + potential, rel=2e-3)
    w = window(r, 18.0, 25.0)
    thrust = r.motors.thrust[w, 0].mean(axis=0)
    area = math.pi * X500.propeller.radius_m**2
    ideal = (thrust**1.5 / math.sqrt(2 * X500.air.density_kg_m3 * area)).sum()
    electric = (r.motors.voltage[w, 0] * r.motors.current[w, 0]).sum(axis=1).mean()
    assert 0.3 < ideal / electric < 0.7


# -- the clock ----------------------------------------------------------------------------------


def test_scaled_clock_paces_simulated_time() -> None:
    now = [100.0]
    slept: list[float] = []

    def sleep(s: float) -> None:
        slept.append(s)
        now[0] += s

    clock = ScaledClock(2.0, monotonic=lambda: now[0], sleep=sleep)
    clock.wait_until(0.0)
    clock.wait_until(1.0)  # half a wall second later at 2x
    assert slept == [pytest.approx(0.5)]
    now[0] += 3.0  # the loop fell behind
    clock.wait_until(2.0)
    assert clock.late_steps == 1
    with pytest.raises(ValueError, match="speed"):
        ScaledClock(0.0)


def test_the_loop_asks_its_clock_for_every_step() -> None:
    seen: list[float] = []

    class Recorder(VirtualClock):
        def wait_until(self, t_sim_s: float) -> None:
            seen.append(t_sim_s)

    loop = ClosedLoop([hover_mission()], [["T"] * 4], duration_s=1.0)
    loop.run(50, clock=Recorder())
    np.testing.assert_allclose(seen, np.arange(50) / 100.0)


def test_mismatched_conditions_are_refused() -> None:
    with pytest.raises(ValueError, match="one per rotor"):
        ClosedLoop([hover_mission()], [["T"] * 3], duration_s=1.0)


def test_benchmark_scenarios_carry_their_loop() -> None:
    """A closed-loop flight scenario answers its damage, its open-loop twin (same mission,
    wind, noise and propellers) does not; batches keep the loops apart."""
    from companion.analysis.scenarios import (  # noqa: PLC0415
        Scenario,
        batches,
        fault_suite,
        simulate_batch,
    )

    twins = [Scenario("flight", "D2", 5, 30.0, 15.0, 1.0, 0, loop) for loop in ("open", "closed")]
    assert twins[0].name != twins[1].name
    groups = list(batches(twins))
    assert len(groups) == 2
    runs = {r.scenario.loop: r for g in groups for r in simulate_batch(g, seed=3) if r.motor == 0}
    after = {k: r.arrays.throttle[r.arrays.t > 20.0].mean() for k, r in runs.items()}
    before = {
        k: r.arrays.throttle[(r.arrays.t > 8.0) & (r.arrays.t < 15.0)].mean()
        for k, r in runs.items()
    }
    assert after["closed"] - before["closed"] > after["open"] - before["open"] + 0.01
    assert {s.loop for s in fault_suite(["D2"], 1, seed0=0)} == {"open"}
    assert {s.loop for s in fault_suite(["D2"], 1, seed0=0, loop="closed")} == {"closed"}


def test_loop_comparison_table() -> None:
    """evaluate detection --loop both: one row per condition, each loop's rate and delay."""
    from companion.analysis.detection_command import loop_comparison  # noqa: PLC0415

    def scored(rate: float, delay: float | None, per_hour: float) -> dict[str, object]:
        row = {"companion": {"rate": rate, "delay_median_s": delay}}
        return {
            "detection": {"D2": row, "motor_stop": row},
            "false_faults": {"vehicle": {"detectors": {"companion": {"per_hour": per_hour}}}},
        }

    text = loop_comparison({"open": scored(0.9, 1.25, 0.0), "closed": scored(0.8, None, 0.5)})
    assert "| D2 | 0.90 | 1.25 | 0.80 | - |" in text
    assert "| motor_stop |" in text
    assert "open: 0.0, closed: 0.5" in text
