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
filters. The set-points are open loop with respect to a damaged motor: the closed-loop
vehicle, which flies on the motor physics itself, is :mod:`companion.sim.closed_loop`.

The parts live in their own modules, re-exported here: the missions
(:mod:`companion.sim.mission`), the wind (:mod:`companion.sim.wind`), the airframe and rotor
map (:mod:`companion.sim.vehicle`), the controller's gains (:mod:`companion.sim.control`)
and the comparison with a real log (:mod:`companion.sim.flight_log`).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion.sim.control import ControllerGains
from companion.sim.flight_log import (
    BANDS_BELOW_5HZ,
    LOG_RATE_HZ,
    SITL_TOLERANCES,
    LogComparison,
    compare_with_log,
    decimate,
    flight_segment_length,
)
from companion.sim.log_profiles import ProfileError, ThrottleProfile
from companion.sim.mission import (
    LEG_KINDS,
    PHASES,
    Leg,
    LegKind,
    Mission,
    Noise,
    Phase,
    Weather,
    random_mission,
    sitl_like_mission,
)
from companion.sim.vehicle import Airframe, G, ThrustMap, thrust_map
from companion.sim.wind import dryden_wind, gust_series, lowpass_noise, wind_series

F64 = NDArray[np.float64]

# PX4 quad-X, actuator_motors order: position (x forward, y right, in units of the arm's
# x/y offset) and spin (+1 CCW seen from above: its reaction torque yaws the body clockwise,
# which is positive yaw in FRD). PX4's quad_x geometry (ROTOR0..3 of CA_ROTOR*_PX/PY/KM).
MOTOR_X = (1.0, -1.0, 1.0, -1.0)
MOTOR_Y = (1.0, -1.0, -1.0, 1.0)
MOTOR_SPIN = (1.0, 1.0, -1.0, -1.0)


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
    wind_n, wind_e, wind_d, grad_p, grad_q = wind_series(
        rng, n, rate_hz * substeps, mission.weather, span_m=2 * math.hypot(lx, ly)
    )
    noise = mission.noise
    gyro_noise = rng.standard_normal((n, 3)) * noise.gyro_rad_s
    vel_noise = np.stack(
        [lowpass_noise(rng, n, rate_hz * substeps, noise.velocity_m_s, 2.0) for _ in range(3)],
        axis=1,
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


__all__ = [
    "BANDS_BELOW_5HZ",
    "LEG_KINDS",
    "LOG_RATE_HZ",
    "MOTOR_SPIN",
    "MOTOR_X",
    "MOTOR_Y",
    "PHASES",
    "SITL_TOLERANCES",
    "Airframe",
    "ControllerGains",
    "FlightResult",
    "Leg",
    "LegKind",
    "LogComparison",
    "Mission",
    "Noise",
    "Phase",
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
