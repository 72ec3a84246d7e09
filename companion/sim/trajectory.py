"""Mission sequencing and trajectory set-points of many vehicles at once, for the closed loop.

The same logic as the open-loop generator (:func:`companion.sim.flight.simulate_flight`):
ground, take-off (PX4's constant-acceleration ramp from the landed set-point), legs one after
another, landing at MPC_LAND_SPEED, the land detector's "maybe landed", disarm; horizontal and
vertical set-points from a jerk-limited tracker (the idea of PX4's
computeMaxSpeedFromDistance for the stop). Here each quantity is a (V,) array, one entry per
vehicle, each vehicle with its own mission.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from companion.sim.control import ControllerGains
from companion.sim.mission import Mission

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
GROUND, TAKEOFF, MISSION, LAND, LANDED, DISARMED = range(6)


class Trajectory:
    """The set-point generator of V vehicles; :meth:`step` once per control period."""

    def __init__(self, missions: Sequence[Mission], gains: ControllerGains, dt: float) -> None:
        V = len(missions)
        self.k, self.dt, self.V = gains, dt, V
        self.n_legs = max(1, *(len(m.legs) for m in missions))

        def col(name: str) -> F64:
            return np.array([float(getattr(m, name)) for m in missions])

        def legs(name: str) -> F64:
            out = np.zeros((V, self.n_legs))
            for v, m in enumerate(missions):
                out[v, : len(m.legs)] = [float(getattr(leg, name)) for leg in m.legs]
            return out

        self.ground_s = col("ground_s")
        self.alt_to = col("takeoff_altitude_m")
        self.v_to = col("takeoff_speed_m_s")
        self.v_land = col("land_speed_m_s")
        self.ramp_slope = self.v_to / col("takeoff_ramp_s")
        self.accept = col("takeoff_acceptance_m")
        self.hold = col("takeoff_hold_s")
        self.maybe_landed = col("maybe_landed_s")
        self.disarm_delay = col("disarm_delay_s")
        self.spoolup = col("spoolup_per_s")
        # A take-off that cannot reach its altitude (too heavy, too windy, damaged) ends anyway.
        self.takeoff_limit = col("takeoff_ramp_s") + 2.0 * self.alt_to / self.v_to + 5.0
        durations = legs("duration_s")
        self.leg_ends = np.cumsum(durations, axis=1)
        self.leg_ends[durations == 0.0] = np.inf  # padding never ends (and is never reached)
        self.legs_s = durations.sum(axis=1)
        self.leg_alt, self.leg_vz = legs("altitude_m"), legs("vertical_speed_m_s")
        self.leg_fwd, self.leg_yaw_rate = legs("forward_speed_m_s"), legs("yaw_rate_rad_s")
        z = np.zeros(V)
        self.phase: I64 = np.zeros(V, np.int64)
        self.t_phase, self.t_legs = z.copy(), z.copy()
        self.leg: I64 = np.full(V, -1, np.int64)
        self.sp_n, self.sp_e, self.sp_vn, self.sp_ve = z.copy(), z.copy(), z.copy(), z.copy()
        self.sp_an, self.sp_ae = z.copy(), z.copy()
        self.yaw_sp, self.yaw_rate_sp = z.copy(), z.copy()
        self.sp_h, self.sp_vu, self.sp_au = z.copy(), z.copy(), z.copy()
        self.t_touch = np.full(V, -1.0)
        self.t_landed = np.full(V, -1.0)

    def _track(
        self, v: F64, a: F64, target: F64, a_up: float | F64, a_down: float | F64
    ) -> tuple[F64, F64]:
        """A jerk-limited tracker: the acceleration moves at most jerk * dt towards the value
        that stops exactly at ``target`` while ramping back to zero."""
        jerk = self.k.jerk_m_s3
        dv = target - v
        want = np.sqrt(2.0 * jerk * np.abs(dv))
        want = np.where(dv >= 0, np.minimum(a_up, want), -np.minimum(a_down, want))
        a = a + np.minimum(np.maximum(want - a, -jerk * self.dt), jerk * self.dt)
        return v + a * self.dt, a

    def _max_speed(self, accel: float, distance: F64) -> F64:
        """Largest speed from which a jerk-limited stop fits in ``distance``."""
        b = accel * accel / self.k.jerk_m_s3
        out: F64 = 0.5 * (-b + np.sqrt(b * b + 8.0 * accel * distance))
        return out

    def step(self, t: float, h: F64, pn: F64, pe: F64, on_ground: NDArray[np.bool_]) -> None:
        """Advance the phases and set-points to time ``t`` (s) from the vehicles' altitude (m,
        up), position (m, north and east) and ground contact."""
        k, dt, ph = self.k, self.dt, self.phase
        start = (ph == GROUND) & (t >= self.ground_s)
        done_to = (ph == TAKEOFF) & (
            (h >= self.alt_to - self.accept) | (t - self.t_phase > self.takeoff_limit)
        )
        elapsed = t - self.t_legs
        in_mission = ph == MISSION
        done_legs = in_mission & (elapsed >= self.legs_s)
        leg_now = (self.leg_ends <= elapsed[:, None]).sum(axis=1)
        self.leg = np.where(in_mission & (elapsed >= 0.0) & ~done_legs, leg_now, self.leg)
        self.leg = np.where(done_legs, -1, self.leg)
        self.sp_vu = np.where(start, -self.v_land, self.sp_vu)
        self.sp_au = np.where(start, 0.0, self.sp_au)
        self.sp_h = np.where(start, 0.0, self.sp_h)
        self.t_legs = np.where(done_to, t + self.hold, self.t_legs)
        moved = start | done_to | done_legs
        self.t_phase = np.where(moved, t, self.t_phase)
        ph = ph + moved
        self.phase = ph

        # horizontal: the leg's velocity along the heading, jerk-limited; position integrates
        leg_ok = (ph == MISSION) & (self.leg >= 0)
        li = np.minimum(np.maximum(self.leg, 0), self.n_legs - 1)[:, None]
        fwd = np.where(leg_ok, np.take_along_axis(self.leg_fwd, li, 1)[:, 0], 0.0)
        yaw_rate = np.where(leg_ok, np.take_along_axis(self.leg_yaw_rate, li, 1)[:, 0], 0.0)
        step_r = k.yaw_acc_rad_s2 * dt
        self.yaw_rate_sp = self.yaw_rate_sp + np.minimum(
            np.maximum(yaw_rate - self.yaw_rate_sp, -step_r), step_r
        )
        self.yaw_sp = self.yaw_sp + np.where(on_ground, 0.0, self.yaw_rate_sp * dt)
        cy, sy = np.cos(self.yaw_sp), np.sin(self.yaw_sp)
        vn, an = self._track(self.sp_vn, self.sp_an, fwd * cy, k.acc_hor_m_s2, k.acc_hor_m_s2)
        ve, ae = self._track(self.sp_ve, self.sp_ae, fwd * sy, k.acc_hor_m_s2, k.acc_hor_m_s2)
        self.sp_vn, self.sp_an = np.where(on_ground, 0.0, vn), np.where(on_ground, 0.0, an)
        self.sp_ve, self.sp_ae = np.where(on_ground, 0.0, ve), np.where(on_ground, 0.0, ae)
        self.sp_n = np.where(on_ground, pn, self.sp_n + self.sp_vn * dt)
        self.sp_e = np.where(on_ground, pe, self.sp_e + self.sp_ve * dt)

        # vertical: towards the target at no more than the leg's speed, stopping in time
        armed = (ph >= TAKEOFF) & (ph <= LANDED)
        target_h = np.where(ph == TAKEOFF, self.alt_to, -1e3)
        leg_alt = np.take_along_axis(self.leg_alt, li, 1)[:, 0]
        leg_vz = np.take_along_axis(self.leg_vz, li, 1)[:, 0]
        in_m = ph == MISSION
        target_h = np.where(in_m, np.where(leg_ok, leg_alt, self.alt_to), target_h)
        v_up = np.where(ph == TAKEOFF, self.v_to, np.where(in_m & leg_ok, leg_vz, 0.0))
        v_up = np.where(in_m & ~leg_ok, self.v_land, v_up)
        v_dn = np.where(in_m & leg_ok, leg_vz, self.v_land)
        err = target_h - self.sp_h
        v_target = np.where(
            err >= 0.0,
            np.minimum(v_up, self._max_speed(k.acc_up_m_s2, np.abs(err))),
            -np.minimum(v_dn, self._max_speed(k.acc_down_m_s2, np.abs(err))),
        )
        ramp_v = -self.v_land + self.ramp_slope * (t - self.t_phase)
        use_ramp = (ph == TAKEOFF) & (ramp_v < np.minimum(v_target, self.v_to))
        vu, au = self._track(self.sp_vu, self.sp_au, v_target, k.acc_up_m_s2, k.acc_down_m_s2)
        self.sp_vu = np.where(armed, np.where(use_ramp, ramp_v, vu), self.sp_vu)
        self.sp_au = np.where(armed, np.where(use_ramp, self.ramp_slope, au), self.sp_au)
        hold_ground = on_ground & (ph == TAKEOFF)
        self.sp_h = np.where(
            armed, np.where(hold_ground, h, self.sp_h + self.sp_vu * dt), self.sp_h
        )

    def after_contact(
        self, t: float, on_ground: NDArray[np.bool_], crashed: NDArray[np.bool_]
    ) -> NDArray[np.bool_]:
        """The land detector after the rigid body's step: touchdown -> "maybe landed" after
        ``maybe_landed_s`` -> disarmed after ``disarm_delay_s``; a crash disarms at once.

        Returns:
            The vehicles that disarmed at this step (their integrators are reset).
        """
        ph = self.phase
        landing = (ph == LAND) & on_ground
        self.t_touch = np.where(landing & (self.t_touch < 0.0), t, self.t_touch)
        maybe = landing & (self.t_touch >= 0.0) & (t - self.t_touch >= self.maybe_landed)
        self.t_landed = np.where(maybe, t, self.t_landed)
        disarm: NDArray[np.bool_] = (ph == LANDED) & (t - self.t_landed >= self.disarm_delay)
        out: NDArray[np.bool_] = disarm | (crashed & (ph != DISARMED))
        self.phase = np.where(out, DISARMED, np.where(maybe, LANDED, ph))
        return out


def wrap_pi(x: F64) -> F64:
    """Angles to [-pi, pi)."""
    out: F64 = (x + math.pi) % (2 * math.pi) - math.pi
    return out


__all__ = ["DISARMED", "GROUND", "LAND", "LANDED", "MISSION", "TAKEOFF", "Trajectory", "wrap_pi"]
