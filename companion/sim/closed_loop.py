"""The closed-loop vehicle: many X500s flying on the thrust and torque their motors really make.

Unlike the open-loop profiles (:mod:`companion.sim.flight`, set-points computed for ideal
rotors and then played into the damaged ones), here the flight controller sees what the
:class:`~companion.sim.physics.MotorBank` does: a weak rotor is answered by commanding it
harder and its neighbours softer, a lost blade tilts and yaws the vehicle, a stopped motor
may leave a quadrotor that cannot hold its heading, and the battery's sag (one battery per
vehicle, shared by its motors) is flown through by the velocity loop's integrator.

Per control period (the ESC command rate, 100 Hz), for V vehicles at once:

1. the mission's set-points (:class:`~companion.sim.trajectory.Trajectory`);
2. position P -> velocity PID -> thrust vector and tilt; attitude P -> rate PID -> torque
   demands, PX4's gains (:class:`~companion.sim.control.ControllerGains`);
3. control allocation with saturation and PX4's priorities
   (:func:`~companion.sim.control.allocate`), rotor positions and spins from the vehicle's
   parameters;
4. the motors, each rotor with its axial inflow, at the physics' internal rate (400 Hz);
5. the rigid body (semi-implicit Euler, NED world, FRD body, ZYX Euler angles) under the
   rotors' thrust and reaction torques, drag, rotor flapping, the rotors' in-plane drag
   against a yaw rotation, the CG offset, wind (mean, Dryden, gusts) and ground contact.

Time is the loop's own; a :class:`~companion.sim.clock.Clock` paces it against the wall
(virtual, or scaled real time for a mock vehicle).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from companion.sim.clock import Clock, VirtualClock
from companion.sim.control import ControllerGains, Mixer, allocate
from companion.sim.mission import Mission
from companion.sim.physics import MotorBank, MotorState, Sample
from companion.sim.trajectory import LAND, LANDED, TAKEOFF, Trajectory, wrap_pi
from companion.sim.vehicle import Airframe, G, thrust_map
from companion.sim.vehicle_params import X500, VehicleParams
from companion.sim.wind import lowpass_noise, wind_series

F64 = NDArray[np.float64]
CRASH_SPEED_M_S = 2.0
"""A touchdown faster than this (m/s, vertical), or more tilted than :data:`CRASH_TILT_RAD`,
is a crash: the vehicle disarms where it lies (PX4 lands at 0.7 m/s, MPC_LAND_SPEED)."""
CRASH_TILT_RAD = math.radians(30.0)


@dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """V closed-loop flights at the control rate; arrays are (N, V, ...).

    Attributes:
        motors: the motors' noise-free state (for :func:`companion.sim.sensors.sense`).
        torque: (N, V, M) each rotor's reaction torque on the airframe (N m).
        inflow: (N, V, M) axial inflow (m/s, positive in climb).
        position, velocity: (N, V, 3) NED (m, m/s).
        attitude, rates: (N, V, 3) roll, pitch, yaw (rad) and p, q, r (rad/s).
        phase: (N, V) index into :data:`companion.sim.mission.PHASES`.
        crashed_at_s: (V,) time of a crash (s), NaN if none.
        work: (V, 4) energy terms over the flight (J): thrust work, drag work, kinetic and
            potential energy gained (thrust + drag = kinetic + potential, for the tests).
        missions: what each vehicle flew. hover_throttle: the controller's hover estimate.
        rate_hz: Hz.
    """

    motors: MotorState
    torque: F64
    inflow: F64
    position: F64
    velocity: F64
    attitude: F64
    rates: F64
    phase: NDArray[np.int8]
    crashed_at_s: F64
    work: F64
    missions: tuple[Mission, ...]
    hover_throttle: float
    rate_hz: float

    @property
    def altitude(self) -> F64:
        out: F64 = -self.position[:, :, 2]
        return out


class ClosedLoop:
    """V vehicles flying their missions on their motors' physics, one control period per
    :meth:`step`.

    Args:
        missions: one per vehicle.
        conditions: V lists of M condition names (the motors, in the vehicle's motor order).
        duration_s: the longest time that will be flown (s): the wind is drawn for it.
        params: the vehicle (motors, propellers, battery with its initial charge, geometry).
        airframe: the rigid body; its ``vehicle`` is replaced by ``params``.
        gains: the controller.
        rate_hz: control and ESC command rate (Hz).
        onset_s: (V, M) when each condition appears (s); None or NaN = from the start.
        seeds: per vehicle: wind, sensor noise and trims; default 0, 1, ...
        motor_seed: the rotors' random phases.
        substeps: physics steps per control period.

    Raises:
        ValueError: missions and conditions of different counts, or motors that do not
            match the vehicle's rotors.
    """

    def __init__(
        self,
        missions: Sequence[Mission],
        conditions: list[list[str]],
        *,
        duration_s: float,
        params: VehicleParams = X500,
        airframe: Airframe | None = None,
        gains: ControllerGains | None = None,
        rate_hz: float = 100.0,
        onset_s: NDArray[np.floating] | None = None,
        seeds: Sequence[int] | None = None,
        motor_seed: int = 0,
        substeps: int = 4,
    ) -> None:
        V, M = len(missions), len(params.rotor_spin)
        if len(conditions) != V or any(len(c) != M for c in conditions):
            raise ValueError(f"conditions must be {V} lists of {M} names (one per rotor)")
        self.missions = tuple(missions)
        self.params, self.V, self.M = params, V, M
        self.k = gains or ControllerGains()
        self.af = replace(airframe or Airframe(), vehicle=params)
        self.rate_hz = float(rate_hz)
        self.dt = dt = 1.0 / rate_hz
        self.n_max = round(duration_s * rate_hz)
        self.bank = MotorBank(
            params, conditions, rate_hz=rate_hz, onset_s=onset_s, substeps=substeps, seed=motor_seed
        )
        # The controller's model of its rotors at 15.2 V, mid-discharge (as PX4's hover-thrust
        # estimate and the mixer's effectiveness are tuned once, not per flight).
        tmap = thrust_map(replace(params, battery=replace(params.battery, initial_soc=1.0)))
        self.hover_u = tmap.throttle_for(params.mass_kg * G / M)
        self.dtdu = tmap.slope(self.hover_u)
        self.mixer = Mixer.for_vehicle(params, self.dtdu, tmap.yaw_moment_m)
        pos = np.asarray(params.rotor_positions_m, np.float64)
        self.rx, self.ry = pos[:, 0], pos[:, 1]
        self.spin = np.asarray(params.rotor_spin, np.float64)
        self.inertia = np.asarray(self.af.inertia_kg_m2, np.float64)
        span = 2.0 * float(np.max(np.hypot(self.rx, self.ry)))
        # The rotors' in-plane drag against a yaw rotation: each rotor moves at r * l through
        # the air, with a quarter of the airframe's linear (rotor) drag coefficient.
        self.yaw_damping = self.af.linear_drag_n_s_m / M * float(np.sum(self.rx**2 + self.ry**2))
        self.traj = Trajectory(self.missions, self.k, dt)
        # constant factors of the rigid body: flapping (roll from side airspeed, pitch from
        # forward), quadratic drag, Euler's gyroscopic terms (Izz - Iyy, Ixx - Izz, Iyy - Ixx)
        self.flap_sign = np.array([-1.0, 1.0])
        self.quad_drag = 0.5 * params.air.density_kg_m3 * self.af.drag_area_m2
        i = self.inertia
        self.gyro_k = np.array([i[2] - i[1], i[0] - i[2], i[1] - i[0]])
        seeds = list(range(V)) if seeds is None else list(seeds)
        # Drawn in the open loop's order (simulate_flight): a seed's healthy flight meets the
        # same wind, sensor noise and trims in both loops.
        winds, gyro_noise, vel_noise, trims = [], [], [], []
        for mission, s in zip(self.missions, seeds, strict=True):
            rng = np.random.default_rng(s)
            winds.append(np.stack(wind_series(rng, self.n_max, rate_hz, mission.weather, span)))
            gyro_noise.append(rng.standard_normal((self.n_max, 3)) * mission.noise.gyro_rad_s)
            sig = mission.noise.velocity_m_s
            vel_noise.append(
                np.stack([lowpass_noise(rng, self.n_max, rate_hz, sig, 2.0) for _ in range(3)])
            )
            if mission.trims:
                cg = rng.uniform(-self.af.cg_offset_max_m, self.af.cg_offset_max_m, 2)
                yaw_trim = float(rng.uniform(-self.af.yaw_trim_max_nm, self.af.yaw_trim_max_nm))
            else:
                cg, yaw_trim = np.zeros(2), 0.0
            if self.af.cg_offset_m is not None:
                cg = np.asarray(self.af.cg_offset_m, np.float64)
            trims.append((float(cg[0]), float(cg[1]), yaw_trim))
        # (n, 5, V) and (n, 3, V): one row per step, read once per step
        self.wind = np.ascontiguousarray(np.stack(winds, axis=2).transpose(1, 0, 2))
        self.vel_noise = np.ascontiguousarray(np.stack(vel_noise, axis=2).transpose(1, 0, 2))
        self.cg_x, self.cg_y, self.yaw_trim = (np.array(c) for c in zip(*trims, strict=True))
        # the CG offset's lever arm: roll torque + cg_y * thrust, pitch torque - cg_x * thrust
        self.cg_lever = np.stack([self.cg_y, -self.cg_x], axis=1)
        self.gyro_noise = np.ascontiguousarray(np.stack(gyro_noise, axis=1))  # (n, V, 3)
        self.gyro_alpha = 1.0 - math.exp(-dt * 2 * math.pi * self.k.gyro_cutoff_hz)
        z3 = np.zeros((V, 3))
        self.pos, self.vel, self.att, self.rates = z3.copy(), z3.copy(), z3.copy(), z3.copy()
        self.on_ground = np.ones(V, bool)
        self.crashed_at = np.full(V, np.nan)
        self.gyro_f, self.gyro_prev, self.int_rate = z3.copy(), z3.copy(), z3.copy()
        self.int_vel = z3.copy()  # north, east, up
        self.ev_prev = np.zeros((V, 2))
        self.u = np.zeros((V, M))
        self.cmd_vu = np.zeros(V)
        """The vertical speed set-point of the last control step (m/s, up): what PX4 sends as
        POSITION_TARGET_LOCAL_NED's vz (the mock PX4 reports it)."""
        self.inflow = np.zeros((V, M))
        self.work = np.zeros((V, 4))
        self.step_i = 0

    @property
    def t(self) -> float:
        """Time (s) of the next step."""
        return self.step_i * self.dt

    # -- controller ----------------------------------------------------------------------------

    def _position_control(self, t: float) -> tuple[F64, F64, F64]:
        """Velocity-noise-corrupted PID on position and velocity -> tilt set-points and the
        collective (throttle units, linear in thrust with the hover throttle as scale)."""
        k, tr, dt = self.k, self.traj, self.dt
        ph, on_ground = tr.phase, self.on_ground
        pn, pe, h = self.pos[:, 0], self.pos[:, 1], -self.pos[:, 2]
        noise = self.vel_noise[self.step_i]
        mvn, mve = self.vel[:, 0] + noise[0], self.vel[:, 1] + noise[1]
        mvu = -self.vel[:, 2] + noise[2]
        armed = (ph >= TAKEOFF) & (ph <= LANDED)
        # After touchdown only the descending position drives the vertical loop (no step).
        cmd_vu = np.where(
            on_ground & (ph == TAKEOFF),
            tr.sp_vu,
            np.where(on_ground & (ph >= LAND), 0.0, tr.sp_vu) + k.z_p * (tr.sp_h - h),
        )
        self.cmd_vu = cmd_vu
        e_vu = cmd_vu - mvu
        integ_up = armed & (~on_ground | (ph >= LAND))
        iv = self.int_vel
        iv[:, 2] = np.minimum(
            np.maximum(iv[:, 2] + np.where(integ_up, k.z_vel_i * e_vu * dt, 0.0), -G), G
        )
        a_up = k.z_vel_p * e_vu + iv[:, 2] + tr.sp_au
        ev_n = tr.sp_vn + k.xy_p * (tr.sp_n - pn) - mvn
        ev_e = tr.sp_ve + k.xy_p * (tr.sp_e - pe) - mve
        flying = armed & ~on_ground
        iv[:, 0] += np.where(flying, k.xy_vel_i * ev_n * dt, 0.0)
        iv[:, 1] += np.where(flying, k.xy_vel_i * ev_e * dt, 0.0)
        a_n = k.xy_vel_p * ev_n + iv[:, 0] + k.xy_vel_d * (ev_n - self.ev_prev[:, 0]) / dt
        a_e = k.xy_vel_p * ev_e + iv[:, 1] + k.xy_vel_d * (ev_e - self.ev_prev[:, 1]) / dt
        a_n, a_e = a_n + tr.sp_an, a_e + tr.sp_ae
        self.ev_prev[:, 0], self.ev_prev[:, 1] = ev_n, ev_e
        a_hor_max = np.maximum(G + a_up, 0.1) * math.tan(k.tilt_max_rad)
        scale = np.minimum(1.0, a_hor_max / np.maximum(np.hypot(a_n, a_e), 1e-9))
        scale = np.where(on_ground, 0.0, scale)
        a_n, a_e = a_n * scale, a_e * scale
        fz = G + a_up
        fz_dir = np.maximum(fz, 0.5)  # near zero thrust keep upright, never flip over
        norm = np.sqrt(a_n * a_n + a_e * a_e + fz_dir * fz_dir)
        cy, sy = np.cos(tr.yaw_sp), np.sin(tr.yaw_sp)
        zx = (-a_n * cy - a_e * sy) / norm
        zy = (a_n * sy - a_e * cy) / norm
        roll_sp = np.arcsin(np.minimum(np.maximum(-zy, -1.0), 1.0))
        pitch_sp = np.arctan2(zx, fz_dir / norm)
        bz = self._body_z_ned()
        thrust_acc = -a_n * bz[:, 0] - a_e * bz[:, 1] + fz * bz[:, 2]
        coll = self.hover_u * np.maximum(thrust_acc, 0.0) / G
        coll = np.minimum(np.maximum(coll, np.where(ph == TAKEOFF, 0.0, k.thr_min)), k.thr_max)
        spool = tr.spoolup * (t - tr.t_phase)
        coll = np.where((ph == TAKEOFF) & on_ground, np.minimum(coll, spool), coll)
        coll = np.where(ph == LANDED, k.thr_min, coll)
        coll = np.where(armed, coll, 0.0)
        return np.where(armed, roll_sp, 0.0), np.where(armed, pitch_sp, 0.0), coll

    def _body_z_ned(self) -> F64:
        """(V, 3) the body's z axis (down) in NED."""
        roll, pitch, yaw = self.att[:, 0], self.att[:, 1], self.att[:, 2]
        cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
        cy, sy = np.cos(yaw), np.sin(yaw)
        return np.stack([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr], axis=1)

    def _rate_control(self, roll_sp: F64, pitch_sp: F64) -> F64:
        """Attitude P -> rate PID -> torque demands (V, 3), N m."""
        k, tr, dt = self.k, self.traj, self.dt
        armed = (tr.phase >= TAKEOFF) & (tr.phase <= LANDED)
        gyro = self.rates + self.gyro_noise[self.step_i]
        self.gyro_f += self.gyro_alpha * (gyro - self.gyro_f)
        sp = np.empty((self.V, 3))
        sp[:, 0] = np.minimum(
            np.maximum(k.att_p * (roll_sp - self.att[:, 0]), -k.rate_max_rad_s), k.rate_max_rad_s
        )
        sp[:, 1] = np.minimum(
            np.maximum(k.att_p * (pitch_sp - self.att[:, 1]), -k.rate_max_rad_s), k.rate_max_rad_s
        )
        yaw_err = wrap_pi(tr.yaw_sp - self.att[:, 2])
        sp[:, 2] = np.minimum(
            np.maximum(k.yaw_p * yaw_err + tr.yaw_rate_sp, -k.yaw_rate_max_rad_s),
            k.yaw_rate_max_rad_s,
        )
        kp = np.array([k.rate_p, k.rate_p, k.yaw_rate_p])
        ki = np.array([k.rate_i, k.rate_i, k.yaw_rate_i])
        kd = np.array([k.rate_d, k.rate_d, 0.0])
        e = sp - self.gyro_f
        flying = (armed & ~self.on_ground)[:, None]
        self.int_rate = np.minimum(
            np.maximum(self.int_rate + np.where(flying, ki * e * dt, 0.0), -30.0), 30.0
        )
        alpha = kp * e + self.int_rate - kd * (self.gyro_f - self.gyro_prev) / dt
        self.gyro_prev = self.gyro_f.copy()
        torque: F64 = np.where(armed[:, None], alpha * self.inertia, 0.0)
        return torque

    # -- one period ------------------------------------------------------------------------------

    def step(self, clock: Clock | None = None) -> Sample:
        """One control period: set-points, controller, allocation, motors, rigid body.

        Args:
            clock: paces the step against the wall; None runs as fast as possible.

        Returns:
            The motors' sample at the end of the period.

        Raises:
            IndexError: a step beyond ``duration_s``.
        """
        if self.step_i >= self.n_max:
            raise IndexError(f"the wind was drawn for {self.n_max} steps")
        t = self.t
        h = -self.pos[:, 2]
        self.traj.step(t, h, self.pos[:, 0], self.pos[:, 1], self.on_ground)
        roll_sp, pitch_sp, coll = self._position_control(t)
        torque = self._rate_control(roll_sp, pitch_sp)
        self.u = allocate(self.mixer, torque, coll * (self.M * self.dtdu))
        self.u[self.traj.phase > LANDED] = 0.0

        # rotors: each sees its axial inflow from the body's motion, rotation and the gust
        # gradient across the frame
        w = self.wind[self.step_i]
        rot = self._rotation()
        air_w = self.vel - w[:3].T
        air_b = np.einsum("vij,vi->vj", rot, air_w)
        p, q = self.rates[:, 0:1], self.rates[:, 1:2]
        gp, gq = w[3][:, None], w[4][:, None]
        self.inflow = -(air_b[:, 2:3] + p * self.ry - q * self.rx) + (gp * self.ry - gq * self.rx)
        if clock is not None:
            clock.wait_until(t)
        sample = self.bank.step(self.u, self.inflow)
        assert sample.torque is not None
        thrust, q_rot = sample.thrust, sample.torque
        self._rigid_body(thrust, q_rot, rot, air_w, air_b)
        self.step_i += 1
        return sample

    def _rotation(self) -> F64:
        """(V, 3, 3) body -> NED rotation (ZYX Euler)."""
        roll, pitch, yaw = self.att[:, 0], self.att[:, 1], self.att[:, 2]
        cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
        cy, sy = np.cos(yaw), np.sin(yaw)
        r = np.empty((self.V, 3, 3))
        r[:, 0, 0], r[:, 0, 1], r[:, 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
        r[:, 1, 0], r[:, 1, 1], r[:, 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
        r[:, 2, 0], r[:, 2, 1], r[:, 2, 2] = -sp, cp * sr, cp * cr
        return r

    def _rigid_body(self, thrust: F64, q_rot: F64, rot: F64, air_w: F64, air_b: F64) -> None:
        af, dt, mass = self.af, self.dt, self.params.mass_kg
        total = thrust.sum(axis=1)
        # torques: rotors' thrust and reaction, flapping from airspeed, the CG's lever arm,
        # the yaw trim and the rotors' in-plane drag against a yaw rotation
        tau = np.stack([thrust @ -self.ry, thrust @ self.rx, q_rot @ self.spin], axis=1)
        tau[:, :2] += af.flapping_moment_nm_s_m * air_b[:, 1::-1] * self.flap_sign
        tau[:, :2] += self.cg_lever * total[:, None]
        tau[:, 2] += self.yaw_trim - self.yaw_damping * self.rates[:, 2]
        speed = np.sqrt((air_w * air_w).sum(axis=1))
        drag_k = af.linear_drag_n_s_m + self.quad_drag * speed
        f_thrust = -total[:, None] * rot[:, :, 2]
        f_drag = -drag_k[:, None] * air_w
        force = f_thrust + f_drag
        force[:, 2] += mass * G
        ground = self.on_ground
        any_ground = bool(ground.any())
        v_old = self.vel
        self.vel = v_old + force * (dt / mass)
        i = self.inertia
        pqr = self.rates
        gyro = np.stack([pqr[:, 1] * pqr[:, 2], pqr[:, 0] * pqr[:, 2], pqr[:, 0] * pqr[:, 1]], 1)
        pqr = pqr + (tau - self.gyro_k * gyro) * (dt / i)
        if any_ground:
            lift_off = ground & (force[:, 2] < 0.0)
            flying = ~ground | lift_off
            self.vel[~flying] = 0.0
            pqr[~flying] = 0.0
            fly_f = flying.astype(np.float64)
        v_mid = 0.5 * (v_old + self.vel)
        w_t = (f_thrust * v_mid).sum(axis=1) * dt
        w_d = (f_drag * v_mid).sum(axis=1) * dt
        w_g = -mass * G * v_mid[:, 2] * dt
        if any_ground:
            w_t, w_d, w_g = w_t * fly_f, w_d * fly_f, w_g * fly_f
        self.work[:, 0] += w_t
        self.work[:, 1] += w_d
        self.work[:, 3] += w_g
        self.pos = self.pos + self.vel * dt
        p, q, r = pqr[:, 0], pqr[:, 1], pqr[:, 2]
        roll, pitch = self.att[:, 0], self.att[:, 1]
        cr, sr = np.cos(roll), np.sin(roll)
        cp = np.cos(pitch)
        cp = np.where(np.abs(cp) < 1e-3, np.copysign(1e-3, cp), cp)  # keep off the singularity
        qs_rc = q * sr + r * cr
        datt = np.stack([p + qs_rc * np.tan(pitch), q * cr - r * sr, qs_rc / cp], 1)
        att = self.att + datt * dt
        att[:, :2] = wrap_pi(att[:, :2])
        if any_ground:
            att[~flying] = self.att[~flying]
            att[~flying, :2] = 0.0
        self.att = att
        self.rates = pqr
        touch = self.pos[:, 2] >= 0.0
        if any_ground:
            touch &= flying
        if touch.any():
            tilt = np.arccos(np.minimum(np.cos(att[:, 0]) * np.cos(att[:, 1]), 1.0))
            crash = touch & ((self.vel[:, 2] > CRASH_SPEED_M_S) | (tilt > CRASH_TILT_RAD))
            crash &= np.isnan(self.crashed_at)
            self.crashed_at[crash] = self.t
            self.pos[touch, 2] = 0.0
            self.vel[touch] = 0.0
            self.rates[touch] = 0.0
            self.att[touch, :2] = 0.0
        self.on_ground = (ground & ~lift_off) | touch if any_ground else touch
        ke = 0.5 * mass * (self.vel * self.vel).sum(axis=1)
        self.work[:, 2] = ke
        disarm = self.traj.after_contact(self.t, self.on_ground, ~np.isnan(self.crashed_at))
        self.int_vel[disarm] = 0.0

    # -- a whole flight -----------------------------------------------------------------------

    def run(
        self,
        n_steps: int | None = None,
        *,
        clock: Clock | None = None,
        progress: Callable[[int, int], None] | None = None,
        vehicle_state: bool = True,
    ) -> ClosedLoopResult:
        """Fly ``n_steps`` periods (default: to ``duration_s``) and record them.

        ``vehicle_state=False`` records the motors only (what the sensors need): the torque,
        inflow and rigid-body arrays of the result are then empty (0, V, ...).
        """
        n = self.n_max if n_steps is None else n_steps
        V, M = self.V, self.M
        clock = clock or VirtualClock()
        n_veh = n if vehicle_state else 0
        rec = {k: np.empty((n, V, M)) for k in ("u", "rpm", "v", "i", "temp", "thrust")}
        rec |= {k: np.empty((n_veh, V, M)) for k in ("q", "ax")}
        faulted = np.zeros((n, V, M), bool)
        state = np.empty((n_veh, V, 12), np.float32)
        phase = np.empty((n, V), np.int8)
        t0 = self.t
        for j in range(n):
            if progress is not None and j % 1000 == 0:
                progress(j, n)
            s = self.step(clock)
            rec["u"][j] = self.u
            rec["rpm"][j], rec["v"][j], rec["i"][j] = s.rpm, s.voltage, s.current
            rec["temp"][j], rec["thrust"][j], faulted[j] = s.temperature, s.thrust, s.faulted
            phase[j] = self.traj.phase
            if vehicle_state:
                assert s.torque is not None
                rec["q"][j], rec["ax"][j] = s.torque, self.inflow
                state[j] = np.concatenate([self.pos, self.vel, self.att, self.rates], axis=1)
        if progress is not None:
            progress(n, n)
        t = t0 + np.arange(n) / self.rate_hz
        motors = MotorState(
            t=np.broadcast_to(t[:, None, None], (n, V, M)).copy(),
            throttle=rec["u"],
            rpm=rec["rpm"],
            voltage=rec["v"],
            current=rec["i"],
            temperature=rec["temp"],
            thrust=rec["thrust"],
            faulted=faulted,
        )
        st = state.astype(np.float64)
        return ClosedLoopResult(
            motors=motors,
            torque=rec["q"],
            inflow=rec["ax"],
            position=st[:, :, 0:3],
            velocity=st[:, :, 3:6],
            attitude=st[:, :, 6:9],
            rates=st[:, :, 9:12],
            phase=phase,
            crashed_at_s=self.crashed_at.copy(),
            work=self.work.copy(),
            missions=self.missions,
            hover_throttle=self.hover_u,
            rate_hz=self.rate_hz,
        )


def fly(
    missions: Sequence[Mission],
    conditions: list[list[str]],
    duration_s: float,
    *,
    params: VehicleParams = X500,
    onset_s: NDArray[np.floating] | None = None,
    seeds: Sequence[int] | None = None,
    motor_seed: int = 0,
    clock: Clock | None = None,
    progress: Callable[[int, int], None] | None = None,
    **kwargs: object,
) -> ClosedLoopResult:
    """Fly V missions closed-loop for ``duration_s`` (s) at 100 Hz; see :class:`ClosedLoop`."""
    loop = ClosedLoop(
        missions,
        conditions,
        duration_s=duration_s,
        params=params,
        onset_s=onset_s,
        seeds=seeds,
        motor_seed=motor_seed,
        **kwargs,  # type: ignore[arg-type]  # airframe, gains, rate_hz, substeps
    )
    return loop.run(round(duration_s * loop.rate_hz), clock=clock, progress=progress)


__all__ = ["CRASH_SPEED_M_S", "CRASH_TILT_RAD", "ClosedLoop", "ClosedLoopResult", "fly"]
