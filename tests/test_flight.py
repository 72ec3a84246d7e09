"""The flight-controller-like profiles (companion.sim.flight): the thrust map from the physics,
the quadcopter model's behaviour (hover, climbs, attitude corrections, take-off and landing),
and the SITL-like mission against the shared PX4 log."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.sim.flight import (
    BANDS_BELOW_5HZ,
    PHASES,
    SITL_TOLERANCES,
    Airframe,
    FlightResult,
    Leg,
    Mission,
    Noise,
    Weather,
    compare_with_log,
    decimate,
    dryden_wind,
    flight_profile,
    flight_segment_length,
    random_mission,
    simulate_flight,
    sitl_like_mission,
    thrust_map,
)
from companion.sim.log_profiles import ProfileError, ThrottleProfile

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SITL_LOG = SHARED / "data" / "ulog" / "sample_px4_events.ulg"

# The comparison's tolerances, as documented in companion.sim.flight.SITL_TOLERANCES (and
# the report): fixed before the model was compared with the log. This copy makes a silent
# change of the module's values fail here.
DOCUMENTED_TOLERANCES = {
    "mean": 0.05,
    "std": 0.04,
    "quantiles": 0.08,
    "fraction_mid": 0.10,
    "band_fractions": 0.10,
    "f50_rel": math.inf,
    "f90_rel": 0.5,
    "mean_abs_step_rel": 0.5,
    "mean_correlation": 0.05,
}


def sitl_log() -> Path:
    if not SITL_LOG.is_file():
        pytest.skip(f"{SITL_LOG} is absent (CI lays shared/ beside the clone)")
    return SITL_LOG


def in_phase(result: FlightResult, name: str) -> np.ndarray:
    return np.asarray(result.phase == PHASES.index(name))


def lowpass(x: np.ndarray, n: int = 50) -> np.ndarray:
    """Moving average over n samples (0.5 s at 100 Hz): the controller's answer to slow
    disturbances, without the gyro noise."""
    return np.convolve(x, np.ones(n) / n, mode="same")


@pytest.fixture(scope="module")
def flight() -> FlightResult:
    return simulate_flight(random_mission(0, 120.0), 120.0, seed=0)


# -- thrust map --------------------------------------------------------------------------------


def test_thrust_map_from_the_physics() -> None:
    tmap = thrust_map()
    weight_share = 1.9 * 9.80665 / 4
    hover = tmap.throttle_for(weight_share)
    assert hover == pytest.approx(0.46, abs=0.01)  # the X500's hover at 15.2 V
    column = tmap.thrust(tmap.throttle, 0.0)
    assert column[0] == 0.0
    assert np.all(np.diff(column) > 0)
    # Inflow from above (climb) lowers thrust at a fixed throttle; from below raises it.
    assert tmap.thrust(np.array(hover), 2.0) < weight_share < tmap.thrust(np.array(hover), -2.0)
    assert 0.03 < tmap.time_constant_s < 0.12
    assert tmap.yaw_moment_m == pytest.approx(0.045 / (2 * math.pi) * 0.254 / 0.110)
    assert thrust_map() is tmap  # computed once


# -- the flight profile ------------------------------------------------------------------------


def test_flight_profile_shape_inflow_and_metadata() -> None:
    p = flight_profile(seed=0, duration_s=30.0)
    assert isinstance(p, ThrottleProfile)
    assert p.throttle.shape == (3000, 4)
    assert p.rate_hz == 100.0
    assert p.inflow is not None
    assert p.inflow.shape == (3000, 4)
    assert p.metadata["hover_throttle"] == pytest.approx(0.46, abs=0.01)
    assert p.metadata["mission"]["name"] == "random"
    assert "front-right" in p.metadata["motor_order"]


def test_flight_profile_is_deterministic_per_seed() -> None:
    a = flight_profile(seed=4, duration_s=40.0)
    b = flight_profile(seed=4, duration_s=40.0)
    c = flight_profile(seed=5, duration_s=40.0)
    np.testing.assert_array_equal(a.throttle, b.throttle)
    assert a.inflow is not None
    assert b.inflow is not None
    np.testing.assert_array_equal(a.inflow, b.inflow)
    assert not np.array_equal(a.throttle, c.throttle)


def test_flight_hovers_near_the_hover_throttle(flight: FlightResult) -> None:
    air = in_phase(flight, "mission")
    assert air.mean() > 0.7  # most of the record is the mission's legs
    hover = flight.hover_throttle
    # Hover legs in the wind tilt into it (and see some inflow): a little above hover.
    legs = np.array(flight.leg_kind()) == "hover"
    assert abs(flight.collective[legs].mean() - hover) < 0.04
    # Over the whole mission, tilt and the axial inflow of forward flight add throttle (the
    # physics has no translational lift to give it back): above hover, but not far.
    assert hover - 0.02 < flight.throttle[air].mean() < hover + 0.08
    assert flight.throttle.max() < 0.9  # never saturated


def test_calm_hover_is_the_hover_throttle() -> None:
    r = simulate_flight(calm((Leg("hover", 10.0, 5.0),)), 25.0)
    legs = np.array(r.leg_kind()) == "hover"
    assert r.collective[legs].mean() == pytest.approx(r.hover_throttle, abs=0.005)
    assert r.altitude[legs].mean() == pytest.approx(5.0, abs=0.05)


def test_motors_are_strongly_but_not_perfectly_correlated(flight: FlightResult) -> None:
    u = flight.throttle[in_phase(flight, "mission")]
    corr = np.corrcoef(u.T)
    off = corr[~np.eye(4, dtype=bool)]
    assert off.min() > 0.6
    assert 0.85 < off.mean() < 0.995
    assert off.max() < 0.999


def test_takeoff_ramps_from_zero_and_the_flight_ends_disarmed(flight: FlightResult) -> None:
    mission = flight.mission
    ground = flight.t < mission.ground_s
    assert np.all(flight.throttle[ground] == 0.0)
    takeoff = np.flatnonzero(in_phase(flight, "takeoff"))
    first = flight.throttle[takeoff[0]]
    assert first.max() < 0.05  # spool-up starts from zero
    assert flight.altitude[takeoff[0]] == 0.0
    assert flight.altitude.max() > mission.takeoff_altitude_m - 0.2
    assert in_phase(flight, "landed").any()
    assert PHASES[flight.phase[-1]] == "disarmed"
    assert np.all(flight.throttle[-10:] == 0.0)
    landed = flight.throttle[in_phase(flight, "landed")]
    assert np.allclose(landed.mean(), 0.12, atol=0.01)  # MPC_THR_MIN


def calm(legs: tuple[Leg, ...], takeoff_m: float = 5.0, **kw: object) -> Mission:
    return Mission(
        "test",
        takeoff_altitude_m=takeoff_m,
        legs=legs,
        noise=Noise(gyro_rad_s=0.003, velocity_m_s=0.01),
        trims=False,
        **kw,  # type: ignore[arg-type]
    )


def test_climbs_raise_the_collective_and_see_positive_inflow() -> None:
    legs = (
        Leg("hover", 5.0, 5.0),
        Leg("climb", 8.0, 17.0, vertical_speed_m_s=2.0),
        Leg("hover", 5.0, 17.0),
        Leg("descend", 12.0, 5.0, vertical_speed_m_s=1.0),
        Leg("hover", 5.0, 5.0),
    )
    r = simulate_flight(calm(legs), 60.0)
    kind = np.array(r.leg_kind())
    vz = r.vertical_speed

    def steady(name: str, speed: float) -> np.ndarray:
        return np.asarray((kind == name) & (np.abs(vz - speed) < 0.1))

    hover, climb, descent = steady("hover", 0.0), steady("climb", 2.0), steady("descend", -1.0)
    assert climb.sum() > 200
    assert descent.sum() > 500
    # At a steady climb the thrust equals the weight, but the inflow lowers the thrust per
    # throttle: the collective is higher. The descent's inflow from below does the opposite.
    assert r.collective[climb].mean() > r.collective[hover].mean() + 0.02
    assert r.collective[descent].mean() < r.collective[hover].mean() - 0.01
    assert r.inflow[climb].mean() == pytest.approx(2.0, abs=0.1)
    assert r.inflow[descent].mean() == pytest.approx(-1.0, abs=0.1)
    assert abs(r.inflow[hover].mean()) < 0.05
    assert r.altitude.max() == pytest.approx(17.0, abs=0.5)


def test_forward_flight_tilts_and_adds_inflow() -> None:
    legs = (Leg("hover", 4.0, 5.0), Leg("forward", 15.0, 5.0, forward_speed_m_s=8.0))
    r = simulate_flight(calm(legs), 30.0)
    kind = np.array(r.leg_kind())
    cruise = (kind == "forward") & (np.abs(r.velocity[:, 0] - 8.0) < 0.2)
    assert cruise.sum() > 300
    pitch = r.attitude[cruise, 1]
    assert pitch.mean() < -math.radians(5)  # nose down against the drag
    # The tilted rotor moves up along its axis through the air: positive inflow.
    assert r.inflow[cruise].mean() == pytest.approx(8.0 * math.sin(-pitch.mean()), rel=0.1)
    # The flapping moment pitches the nose up: the front motors (0, 2) work less.
    u = r.throttle[cruise]
    assert (u[:, 0] + u[:, 2]).mean() < (u[:, 1] + u[:, 3]).mean()


@pytest.mark.parametrize(
    ("cg", "high", "low"),
    [((0.0, 0.005), (0, 3), (1, 2)), ((0.005, 0.0), (0, 2), (1, 3))],
    ids=["cg_right", "cg_forward"],
)
def test_cg_offset_is_trimmed_by_differential_thrust(
    cg: tuple[float, float], high: tuple[int, int], low: tuple[int, int]
) -> None:
    m = calm((Leg("hover", 10.0, 3.0),), takeoff_m=3.0)
    r = simulate_flight(m, 25.0, airframe=Airframe(cg_offset_m=cg))
    u = r.throttle[in_phase(r, "mission")].mean(axis=0)
    # The heavy side's motors carry more: 5 mm of offset is a few hundredths of throttle.
    diff = (u[list(high)].sum() - u[list(low)].sum()) / 2
    assert 0.005 < diff < 0.03
    others = [i for i in range(4) if i not in high]
    assert abs(u[high[0]] - u[high[1]]) < 1e-3
    assert abs(u[others[0]] - u[others[1]]) < 1e-3


def test_a_side_gust_is_countered_by_anti_correlated_motor_pairs() -> None:
    gust = (15.0, 2.0, 0.0, 4.0, 0.0)  # 4 m/s from the west for 2 s
    m = calm((Leg("hover", 20.0, 5.0),), weather=Weather(gusts=(gust,)))
    r = simulate_flight(m, 30.0)
    w = (r.t > 14.5) & (r.t < 18.5)
    u = r.throttle[w]
    left = (u[:, 1] + u[:, 2]) / 2 - r.collective[w]  # PX4 motors 2 and 3
    right = (u[:, 0] + u[:, 3]) / 2 - r.collective[w]  # PX4 motors 1 and 4
    assert np.abs(left).max() > 0.003
    assert np.corrcoef(left, right)[0, 1] < -0.95
    # The roll differential opposes the roll torque the gust applies.
    roll_diff = left - right
    assert np.corrcoef(roll_diff, r.disturbance_torque[w, 0])[0, 1] < -0.7
    # A side gust rolls more than it pitches.
    pitch_diff = (u[:, 0] + u[:, 2] - u[:, 1] - u[:, 3]) / 2
    assert np.abs(roll_diff).max() > 2 * np.abs(pitch_diff).max()


def test_turbulence_corrections_oppose_the_disturbance() -> None:
    m = Mission(
        "turbulent hover",
        takeoff_altitude_m=5.0,
        legs=(Leg("hover", 40.0, 5.0),),
        weather=Weather(wind_m_s=4.0, w20_m_s=4.0),
        trims=False,
    )
    r = simulate_flight(m, 60.0, seed=3)
    sel = in_phase(r, "mission")
    u = r.throttle[sel]
    roll = (u[:, 1] + u[:, 2] - u[:, 0] - u[:, 3]) / 4
    pitch = (u[:, 0] + u[:, 2] - u[:, 1] - u[:, 3]) / 4
    tau = r.disturbance_torque[sel]
    assert np.corrcoef(lowpass(roll), lowpass(tau[:, 0]))[0, 1] < -0.8
    assert np.corrcoef(lowpass(pitch), lowpass(tau[:, 1]))[0, 1] < -0.8
    # Diagonally opposite motors (0 and 1, 2 and 3) share only yaw; side by side ones
    # differ in roll or pitch: their deviations from the collective anti-correlate.
    d = u - u.mean(axis=1, keepdims=True)
    corr = np.corrcoef(d.T)
    assert corr[0, 2] < -0.3
    assert corr[0, 3] < -0.3
    assert corr[1, 2] < -0.3


def test_dryden_turbulence_has_its_variance() -> None:
    rng = np.random.default_rng(0)
    weather = Weather(wind_m_s=5.0, w20_m_s=5.0, reference_altitude_m=10.0)
    turb = dryden_wind(rng, 200_000, 100.0, weather, span_m=0.5)
    sigma_w = 0.1 * 5.0
    h_ft = 10.0 / 0.3048
    sigma_u = sigma_w / (0.177 + 0.000823 * h_ft) ** 0.4
    assert turb["w"].std() == pytest.approx(sigma_w, rel=0.1)
    assert turb["u"].std() == pytest.approx(sigma_u, rel=0.15)
    assert turb["v"].std() == pytest.approx(sigma_u, rel=0.15)
    calm_air = dryden_wind(rng, 1000, 100.0, Weather(), span_m=0.5)
    assert all(np.all(v == 0.0) for v in calm_air.values())


def test_bad_arguments() -> None:
    with pytest.raises(ProfileError):
        simulate_flight(sitl_like_mission(), 0.0)
    with pytest.raises(ProfileError):
        flight_profile(mission="nope")  # type: ignore[arg-type]


# -- against the shared SITL log ---------------------------------------------------------------


def test_decimate_is_a_zero_order_hold() -> None:
    p = flight_profile(seed=0, duration_s=5.0)
    d = decimate(p, 10.0)
    assert d.rate_hz == 10.0
    np.testing.assert_array_equal(d.throttle, p.throttle[::10])


def test_segment_length_tiles_the_record() -> None:
    assert flight_segment_length(1190) == 595
    assert flight_segment_length(10) == 8


def test_documented_tolerances() -> None:
    assert dict(SITL_TOLERANCES) == DOCUMENTED_TOLERANCES
    assert BANDS_BELOW_5HZ == ((0.0, 0.5), (0.5, 2.0), (2.0, 5.0))


def test_the_sitl_like_mission_matches_the_log() -> None:
    log = sitl_log()
    profile = flight_profile(seed=0, duration_s=20.0, mission="sitl_like")
    result = compare_with_log(profile, log)
    assert result.tolerances == DOCUMENTED_TOLERANCES
    assert result.passed, "\n" + result.table() + "\n" + "\n".join(result.differences)
    # The comparison looks at the flight only, and both flights last about as long.
    assert 9.0 < result.synthetic.duration_s < 15.0
    assert 11.0 < result.log.duration_s < 13.0
    assert result.log_log_rate.rate_hz == 10.0


def test_a_dynamic_flight_does_not_pass_for_the_gentle_log() -> None:
    # The comparison can fail: the default mission (wind, manoeuvres) is not the SITL flight.
    log = sitl_log()
    result = compare_with_log(flight_profile(seed=0, duration_s=120.0), log)
    assert not result.passed


def test_compare_with_log_needs_as_many_motors() -> None:
    log = sitl_log()
    p = flight_profile(seed=0, duration_s=20.0, mission="sitl_like")
    one = ThrottleProfile(p.t, p.throttle[:, :1], p.rate_hz, "one motor")
    with pytest.raises(ValueError, match="motors"):
        compare_with_log(one, log)
