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

Once-per-revolution ripple (a blade-to-blade asymmetry passing the arm, torque Q_r sin(phase))
is an averaged model: its mean effect on the rotor is second order and left out of the
integration, and what the ESC samples is computed at each sample instant from the integrated
rotor phase. At 50-170 Hz the ripple is far above the rotor's mechanical bandwidth (about
3 Hz), so the speed ripple is dw = -Q_r cos(phase) / (J w), and with a voltage-driven winding
the current follows the back-EMF: dI = -Ke dw / R. This lets 100 Hz steps reproduce the
sampled statistics of the ripple without integrating at tens of kHz; a test compares it with
a 40 kHz integration that carries the ripple torque (``ripple_in_dynamics=True``).

A rotating imbalance m r (kg m) pulls on the bearings with m r w^2 (13 N for D2 at hover)
and shakes the motor on its arm. The ESC sees the shaking as a once-per-revolution
modulation of its current and back-EMF (rpm) measurements, ``VIBRATION_COUPLING_PER_N`` and
``VIBRATION_RPM_COUPLING_PER_N`` of the value per newton, at the rotor phase: this is what
makes a one-sided damage (D2) vary far more than a balanced one (D4), as the thesis observed
(2.4, 5.2).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.sim.conditions import Effect, effect
from companion.sim.vehicle_params import VehicleParams

F64 = NDArray[np.float64]
TWO_PI = 2.0 * np.pi
VIBRATION_COUPLING_PER_N = 0.002
"""Relative once-per-revolution modulation of the measured current per newton of rotating
imbalance force (2.6 % for D2 at hover). Assumed: chosen so that D2's sampled power variance
stands out at mid and high throttle as in the thesis (2.4, 5.2), and fixed here, with
sensor noise included, before any detector was trained."""
VIBRATION_RPM_COUPLING_PER_N = 0.0005
"""The same for the rpm measurement (0.65 % for D2 at hover): the back-EMF zero crossings
shift with the air gap; a rotor with its inertia cannot swing its real speed that much."""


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


@dataclass(frozen=True, slots=True)
class Sample:
    """The state at one sample instant, arrays of shape (V, M)."""

    t: float
    rpm: F64
    voltage: F64
    current: F64
    temperature: F64
    thrust: F64
    faulted: NDArray[np.bool_]
    torque: F64 | None = None
    """The rotor's reaction torque on the airframe (N m, about the rotor axis, against the
    rotor's spin): what the stator gives the rotor, the winding's ``Ke I`` less the bearings'
    friction (which the stator takes back), so ``J dw/dt + Q_prop``; None from older callers."""


class MotorBank:
    """V vehicles of M motors, stepped one sample period at a time.

    The one implementation of the physics: :func:`simulate` steps it through a whole profile,
    and simulated ESC nodes step it as commands arrive (a node's one motor on its stand with
    :meth:`step_one`, the same arithmetic on floats, bit for bit: numpy's overhead on
    one-element arrays was a third of a fault-campaign run). Arguments as :func:`simulate`'s.
    """

    def __init__(
        self,
        params: VehicleParams,
        conditions: list[list[str]],
        *,
        rate_hz: float = 100.0,
        onset_s: NDArray[np.floating] | None = None,
        substeps: int = 4,
        seed: int = 0,
        ambient_c: float | None = None,
        ripple_in_dynamics: bool = False,
    ) -> None:
        V = len(conditions)
        M = len(conditions[0]) if V else 0
        if V == 0 or M == 0 or any(len(c) != M for c in conditions):
            raise ValueError("conditions must be V >= 1 lists of the same M >= 1 names")
        if not rate_hz > 0 or substeps < 1:
            raise ValueError(f"rate_hz must be > 0 and substeps >= 1, got {rate_hz}, {substeps}")
        self.params, self.V, self.M = params, V, M
        self.rate_hz, self.substeps = float(rate_hz), int(substeps)
        self.ripple_in_dynamics = ripple_in_dynamics
        p = params.propeller
        flat = [c for row in conditions for c in row]
        self._fault = _effect_arrays([effect(c, p, params.arm_blockage) for c in flat])
        self._base = _effect_arrays([effect("T", p, params.arm_blockage) for _ in flat])
        onset = (
            np.full(V * M, -np.inf) if onset_s is None else np.asarray(onset_s, np.float64).ravel()
        )
        if onset.shape != (V * M,):
            raise ValueError(f"onset_s must be ({V}, {M}) values, got {onset.size}")
        self._onset = np.where(np.isnan(onset), -np.inf, onset)
        self.t_amb = params.air.temperature_c if ambient_c is None else ambient_c
        rng = np.random.default_rng(seed)
        self.w = np.zeros(V * M)
        self.phase = rng.uniform(0.0, TWO_PI, V * M)
        self._phase_vib = rng.uniform(0.0, TWO_PI, V * M)  # where on the rotor the imbalance sits
        self.temp = np.full(V * M, self.t_amb)
        bat = params.battery
        if not 0.0 < bat.initial_soc <= 1.0:
            raise ValueError(f"battery.initial_soc must be in (0, 1], got {bat.initial_soc!r}")
        self.charge_ah = np.full(V, bat.initial_soc * bat.capacity_ah)
        self.v_bus = np.full(V, bat.bench_supply_v or bat.open_circuit_v(bat.initial_soc))
        self.i_m = np.zeros(V * M)
        self._speed_integ = np.zeros(V * M)
        if params.esc.control not in ("duty", "speed"):
            raise ValueError(f"esc.control must be 'duty' or 'speed', got {params.esc.control!r}")
        self.k = 0
        self._on: NDArray[np.bool_] | None = None
        self._apply_effects(np.zeros(V * M, bool))

    @property
    def t(self) -> float:
        """Time (s) of the next sample."""
        return self.k / self.rate_hz

    def set_condition(self, index: int, condition: str, onset_s: float) -> None:
        """From ``onset_s`` (this bank's time), motor ``index`` (flat: vehicle * M + motor) has
        ``condition``: a fault that strikes a motor already running (the fault-injection
        campaign forks one healthy flight into many), its state (speed, heat) carried on."""
        if not 0 <= index < self.V * self.M:
            raise ValueError(f"motor index {index} outside 0..{self.V * self.M - 1}")
        new = effect(condition, self.params.propeller, self.params.arm_blockage)
        for name, values in _effect_arrays([new]).items():
            self._fault[name][index] = values[0]
        self._onset[index] = onset_s
        self._on = None  # re-apply the effects at the next step

    def _speed_loop(self, u: F64) -> F64:
        """Closed-loop ESC: the PI duty that holds u * max_rpm, updated once per sample
        (the ESC's loop runs faster; at 100 Hz against a 60 ms rotor it is well damped).
        Anti-windup: the integrator stops where the duty saturates."""
        esc = self.params.esc
        target = u * esc.max_rpm * TWO_PI / 60.0
        err = target - self.w
        dt = 1.0 / self.rate_hz
        integ = self._speed_integ + esc.speed_ki * err * dt
        duty = esc.speed_kp * err + integ
        saturated = (duty > 1.0) | (duty < 0.0)
        self._speed_integ = np.where(saturated, self._speed_integ, integ)
        return np.minimum(np.maximum(duty, 0.0), 1.0)

    def _apply_effects(self, on: NDArray[np.bool_]) -> None:
        """Per-motor constants of the conditions in force (they change only at an onset)."""
        m, p, esc = self.params.motor, self.params.propeller, self.params.esc
        self._on = on
        e = {name: np.where(on, self._fault[name], self._base[name]) for name in self._fault}
        k_torque = self.params.air.density_kg_m3 * p.diameter_m**5 / TWO_PI
        self.enabled = e["enabled"]
        self.ke = m.ke_v_s / e["kv_factor"]
        self.J = m.rotor_inertia_kg_m2 + p.inertia_kg_m2 * e["inertia_factor"]
        self.q_fric = m.friction_torque_nm * e["friction_factor"]
        self.b_visc = m.viscous_friction_nm_s * e["friction_factor"]
        self.q_bear_k = (
            self.params.bearing_friction_coeff * self.params.bearing_radius_m * e["imbalance_kg_m"]
        )
        self.r_th = esc.thermal_resistance_k_per_w * e["thermal_resistance_factor"]
        self.ct_k = p.ct_static * e["thrust_factor"]
        self.cq_k = p.cp_static * e["torque_factor"] * k_torque / TWO_PI**2
        self.ke2_r = self.ke * self.ke / m.resistance_ohm
        self.rip_k = e["ripple_torque_frac"]
        self.vib_k = VIBRATION_COUPLING_PER_N * e["imbalance_kg_m"]
        self.vib_rpm_k = VIBRATION_RPM_COUPLING_PER_N * e["imbalance_kg_m"]
        if self.V * self.M == 1:  # step_one's constants, as floats
            self._one = tuple(
                float(a[0])
                for a in (self.enabled, self.ke, self.J, self.q_fric, self.b_visc, self.q_bear_k,
                          self.r_th, self.ct_k, self.cq_k, self.ke2_r, self.rip_k, self.vib_k,
                          self.vib_rpm_k)
            )  # fmt: skip

    def step(
        self, throttle: NDArray[np.floating], axial_speed: NDArray[np.floating] | None = None
    ) -> Sample:
        """Hold ``throttle`` (V, M) in [0, 1] for one sample period and sample the state.

        Args:
            throttle: set-points, clipped to [0, 1].
            axial_speed: (V, M) inflow through each rotor (m/s, positive in climb).
        """
        params, V, M = self.params, self.V, self.M
        m, p, esc, bat = params.motor, params.propeller, params.esc, params.battery
        t_k = self.k / self.rate_hz
        on = t_k >= self._onset
        if self._on is None or (on != self._on).any():
            self._apply_effects(on)
        u = np.minimum(np.maximum(np.asarray(throttle, np.float64).reshape(V * M), 0.0), 1.0)
        # the duty cycle: the throttle itself, or what the ESC's speed loop makes of it
        setpoint = self._speed_loop(u) if esc.control == "speed" else u
        duty = setpoint * self.enabled
        vax = None if axial_speed is None else np.asarray(axial_speed, np.float64).reshape(V * M)
        has_inflow = vax is not None and bool(vax.any())
        D = p.diameter_m
        k_thrust = params.air.density_kg_m3 * D**4
        dt = 1.0 / (self.rate_hz * self.substeps)
        ocv_x, ocv_v = bat.ocv_curve()
        loss_frac = (1.0 - esc.efficiency) / esc.efficiency
        ke, J, ke2_r = self.ke, self.J, self.ke2_r
        q_fric, b_visc, q_bear_k, r_th = self.q_fric, self.b_visc, self.q_bear_k, self.r_th
        w, phase, temp, v_bus = self.w, self.phase, self.temp, self.v_bus
        charge_ah, i_m = self.charge_ah, self.i_m
        ct, kq = self.ct_k, self.cq_k
        q_body = np.zeros(V * M)
        for _ in range(self.substeps):
            if has_inflow:
                assert vax is not None
                J_adv = np.minimum(np.maximum(vax * TWO_PI / (np.maximum(w, 1.0) * D), -1.0), 1.0)
                ct = self.ct_k * np.minimum(np.maximum(1.0 - J_adv / p.j_zero_thrust, 0.0), 1.5)
                kq = self.cq_k * np.minimum(
                    np.maximum(1.0 - J_adv / p.j_zero_power, 0.0), 1.5
                )  # Q = kq w^2
            vm = duty * (v_bus if M == 1 else np.repeat(v_bus, M))
            i_m = (vm - ke * w) / m.resistance_ohm
            # Coulomb friction (smoothed through zero), viscous, propeller, and the radial
            # bearing load of an imbalance
            w2 = w * w
            q_fr = q_fric * np.tanh(w / 5.0) + b_visc * w + q_bear_k * w2
            q_net = ke * i_m - q_fr - kq * w2
            if self.ripple_in_dynamics:
                q_net = q_net - self.rip_k * kq * w2 * np.sin(phase)
            dq_dw = -ke2_r - b_visc - 2.0 * (kq + q_bear_k) * w
            w = np.maximum(w + dt * q_net / (J - dt * dq_dw), 0.0)
            phase = phase + w * dt
            i_m = (vm - ke * w) / m.resistance_ohm
            q_body = ke * i_m - q_fr
            if bat.bench_supply_v is None:
                total = (duty * i_m).reshape(V, M).sum(axis=1) / esc.efficiency
                charge_ah = np.maximum(charge_ah - total * dt / 3600.0, 0.0)
                ocv = np.interp(charge_ah / bat.capacity_ah, ocv_x, ocv_v)
                v_bus = np.maximum(ocv - bat.internal_resistance_ohm * total, 0.0)
            p_loss = loss_frac * np.abs(vm * i_m)
            temp = temp + dt * (p_loss - (temp - self.t_amb) / r_th) / esc.thermal_capacity_j_per_k
        phase %= TWO_PI
        self.w, self.phase, self.temp, self.v_bus = w, phase, temp, v_bus
        self.charge_ah, self.i_m = charge_ah, i_m
        self.k += 1
        # sampled values, with the once-per-revolution ripple at this instant's phase
        if self.ripple_in_dynamics:
            w_s, i_m_s = w, i_m
        else:
            dw = -self.rip_k * kq * w * w * np.cos(phase) / (J * np.maximum(w, 1.0))
            w_s = w + dw
            i_m_s = i_m - ke * dw / m.resistance_ohm
        shake = w * w * np.sin(phase + self._phase_vib)  # imbalance force m r w^2 (N) per m r
        w_s = w_s * (1.0 + self.vib_rpm_k * shake)
        i_m_s = i_m_s * (1.0 + self.vib_k * shake)
        shape = (V, M)
        return Sample(
            t=t_k,
            rpm=(w_s * 60.0 / TWO_PI).reshape(shape),
            voltage=(v_bus if M == 1 else np.repeat(v_bus, M)).reshape(shape),
            # bus current; negative while the rotor slows faster than the load alone would
            # slow it (a synchronous-rectifying ESC regenerates into the battery)
            current=(duty * i_m_s / esc.efficiency).reshape(shape),
            temperature=temp.reshape(shape),
            thrust=(ct * k_thrust * (w / TWO_PI) ** 2).reshape(shape),
            faulted=on.reshape(shape),
            torque=q_body.reshape(shape),
        )

    def step_one(self, throttle: float) -> Sample:
        """:meth:`step` for a bank of one motor on a bench supply, on Python floats: the same
        operations in the same order, numpy's own functions for tanh, sin and cos, so the
        same bits (tests/test_sim_physics.py holds it to :meth:`step`). Any other bank (a
        battery, the ripple in the dynamics) goes through :meth:`step`."""
        params = self.params
        m, p, esc = params.motor, params.propeller, params.esc
        if self.V * self.M != 1 or self.ripple_in_dynamics or params.battery.bench_supply_v is None:
            return self.step(np.array([[throttle]], np.float64))
        t_k = self.k / self.rate_hz
        on = bool(t_k >= self._onset[0])
        if self._on is None or on != bool(self._on[0]):
            self._apply_effects(np.array([on]))
        enabled, ke, J, q_fric, b_visc, q_bear_k, r_th, ct, kq, ke2_r, rip_k, vib_k, vib_rpm_k = (
            self._one
        )
        u = min(max(float(throttle), 0.0), 1.0)
        w = float(self.w[0])
        if esc.control == "speed":  # as _speed_loop
            err = u * esc.max_rpm * TWO_PI / 60.0 - w
            integ = float(self._speed_integ[0]) + esc.speed_ki * err * (1.0 / self.rate_hz)
            setpoint = esc.speed_kp * err + integ
            if not (setpoint > 1.0 or setpoint < 0.0):
                self._speed_integ = np.array([integ])
            setpoint = min(max(setpoint, 0.0), 1.0)
        else:
            setpoint = u
        duty = setpoint * enabled
        D = p.diameter_m
        k_thrust = params.air.density_kg_m3 * D**4
        dt = 1.0 / (self.rate_hz * self.substeps)
        loss_frac = (1.0 - esc.efficiency) / esc.efficiency
        r_ohm, t_amb, c_th = m.resistance_ohm, self.t_amb, esc.thermal_capacity_j_per_k
        phase, temp, v_bus = float(self.phase[0]), float(self.temp[0]), float(self.v_bus[0])
        tanh = np.tanh
        i_m = q_body = 0.0
        for _ in range(self.substeps):
            vm = duty * v_bus
            i_m = (vm - ke * w) / r_ohm
            w2 = w * w
            q_fr = q_fric * float(tanh(w / 5.0)) + b_visc * w + q_bear_k * w2
            q_net = ke * i_m - q_fr - kq * w2
            dq_dw = -ke2_r - b_visc - 2.0 * (kq + q_bear_k) * w
            w = max(w + dt * q_net / (J - dt * dq_dw), 0.0)
            phase = phase + w * dt
            i_m = (vm - ke * w) / r_ohm
            q_body = ke * i_m - q_fr
            p_loss = loss_frac * abs(vm * i_m)
            temp = temp + dt * (p_loss - (temp - t_amb) / r_th) / c_th
        phase %= TWO_PI
        self.w, self.phase, self.temp = np.array([w]), np.array([phase]), np.array([temp])
        self.i_m = np.array([i_m])
        self.k += 1
        dw = -rip_k * kq * w * w * float(np.cos(phase)) / (J * max(w, 1.0))
        w_s = w + dw
        i_m_s = i_m - ke * dw / r_ohm
        shake = w * w * float(np.sin(phase + float(self._phase_vib[0])))
        w_s = w_s * (1.0 + vib_rpm_k * shake)
        i_m_s = i_m_s * (1.0 + vib_k * shake)
        n = w / TWO_PI
        return Sample(
            t=t_k,
            rpm=np.array([[w_s * 60.0 / TWO_PI]]),
            voltage=np.array([[v_bus]]),
            current=np.array([[duty * i_m_s / esc.efficiency]]),
            temperature=np.array([[temp]]),
            thrust=np.array([[ct * k_thrust * (n * n)]]),
            faulted=np.array([[on]]),
            torque=np.array([[q_body]]),
        )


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
    ripple_in_dynamics: bool = False,
    progress: Callable[[int, int], None] | None = None,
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
        ripple_in_dynamics: integrate the ripple torque instead of the averaged model (needs
            hundreds of substeps per sample; for checking the averaged model).
        progress: called as ``progress(done, total)`` samples every 1,000 samples and at the end.

    Returns:
        The noise-free state at every sample instant (sensor effects are added separately).
    """
    u = np.minimum(np.maximum(np.asarray(throttle, np.float64), 0.0), 1.0)
    if u.ndim != 3:
        raise ValueError(f"throttle must be (samples, vehicles, motors), got shape {u.shape}")
    N, V, M = u.shape
    if len(conditions) != V or any(len(c) != M for c in conditions):
        raise ValueError(f"conditions must be {V} lists of {M} names")
    bank = MotorBank(
        params,
        conditions,
        rate_hz=rate_hz,
        onset_s=onset_s,
        substeps=substeps,
        seed=seed,
        ambient_c=ambient_c,
        ripple_in_dynamics=ripple_in_dynamics,
    )
    v_ax = None if axial_speed is None else np.asarray(axial_speed, np.float64)
    shape = (N, V, M)
    out = {k: np.empty(shape) for k in ("rpm", "voltage", "current", "temperature", "thrust")}
    faulted = np.zeros(shape, bool)
    for k in range(N):
        if progress is not None and k % 1000 == 0:
            progress(k, N)
        s = bank.step(u[k], None if v_ax is None else v_ax[k])
        out["rpm"][k] = s.rpm
        out["voltage"][k] = s.voltage
        out["current"][k] = s.current
        out["temperature"][k] = s.temperature
        out["thrust"][k] = s.thrust
        faulted[k] = s.faulted
    if progress is not None:
        progress(N, N)
    return MotorState(
        t=np.broadcast_to((np.arange(N) / rate_hz)[:, None, None], shape).copy(),
        throttle=u,
        rpm=out["rpm"],
        voltage=out["voltage"],
        current=out["current"],
        temperature=out["temperature"],
        thrust=out["thrust"],
        faulted=faulted,
    )
