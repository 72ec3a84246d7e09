"""Flight-controller-like throttle: a small model of an X500 quadcopter flying a mission.

The thesis' flights (5.4) were flown by a flight controller, whose motor set-points are not the
bench's bounded constants, ramps and steps: the four motors move together (collective thrust
for altitude) and apart (differential thrust for attitude), react to turbulence and gusts, and
the rotors see an axial inflow that changes rpm and current at a fixed throttle. This module
produces such set-points, and that inflow, from a model that is small enough to run 120 s of
flight in well under a second:

- **Rigid body** (6 degrees of freedom, NED world, FRD body, ZYX Euler angles): the X500's
  1.9 kg, inertia, 500 mm frame; thrust and yaw reaction torque of each rotor; linear and
  quadratic drag; rotor flapping moments from airspeed; a centre-of-gravity offset.
- **Rotors**: thrust from throttle and axial inflow by a static map computed once from
  :func:`companion.sim.physics.simulate` at 15.2 V (so hover lands at the physics' 0.46), behind
  a first-order lag whose time constant is the physics' rotor time constant at hover.
- **Controller**, a cascade shaped like PX4's multicopter stack with its default gains:
  trajectory generator (speed, acceleration and take-off ramp limits), position P ->
  velocity PID -> acceleration -> thrust vector and tilt; attitude P -> rate PID -> torque;
  a quad-X mixer in PX4's motor order (throttle linear in thrust, as PX4 with
  ``THR_MDL_FAC = 0``); take-off ramp, landing and disarm.
- **Disturbances**: Dryden turbulence (MIL-F-8785C low altitude) for the three wind
  components and the vertical-gust gradients across the frame, discrete 1-cosine gusts, a
  mean wind, gyro and velocity-estimate noise.
- **Missions**: a seeded random mission (climbs, descents, forward legs, turns, hovers) for
  training and evaluation, and ``"sitl_like"``, which mirrors the shared PX4 SITL log
  (take-off to about 2 m and land) for :func:`compare_with_log`.

PX4's quad-X motor order (``actuator_motors`` 0-3, PX4's motors 1-4), body x forward and y
right: 0 front right (CCW from above), 1 rear left (CCW), 2 front left (CW), 3 rear right (CW).
Roll pairs: {1, 2} left against {0, 3} right; pitch pairs: {0, 2} front against {1, 3} rear;
yaw pairs: {0, 1} CCW against {2, 3} CW.

What is left out (so what the profiles cannot show): translational lift and vortex-ring state
(the rotors see only axial inflow, as the physics does, so forward flight costs more throttle
than on a real X500: about 10 % over hover at 8 m/s), ground effect, battery sag during the
flight (the map is at one bus voltage), and PX4's exact control allocation, estimator and
filters.
"""

from __future__ import annotations

import bisect
import functools
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from companion.sim.log_profiles import (
    ProfileError,
    ThrottleProfile,
    profile_from_ulog,
    trim_idle,
    uniform_grid,
    zoh,
)
from companion.sim.physics import simulate
from companion.sim.profile_stats import (
    DEFAULT_TOLERANCES,
    RELATIVE,
    ThrottleStats,
    compare_stats,
    throttle_statistics,
)
from companion.sim.vehicle_params import X500, VehicleParams

F64 = NDArray[np.float64]
G = 9.80665  # standard gravity, m/s^2
FT = 0.3048  # metres per foot (MIL-F-8785C states its turbulence scales in feet)

# PX4 quad-X, actuator_motors order: position (x forward, y right, in units of the arm's
# x/y offset) and spin (+1 CCW seen from above: its reaction torque yaws the body clockwise,
# which is positive yaw in FRD). PX4's quad_x geometry (ROTOR0..3 of CA_ROTOR*_PX/PY/KM).
MOTOR_X = (1.0, -1.0, 1.0, -1.0)
MOTOR_Y = (1.0, -1.0, -1.0, 1.0)
MOTOR_SPIN = (1.0, 1.0, -1.0, -1.0)

LegKind = Literal["hover", "climb", "descend", "forward", "turn"]
Phase = Literal["ground", "takeoff", "mission", "land", "landed", "disarmed"]
PHASES: tuple[Phase, ...] = ("ground", "takeoff", "mission", "land", "landed", "disarmed")
LEG_KINDS: tuple[LegKind, ...] = ("hover", "climb", "descend", "forward", "turn")


# -- rotor thrust map --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ThrustMap:
    """Steady-state thrust of one rotor as a function of throttle and axial inflow.

    Attributes:
        throttle: (n_u,) grid of throttle, uniform from 0 to 1.
        inflow_m_s: (n_v,) grid of axial inflow, m/s, positive in climb, uniform.
        thrust_n: (n_u, n_v) thrust, N, from :func:`companion.sim.physics.simulate`.
        bus_voltage_v: the supply voltage the map holds at, V.
        time_constant_s: the rotor's first-order time constant at hover, s.
        yaw_moment_m: reaction torque per newton of thrust, N m/N = m.
    """

    throttle: F64
    inflow_m_s: F64
    thrust_n: F64
    bus_voltage_v: float
    time_constant_s: float
    yaw_moment_m: float

    def thrust(self, u: NDArray[np.floating], inflow_m_s: NDArray[np.floating] | float) -> F64:
        """Thrust (N) by bilinear interpolation; arguments outside the grid are clamped."""
        uu = np.asarray(u, dtype=np.float64)
        vv = np.broadcast_to(np.asarray(inflow_m_s, dtype=np.float64), uu.shape)
        return _bilinear(self.throttle, self.inflow_m_s, self.thrust_n, uu, vv)

    def throttle_for(self, thrust_n: float, inflow_m_s: float = 0.0) -> float:
        """The throttle that gives ``thrust_n`` (N) at ``inflow_m_s`` (m/s) in steady state."""
        column = self.thrust(self.throttle, inflow_m_s)
        return float(np.interp(thrust_n, column, self.throttle))

    def slope(self, u: float, inflow_m_s: float = 0.0) -> float:
        """d thrust / d throttle (N per unit throttle) at ``u``, by central difference."""
        h = 0.02
        hi, lo = self.thrust(np.array(u + h), inflow_m_s), self.thrust(np.array(u - h), inflow_m_s)
        return float(hi - lo) / (2 * h)


def _bilinear(xs: F64, ys: F64, table: F64, x: F64, y: F64) -> F64:
    x = np.clip(x, xs[0], xs[-1])
    y = np.clip(y, ys[0], ys[-1])
    i = np.clip(np.searchsorted(xs, x, side="right") - 1, 0, xs.size - 2)
    j = np.clip(np.searchsorted(ys, y, side="right") - 1, 0, ys.size - 2)
    fx = (x - xs[i]) / (xs[i + 1] - xs[i])
    fy = (y - ys[j]) / (ys[j + 1] - ys[j])
    out: F64 = (
        table[i, j] * (1 - fx) * (1 - fy)
        + table[i + 1, j] * fx * (1 - fy)
        + table[i, j + 1] * (1 - fx) * fy
        + table[i + 1, j + 1] * fx * fy
    )
    return out


@functools.lru_cache(maxsize=8)
def thrust_map(params: VehicleParams = X500, bus_voltage_v: float = 15.2) -> ThrustMap:
    """The rotor's static thrust map, from the physics, computed once per (params, voltage).

    Every (throttle, inflow) pair of the grid is one motor of a single
    :func:`companion.sim.physics.simulate` run on a bench supply of ``bus_voltage_v``, held
    for 1.5 s (more than 15 rotor time constants) and read at the end. The grid: throttle 0 to
    1 in steps of 0.05 (thrust is smooth in throttle: linear interpolation errs by < 0.3 % of
    hover thrust), inflow -6 to +8 m/s in 1 m/s steps (the missions' climb, descent and gust
    range; beyond it the map is clamped).

    Args:
        params: the vehicle (its motor, propeller, ESC); the default is the X500.
        bus_voltage_v: V; 15.2 V is a 4S pack at 3.8 V per cell, mid-discharge, where the
            physics' X500 hovers at throttle 0.46.

    Returns:
        The map, with the rotor time constant at hover (J / (dQ/dw) linearized from the same
        physics: ``Ke^2 / R`` from the motor, ``b`` viscous friction, ``2 k_Q w`` from the
        propeller) and the yaw moment per newton of thrust (``C_P / (2 pi) D / C_T``).
    """
    u_grid = np.linspace(0.0, 1.0, 21)
    v_grid = np.arange(-6.0, 8.0 + 0.5, 1.0)
    uu, vv = np.meshgrid(u_grid, v_grid, indexing="ij")
    n_steps = int(1.5 * 100)
    bench = params.with_bench_supply(bus_voltage_v)
    m = uu.size
    state = simulate(
        bench,
        np.broadcast_to(uu.reshape(1, 1, m), (n_steps, 1, m)),
        [["T"] * m],
        axial_speed=np.broadcast_to(vv.reshape(1, 1, m), (n_steps, 1, m)),
    )
    table = state.thrust[-1, 0].reshape(uu.shape).astype(np.float64)
    motor, prop, air = params.motor, params.propeller, params.air
    hover_thrust = params.mass_kg * G / params.n_motors
    w_hover = (
        2
        * math.pi
        * math.sqrt(hover_thrust / (prop.ct_static * air.density_kg_m3 * prop.diameter_m**4))
    )
    kq = prop.cp_static * air.density_kg_m3 * prop.diameter_m**5 / (2 * math.pi) ** 3
    inertia = motor.rotor_inertia_kg_m2 + prop.inertia_kg_m2
    damping = (
        motor.ke_v_s**2 / motor.resistance_ohm + motor.viscous_friction_nm_s + 2 * kq * w_hover
    )
    return ThrustMap(
        throttle=u_grid,
        inflow_m_s=v_grid,
        thrust_n=table,
        bus_voltage_v=bus_voltage_v,
        time_constant_s=inertia / damping,
        yaw_moment_m=prop.cp_static / (2 * math.pi) * prop.diameter_m / prop.ct_static,
    )


# -- airframe, controller, disturbances, mission -----------------------------------------------


@dataclass(frozen=True)
class Airframe:
    """The X500's rigid body, for the flight model (the rotors come from :func:`thrust_map`)."""

    vehicle: VehicleParams = X500
    """Mass (1.9 kg, thesis eq. 22), motor and propeller for the thrust map."""
    bus_voltage_v: float = 15.2
    """Battery voltage of the thrust map (V): 4S at 3.8 V per cell, mid-discharge."""
    inertia_kg_m2: tuple[float, float, float] = (0.0217, 0.0217, 0.040)
    """Roll, pitch, yaw inertia (kg m^2). PX4's Gazebo x500 model (ixx = iyy = 0.0217,
    izz = 0.040); assumed for the real X500 v1 (same size and mass)."""
    arm_xy_m: float = 0.177
    """x and y offset of each rotor from the centre (m): the X500's 500 mm wheelbase is the
    diagonal, so 0.25 m / sqrt(2)."""
    linear_drag_n_s_m: float = 0.3
    """Rotor (induced) drag, linear in airspeed (N per m/s); typical of a 2 kg quadcopter with
    10 in rotors (0.2-0.4); assumed."""
    drag_area_m2: float = 0.06
    """C_D A of the body for quadratic drag (m^2): frame, battery, landing gear; assumed."""
    flapping_moment_nm_s_m: float = 0.015
    """Rotor flapping moment per m/s of horizontal airspeed (N m s/m): nose-up in forward
    flight, a few per cent of differential thrust at 5 m/s; assumed."""
    cg_offset_max_m: float = 0.005
    """Largest centre-of-gravity offset from the rotor centre in x and y (m), drawn per flight:
    a battery placed a few mm off; assumed."""
    yaw_trim_max_nm: float = 0.01
    """Largest constant yaw torque (N m), drawn per flight: motor and arm-twist mismatch;
    assumed."""
    cg_offset_m: tuple[float, float] | None = None
    """A fixed centre-of-gravity offset (x forward, y right, m) instead of the drawn one, for
    experiments; None draws it (when the mission asks for trims)."""


@dataclass(frozen=True)
class ControllerGains:
    """A PX4-shaped multicopter controller; values are PX4 v1.14 defaults unless noted."""

    z_p: float = 1.0
    """Altitude P (1/s): MPC_Z_P."""
    z_vel_p: float = 4.0
    """Vertical velocity P (m/s^2 per m/s): MPC_Z_VEL_P_ACC."""
    z_vel_i: float = 2.0
    """Vertical velocity I (m/s^3 per m/s): MPC_Z_VEL_I_ACC."""
    xy_p: float = 0.95
    """Horizontal position P (1/s): MPC_XY_P."""
    xy_vel_p: float = 1.8
    """Horizontal velocity P: MPC_XY_VEL_P_ACC."""
    xy_vel_i: float = 0.4
    """Horizontal velocity I: MPC_XY_VEL_I_ACC."""
    xy_vel_d: float = 0.2
    """Horizontal velocity D: MPC_XY_VEL_D_ACC."""
    tilt_max_rad: float = math.radians(45.0)
    """Largest tilt: MPC_TILTMAX_AIR."""
    att_p: float = 6.5
    """Roll and pitch angle P (1/s): MC_ROLL_P, MC_PITCH_P."""
    yaw_p: float = 2.8
    """Yaw angle P (1/s): MC_YAW_P."""
    rate_max_rad_s: float = math.radians(220.0)
    """Roll and pitch rate limit: MC_ROLLRATE_MAX."""
    yaw_rate_max_rad_s: float = math.radians(200.0)
    """Yaw rate limit: MC_YAWRATE_MAX."""
    rate_p: float = 18.0
    """Roll and pitch rate P, as angular acceleration per rate error (1/s). PX4 states it in
    normalized torque; this is the physical loop crossover, below the rotor's 1/tau (about
    17 rad/s) and about 3x the angle loop, as a tuned X500 has it; assumed."""
    rate_i: float = 24.0
    """Roll and pitch rate I (1/s^2): PX4's I/P ratio (MC_ROLLRATE_I / _P = 0.2 / 0.15)."""
    rate_d: float = 0.36
    """Roll and pitch rate D (dimensionless): PX4's D/P ratio (0.003 / 0.15 = 0.02 s)."""
    yaw_rate_p: float = 6.0
    """Yaw rate P (1/s); assumed (PX4's yaw is slower than roll and pitch)."""
    yaw_rate_i: float = 3.0
    """Yaw rate I (1/s^2): PX4's ratio MC_YAWRATE_I / _P = 0.1 / 0.2."""
    yaw_share_max: float = 0.08
    """Largest yaw differential throttle per motor: PX4 gives yaw the lowest priority and
    limits it before it can take thrust from roll and pitch; assumed."""
    thr_min: float = 0.12
    """Least collective throttle in the air and after touchdown: MPC_THR_MIN."""
    thr_max: float = 1.0
    """Most collective throttle: MPC_THR_MAX."""
    acc_hor_m_s2: float = 3.0
    """Horizontal trajectory acceleration: MPC_ACC_HOR."""
    acc_up_m_s2: float = 4.0
    """Upward trajectory acceleration: MPC_ACC_UP_MAX."""
    acc_down_m_s2: float = 3.0
    """Downward trajectory acceleration: MPC_ACC_DOWN_MAX."""
    jerk_m_s3: float = 4.0
    """Trajectory jerk limit (m/s^3): MPC_JERK_AUTO."""
    yaw_acc_rad_s2: float = math.radians(60.0)
    """Yaw-rate set-point slew (rad/s^2); assumed (PX4 auto yaw is smooth)."""
    gyro_cutoff_hz: float = 30.0
    """Gyro low-pass (Hz): IMU_GYRO_CUTOFF (30-40 Hz across PX4 versions)."""


@dataclass(frozen=True)
class Weather:
    """Wind, turbulence and gusts of one flight.

    Attributes:
        wind_m_s: mean wind speed at flight altitude (m/s).
        wind_from_rad: direction the mean wind blows towards (rad, 0 = north).
        w20_m_s: wind at 20 ft, which sets the Dryden turbulence intensity (m/s);
            MIL-F-8785C: sigma_w = 0.1 W20 (light 7.7, moderate 15 m/s). 0 = no turbulence.
        reference_altitude_m: altitude for the Dryden scale lengths (m).
        gusts: discrete 1-cosine gusts, each (start s, duration s, north, east, up m/s peak).
    """

    wind_m_s: float = 0.0
    wind_from_rad: float = 0.0
    w20_m_s: float = 0.0
    reference_altitude_m: float = 10.0
    gusts: tuple[tuple[float, float, float, float, float], ...] = ()


@dataclass(frozen=True)
class Noise:
    """Sensor noise seen by the controller.

    Attributes:
        gyro_rad_s: white gyro noise before the gyro low-pass (rad/s rms, at the loop rate).
            Real X500s: 0.02-0.05 with vibration; PX4 SITL's gyro model about 0.003.
        velocity_m_s: estimated-velocity error (m/s rms), low-passed at 2 Hz like an EKF.
    """

    gyro_rad_s: float = 0.03
    velocity_m_s: float = 0.03


@dataclass(frozen=True)
class Leg:
    """One manoeuvre of a mission, flown after the previous one for ``duration_s``.

    Attributes:
        kind: what it is, for labels and tests.
        duration_s: s.
        altitude_m: target altitude above the take-off point (m).
        vertical_speed_m_s: the largest vertical speed towards ``altitude_m`` (m/s, > 0).
        forward_speed_m_s: horizontal speed along the heading (m/s; 0 holds position).
        yaw_rate_rad_s: heading change rate (rad/s, positive clockwise from above).
    """

    kind: LegKind
    duration_s: float
    altitude_m: float
    vertical_speed_m_s: float = 1.0
    forward_speed_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0


@dataclass(frozen=True)
class Mission:
    """A flight: on the ground, take-off, legs, landing, disarm.

    Attributes:
        name: short identifier.
        ground_s: disarmed on the ground before the take-off ramp (s).
        takeoff_altitude_m: take-off target altitude (m): MIS_TAKEOFF_ALT (2.5 m default).
        takeoff_speed_m_s: MPC_TKO_SPEED (1.5 m/s default).
        takeoff_ramp_s: MPC_TKO_RAMP_T (3 s default): the take-off's vertical velocity
            set-point starts at the landed one (``-land_speed_m_s``, as PX4 logs it) and rises
            at ``takeoff_speed_m_s / takeoff_ramp_s`` (0.5 m/s^2, the slope the shared SITL
            log's ``trajectory_setpoint`` shows).
        spoolup_per_s: the collective's largest rise per second on the ground before lift-off
            (1/s): PX4 ramps thrust from zero at take-off; 0.25/s is the rise of the shared
            SITL log's throttle from idle.
        takeoff_acceptance_m: the take-off ends this close below its altitude (m).
        takeoff_hold_s: time from the take-off's end to the first leg (s).
        legs: the manoeuvres.
        land_speed_m_s: MPC_LAND_SPEED (0.7 m/s default).
        maybe_landed_s: from touchdown to the land detector's "maybe landed", when PX4 drops
            the collective to its minimum (s): LNDMC_TRIG_TIME (1 s default).
        disarm_delay_s: from "maybe landed" to the motors stopping (s): COM_DISARM_LAND
            (2 s default).
        weather: wind, turbulence and gusts.
        noise: sensor noise.
        trims: draw a centre-of-gravity offset and a yaw trim for the flight.
    """

    name: str
    ground_s: float = 1.0
    takeoff_altitude_m: float = 2.5
    takeoff_speed_m_s: float = 1.5
    takeoff_ramp_s: float = 3.0
    spoolup_per_s: float = 0.25
    takeoff_acceptance_m: float = 0.1
    takeoff_hold_s: float = 1.0
    legs: tuple[Leg, ...] = ()
    land_speed_m_s: float = 0.7
    maybe_landed_s: float = 1.0
    disarm_delay_s: float = 2.0
    weather: Weather = field(default_factory=Weather)
    noise: Noise = field(default_factory=Noise)
    trims: bool = True

    def describe(self) -> dict[str, Any]:
        """A plain-data description, for profile metadata."""
        out = asdict(self)
        out["legs"] = [asdict(leg) for leg in self.legs]
        return out


def sitl_like_mission() -> Mission:
    """The shared PX4 SITL log's flight (``sample_px4_events.ulg``): take off, climb to about
    2 m, land at once, disarm.

    Each value is read from the log where it shows: the climb peaks 2.16 m above the take-off
    point (``vehicle_global_position``); the land command follows the climb's end at once
    (``vehicle_command`` 176 at 22.1 s, 2.12 m); the descent is at 0.7 m/s
    (``trajectory_setpoint``: MPC_LAND_SPEED); the throttle drops to its minimum (0.12,
    MPC_THR_MIN) 1.5 s after touchdown and the motors stop 0.7 s later (``actuator_motors``).
    Take-off speed and ramp are PX4's defaults (the log's set-point slope, 0.5 m/s^2, is
    their ratio). SITL (Gazebo without a wind world) has no wind or turbulence, a small gyro
    noise and no centre-of-gravity offset.
    """
    return Mission(
        name="sitl_like",
        ground_s=2.0,
        takeoff_altitude_m=2.2,
        takeoff_speed_m_s=1.5,
        takeoff_ramp_s=3.0,
        spoolup_per_s=0.25,
        takeoff_acceptance_m=0.1,
        takeoff_hold_s=0.0,
        legs=(),
        land_speed_m_s=0.7,
        maybe_landed_s=1.5,
        disarm_delay_s=0.7,
        weather=Weather(),
        noise=Noise(gyro_rad_s=0.003, velocity_m_s=0.01),
        trims=False,
    )


def random_mission(seed: int = 0, duration_s: float = 120.0) -> Mission:
    """A seeded, dynamic mission that fills ``duration_s``: take-off to 3-8 m, then legs drawn
    at random, then landing.

    Leg kinds and their ranges (documented choices, inside PX4's default limits): hover 3-10 s;
    climb by 2-10 m at 1-3 m/s (MPC_Z_VEL_MAX_UP 3 m/s), half of them while moving forward at
    2-5 m/s; descent by 2-10 m at 0.5-1.5 m/s (MPC_Z_VEL_MAX_DN 1.5 m/s); forward flight at
    2-8 m/s (MPC_XY_CRUISE 5 m/s, MPC_XY_VEL_MAX 12 m/s) for 5-15 s; turns at 2-5 m/s with a
    yaw rate of 15-45 deg/s for 4-10 s. Altitude stays within 3-30 m. Weather: a wind at 20 ft
    (W20) of 1-6 m/s (calm to a moderate breeze, the conditions small multicopters fly in),
    which is also the mean wind, from a random direction; one 1-cosine gust per 20 s on
    average, 1-3 m/s horizontally and up to 1 m/s vertically, lasting 1-4 s.

    Args:
        seed: the random generator's seed.
        duration_s: the whole flight, from the ground to disarmed (s).
    """
    rng = np.random.default_rng(seed)
    takeoff_alt = float(rng.uniform(3.0, 8.0))
    ground_s = 1.0
    land_speed = 0.7
    takeoff_budget = 3.0 + takeoff_alt / 1.5 + 2.0
    legs: list[Leg] = []
    altitude = takeoff_alt
    t = ground_s + takeoff_budget
    # The landing starts where the legs end; keep time for the descent from the highest
    # altitude a leg may leave, the touchdown and the disarm.
    while True:
        kind: LegKind = LEG_KINDS[int(rng.choice(5, p=[0.2, 0.15, 0.15, 0.3, 0.2]))]
        forward, yaw_rate, vspeed = 0.0, 0.0, 1.0
        if kind == "hover":
            duration = float(rng.uniform(3.0, 10.0))
        elif kind == "climb":
            if altitude > 28.0:
                continue
            target = min(altitude + float(rng.uniform(2.0, 10.0)), 30.0)
            vspeed = float(rng.uniform(1.0, 3.0))
            forward = float(rng.uniform(2.0, 5.0)) if rng.random() < 0.5 else 0.0
            duration = (target - altitude) / vspeed + 3.0
            altitude = target
        elif kind == "descend":
            if altitude < 5.0:
                continue
            target = max(altitude - float(rng.uniform(2.0, 10.0)), 3.0)
            vspeed = float(rng.uniform(0.5, 1.5))
            duration = (altitude - target) / vspeed + 3.0
            altitude = target
        elif kind == "forward":
            forward = float(rng.uniform(2.0, 8.0))
            duration = float(rng.uniform(5.0, 15.0))
        else:
            forward = float(rng.uniform(2.0, 5.0))
            yaw_rate = math.radians(float(rng.uniform(15.0, 45.0))) * float(rng.choice([-1, 1]))
            duration = float(rng.uniform(4.0, 10.0))
        land_time = altitude / land_speed + 5.0
        if t + duration + land_time > duration_s:
            break
        legs.append(Leg(kind, duration, altitude, vspeed, forward, yaw_rate))
        t += duration
    w20 = float(rng.uniform(1.0, 6.0))
    n_gusts = int(rng.poisson(duration_s / 20.0))
    gusts = []
    for _ in range(n_gusts):
        direction = float(rng.uniform(0.0, 2 * math.pi))
        amplitude = float(rng.uniform(1.0, 3.0))
        gusts.append(
            (
                float(rng.uniform(0.0, duration_s)),
                float(rng.uniform(1.0, 4.0)),
                amplitude * math.cos(direction),
                amplitude * math.sin(direction),
                float(rng.uniform(-1.0, 1.0)),
            )
        )
    return Mission(
        name="random",
        ground_s=ground_s,
        takeoff_altitude_m=takeoff_alt,
        takeoff_hold_s=1.0,
        legs=tuple(legs),
        land_speed_m_s=land_speed,
        weather=Weather(
            wind_m_s=w20,
            wind_from_rad=float(rng.uniform(0.0, 2 * math.pi)),
            w20_m_s=w20,
            reference_altitude_m=10.0,
            gusts=tuple(gusts),
        ),
        noise=Noise(),
        trims=True,
    )


# -- disturbances ------------------------------------------------------------------------------


def dryden_wind(
    rng: np.random.Generator, n: int, rate_hz: float, weather: Weather, span_m: float
) -> dict[str, F64]:
    """Dryden turbulence (MIL-F-8785C, low altitude) as time series, by spectral shaping.

    White noise is shaped in the frequency domain by the square root of each Dryden spectrum
    and scaled to the component's variance, so the series has the Dryden spectrum exactly in
    expectation and costs one FFT per component. Frozen turbulence (Taylor) turns spatial
    into temporal frequencies at the speed ``max(wind, 2 m/s)``: in hover the airspeed is the
    wind's, and the 2 m/s floor keeps the time scale ``L / V`` finite in calm air.

    Args:
        rng: the generator.
        n: samples.
        rate_hz: Hz.
        weather: intensity (W20) and reference altitude.
        span_m: the rotor span that sets the gradient filters' break (m).

    Returns:
        ``u, v, w`` (m/s: along, across the mean wind, up) and ``p, q`` (rad/s: the vertical
        gust's gradients across and along the frame, MIL-F-8785C's p_g and q_g), each (n,).
    """
    zeros = {k: np.zeros(n) for k in ("u", "v", "w", "p", "q")}
    if weather.w20_m_s <= 0 or n < 2:
        return zeros
    h_ft = max(weather.reference_altitude_m / FT, 10.0)
    speed = max(weather.wind_m_s, 2.0)
    sigma_w = 0.1 * weather.w20_m_s
    sigma_uv = sigma_w / (0.177 + 0.000823 * h_ft) ** 0.4
    l_w = h_ft * FT
    l_uv = h_ft / (0.177 + 0.000823 * h_ft) ** 1.2 * FT
    omega: F64 = 2 * np.pi * np.fft.rfftfreq(n, d=1.0 / rate_hz).astype(np.float64)

    def shaped(shape: F64, sigma: float) -> tuple[F64, NDArray[np.complex128]]:
        spectrum = np.fft.rfft(rng.standard_normal(n))
        # Each rfft bin but DC and Nyquist stands for two bins of the full FFT.
        weights = np.full(shape.size, 2.0)
        weights[0] = 1.0
        if n % 2 == 0:
            weights[-1] = 1.0
        gain = np.sqrt(shape)
        scale = sigma / math.sqrt(float(np.sum(weights * shape)) / n)
        filtered = spectrum * gain * scale
        return np.fft.irfft(filtered, n), filtered

    x_uv = l_uv * omega / speed
    x_w = l_w * omega / speed
    u, _ = shaped(1.0 / (1.0 + x_uv**2), sigma_uv)
    v, _ = shaped((1.0 + 3.0 * x_uv**2) / (1.0 + x_uv**2) ** 2, sigma_uv)
    w, w_spec = shaped((1.0 + 3.0 * x_w**2) / (1.0 + x_w**2) ** 2, sigma_w)
    # p_g: its own spectrum, sigma^2 0.8 (pi L / 4 b)^(1/3) / (V L) / (1 + (4 b w / pi V)^2).
    sigma_p = sigma_w * math.sqrt(0.8 / (speed * l_w)) * (math.pi * l_w / (4 * span_m)) ** (1 / 6)
    p, _ = shaped(1.0 / (1.0 + (4 * span_m * omega / (math.pi * speed)) ** 2), sigma_p)
    # q_g = (s / V) / (1 + 4 b s / (pi V)) w_g: the along-wind gradient of the same gust field.
    jw = 1j * omega
    q = np.fft.irfft(w_spec * (jw / speed) / (1.0 + 4 * span_m * jw / (math.pi * speed)), n)
    return {"u": u, "v": v, "w": w, "p": p, "q": q}


def gust_series(t: F64, gusts: tuple[tuple[float, float, float, float, float], ...]) -> F64:
    """Discrete 1-cosine gusts, (n, 3) north, east, up (m/s), summed."""
    out = np.zeros((t.size, 3))
    for start, duration, north, east, up in gusts:
        inside = (t >= start) & (t < start + duration)
        shape = 0.5 * (1.0 - np.cos(2 * np.pi * (t[inside] - start) / duration))
        out[inside] += shape[:, None] * np.array([north, east, up])[None, :]
    return out


def _lowpass(
    rng: np.random.Generator, n: int, rate_hz: float, sigma: float, cutoff_hz: float
) -> F64:
    """White noise of rms ``sigma`` through a first-order low-pass at ``cutoff_hz``, by FFT."""
    if sigma <= 0 or n < 2:
        return np.zeros(n)
    f = np.fft.rfftfreq(n, d=1.0 / rate_hz)
    gain = 1.0 / np.sqrt(1.0 + (f / cutoff_hz) ** 2)
    out: F64 = np.fft.irfft(np.fft.rfft(rng.standard_normal(n)) * gain, n) * sigma
    return out


# -- the simulation ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FlightResult:
    """A simulated flight at the output rate. Arrays are (N,) unless noted; NED position
    and velocity, altitude up.

    Attributes:
        t: s.
        throttle: (N, 4) motor set-points in PX4's order.
        inflow: (N, 4) axial inflow per rotor (m/s, positive in climb).
        thrust: (N, 4) rotor thrust (N).
        collective: the collective throttle before mixing.
        altitude: m above the take-off point.
        vertical_speed: m/s, positive up.
        position: (N, 3) m, north, east, down.
        velocity: (N, 3) m/s, north, east, down.
        attitude: (N, 3) roll, pitch, yaw (rad).
        rates: (N, 3) body rates p, q, r (rad/s).
        wind: (N, 3) wind north, east, down at the vehicle (m/s).
        airspeed_body: (N, 3) the vehicle's velocity through the air in body axes (m/s).
        disturbance_torque: (N, 3) roll, pitch, yaw torque from outside the controller (N m):
            rotor flapping, the CG offset, the yaw trim and the vertical gust's gradient.
        cg_offset_m: the flight's centre-of-gravity offset (x forward, y right, m).
        phase: index into :data:`PHASES` per sample.
        leg: index of the mission leg flown, -1 outside the legs.
        mission: the mission flown.
        hover_throttle: the map's hover throttle.
        rate_hz: Hz.
    """

    t: F64
    throttle: F64
    inflow: F64
    thrust: F64
    collective: F64
    altitude: F64
    vertical_speed: F64
    position: F64
    velocity: F64
    attitude: F64
    rates: F64
    wind: F64
    airspeed_body: F64
    disturbance_torque: F64
    cg_offset_m: tuple[float, float]
    phase: NDArray[np.int64]
    leg: NDArray[np.int64]
    mission: Mission
    hover_throttle: float
    rate_hz: float

    def leg_kind(self) -> list[str]:
        """The kind of leg at every sample (``""`` outside the legs)."""
        kinds = [leg.kind for leg in self.mission.legs]
        return [kinds[i] if i >= 0 else "" for i in self.leg.tolist()]

    def profile(self, name: str | None = None, seed: int | None = None) -> ThrottleProfile:
        """The motor set-points and inflow as a :class:`ThrottleProfile`; the vehicle state
        stays here (metadata holds the mission, hover throttle and a phase summary)."""
        phase_s = {p: float(np.sum(self.phase == i)) / self.rate_hz for i, p in enumerate(PHASES)}
        return ThrottleProfile(
            t=self.t,
            throttle=self.throttle,
            rate_hz=self.rate_hz,
            name=name or f"flight_{self.mission.name}",
            source=f"companion.sim.flight mission {self.mission.name!r} seed {seed}",
            metadata={
                "generator": "flight_profile",
                "seed": seed,
                "mission": self.mission.describe(),
                "hover_throttle": self.hover_throttle,
                "phase_s": phase_s,
                "motor_order": "PX4 quad-X: front-right, rear-left, front-left, rear-right",
            },
            inflow=self.inflow,
        )


def simulate_flight(
    mission: Mission,
    duration_s: float = 120.0,
    rate_hz: float = 100.0,
    *,
    seed: int = 0,
    airframe: Airframe | None = None,
    gains: ControllerGains | None = None,
    substeps: int = 1,
) -> FlightResult:
    """Fly ``mission`` for ``duration_s`` and record the state at ``rate_hz``.

    The model is integrated at ``rate_hz * substeps`` by semi-implicit Euler (velocity, then
    position); the rotor lag and the gyro low-pass are exact discretizations. At 100 Hz the
    fastest closed-loop pole (the rate loop, ~18 rad/s) is 0.18 per step, well inside
    Euler's stability range. ``substeps`` of 2 or 4 move the statistics below 5 Hz (mean,
    quantiles, band shares) by 1-2 % and the roughness at 100 Hz (mean |du|, 20-50 Hz) by up
    to 20 %: the gyro noise is white at the integration rate, so finer steps see more of it.

    Args:
        mission: what to fly (:func:`random_mission`, :func:`sitl_like_mission`, or any).
        duration_s: length of the record (s); a mission that ends earlier stays disarmed,
            one that lasts longer is cut.
        rate_hz: output rate (Hz): the ESC command rate, 100 Hz in the thesis.
        seed: turbulence, noise and trims.
        airframe: the rigid body; default :class:`Airframe`.
        gains: the controller; default :class:`ControllerGains`.
        substeps: integration steps per output sample.

    Raises:
        ProfileError: a duration, rate or substep count that is not positive.
    """
    if not (duration_s > 0 and rate_hz > 0 and substeps >= 1):
        raise ProfileError(
            f"need duration_s > 0, rate_hz > 0, substeps >= 1; got {duration_s}, {rate_hz}, "
            f"{substeps}"
        )
    af = airframe or Airframe()
    k = gains or ControllerGains()
    tmap = thrust_map(af.vehicle, af.bus_voltage_v)
    rng = np.random.default_rng(seed)
    n_out = round(duration_s * rate_hz)
    n = n_out * substeps
    dt = 1.0 / (rate_hz * substeps)
    t_int: F64 = np.arange(n, dtype=np.float64) * dt

    mass = af.vehicle.mass_kg
    weight = mass * G
    n_motors = 4
    hover_u = tmap.throttle_for(weight / n_motors)
    dtdu = tmap.slope(hover_u)  # N per unit throttle, the mixer's effectiveness
    kappa = tmap.yaw_moment_m
    lx = ly = af.arm_xy_m
    ixx, iyy, izz = af.inertia_kg_m2
    rho = af.vehicle.air.density_kg_m3
    motor_alpha = 1.0 - math.exp(-dt / tmap.time_constant_s)
    gyro_alpha = 1.0 - math.exp(-dt * 2 * math.pi * k.gyro_cutoff_hz)

    # Exogenous signals, vectorized: wind (mean + Dryden + gusts, NED) and its gradients,
    # sensor noise, trims.
    weather = mission.weather
    turb = dryden_wind(rng, n, rate_hz * substeps, weather, span_m=2 * math.hypot(lx, ly))
    c, s = math.cos(weather.wind_from_rad), math.sin(weather.wind_from_rad)
    gust = gust_series(t_int, weather.gusts)
    wind_n = weather.wind_m_s * c + turb["u"] * c - turb["v"] * s + gust[:, 0]
    wind_e = weather.wind_m_s * s + turb["u"] * s + turb["v"] * c + gust[:, 1]
    wind_d = -(turb["w"] + gust[:, 2])
    grad_p, grad_q = turb["p"], turb["q"]
    noise = mission.noise
    gyro_noise = rng.standard_normal((n, 3)) * noise.gyro_rad_s
    vel_noise = np.stack(
        [_lowpass(rng, n, rate_hz * substeps, noise.velocity_m_s, 2.0) for _ in range(3)], axis=1
    )
    if mission.trims:
        cg_x, cg_y = rng.uniform(-af.cg_offset_max_m, af.cg_offset_max_m, 2).tolist()
        yaw_trim = float(rng.uniform(-af.yaw_trim_max_nm, af.yaw_trim_max_nm))
    else:
        cg_x = cg_y = yaw_trim = 0.0
    if af.cg_offset_m is not None:
        cg_x, cg_y = af.cg_offset_m

    wn_l, we_l, wd_l = wind_n.tolist(), wind_e.tolist(), wind_d.tolist()
    gp_l, gq_l = grad_p.tolist(), grad_q.tolist()
    gyro_l = gyro_noise.tolist()
    vel_l = vel_noise.tolist()

    # Thrust map as lists for scalar bilinear lookups in the loop.
    tab: list[list[float]] = tmap.thrust_n.tolist()
    u0, du = float(tmap.throttle[0]), float(tmap.throttle[1] - tmap.throttle[0])
    v0, dv = float(tmap.inflow_m_s[0]), float(tmap.inflow_m_s[1] - tmap.inflow_m_s[0])
    nu_1, nv_1 = tmap.throttle.size - 1, tmap.inflow_m_s.size - 1

    def rotor_thrust(u: float, v: float) -> float:
        x = (u - u0) / du
        y = (v - v0) / dv
        x = 0.0 if x < 0.0 else (nu_1 if x > nu_1 else x)
        y = 0.0 if y < 0.0 else (nv_1 if y > nv_1 else y)
        i = min(int(x), nu_1 - 1)
        j = min(int(y), nv_1 - 1)
        fx, fy = x - i, y - j
        r0, r1 = tab[i], tab[i + 1]
        return (r0[j] * (1 - fx) + r1[j] * fx) * (1 - fy) + (
            r0[j + 1] * (1 - fx) + r1[j + 1] * fx
        ) * fy

    # Leg schedule: legs start after the take-off (dynamic), one after another.
    legs = mission.legs
    leg_ends = np.cumsum([leg.duration_s for leg in legs]).tolist()
    legs_s = leg_ends[-1] if leg_ends else 0.0
    # A take-off that cannot reach its altitude (too heavy, too windy) ends anyway.
    takeoff_limit = (
        mission.takeoff_ramp_s + 2.0 * mission.takeoff_altitude_m / mission.takeoff_speed_m_s + 5.0
    )

    # State.
    pn = pe = 0.0
    h = 0.0  # altitude, up
    vn = ve = 0.0
    vu = 0.0  # vertical speed, up
    roll = pitch = yaw = 0.0
    p = q = r = 0.0
    ubar = [0.0, 0.0, 0.0, 0.0]
    gyro_f = [0.0, 0.0, 0.0]
    gyro_prev = [0.0, 0.0, 0.0]
    # Controller state.
    phase = 0  # index into PHASES
    t_phase = 0.0
    leg_i = -1
    t_legs = 0.0
    sp_n = sp_e = 0.0  # horizontal position set-point
    sp_vn = sp_ve = 0.0  # horizontal velocity set-point (smoothed)
    sp_an = sp_ae = 0.0  # its acceleration (feed-forward)
    yaw_sp = 0.0
    yaw_rate_sp = 0.0
    sp_h = 0.0  # altitude set-point
    sp_vu = 0.0  # vertical velocity set-point
    sp_au = 0.0  # its acceleration
    int_vu = 0.0
    int_vn = int_ve = 0.0
    int_rate = [0.0, 0.0, 0.0]
    ev_prev_n = ev_prev_e = 0.0
    on_ground = True
    collective = 0.0
    t_touch = t_landed = -1.0
    v_to, v_land = mission.takeoff_speed_m_s, mission.land_speed_m_s
    ramp_slope = v_to / mission.takeoff_ramp_s
    jerk = k.jerk_m_s3
    jerk_dt = jerk * dt

    def track(
        v: float, a: float, target: float, a_up: float, a_down: float = -1.0
    ) -> tuple[float, float]:
        """One step of a jerk-limited tracker: the acceleration moves at most jerk * dt
        towards the value that stops exactly at ``target`` while ramping back to zero."""
        a_down = a_up if a_down < 0 else a_down
        dv = target - v
        want = math.sqrt(2.0 * jerk * abs(dv))
        want = min(a_up, want) if dv >= 0 else -min(a_down, want)
        a += max(-jerk_dt, min(jerk_dt, want - a))
        return v + a * dt, a

    def max_speed(accel: float, distance: float) -> float:
        """Largest speed from which a stop with jerk ``jerk`` and deceleration ``accel`` fits in
        ``distance``: the root of ``v^2 / (2 a) + v a / (2 j) = d`` (the idea of PX4's
        computeMaxSpeedFromDistance)."""
        b = accel * accel / jerk
        return 0.5 * (-b + math.sqrt(b * b + 8.0 * accel * distance))

    out_u = np.zeros((n_out, 4))
    out_inflow = np.zeros((n_out, 4))
    out_thrust = np.zeros((n_out, 4))
    out_coll = np.zeros(n_out)
    out_state = np.zeros((n_out, 12))
    out_wind = np.zeros((n_out, 3))
    out_air = np.zeros((n_out, 4))  # body airspeed x, y, z and total rotor thrust
    out_phase = np.zeros(n_out, dtype=np.int64)
    out_leg = np.full(n_out, -1, dtype=np.int64)

    u_cmd = [0.0, 0.0, 0.0, 0.0]
    inflow = [0.0, 0.0, 0.0, 0.0]
    thrust = [0.0, 0.0, 0.0, 0.0]

    for step in range(n):
        t = step * dt
        # ---- mission sequencing -------------------------------------------------------------
        if phase == 0 and t >= mission.ground_s:
            phase, t_phase = 1, t
            sp_vu, sp_au = -v_land, 0.0
            sp_h = 0.0
        elif phase == 1:
            reached = h >= mission.takeoff_altitude_m - mission.takeoff_acceptance_m
            if reached or t - t_phase > takeoff_limit:
                phase, t_phase = 2, t
                t_legs = t + mission.takeoff_hold_s
        elif phase == 2:
            elapsed = t - t_legs
            if elapsed >= legs_s:
                phase, t_phase = 3, t
                leg_i = -1
            elif elapsed >= 0.0:
                leg_i = bisect.bisect_right(leg_ends, elapsed)

        # ---- trajectory set-points ----------------------------------------------------------
        if phase == 2 and leg_i >= 0:
            target_fwd = legs[leg_i].forward_speed_m_s
            target_yaw_rate = legs[leg_i].yaw_rate_rad_s
        else:
            target_fwd, target_yaw_rate = 0.0, 0.0
        step_r = k.yaw_acc_rad_s2 * dt
        yaw_rate_sp += max(-step_r, min(step_r, target_yaw_rate - yaw_rate_sp))
        if not on_ground:
            yaw_sp += yaw_rate_sp * dt
        # Horizontal: the velocity set-point tracks the leg's velocity along the heading,
        # jerk-limited; the position set-point integrates it (position hold when it is 0).
        sp_vn, sp_an = track(sp_vn, sp_an, target_fwd * math.cos(yaw_sp), k.acc_hor_m_s2)
        sp_ve, sp_ae = track(sp_ve, sp_ae, target_fwd * math.sin(yaw_sp), k.acc_hor_m_s2)
        if on_ground:
            sp_n, sp_e = pn, pe
            sp_vn = sp_ve = sp_an = sp_ae = 0.0
        else:
            sp_n += sp_vn * dt
            sp_e += sp_ve * dt

        # Vertical: towards the target altitude at no more than the leg's speed, and no faster
        # than a jerk-limited stop at the target allows (PX4's computeMaxSpeedFromDistance).
        if 1 <= phase <= 4:
            if phase == 1:
                target_h, v_up_lim, v_dn_lim = mission.takeoff_altitude_m, v_to, v_land
            elif phase == 2:
                leg = legs[leg_i] if leg_i >= 0 else None
                target_h = leg.altitude_m if leg else mission.takeoff_altitude_m
                v_up_lim = v_dn_lim = leg.vertical_speed_m_s if leg else v_land
            else:
                target_h, v_up_lim, v_dn_lim = -1e3, 0.0, v_land
            err_h = target_h - sp_h
            if err_h >= 0.0:
                v_target = min(v_up_lim, max_speed(k.acc_up_m_s2, err_h))
            else:
                v_target = -min(v_dn_lim, max_speed(k.acc_down_m_s2, -err_h))
            ramp_v = -v_land + ramp_slope * (t - t_phase)
            if phase == 1 and ramp_v < min(v_target, v_to):
                # PX4's take-off: the set-point rises from the landed one at a constant
                # acceleration, fed forward.
                sp_vu, sp_au = ramp_v, ramp_slope
            else:
                sp_vu, sp_au = track(sp_vu, sp_au, v_target, k.acc_up_m_s2, k.acc_down_m_s2)
            if on_ground and phase == 1:
                sp_h = h
            else:
                sp_h += sp_vu * dt

        # ---- position and velocity control -> thrust vector ---------------------------------
        mvn, mve = vn + vel_l[step][0], ve + vel_l[step][1]
        mvu = vu + vel_l[step][2]
        armed = 1 <= phase <= 4
        if armed:
            if on_ground and phase == 1:
                cmd_vu = sp_vu
            elif on_ground and phase >= 3:
                # After touchdown the set-point's velocity no longer drives the velocity error,
                # only its descending position does (with the integrator): the shared SITL log's
                # throttle falls smoothly from hover, with no step at touchdown.
                cmd_vu = k.z_p * (sp_h - h)
            else:
                cmd_vu = sp_vu + k.z_p * (sp_h - h)
            e_vu = cmd_vu - mvu
            if not on_ground or phase >= 3:
                int_vu += k.z_vel_i * e_vu * dt
                int_vu = max(-G, min(G, int_vu))
            a_up = k.z_vel_p * e_vu + int_vu + sp_au
            cmd_vn = sp_vn + k.xy_p * (sp_n - pn)
            cmd_ve = sp_ve + k.xy_p * (sp_e - pe)
            ev_n, ev_e = cmd_vn - mvn, cmd_ve - mve
            if not on_ground:
                int_vn += k.xy_vel_i * ev_n * dt
                int_ve += k.xy_vel_i * ev_e * dt
            a_n = k.xy_vel_p * ev_n + int_vn + k.xy_vel_d * (ev_n - ev_prev_n) / dt + sp_an
            a_e = k.xy_vel_p * ev_e + int_ve + k.xy_vel_d * (ev_e - ev_prev_e) / dt + sp_ae
            ev_prev_n, ev_prev_e = ev_n, ev_e
            # Tilt limit: the horizontal acceleration may tilt the thrust by tilt_max at most.
            a_hor_max = max(G + a_up, 0.1) * math.tan(k.tilt_max_rad)
            a_hor = math.hypot(a_n, a_e)
            if a_hor > a_hor_max:
                a_n *= a_hor_max / a_hor
                a_e *= a_hor_max / a_hor
            if on_ground:
                a_n = a_e = 0.0
            # Desired body z (down) opposite the specific force; roll/pitch in the heading frame.
            fz = G + a_up
            # Near zero thrust (the take-off ramp's start) the thrust direction is undefined:
            # keep it upright rather than flip the set-point over.
            fz_dir = max(fz, 0.5)
            norm = math.sqrt(a_n * a_n + a_e * a_e + fz_dir * fz_dir)
            cy, sy = math.cos(yaw_sp), math.sin(yaw_sp)
            zx = (-a_n * cy - a_e * sy) / norm
            zy = (a_n * sy - a_e * cy) / norm
            zz = fz_dir / norm
            roll_sp = math.asin(max(-1.0, min(1.0, -zy)))
            pitch_sp = math.atan2(zx, zz)
            # Collective: the thrust along the current body z, linear in throttle with the hover
            # throttle as scale (PX4, THR_MDL_FAC = 0).
            cr, sr = math.cos(roll), math.sin(roll)
            cp_, sp_ = math.cos(pitch), math.sin(pitch)
            cyaw, syaw = math.cos(yaw), math.sin(yaw)
            bz_n = cyaw * sp_ * cr + syaw * sr
            bz_e = syaw * sp_ * cr - cyaw * sr
            bz_d = cp_ * cr
            thrust_acc = -a_n * bz_n - a_e * bz_e + fz * bz_d
            coll = hover_u * max(thrust_acc, 0.0) / G
            lo = 0.0 if phase == 1 else k.thr_min
            coll = max(lo, min(k.thr_max, coll))
            if phase == 1 and on_ground:
                # Thrust ramps up from zero on the ground (the motors spool up).
                coll = min(coll, mission.spoolup_per_s * (t - t_phase))
            if phase == 4:
                coll = k.thr_min
            collective = coll
        else:
            roll_sp = pitch_sp = 0.0
            collective = 0.0

        # ---- attitude and rate control -> torques -> mixer ----------------------------------
        g_meas = gyro_l[step]
        for ax, rate in enumerate((p, q, r)):
            gyro_f[ax] += gyro_alpha * (rate + g_meas[ax] - gyro_f[ax])
        if armed:
            rp_sp = max(-k.rate_max_rad_s, min(k.rate_max_rad_s, k.att_p * (roll_sp - roll)))
            rq_sp = max(-k.rate_max_rad_s, min(k.rate_max_rad_s, k.att_p * (pitch_sp - pitch)))
            yaw_err = (yaw_sp - yaw + math.pi) % (2 * math.pi) - math.pi
            rr_sp = k.yaw_p * yaw_err + yaw_rate_sp
            rr_sp = max(-k.yaw_rate_max_rad_s, min(k.yaw_rate_max_rad_s, rr_sp))
            alpha = [0.0, 0.0, 0.0]
            for ax, (sp_rate, kp, ki, kd) in enumerate(
                (
                    (rp_sp, k.rate_p, k.rate_i, k.rate_d),
                    (rq_sp, k.rate_p, k.rate_i, k.rate_d),
                    (rr_sp, k.yaw_rate_p, k.yaw_rate_i, 0.0),
                )
            ):
                e = sp_rate - gyro_f[ax]
                if not on_ground:
                    int_rate[ax] += ki * e * dt
                    int_rate[ax] = max(-30.0, min(30.0, int_rate[ax]))
                alpha[ax] = kp * e + int_rate[ax] - kd * (gyro_f[ax] - gyro_prev[ax]) / dt
            tau_x, tau_y, tau_z = alpha[0] * ixx, alpha[1] * iyy, alpha[2] * izz
            # Mixer: the differential throttle of each axis from its torque, by the rotors'
            # effectiveness at hover (dT/du, arm, yaw moment per newton).
            d_roll = tau_x / (4 * ly * dtdu)
            d_pitch = tau_y / (4 * lx * dtdu)
            d_yaw = tau_z / (4 * kappa * dtdu)
            d_yaw = max(-k.yaw_share_max, min(k.yaw_share_max, d_yaw))
            for i in range(4):
                ui = collective - MOTOR_Y[i] * d_roll + MOTOR_X[i] * d_pitch + MOTOR_SPIN[i] * d_yaw
                u_cmd[i] = 0.0 if ui < 0.0 else (1.0 if ui > 1.0 else ui)
        else:
            u_cmd = [0.0, 0.0, 0.0, 0.0]
        gyro_prev = list(gyro_f)

        # ---- rotors -------------------------------------------------------------------------
        cr, sr = math.cos(roll), math.sin(roll)
        cp_, sp_ = math.cos(pitch), math.sin(pitch)
        cyaw, syaw = math.cos(yaw), math.sin(yaw)
        # Rotation body -> NED (ZYX), rows are world axes.
        r00, r01, r02 = cyaw * cp_, cyaw * sp_ * sr - syaw * cr, cyaw * sp_ * cr + syaw * sr
        r10, r11, r12 = syaw * cp_, syaw * sp_ * sr + cyaw * cr, syaw * sp_ * cr - cyaw * sr
        r20, r21, r22 = -sp_, cp_ * sr, cp_ * cr
        an_w, ae_w, ad_w = vn - wn_l[step], ve - we_l[step], -vu - wd_l[step]
        vb_x = r00 * an_w + r10 * ae_w + r20 * ad_w
        vb_y = r01 * an_w + r11 * ae_w + r21 * ad_w
        vb_z = r02 * an_w + r12 * ae_w + r22 * ad_w
        gp_, gq_ = gp_l[step], gq_l[step]
        total = 0.0
        tau_rx = tau_ry = tau_rz = 0.0
        for i in range(4):
            ubar[i] += motor_alpha * (u_cmd[i] - ubar[i])
            xi, yi = MOTOR_X[i] * lx, MOTOR_Y[i] * ly
            # Axial inflow: the rotor's velocity through the air along its axis (up), from the
            # body's motion, its rotation, and the vertical gust's gradient across the frame.
            v_ax = -(vb_z + p * yi - q * xi) + (gp_ * yi - gq_ * xi)
            ti = rotor_thrust(ubar[i], v_ax) if ubar[i] > 0.0 else 0.0
            inflow[i] = v_ax
            thrust[i] = ti
            total += ti
            tau_rx += -yi * ti
            tau_ry += xi * ti
            tau_rz += MOTOR_SPIN[i] * kappa * ti

        # ---- rigid body ---------------------------------------------------------------------
        # Moments: rotors, flapping (nose-up with forward airspeed), the CG offset's lever arm.
        tau_x = tau_rx - af.flapping_moment_nm_s_m * vb_y + cg_y * total
        tau_y = tau_ry + af.flapping_moment_nm_s_m * vb_x - cg_x * total
        tau_z = tau_rz + yaw_trim
        air_speed = math.sqrt(an_w * an_w + ae_w * ae_w + ad_w * ad_w)
        drag = af.linear_drag_n_s_m + 0.5 * rho * af.drag_area_m2 * air_speed
        fn = r02 * -total - drag * an_w
        fe = r12 * -total - drag * ae_w
        fd = r22 * -total - drag * ad_w + weight
        if on_ground:
            if -fd > 0.0:
                on_ground = False
            else:
                vn = ve = vu = 0.0
                p = q = r = 0.0
                roll = pitch = 0.0
        if not on_ground:
            vn += fn / mass * dt
            ve += fe / mass * dt
            vu += -fd / mass * dt
            pn += vn * dt
            pe += ve * dt
            h += vu * dt
            dp = (tau_x - (izz - iyy) * q * r) / ixx
            dq = (tau_y - (ixx - izz) * p * r) / iyy
            dr = (tau_z - (iyy - ixx) * p * q) / izz
            p += dp * dt
            q += dq * dt
            r += dr * dt
            tp = math.tan(pitch)
            roll += (p + (q * sr + r * cr) * tp) * dt
            pitch += (q * cr - r * sr) * dt
            yaw += (q * sr + r * cr) / cp_ * dt
            if h <= 0.0:
                h = 0.0
                on_ground = True
                vn = ve = vu = 0.0
                p = q = r = 0.0
                roll = pitch = 0.0
        # Landing: after touchdown the controller keeps pushing down (its set-point descends
        # on), the land detector's "maybe landed" drops the collective to its minimum, then
        # the motors stop.
        if phase == 3 and on_ground:
            if t_touch < 0.0:
                t_touch = t
            elif t - t_touch >= mission.maybe_landed_s:
                phase, t_phase = 4, t
                t_landed = t
        elif phase == 4 and t - t_landed >= mission.disarm_delay_s:
            phase, t_phase = 5, t
            int_vu = 0.0

        if step % substeps == substeps - 1:
            j = step // substeps
            out_u[j] = u_cmd
            out_inflow[j] = inflow
            out_thrust[j] = thrust
            out_coll[j] = collective
            out_state[j] = (pn, pe, -h, vn, ve, -vu, roll, pitch, yaw, p, q, r)
            out_wind[j] = (wn_l[step], we_l[step], wd_l[step])
            out_air[j] = (vb_x, vb_y, vb_z, total)
            out_phase[j] = phase
            out_leg[j] = leg_i if phase == 2 else -1

    # The torques the controller works against, for analysis: flapping from airspeed, the
    # CG offset's lever arm, the yaw trim, and the vertical gust's gradient across the frame
    # (each rotor's thrust change, linearized at hover: dT/dv from the map).
    keep = slice(substeps - 1, None, substeps)
    dtdv = float(tmap.thrust(np.array(hover_u), 0.5) - tmap.thrust(np.array(hover_u), -0.5))
    gp_out, gq_out = grad_p[keep], grad_q[keep]
    disturbance = np.stack(
        [
            -af.flapping_moment_nm_s_m * out_air[:, 1]
            + cg_y * out_air[:, 3]
            - 4 * dtdv * ly * ly * gp_out,
            af.flapping_moment_nm_s_m * out_air[:, 0]
            - cg_x * out_air[:, 3]
            - 4 * dtdv * lx * lx * gq_out,
            np.full(n_out, yaw_trim),
        ],
        axis=1,
    )
    return FlightResult(
        t=np.arange(n_out) / rate_hz,
        throttle=out_u,
        inflow=out_inflow,
        thrust=out_thrust,
        collective=out_coll,
        altitude=-out_state[:, 2],
        vertical_speed=-out_state[:, 5],
        position=out_state[:, 0:3],
        velocity=out_state[:, 3:6],
        attitude=out_state[:, 6:9],
        rates=out_state[:, 9:12],
        wind=out_wind,
        airspeed_body=out_air[:, :3],
        disturbance_torque=disturbance,
        cg_offset_m=(cg_x, cg_y),
        phase=out_phase,
        leg=out_leg,
        mission=mission,
        hover_throttle=hover_u,
        rate_hz=float(rate_hz),
    )


def flight_profile(
    seed: int = 0,
    duration_s: float = 120.0,
    rate_hz: float = 100.0,
    *,
    mission: Literal["default", "sitl_like"] | Mission = "default",
    airframe: Airframe | None = None,
    gains: ControllerGains | None = None,
) -> ThrottleProfile:
    """Flight-controller-like set-points of the four motors, with each rotor's inflow.

    Args:
        seed: the mission (for ``"default"``), turbulence, noise and trims.
        duration_s: s; ``"sitl_like"`` flies about 13 s after 2 s on the ground, so 20 s
            holds it all (the rest is disarmed, zero throttle).
        rate_hz: Hz.
        mission: ``"default"`` (:func:`random_mission` of ``seed`` filling ``duration_s``),
            ``"sitl_like"`` (:func:`sitl_like_mission`) or a :class:`Mission`.
        airframe, gains: see :func:`simulate_flight`.

    Returns:
        A 4-motor profile in PX4's motor order with ``inflow``; the vehicle state is in
        :func:`simulate_flight`'s result.
    """
    if isinstance(mission, Mission):
        chosen = mission
    elif mission == "sitl_like":
        chosen = sitl_like_mission()
    elif mission == "default":
        chosen = random_mission(seed, duration_s)
    else:
        raise ProfileError(f"unknown mission {mission!r}: 'default', 'sitl_like' or a Mission")
    result = simulate_flight(chosen, duration_s, rate_hz, seed=seed, airframe=airframe, gains=gains)
    return result.profile(seed=seed)


# -- comparison with a real log ----------------------------------------------------------------

LOG_RATE_HZ = 10.0
"""The shared PX4 logs' actuator_motors rate (Hz): what |du| can be compared at."""
BANDS_BELOW_5HZ: tuple[tuple[float, float], ...] = ((0.0, 0.5), (0.5, 2.0), (2.0, 5.0))
"""The bands compared: a 10 Hz log's zero-order hold has no real content at or above 5 Hz
(its Nyquist frequency); its 100 Hz spectrum there is the hold's staircase."""

SITL_TOLERANCES: Mapping[str, float] = {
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
"""Tolerances of :func:`compare_with_log`, fixed before the model was run against the log.

- ``mean`` 0.05, ``std`` 0.04, ``quantiles`` 0.08 (throttle), ``fraction_mid`` 0.10:
  :data:`~companion.sim.profile_stats.DEFAULT_TOLERANCES`. The physical scale is the hover
  throttle's spread: it goes as about 1/V over a 4S pack (16.8 to 14.8 V: +-6 %, +-0.03) and
  differs between airframes and props (PX4's SITL x500 hovers near 0.49, the physics' X500
  at 0.46), so two honest simulations of one mission can differ by ~0.05 in level and a
  little more in a quantile.
- ``band_fractions`` 0.10 (share of variance), bands below 5 Hz only (see
  :data:`BANDS_BELOW_5HZ`): a tenth of the variance moving between bands is a visible
  change of character (e.g. manoeuvres against hover), smaller shifts are within what two
  flights of one mission differ by.
- ``f50_rel`` not compared: in a 12 s flight half the variance lies in the first bin or two
  of any Welch spectrum (0.17-0.2 Hz bins with :func:`flight_segment_length`, 0.1 Hz with
  1024 samples), so one bin either way is a 50-100 % relative change that says nothing (the
  0-0.5 Hz band covers it). ``f90_rel`` 0.5 (a factor of 2): a gentle flight keeps 90 % of
  its variance below 1 Hz, a dynamic one reaches several Hz.
- ``mean_abs_step_rel`` 0.5 (a factor of 2), at the log's 10 Hz (both decimated by zero-order
  hold): at 100 Hz the log's |du| is the hold's staircase (nine zero steps and one jump per
  0.1 s). A factor of 2 separates a gentle flight from a manoeuvring one; a 12 s flight's
  |du| is dominated by a few ramps (spool-up, landing), so it cannot be asked for more.
- ``mean_correlation`` 0.05, tighter than the default 0.15: with the log's collective spread
  (std 0.12), a cross-motor correlation of 0.95 is a differential (attitude) throttle of
  about 0.03 rms, the difference between calm air (SITL: 0.999) and a gusty day.
"""


def flight_segment_length(n_samples: int) -> int:
    """Welch segment length for a short flight record: half of it, so that three
    half-overlapping segments tile the whole record.

    The statistics' default (1024 samples) is made for long logs. On a 12 s flight it is one
    segment: a single periodogram (each bin as uncertain as its value) that covers the first
    10.24 s only, so a flight 2 s longer or shorter puts its landing inside or outside the
    spectrum. Three averaged segments over every sample, with 0.17-0.2 Hz bins (three in the
    0-0.5 Hz band), are the least averaging that keeps the lowest band resolved.
    """
    return max(n_samples // 2, 8)


@dataclass(frozen=True, eq=False)
class LogComparison:
    """The outcome of :func:`compare_with_log`.

    Attributes:
        synthetic, log: statistics of the in-flight parts at the profiles' rate (100 Hz).
        synthetic_log_rate, log_log_rate: the same decimated to :data:`LOG_RATE_HZ`.
        differences: :func:`~companion.sim.profile_stats.compare_stats` lines, empty = pass.
        rows: (statistic, synthetic, log, tolerance, kind "abs"/"rel"/"skip", passed).
        tolerances: the tolerances used.
    """

    synthetic: ThrottleStats
    log: ThrottleStats
    synthetic_log_rate: ThrottleStats
    log_log_rate: ThrottleStats
    differences: list[str]
    rows: list[tuple[str, float, float, float, str, bool]]
    tolerances: Mapping[str, float]

    @property
    def passed(self) -> bool:
        return not self.differences

    def table(self) -> str:
        """A Markdown table of every statistic compared."""
        lines = [
            "| statistic | synthetic | log | tolerance | pass |",
            "| --- | ---: | ---: | ---: | :---: |",
        ]
        for key, a, b, tol, kind, ok in self.rows:
            tol_s = (
                "not compared"
                if kind == "skip"
                else (f"{tol:g} rel" if kind == "rel" else f"{tol:g}")
            )
            mark = "-" if kind == "skip" else ("yes" if ok else "**no**")
            lines.append(f"| {key} | {a:.4g} | {b:.4g} | {tol_s} | {mark} |")
        return "\n".join(lines)


def decimate(profile: ThrottleProfile, rate_hz: float = LOG_RATE_HZ) -> ThrottleProfile:
    """``profile`` at ``rate_hz`` by zero-order hold (each new sample is the newest old one at
    or before it), as PX4's logger samples a topic."""
    grid = uniform_grid(float(profile.t[0]), float(profile.t[-1]), rate_hz)
    return ThrottleProfile(
        t=grid,
        throttle=zoh(profile.t, profile.throttle, grid),
        rate_hz=rate_hz,
        name=profile.name,
        source=f"{profile.source}, zero-order hold at {rate_hz:g} Hz",
        metadata=dict(profile.metadata),
    )


def compare_with_log(
    profile: ThrottleProfile,
    log_path: str | Path,
    *,
    tolerances: Mapping[str, float] | None = None,
    idle_threshold: float = 0.05,
) -> LogComparison:
    """Compare a synthetic profile's flight with a real log's, on what the log can tell.

    Both are cut to their flight by :func:`~companion.sim.log_profiles.trim_idle` (first to
    last sample with a motor above ``idle_threshold``). At the profiles' 100 Hz: mean, std,
    quantiles, time in [0.2, 0.8], the spectrum's bands below 5 Hz and f90, and the mean
    cross-motor correlation. At :data:`LOG_RATE_HZ`, after a zero-order-hold decimation of
    both: the mean ``|du|`` per sample. Welch segments: :func:`flight_segment_length` of each
    record. Tolerances: :data:`SITL_TOLERANCES`, or those given.

    Args:
        profile: the synthetic profile (same number of motors as the log).
        log_path: a PX4 ULog.
        tolerances: over :data:`SITL_TOLERANCES` (keys of ``DEFAULT_TOLERANCES``).
        idle_threshold: throttle below which a motor idles (on the ground).

    Raises:
        LogError: the log cannot be read; ProfileError: nothing above the threshold.
        ValueError: the motor counts differ, or an unknown tolerance key.
    """
    tol = {**SITL_TOLERANCES, **dict(tolerances or {})}
    log_profile = profile_from_ulog(log_path)
    if log_profile.n_motors != profile.n_motors:
        raise ValueError(
            f"the log has {log_profile.n_motors} motors, the profile {profile.n_motors}"
        )
    syn = trim_idle(profile, idle_threshold)
    real = trim_idle(log_profile, idle_threshold)
    s_syn, s_log, d_syn, d_log = (
        throttle_statistics(
            p, segment_length=flight_segment_length(p.n_samples), bands=BANDS_BELOW_5HZ
        )
        for p in (syn, real, decimate(syn), decimate(real))
    )
    at_rate = {**tol, "mean_abs_step_rel": math.inf}
    only_step = dict.fromkeys(DEFAULT_TOLERANCES, math.inf) | {
        "mean_abs_step_rel": tol["mean_abs_step_rel"]
    }
    differences = compare_stats(s_syn, s_log, at_rate) + compare_stats(d_syn, d_log, only_step)

    rows: list[tuple[str, float, float, float, str, bool]] = []

    def row(key: str, group: str, a: float, b: float) -> None:
        t_ = tol[group]
        if t_ == math.inf:
            rows.append((key, a, b, t_, "skip", True))
            return
        diff = abs(a - b)
        kind = "abs"
        if group in RELATIVE:
            scale = max(abs(a), abs(b))
            diff = diff / scale if scale > 0 else 0.0
            kind = "rel"
        rows.append((key, a, b, t_, kind, bool(diff <= t_)))

    row("mean", "mean", s_syn.mean, s_log.mean)
    row("std", "std", s_syn.std, s_log.std)
    for qq in sorted(s_log.quantiles):
        row(f"q{qq:g}", "quantiles", s_syn.quantiles[qq], s_log.quantiles[qq])
    row("fraction_mid", "fraction_mid", s_syn.fraction_mid, s_log.fraction_mid)
    for band in BANDS_BELOW_5HZ:
        row(
            f"band {band[0]:g}-{band[1]:g} Hz",
            "band_fractions",
            s_syn.band_fractions[band],
            s_log.band_fractions[band],
        )
    row("f50_hz", "f50_rel", s_syn.f50_hz, s_log.f50_hz)
    row("f90_hz", "f90_rel", s_syn.f90_hz, s_log.f90_hz)
    row(
        f"mean |du| at {LOG_RATE_HZ:g} Hz",
        "mean_abs_step_rel",
        d_syn.mean_abs_step,
        d_log.mean_abs_step,
    )
    row("mean_correlation", "mean_correlation", s_syn.mean_correlation, s_log.mean_correlation)
    return LogComparison(
        synthetic=s_syn,
        log=s_log,
        synthetic_log_rate=d_syn,
        log_log_rate=d_log,
        differences=differences,
        rows=rows,
        tolerances=tol,
    )


__all__ = [
    "BANDS_BELOW_5HZ",
    "LEG_KINDS",
    "LOG_RATE_HZ",
    "PHASES",
    "SITL_TOLERANCES",
    "Airframe",
    "ControllerGains",
    "FlightResult",
    "Leg",
    "LogComparison",
    "Mission",
    "Noise",
    "ThrustMap",
    "Weather",
    "compare_with_log",
    "decimate",
    "dryden_wind",
    "flight_profile",
    "flight_segment_length",
    "gust_series",
    "random_mission",
    "simulate_flight",
    "sitl_like_mission",
    "thrust_map",
]
