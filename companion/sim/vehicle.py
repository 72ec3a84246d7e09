"""The simulated vehicle's airframe and its rotors' static thrust map.

The rigid body's parameters (:class:`Airframe`) and, for the open-loop profile generator,
the static rotor map (:func:`thrust_map`) computed from the motor physics. The closed loop
(:mod:`companion.sim.closed_loop`) flies on the :class:`~companion.sim.physics.MotorBank`
itself and uses the map only to scale its mixer (the controller's model of its rotors).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.sim.physics import simulate
from companion.sim.vehicle_params import X500, VehicleParams

F64 = NDArray[np.float64]
G = 9.80665  # standard gravity, m/s^2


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


__all__ = ["Airframe", "G", "ThrustMap", "thrust_map"]
