"""Motor, propeller, ESC and battery physics, vectorized over many motors at once.

State per motor: rotor speed w (rad/s), rotor phase (rad), ESC temperature; per vehicle: the
battery's charge. Per step of ``dt`` (default 2.5 ms, four per 100 Hz sample):

    V_m = u V_bus                         duty-cycle ESC (u the throttle)
    I_m = (V_m - Ke w) / R                winding current (its 0.1 ms time constant neglected)
    J dw/dt = Kt I_m - Q_fric(w) - Q_prop(w, J_adv)
    Q_prop = C_P(J_adv) / (2 pi) rho n^2 D^5,   T = C_T(J_adv) rho n^2 D^4,   n = w / 2 pi
    I_bus = u I_m / eta,   V_bus = OCV(soc) - R_bat sum(I_bus)   (one battery per vehicle)
    C_th dT/dt = P_loss - (T - T_amb) / R_th

integrated semi-implicitly in w (stable at any step for this stiff, well-damped system).
The advance ratio J_adv = V_axial / (n D) makes climb, descent, forward flight and gusts change
rpm and current at a fixed throttle.

Once-per-revolution ripple (a blade-to-blade asymmetry passing the arm) is an averaged model:
its mean effect on the rotor is second order and left out of the integration, and what the
ESC samples is computed exactly at each sample instant from the integrated rotor phase:
the winding current carries Q_r sin(phase) / Kt, the speed -Q_r cos(phase) / (J w). This is
what lets 100 Hz steps reproduce the sampled statistics of a ripple at 50-170 Hz without
integrating at tens of kHz (tests compare it with a fine integration).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.sim.conditions import Effect, effect
from companion.sim.vehicle_params import VehicleParams

F64 = NDArray[np.float64]
TWO_PI = 2.0 * np.pi


@dataclass(frozen=True, slots=True)
class MotorState:
    """Continuous quantities at sample instants, shape (N, V, M)."""

    t: F64
    throttle: F64
    rpm: F64
    voltage: F64
    current: F64
    temperature: F64
    thrust: F64
    faulted: NDArray[np.bool_]


def _effect_arrays(effects: list[Effect]) -> dict[str, F64]:
    keys = (
        "thrust_factor",
        "torque_factor",
        "ripple_torque_frac",
        "imbalance_kg_m",
        "inertia_factor",
        "friction_factor",
        "kv_factor",
        "thermal_resistance_factor",
    )
    out = {k: np.array([getattr(e, k) for e in effects], np.float64) for k in keys}
    out["enabled"] = np.array([1.0 if e.output_enabled else 0.0 for e in effects])
    return out


def simulate(
    params: VehicleParams,
    throttle: NDArray[np.floating],
    conditions: list[list[str]],
    *,
    rate_hz: float = 100.0,
    onset_s: NDArray[np.floating] | None = None,
    axial_speed: NDArray[np.floating] | None = None,
    substeps: int = 4,
    seed: int = 0,
    ambient_c: float | None = None,
) -> MotorState:
    """Integrate the physics for V vehicles of M motors over N samples.

    Args:
        params: the vehicle.
        throttle: (N, V, M) set-points in [0, 1], held over each sample period.
        conditions: V lists of M condition names (``companion.sim.conditions``).
        rate_hz: sample rate of ``throttle`` and of the returned state.
        onset_s: (V, M) time a condition appears (the motor is "T" before); None or NaN =
            present from the start.
        axial_speed: (N, V, M) inflow through each rotor (m/s, positive in climb).
        substeps: integration steps per sample.
        seed: the random phase of every rotor.
        ambient_c: ambient temperature; default the air's.

    Returns:
        The noise-free state at every sample instant (sensor effects are added separately).
    """
    u = np.clip(np.asarray(throttle, np.float64), 0.0, 1.0)
    if u.ndim != 3:
        raise ValueError(f"throttle must be (samples, vehicles, motors), got shape {u.shape}")
    N, V, M = u.shape
    if len(conditions) != V or any(len(c) != M for c in conditions):
        raise ValueError(f"conditions must be {V} lists of {M} names")
    m, p, esc, bat, air = params.motor, params.propeller, params.esc, params.battery, params.air
    flat = [c for row in conditions for c in row]
    fault = _effect_arrays([effect(c, p, params.arm_blockage) for c in flat])
    base = _effect_arrays([effect("T", p, params.arm_blockage) for _ in flat])
    onset = np.full(V * M, -np.inf) if onset_s is None else np.asarray(onset_s, np.float64).ravel()
    onset = np.where(np.isnan(onset), -np.inf, onset)
    v_ax = (
        np.zeros((N, V * M))
        if axial_speed is None
        else np.asarray(axial_speed, np.float64).reshape(N, V * M)
    )
    rho = air.density_kg_m3
    t_amb = air.temperature_c if ambient_c is None else ambient_c
    D = p.diameter_m
    k_thrust = rho * D**4
    k_torque = rho * D**5 / TWO_PI
    dt = 1.0 / (rate_hz * substeps)
    rng = np.random.default_rng(seed)

    w = np.zeros(V * M)
    phase = rng.uniform(0.0, TWO_PI, V * M)
    temp = np.full(V * M, t_amb)
    charge_ah = np.full(V, bat.capacity_ah)
    v_bus = np.full(V, bat.bench_supply_v or bat.v_full)

    out = {k: np.empty((N, V * M)) for k in ("rpm", "voltage", "current", "temperature", "thrust")}
    out_t = np.arange(N) / rate_hz
    faulted = np.zeros((N, V * M), bool)

    for k in range(N):
        t_k = out_t[k]
        on = t_k >= onset
        faulted[k] = on
        e = {name: np.where(on, fault[name], base[name]) for name in fault}
        ke = m.ke_v_s / e["kv_factor"]
        J = m.rotor_inertia_kg_m2 + p.inertia_kg_m2 * e["inertia_factor"]
        q_fric = m.friction_torque_nm * e["friction_factor"]
        b_visc = m.viscous_friction_nm_s * e["friction_factor"]
        duty = u[k].ravel() * e["enabled"]
        for _ in range(substeps):
            n = np.maximum(w, 1.0) / TWO_PI
            J_adv = np.clip(v_ax[k] / (n * D), -1.0, 1.0)
            ct = p.ct_static * np.clip(1.0 - J_adv / p.j_zero_thrust, 0.0, 1.5) * e["thrust_factor"]
            cq = p.cp_static * np.clip(1.0 - J_adv / p.j_zero_power, 0.0, 1.5) * e["torque_factor"]
            kq = cq * k_torque / TWO_PI**2  # Q = kq w^2
            # radial bearing load from the imbalance adds friction
            q_bear = (
                params.bearing_friction_coeff * params.bearing_radius_m * e["imbalance_kg_m"] * w**2
            )
            vm = duty * np.repeat(v_bus, M)
            i_m = (vm - ke * w) / m.resistance_ohm
            q_net = ke * i_m - q_fric * np.tanh(w / 5.0) - b_visc * w - kq * w * np.abs(w) - q_bear
            dq_dw = -(ke * ke) / m.resistance_ohm - b_visc - 2.0 * kq * np.abs(w)
            w = np.maximum(w + dt * q_net / J / (1.0 - dt * dq_dw / J), 0.0)
            phase = (phase + w * dt) % TWO_PI
            i_m = (vm - ke * w) / m.resistance_ohm
            i_bus = duty * i_m / esc.efficiency
            if bat.bench_supply_v is None:
                total = i_bus.reshape(V, M).sum(axis=1)
                charge_ah = np.maximum(charge_ah - total * dt / 3600.0, 0.0)
                soc = charge_ah / bat.capacity_ah
                ocv = np.array([bat.open_circuit_v(float(s)) for s in soc])
                v_bus = np.maximum(ocv - bat.internal_resistance_ohm * total, 0.0)
            p_loss = (1.0 - esc.efficiency) * np.abs(vm * i_m) / max(esc.efficiency, 1e-6)
            r_th = esc.thermal_resistance_k_per_w * e["thermal_resistance_factor"]
            temp = temp + dt * (p_loss - (temp - t_amb) / r_th) / esc.thermal_capacity_j_per_k
        # sampled values, with the once-per-revolution ripple at this instant's phase
        q_mean = kq * w * w
        q_rip = e["ripple_torque_frac"] * q_mean
        i_m_s = i_m + q_rip * np.sin(phase) / ke
        w_s = w - q_rip * np.cos(phase) / (J * np.maximum(w, 1.0))
        out["rpm"][k] = w_s * 60.0 / TWO_PI
        out["voltage"][k] = np.repeat(v_bus, M)
        out["current"][k] = np.maximum(duty * i_m_s / esc.efficiency, 0.0)
        out["temperature"][k] = temp
        out["thrust"][k] = ct * k_thrust * (w / TWO_PI) ** 2

    shape = (N, V, M)
    return MotorState(
        t=np.broadcast_to(out_t[:, None, None], shape).copy(),
        throttle=u,
        rpm=out["rpm"].reshape(shape),
        voltage=out["voltage"].reshape(shape),
        current=out["current"].reshape(shape),
        temperature=out["temperature"].reshape(shape),
        thrust=out["thrust"].reshape(shape),
        faulted=faulted.reshape(shape),
    )
