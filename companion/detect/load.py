"""The load signature: the torque a rotor takes at its measured speed, against a healthy one's.

A propeller's drag torque is ``Q = k_Q omega^2``; a shortened or broken blade has a smaller
``k_Q`` (a cut at ``r - c`` keeps ``((r - c) / r)^5`` of it: 17 % less for the thesis' D2, half
for a lost blade), worn bearings add friction torque. The motor tells us its torque through its
current, so from the ESC's telemetry alone, per reading:

    P_bus = V I                                       the ESC's input power (bus voltage, current)
    eta P_bus = V_m I_m = (Ke omega + R I_m) I_m       the winding's power, solved for I_m
    Q_load = Ke I_m - Q_friction(omega) - J d omega/dt  the torque the propeller took
    e = (Q_load - k_Q omega^2) / (k_Q w_k w_{k-1})     its deviation from a healthy k_Q
                                                      (w = max(omega, omega_floor); below)

Nothing here uses the recurrent model or the set-point: the error is what the rotor's physics
says about its propeller. Its healthy spread in flight is dominated by what changes ``k_Q`` for
every rotor alike (the inflow of a climb or descent, the air's density, a wrong constant), so
the channels built on it (``Channel("load", "torque", ...)``) are signed and common-mode: the
motor's smoothed error against the median of the others'. Measured in closed-loop flight
(docs/evaluation.md, "The load signature"): what is left of a healthy rotor is a few per cent
(gusts across the frame change the rotors' inflow apart), against -17 % for D2 and -50 % for a
lost blade, and errors of 10-30 % in Ke, R, the efficiency or the friction change it little; the
inertia ``J`` matters (the acceleration term), so it is a parameter of the airframe.

The interval between two readings counts as the whole number of ESC reporting periods
(``telemetry_period_s``) nearest to it, at least one: an ESC samples on its own clock, so a
reading stamped 9 or 11.5 ms after the one before was sampled one period later, and one 20 ms
after it follows a lost frame (two periods). A rotor's speed change over one period divided by
a stamped interval half as long would read as twice the acceleration, and ``J dw/dt`` of a
spooling rotor is of the order of the drag torque itself; counted in periods, the window's sum
telescopes to the speed change over the window whatever the stamps. This is exact while the
stamps are within half a period of the ESC's clock: the receive stamps of SocketCAN (the
kernel's), of the virtual bus and of the simulator (0.5 ms of sampling jitter) are. Counting a
lost frame's interval as one period instead doubled that reading's acceleration term: measured
in random set-points' spool-ups (0.1 % of frames lost), one such reading moved the 0.1 s window
by 0.2 and set its threshold five times higher. A source whose stamps wander further loses
the exactness at the readings it misplaces: the SITL demo's frames, stamped when the simulated
node sends them, carry about 2 ms of scheduling jitter and 0.3-0.8 % of their intervals reach
15 ms (a late frame, counted as two periods: measured, one lost blade confirmed 0.08 s later
than under the older one-period-below-2.5 rule). Tracking the ESC's sample clock (a phase-locked
grid the stamps are rounded to) would serve both; not built.

The derivative is the difference to the motor's previous reading over their time difference:
the smoothed error of ``n`` readings then holds ``J (omega_k - omega_{k-n}) / (n dt)``, the
rotor's change of kinetic energy over the window, without the noise of a numerical derivative.
The ESC's current is a sample at the end of the period over which the duty was held; the
winding's current moved over it with the back-EMF (``dI = -Ke d omega / R``), so the period's
mean drive torque is the sample's plus ``Ke^2 (omega_k - omega_{k-1}) / (2 R)``. Left out, it
shows as an inertia 7 % too large: on random set-points' spool-ups (2,000 rpm in 0.1 s, the
acceleration torque four times the drag) the healthy 0.1 s error reached 0.35 instead of 0.16.

**A shaking rotor.** A lost blade makes the simulated rotor's measured speed swing by about
+-90 rpm from reading to reading at 4,100-4,300 rpm (the 1/rev shake seen at 100 Hz), more at
higher speeds. The window's acceleration term telescopes to its two end readings, so that swing
enters whole: about +-0.17 of the drag torque over 0.1 s, +-0.07 over 0.25 s, against what the
windows must tell apart. The torque channels therefore take, per reading, the mean of its error
and the ones before it (``DetectorConfig.torque_smoothing``, 4 readings by default, inside the
window's run): the window becomes a trapezoid of ``n + 3`` readings whose acceleration term is
the rotor's mean speed over its last four readings against that over its first four. Measured
(docs/evaluation.md, "Prop loss, in a blink"): a lost blade in design missions is confirmed
in 0.16 s at p95 where it took 0.24 s, and the healthy spool-ups' extremes, which set the
thresholds, are quieter too (a calibration on the same 4 + 4 simulated hours: the 0.1 s
window's threshold 0.46 -> 0.27, the 0.25 s one's 0.18 -> 0.14). It costs 1.5 readings of
delay.

The same shake, read per reading, biased the torque error: at high throttle the simulated lost
blade's imbalance (over 200 N at 9,000 rpm) modulates the ESC's speed reading by about +-10 %
at the rotor's phase, which at 100 Hz alternates nearly reading by reading (8,000 and 10,000
rpm), so the acceleration term ``J (omega_k - omega_{k-1}) / T`` is eight times the drag and
alternates too. Divided by ``omega_k^2``, its large negative values (a reading low in speed)
are divided by less than its large positive ones, so its sum no longer telescopes: a lost
blade at 0.75-0.8 throttle read +0.5 to +1.0 (the opposite side) after -0.4, and confirmation
waited for the crossing (0.37 s, a held-apart mission). Divided by ``omega_k omega_{k-1}``
instead (the drag at the interval's two speeds' geometric mean), the acceleration term is
``J (1 / omega_{k-1} - 1 / omega_k) / (T k_Q)`` and telescopes exactly; measured on that
mission the lost blade then reads -0.33 to -0.8 throughout, and on healthy random set-points'
spool-ups the largest values moved by at most 0.003 (0.1 s) (docs/evaluation.md).

While the ESC brakes (bus power at or below zero: a rotor slowing faster than its load alone
would slow it regenerates into the battery) the current measures the braking, not the
propeller; below ``min_throttle`` the drag is small beside the friction and the acceleration
term. Such a reading counts as no evidence (0, a healthy rotor's value), so a descent neither
alarms nor empties the smoothing window (measured in closed-loop flight: with those readings
kept, every largest healthy value came from the landing, up to 0.78 over 0.1 s; without, 0.12).
Below idle throttle, without a previous reading, or with readings not after each other, the
error is undefined (NaN). :func:`load_errors` (arrays, the batch detector) and
:func:`load_error` (one reading, the pipeline) compute the same number.

**The back-EMF constant** (``Channel("load", "emf", ...)``): the same power balance read the
other way. A duty-cycle ESC puts ``V_m = u V`` on the winding (``u`` the set-point it was
sent), so the winding current is ``I_m = eta V I / V_m = eta I / u`` and the motor's back-EMF
constant at this reading is ``Ke_hat = (u V - R I_m) / omega``; its deviation
``Ke_hat / Ke - 1`` is a property of the motor alone. Weakened magnets (the simulator's: KV up
10 %) read -9 %, whatever the propeller, the inflow or the manoeuvre; the torque error above
hardly sees them (``Q omega`` is the shaft power whatever ``Ke``: a motor with weaker magnets
draws more current for the same torque, and the torque solved from the power is right but
for the larger current's copper loss, which the nominal ``Ke`` misplaces: +3 %).
Measured in closed loop during design (seeds of their own, 12 healthy runs of 300 s of random
set-points and missions): healthy largest 0.003 over 0.5 s with the common mode removed,
weakened magnets -0.091, a lost blade's rpm ripple up to +0.048, the blade and bearing classes
below 0.01. It needs the set-point to be the duty (a duty-cycle ESC, PX4's DroneCAN
RawCommand to most ESCs); an ESC that closes its own speed loop makes ``u`` a speed command,
and what the channel reads then has not been measured (``companion train adapt`` reports its
healthy values against its threshold on the airframe's own recording). Braking, near idle or
below the rpm floor a reading is no evidence (0), as for the torque. The motors of one
airframe differ in KV by a few per cent, which the simulator does not model, so a
calibration's threshold for this channel is at least ``LoadModel.kv_tolerance``
(:func:`emf_errors`, :func:`emf_error`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import isnan
from typing import Final, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import ConfigError

F64 = NDArray[np.float64]
TWO_PI: Final = 2.0 * math.pi
RPM_TO_RAD_S: Final = TWO_PI / 60.0
COULOMB_SMOOTHING_RAD_S: Final = 5.0
"""The Coulomb friction torque rises through zero speed as ``tanh(omega / 5 rad/s)``."""


@dataclass(frozen=True, slots=True)
class LoadModel:
    """An airframe's motor, ESC and propeller, in datasheet terms. Defaults: the X500 (Holybro
    2216 KV880 motors, 1045 propellers), the values the simulator flies
    (``companion.sim.vehicle_params``; a test holds them together).

    Attributes:
        kv_rpm_per_v: the motor's speed constant (rpm/V).
        resistance_ohm: phase-to-phase winding resistance (ohm).
        no_load_current_a: no-load current (A): the friction the motor overcomes unloaded.
        viscous_friction_nm_s: viscous friction (N m s/rad).
        esc_efficiency: bus power to winding power (0..1].
        inertia_kg_m2: rotor plus propeller about the axis (kg m^2).
        cp_static: the propeller's static power coefficient ``P / (rho n^3 D^5)``.
        diameter_m: propeller diameter (m).
        air_density_kg_m3: the air the thresholds were set in (a common factor: the
            common-mode channels cancel its changes).
        rpm_floor: the smallest speed in the denominator (rpm; default 3,000, about half an
            X500's hover): below it a watt of sensor noise is a large share of the torque.
        min_throttle: below this set-point a reading is no evidence (default 0.2: near idle
            the propeller's drag is small beside the friction and the rotor's acceleration).
        telemetry_period_s: the ESC's reporting period (s; default 0.01, 100 Hz; 0: take the
            intervals as stamped). An interval between readings counts as the nearest whole
            number of periods, at least one (module docstring).
        kv_tolerance: the spread of KV between healthy motors of the airframe that the
            back-EMF channels tolerate (fraction; default 0.04, a datasheet's +-4 %): their
            calibrated threshold is never below it (module docstring). The simulator's motors
            are identical, so without it a threshold fitted there would be a tenth of a real
            airframe's spread.
    """

    kv_rpm_per_v: float = 880.0
    resistance_ohm: float = 0.105
    no_load_current_a: float = 0.35
    viscous_friction_nm_s: float = 1.0e-6
    esc_efficiency: float = 0.97
    inertia_kg_m2: float = 1.6e-5 + 0.012 * 0.254**2 / 12.0
    cp_static: float = 0.045
    diameter_m: float = 0.254
    air_density_kg_m3: float = 101_325.0 / (287.05 * 288.15)
    rpm_floor: float = 3000.0
    min_throttle: float = 0.2
    telemetry_period_s: float = 0.01
    kv_tolerance: float = 0.04

    def __post_init__(self) -> None:
        checks = [
            (self.kv_rpm_per_v > 0.0, "kv_rpm_per_v must be > 0"),
            (self.resistance_ohm > 0.0, "resistance_ohm must be > 0"),
            (self.no_load_current_a >= 0.0, "no_load_current_a must be >= 0"),
            (self.viscous_friction_nm_s >= 0.0, "viscous_friction_nm_s must be >= 0"),
            (0.0 < self.esc_efficiency <= 1.0, "esc_efficiency must be in (0, 1]"),
            (self.inertia_kg_m2 >= 0.0, "inertia_kg_m2 must be >= 0"),
            (self.cp_static > 0.0, "cp_static must be > 0"),
            (self.diameter_m > 0.0, "diameter_m must be > 0"),
            (self.air_density_kg_m3 > 0.0, "air_density_kg_m3 must be > 0"),
            (self.rpm_floor > 0.0, "rpm_floor must be > 0"),
            (0.0 <= self.min_throttle <= 1.0, "min_throttle must be in [0, 1]"),
            (0.0 <= self.telemetry_period_s <= 1.0, "telemetry_period_s must be 0..1 s"),
            (0.0 <= self.kv_tolerance < 0.5, "kv_tolerance must be in [0, 0.5)"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(f"load model: {message}")

    @property
    def ke_v_s(self) -> float:
        """Back-EMF constant (V s/rad), equal to the torque constant (N m/A)."""
        return 60.0 / (TWO_PI * self.kv_rpm_per_v)

    @property
    def k_q(self) -> float:
        """Healthy drag torque per speed squared (N m s^2): ``C_P rho D^5 / (2 pi)^3``."""
        return self.cp_static * self.air_density_kg_m3 * self.diameter_m**5 / TWO_PI**3

    @property
    def friction_nm(self) -> float:
        """Coulomb friction torque (N m) the no-load current overcomes."""
        return self.ke_v_s * self.no_load_current_a


def load_errors(
    t: ArrayLike,
    rpm: ArrayLike,
    voltage: ArrayLike,
    current: ArrayLike,
    throttle: ArrayLike,
    model: LoadModel,
    *,
    idle_throttle: float,
) -> F64:
    """Per reading of one motor (time-ordered), the relative deviation of the propeller's torque
    from a healthy one's at the measured speed (module docstring); NaN where undefined."""
    t_ = np.asarray(t, np.float64)
    w = np.asarray(rpm, np.float64) * RPM_TO_RAD_S
    p = np.asarray(voltage, np.float64) * np.asarray(current, np.float64)
    u = np.asarray(throttle, np.float64)
    ke, r = model.ke_v_s, model.resistance_ohm
    out = np.full(len(t_), np.nan)
    if len(t_) < 2:
        return out
    with np.errstate(invalid="ignore", divide="ignore"):
        kw = ke * w
        i_m = (np.sqrt(np.maximum(kw * kw + 4.0 * r * model.esc_efficiency * p, 0.0)) - kw) / (
            2.0 * r
        )
        friction = model.friction_nm * np.tanh(w / COULOMB_SMOOTHING_RAD_S)
        q = ke * i_m - friction - model.viscous_friction_nm_s * w
        dt = np.diff(t_)
        period = model.telemetry_period_s
        if period > 0.0:  # whole periods: the ESC samples on its clock (module docstring)
            periods = np.maximum(1.0, np.round(dt / period))
            dt = np.where(dt > 0.0, period * periods, dt)
        dw = np.diff(w)
        acc = model.inertia_kg_m2 * dw / dt
        held = ke * ke * dw / (2.0 * r)  # the period's mean drive torque (module docstring)
        floor = model.rpm_floor * RPM_TO_RAD_S
        # the drag at the interval's two speeds' geometric mean (module docstring, "A shaking
        # rotor": the acceleration term then telescopes exactly)
        ref = model.k_q * np.maximum(w[1:], floor) * np.maximum(w[:-1], floor)
        e = (q[1:] + held - acc - model.k_q * w[1:] ** 2) / ref
        weak = ~(p[1:] > 0.0) | ~(u[1:] >= model.min_throttle)
        e[weak & np.isfinite(e)] = 0.0  # braking or near idle: no evidence (module docstring)
        e[~(dt > 0.0) | ~(u[1:] >= idle_throttle)] = np.nan
    out[1:] = e
    return out


class LoadConstants(NamedTuple):
    """A :class:`LoadModel`'s constants in the units :func:`load_error` computes in (made once:
    a property per reading would cost more than the arithmetic)."""

    ke: float
    resistance: float
    efficiency: float
    friction: float
    viscous: float
    inertia: float
    k_q: float
    floor_rad_s: float
    min_throttle: float
    period: float

    @classmethod
    def of(cls, m: LoadModel) -> LoadConstants:
        return cls(
            m.ke_v_s,
            m.resistance_ohm,
            m.esc_efficiency,
            m.friction_nm,
            m.viscous_friction_nm_s,
            m.inertia_kg_m2,
            m.k_q,
            m.rpm_floor * RPM_TO_RAD_S,
            m.min_throttle,
            m.telemetry_period_s,
        )


def load_error(
    dt: float,
    rpm_prev: float,
    rpm: float,
    voltage: float,
    current: float,
    throttle: float,
    k: LoadConstants,
    idle_throttle: float,
) -> float:
    """:func:`load_errors` for one reading, ``dt`` after the motor's previous one (plain floats:
    a NumPy call per reading would cost more than the arithmetic)."""
    if not (dt > 0.0 and throttle >= idle_throttle):
        return math.nan
    if k.period > 0.0:  # whole periods (module docstring)
        dt = k.period * max(1, round(dt / k.period))
    ke, r = k.ke, k.resistance
    w = rpm * RPM_TO_RAD_S
    kw = ke * w
    power = voltage * current
    disc = kw * kw + 4.0 * r * k.efficiency * power
    if isnan(disc) or isnan(rpm_prev):
        return math.nan
    if not (power > 0.0 and throttle >= k.min_throttle):
        return 0.0  # braking or near idle: no evidence (module docstring)
    i_m = (math.sqrt(disc if disc > 0.0 else 0.0) - kw) / (2.0 * r)
    w_prev = rpm_prev * RPM_TO_RAD_S
    dw = w - w_prev
    q = ke * i_m + ke * ke * dw / (2.0 * r) - k.friction * math.tanh(w / COULOMB_SMOOTHING_RAD_S)
    q -= k.viscous * w + k.inertia * dw / dt
    lo, k_q = k.floor_rad_s, k.k_q
    return (q - k_q * w * w) / (k_q * (w if w > lo else lo) * (w_prev if w_prev > lo else lo))


def emf_errors(
    rpm: ArrayLike,
    voltage: ArrayLike,
    current: ArrayLike,
    throttle: ArrayLike,
    model: LoadModel,
    *,
    idle_throttle: float,
) -> F64:
    """Per reading, the relative deviation of the motor's back-EMF constant from the
    datasheet's (module docstring, "The back-EMF constant"); 0 where a reading is no evidence,
    NaN below idle throttle or where an input is NaN."""
    w = np.asarray(rpm, np.float64) * RPM_TO_RAD_S
    v = np.asarray(voltage, np.float64)
    i = np.asarray(current, np.float64)
    u = np.asarray(throttle, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        i_m = model.esc_efficiency * i / u
        e = (u * v - model.resistance_ohm * i_m) / (model.ke_v_s * w) - 1.0
        floor = model.rpm_floor * RPM_TO_RAD_S
        weak = ~(v * i > 0.0) | ~(u >= model.min_throttle) | ~(u > 0.0) | ~(w >= floor)
        e[weak & ~np.isnan(w) & ~np.isnan(v) & ~np.isnan(i) & ~np.isnan(u)] = 0.0
        e[~(u >= idle_throttle)] = np.nan
    return np.asarray(e, np.float64)


def emf_error(
    rpm: float,
    voltage: float,
    current: float,
    throttle: float,
    k: LoadConstants,
    idle_throttle: float,
) -> float:
    """:func:`emf_errors` for one reading (plain floats, as :func:`load_error`)."""
    if not throttle >= idle_throttle or isnan(rpm) or isnan(voltage) or isnan(current):
        return math.nan
    w = rpm * RPM_TO_RAD_S
    evidence = voltage * current > 0.0 and throttle >= k.min_throttle and throttle > 0.0
    if not (evidence and w >= k.floor_rad_s):
        return 0.0  # braking, near idle or below the floor: no evidence (module docstring)
    i_m = k.efficiency * current / throttle
    return (throttle * voltage - k.resistance * i_m) / (k.ke * w) - 1.0
