"""Physical parameters of the simulated motor, propeller, ESC, battery and air.

Defaults are the thesis' X500 v1 (section 4.1): Holybro 2216 KV880 motors, 1045 (10 x 4.5 in)
propellers, Myxa A2 ESCs, a 4S LiPo, 1.9 kg take-off mass. Each field says its unit and
where its value comes from. Where no datasheet value was at hand the value is a typical one
for the part class, and the source says so: the simulator must be credible, and honest about
which numbers are measured and which are assumed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True, slots=True)
class MotorParams:
    """A brushless DC outrunner, as seen by a duty-cycle ESC."""

    kv_rpm_per_v: float = 880.0
    """Speed constant (rpm/V). Holybro 2216 KV880 (the thesis' motor), by its name."""
    resistance_ohm: float = 0.105
    """Phase-to-phase winding resistance (ohm). Typical of 22xx-size 880 KV motors
    (datasheets of the class list 0.09-0.13 ohm); assumed."""
    no_load_current_a: float = 0.35
    """No-load current at 10 V (A): friction and iron losses. Typical of the class
    (0.3-0.5 A); assumed."""
    viscous_friction_nm_s: float = 1.0e-6
    """Viscous bearing and windage friction (N m s/rad). Assumed; small beside the load."""
    rotor_inertia_kg_m2: float = 1.6e-5
    """Rotor (bell and magnets, about 40 g at 14 mm radius) inertia (kg m^2). Estimated."""

    @property
    def ke_v_s(self) -> float:
        """Back-EMF constant (V s/rad) = torque constant (N m/A) in SI units."""
        return 60.0 / (2.0 * math.pi * self.kv_rpm_per_v)

    @property
    def friction_torque_nm(self) -> float:
        """Coulomb friction torque (N m) that the no-load current overcomes."""
        return self.ke_v_s * self.no_load_current_a


@dataclass(frozen=True, slots=True)
class PropellerParams:
    """A two-blade fixed-pitch propeller with coefficients that vary with advance ratio."""

    diameter_m: float = 0.254
    """10 in (1045 propeller)."""
    mass_kg: float = 0.012
    """Mass of a 10 in plastic multicopter propeller (11-13 g); assumed."""
    ct_static: float = 0.110
    """Static thrust coefficient C_T = T / (rho n^2 D^4). Of the order of UIUC propeller-database
    values for 10 x 4.5-4.7 in slow-fly propellers (0.10-0.12); assumed, and consistent with an
    X500 hovering near 50 % throttle (a test checks it)."""
    cp_static: float = 0.045
    """Static power coefficient C_P = P / (rho n^3 D^5) (so C_Q = C_P / 2 pi). Same source."""
    j_zero_thrust: float = 0.60
    """Advance ratio J = V / (n D) where thrust vanishes (about pitch/diameter + slip); assumed."""
    j_zero_power: float = 0.75
    """Advance ratio where power vanishes; assumed."""
    chord_tip_m: float = 0.012
    """Chord near the tip (m), for the mass of a removed tip; measured on a typical 1045."""
    mass_per_tip_mm_kg: float = 3.0e-5
    """Blade mass per mm of span near the tip (kg/mm): 0.03 g/mm; estimated from the mass
    distribution of a 12 g propeller."""

    @property
    def radius_m(self) -> float:
        return self.diameter_m / 2.0

    @property
    def inertia_kg_m2(self) -> float:
        """Inertia of the propeller about its axis, as a uniform rod of length D."""
        return self.mass_kg * self.diameter_m**2 / 12.0


@dataclass(frozen=True, slots=True)
class EscParams:
    """An ESC with current sensing and a first-order thermal model, in one of two modes:
    ``duty`` (the throttle is the PWM duty cycle, as PX4's default and the thesis' Myxa
    ESCs) or ``speed`` (closed-loop: the throttle is a speed set-point, u * max_rpm, held by
    a PI loop on the measured speed)."""

    control: str = "duty"
    """``duty`` or ``speed``."""
    max_rpm: float = 12_000.0
    """Speed-mode set-point at full throttle (rpm): KV 880 times about 13.6 V, reachable
    unloaded on a 4S pack; assumed."""
    speed_kp: float = 0.002
    """Speed-mode proportional gain (duty per rad/s): a loop of about 20 Hz with the X500
    rotor; assumed."""
    speed_ki: float = 0.05
    """Speed-mode integral gain (duty per rad); assumed."""

    efficiency: float = 0.97
    """Electrical efficiency, bus power to phase power, at the currents of an X500 (3-12 A);
    typical of FOC ESCs of the class; assumed. It sets the ESC's heating (3 % of the power)."""
    thermal_resistance_k_per_w: float = 6.0
    """ESC board to air (K/W) with the arm's airflow; assumed."""
    thermal_capacity_j_per_k: float = 15.0
    """Heat capacity of the ESC board (J/K), about 20 g of copper and FR4; estimated."""
    sample_rate_hz: float = 100.0
    """Status rate of the Myxa ESC over DroneCAN (thesis 2.4)."""
    timing_jitter_s: float = 0.0005
    """Standard deviation of the status timing (s); assumed."""
    rpm_noise: float = 8.0
    """Standard deviation of the reported rpm (rpm) from commutation timing; assumed."""
    current_noise_a: float = 0.05
    """Standard deviation of the current measurement (A); assumed."""
    voltage_noise_v: float = 0.01
    """Standard deviation of the voltage measurement (V); assumed."""
    temperature_noise_c: float = 0.05
    """Standard deviation of the temperature sensor (degC); assumed."""
    frame_loss: float = 0.001
    """Probability that a status message is lost on the bus; assumed."""


@dataclass(frozen=True, slots=True)
class BatteryParams:
    """A 4S LiPo pack, or a bench supply when ``bench_supply_v`` is set."""

    cells: int = 4
    capacity_ah: float = 5.0
    """5000 mAh, a common X500 pack; assumed."""
    v_full: float = 16.8
    """4.2 V per cell, full."""
    v_empty: float = 14.0
    """3.5 V per cell: the end of a usable discharge (issue text)."""
    internal_resistance_ohm: float = 0.025
    """Pack internal resistance (ohm), a healthy 4S 5000 mAh 30C pack; assumed."""
    bench_supply_v: float | None = None
    """Constant supply voltage for bench runs; None = the battery."""
    initial_soc: float = 1.0
    """State of charge at t = 0 (fraction of ``capacity_ah``, in (0, 1]): 1.0 = full
    (16.8 V open-circuit), 0.1 = the knee near empty (14.3 V); ignored on a bench supply.
    Lets a short simulated flight start anywhere in the discharge."""

    def ocv_curve(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(state of charge, open-circuit V) breakpoints: a linear middle with a knee at
        the empty end (10 % charge, 12 % of the voltage span), the usual LiPo shape."""
        v_knee = self.v_empty + 0.12 * (self.v_full - self.v_empty)
        return (0.0, 0.1, 1.0), (self.v_empty, v_knee, self.v_full)

    def open_circuit_v(self, soc: float) -> float:
        """Open-circuit voltage (V) at state of charge ``soc`` in [0, 1] (clipped)."""
        xs, vs = self.ocv_curve()
        return float(np.interp(soc, xs, vs))


@dataclass(frozen=True, slots=True)
class AirParams:
    temperature_c: float = 15.0
    pressure_pa: float = 101_325.0

    @property
    def density_kg_m3(self) -> float:
        """Ideal-gas air density (1.225 kg/m^3 at 15 degC, sea level)."""
        return self.pressure_pa / (287.05 * (self.temperature_c + 273.15))


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """The whole vehicle: four motor/propeller/ESC sets on one battery."""

    motor: MotorParams = field(default_factory=MotorParams)
    propeller: PropellerParams = field(default_factory=PropellerParams)
    esc: EscParams = field(default_factory=EscParams)
    battery: BatteryParams = field(default_factory=BatteryParams)
    air: AirParams = field(default_factory=AirParams)
    mass_kg: float = 1.9
    """X500 take-off mass (thesis eq. 22)."""
    n_motors: int = 4
    arm_blockage: float = 0.15
    """Fraction of a blade's torque that it loses passing over the arm (once per blade
    pass): what turns a blade-to-blade asymmetry into once-per-revolution ripple; assumed."""
    bearing_friction_coeff: float = 0.004
    """Friction torque per newton of radial bearing load per metre of bearing radius
    (ball bearings: 0.002-0.005); assumed."""
    bearing_radius_m: float = 0.004
    rotor_positions_m: tuple[tuple[float, float], ...] = (
        (0.177, 0.177),
        (-0.177, -0.177),
        (0.177, -0.177),
        (-0.177, 0.177),
    )
    """Each rotor's position (x forward, y right, m from the centre of the rotors), in the
    motor order of PX4's ``actuator_motors``: the quad-X of CA_ROTOR0..3_PX/PY, front right,
    rear left, front left, rear right. The X500's 500 mm wheelbase is the diagonal, so each
    offset is 0.25 m / sqrt(2)."""
    rotor_spin: tuple[float, ...] = (1.0, 1.0, -1.0, -1.0)
    """Each rotor's spin, +1 counter-clockwise seen from above (its reaction torque yaws the
    body clockwise, positive yaw in FRD), in the same order: PX4 quad-X (CA_ROTORn_KM > 0)."""

    def with_bench_supply(self, volts: float = 16.0) -> VehicleParams:
        """The same parts on a bench supply (the thesis' test stand)."""
        return replace(self, battery=replace(self.battery, bench_supply_v=volts))


X500 = VehicleParams()
