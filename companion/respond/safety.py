"""What a falling multirotor does to a person, and how fast a fault must be found (thesis 5.3).

The low floor of the response stage, the mock vehicle and ``companion safety``: it imports only
the standard library, NumPy and :mod:`companion.errors`, so anything may import it.

Units: SI throughout (kg, m, m^2, s, m/s, J). Heights are heights fallen (positive down), times
are from the fault (the moment the vehicle starts to fall, t0 = 0, v0 = 0 as in the thesis).

The models, from the thesis (docs/safety.md has the derivations and the checks):

- Free fall with quadratic drag (eq. 22): ``dv/dt = g - k v^2 / m`` with
  ``k = c_w rho (A_d + A_p) / 2`` (eq. 23). The thesis integrates it with forward Euler; with
  constant ``k`` it has closed forms, used here (:func:`free_fall_velocity` and friends), and
  :func:`simulate` runs eq. 22 itself when the thesis' own integration is wanted.
- Impact energy ``m v^2 / 2`` (eq. 25) against two thresholds from the thesis' study [13]:
  :data:`SKULL_FRACTURE_J` and :data:`FATAL_J`.
- Parachute (eq. 26): after the command the canopy needs ``deploy_time_s``; it unfolds during
  the last ``unfold_time_s`` of that, its area growing linearly from 0 to ``canopy_area_m2``.
  The thesis' case (command 0.1 s after the fault, 1.5 s deployment of which the last 0.1 s
  unfolds) puts the unfolding at t = 1.5 ... 1.6 s, exactly its eq. 26.
- The detector's delay: a moving average of ``n_inpf`` samples over an error that steps from
  the healthy level ``E_s`` to ``E_t`` crosses the threshold ``E_f`` after ``d_filter`` samples
  (eq. 21); the response time is the sample period times the delay (eq. 18), plus our
  detector's confirmation (:func:`response_time`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from companion.config.airframe import AirframeSafety
from companion.errors import InputError

F64 = NDArray[np.float64]

GRAVITY: Final = 9.81
"""m/s^2, the thesis' value (eq. 22)."""
SKULL_FRACTURE_J: Final = 19.8
"""J: impact energy at which skull fractures begin (thesis section 1, from its reference [13])."""
FATAL_J: Final = 99.0
"""J: impact energy above which fatal injuries can occur (thesis section 1, reference [13])."""
THESIS_RESPONSE_S: Final = 0.1
"""s: the fault-to-command time the thesis assumes for its parachute example (eq. 26)."""

SETTLE_TOLERANCE: Final = 0.05
"""A parachute fall is "converged to a stable falling speed" (thesis 5.3) within 5 % of the
open canopy's terminal velocity. The thesis does not state its criterion; 5 % reproduces all
three of its numbers at once (2.1 s, 13.5 m, and 0.6 s at 20 m: docs/safety.md)."""
_CEIL_TOLERANCE: Final = 1e-9
"""Eq. 21's ceiling of a ratio that is an integer in exact arithmetic (e.g. 10 * 0.5) must not
round up because the float came out 5.000000000000001."""
_UNFOLD_STEPS: Final = 100
"""RK4 steps across the unfolding (the only phase without a closed form): at 0.1 s that is
1 ms per step, agreeing with a 0.5 ms integration of the whole fall to 1e-3 m/s and m (the
tests check it), far below anything the model's own accuracy could notice."""


# --- free fall (eqs. 22-25) -------------------------------------------------------------------


def drag_constant(af: AirframeSafety, parachute_area_m2: float = 0.0) -> float:
    """Eq. 23: ``k = c_w rho (A_d + A_p) / 2`` (kg/m)."""
    return af.drag_coefficient * af.air_density_kg_m3 * (af.frontal_area_m2 + parachute_area_m2) / 2


def terminal_velocity(af: AirframeSafety, parachute: bool = False) -> float:
    """Speed (m/s) at which drag equals weight, ``sqrt(m g / k)``; with the canopy open when
    ``parachute``."""
    k = drag_constant(af, af.canopy_area_m2 if parachute else 0.0)
    return math.sqrt(af.mass_kg * GRAVITY / k)


def impact_energy(af: AirframeSafety, speed: float) -> float:
    """Eq. 25: kinetic energy (J) at ``speed`` (m/s)."""
    return af.mass_kg * speed * speed / 2


def speed_for_energy(af: AirframeSafety, energy_j: float) -> float:
    """The speed (m/s) at which the aircraft carries ``energy_j`` (eq. 25 inverted)."""
    _check_nonneg("energy_j", energy_j)
    return math.sqrt(2 * energy_j / af.mass_kg)


def free_fall_velocity(af: AirframeSafety, t: float) -> float:
    """Speed (m/s) after falling ``t`` seconds from rest: eq. 22's exact solution,
    ``v_t tanh(g t / v_t)``."""
    _check_nonneg("t", t)
    vt = terminal_velocity(af)
    return vt * math.tanh(GRAVITY * t / vt)


def free_fall_height(af: AirframeSafety, t: float) -> float:
    """Height (m) fallen in ``t`` seconds from rest: ``v_t^2 / g * ln cosh(g t / v_t)``."""
    _check_nonneg("t", t)
    vt = terminal_velocity(af)
    x = GRAVITY * t / vt
    # ln cosh x without overflow: x + ln(1 + e^-2x) - ln 2
    return vt * vt / GRAVITY * (x + math.log1p(math.exp(-2 * x)) - math.log(2))


def free_fall_time(af: AirframeSafety, height: float) -> float:
    """Seconds to fall ``height`` metres from rest (inverse of :func:`free_fall_height`)."""
    _check_nonneg("height", height)
    vt = terminal_velocity(af)
    y = GRAVITY * height / (vt * vt)  # = ln cosh x; x = acosh(e^y) = y + ln(1 + sqrt(1-e^-2y))
    return vt / GRAVITY * (y + math.log1p(math.sqrt(-math.expm1(-2 * y))))


def free_fall_impact_speed(af: AirframeSafety, height: float) -> float:
    """Speed (m/s) after falling ``height`` metres from rest: with constant drag v^2 is
    exponential in height, ``v^2 = v_t^2 (1 - exp(-2 g h / v_t^2))``."""
    _check_nonneg("height", height)
    vt = terminal_velocity(af)
    return vt * math.sqrt(-math.expm1(-2 * GRAVITY * height / (vt * vt)))


def free_fall_impact_energy(af: AirframeSafety, height: float) -> float:
    """Impact energy (J) of a free fall (no parachute, e.g. flight termination) from
    ``height``."""
    return impact_energy(af, free_fall_impact_speed(af, height))


def time_to_energy(af: AirframeSafety, energy_j: float) -> float:
    """Seconds of free fall until the aircraft carries ``energy_j``; ``inf`` when even its
    terminal velocity carries less."""
    v = speed_for_energy(af, energy_j)
    vt = terminal_velocity(af)
    if v >= vt:
        return math.inf
    return vt / GRAVITY * math.atanh(v / vt)


def max_termination_height(af: AirframeSafety, energy_j: float = SKULL_FRACTURE_J) -> float:
    """The greatest height (m) from which a free fall (flight termination, no parachute) hits
    with at most ``energy_j``; ``inf`` when the terminal velocity stays below it."""
    v = speed_for_energy(af, energy_j)
    vt = terminal_velocity(af)
    if v >= vt:
        return math.inf
    return -vt * vt / (2 * GRAVITY) * math.log1p(-((v / vt) ** 2))


# --- parachute (eq. 26) -----------------------------------------------------------------------


def parachute_area(af: AirframeSafety, t: float, t_command: float) -> float:
    """Eq. 26: the canopy's area (m^2) at time ``t`` when deployment was commanded at
    ``t_command``: 0 until ``t_command + deploy_time_s - unfold_time_s``, then linear to
    ``canopy_area_m2`` at ``t_command + deploy_time_s``."""
    t_full = t_command + af.deploy_time_s
    t_unfold = t_full - af.unfold_time_s
    if t < t_unfold or not af.has_parachute:
        return 0.0
    if t >= t_full or af.unfold_time_s == 0.0:
        return af.canopy_area_m2
    return af.canopy_area_m2 * (t - t_unfold) / af.unfold_time_s


@dataclass(frozen=True, slots=True)
class Trajectory:
    """A fall sampled in time: t (s), v (m/s down), h (m fallen), area (m^2 of canopy open),
    energy (J)."""

    t: F64
    v: F64
    h: F64
    area: F64
    energy: F64


def simulate(
    af: AirframeSafety,
    t_end: float,
    dt: float = 0.001,
    t_command: float | None = None,
    method: str = "rk4",
) -> Trajectory:
    """Integrate the fall from rest to ``t_end`` with the canopy of eq. 26 commanded at
    ``t_command`` (None: no parachute, a free fall).

    ``method="euler"`` is the thesis' eq. 22 verbatim (``v_{i+1} = v_i + dt (g - k v_i^2 / m)``,
    heights ``h_{i+1} = h_i + dt v_i``); ``"rk4"`` is fourth-order Runge-Kutta, which agrees with
    the closed forms to better than 1e-9 m/s at the default step (the tests check it).
    """
    _check_pos("dt", dt)
    _check_nonneg("t_end", t_end)
    if method not in ("rk4", "euler"):
        raise InputError(f"method must be rk4 or euler, got {method!r}")
    n = round(t_end / dt)
    t = np.arange(n + 1, dtype=np.float64) * dt
    v = np.zeros(n + 1)
    h = np.zeros(n + 1)

    def area(tt: float) -> float:
        return 0.0 if t_command is None else parachute_area(af, tt, t_command)

    def acc(tt: float, vv: float) -> float:
        return GRAVITY - drag_constant(af, area(tt)) * vv * vv / af.mass_kg

    for i in range(n):
        ti, vi = float(t[i]), float(v[i])
        if method == "euler":
            v[i + 1] = vi + dt * acc(ti, vi)
            h[i + 1] = h[i] + dt * vi
            continue
        k1v, k1h = acc(ti, vi), vi
        k2v, k2h = acc(ti + dt / 2, vi + dt / 2 * k1v), vi + dt / 2 * k1v
        k3v, k3h = acc(ti + dt / 2, vi + dt / 2 * k2v), vi + dt / 2 * k2v
        k4v, k4h = acc(ti + dt, vi + dt * k3v), vi + dt * k3v
        v[i + 1] = vi + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        h[i + 1] = h[i] + dt / 6 * (k1h + 2 * k2h + 2 * k3h + k4h)
    areas = np.array([area(float(x)) for x in t])
    return Trajectory(t=t, v=v, h=h, area=areas, energy=af.mass_kg * v * v / 2)


@dataclass(frozen=True, slots=True)
class _Deployment:
    """The fall until the canopy is fully open (semi-analytic), for the height-domain answers."""

    t_unfold: float  # s, unfolding starts
    t_full: float  # s, canopy fully open
    h_grid: F64  # m fallen across the unfolding (RK4), first = free-fall height at t_unfold
    v_grid: F64  # m/s across the unfolding
    vt_open: float  # m/s, terminal velocity under the open canopy


@functools.lru_cache(maxsize=256)
def _deployment(af: AirframeSafety, response_s: float) -> _Deployment:
    # cached: a plot or a budget search asks for the same deployment many times
    _check_nonneg("response_s", response_s)
    if not af.has_parachute:
        raise InputError("the airframe has no parachute (canopy_area_m2 = 0)")
    t_full = response_s + af.deploy_time_s
    t_unfold = t_full - af.unfold_time_s
    h0, v0 = free_fall_height(af, t_unfold), free_fall_velocity(af, t_unfold)
    n = _UNFOLD_STEPS if af.unfold_time_s > 0 else 0
    hs, vs = [h0], [v0]
    if n:
        dt = af.unfold_time_s / n
        m = af.mass_kg

        def acc(tt: float, vv: float) -> float:
            return GRAVITY - drag_constant(af, parachute_area(af, tt, response_s)) * vv * vv / m

        h, v = h0, v0
        for i in range(n):
            ti = t_unfold + i * dt
            k1 = acc(ti, v)
            k2 = acc(ti + dt / 2, v + dt / 2 * k1)
            k3 = acc(ti + dt / 2, v + dt / 2 * k2)
            k4 = acc(ti + dt, v + dt * k3)
            h += dt / 6 * (v + 2 * (v + dt / 2 * k1) + 2 * (v + dt / 2 * k2) + (v + dt * k3))
            v += dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            hs.append(h)
            vs.append(v)
    return _Deployment(
        t_unfold=t_unfold,
        t_full=t_full,
        h_grid=np.array(hs),
        v_grid=np.array(vs),
        vt_open=terminal_velocity(af, parachute=True),
    )


def parachute_impact_speed(af: AirframeSafety, height: float, response_s: float) -> float:
    """Speed (m/s) on reaching the ground after falling ``height`` from rest, the parachute
    commanded ``response_s`` after the fault."""
    _check_nonneg("height", height)
    d = _deployment(af, response_s)
    if height <= d.h_grid[0]:
        return free_fall_impact_speed(af, height)
    if height <= d.h_grid[-1]:
        return float(np.interp(height, d.h_grid, d.v_grid))
    # Open canopy, constant k: d(v^2)/dh = 2 g (1 - v^2 / vt^2), so v^2 relaxes to vt^2
    # exponentially in height (either from above or below).
    vt2 = d.vt_open**2
    v2 = vt2 + (d.v_grid[-1] ** 2 - vt2) * math.exp(-2 * GRAVITY * (height - d.h_grid[-1]) / vt2)
    return math.sqrt(v2)


def parachute_impact_energy(af: AirframeSafety, height: float, response_s: float) -> float:
    """Impact energy (J) from ``height`` with the parachute commanded after ``response_s``."""
    return impact_energy(af, parachute_impact_speed(af, height, response_s))


def _safe_speed(af: AirframeSafety, d: _Deployment, energy_j: float, settle: float) -> float:
    """The speed the fall must stay under from then on: below ``energy_j`` and within
    ``settle`` of the open canopy's terminal velocity (inf-free: the caller checks
    ``vt_open < speed_for_energy``)."""
    if not (math.isfinite(settle) and 0.0 < settle <= 1.0):
        raise InputError(f"settle_tolerance must be in (0, 1], got {settle!r}")
    return min(speed_for_energy(af, energy_j), (1.0 + settle) * d.vt_open)


def _safe_point(
    af: AirframeSafety, response_s: float, energy_j: float, settle: float
) -> tuple[float, float]:
    """(time s, height m) after which the fall stays under :func:`_safe_speed`."""
    d = _deployment(af, response_s)
    if d.vt_open >= speed_for_energy(af, energy_j):
        return math.inf, math.inf
    v_lim = _safe_speed(af, d, energy_j, settle)
    v_full = float(d.v_grid[-1])
    if v_full > v_lim:
        # Open canopy, from above its terminal velocity vt: v = vt coth(g s / vt + c) with
        # c = atanh(vt / v_full), and v^2 - vt^2 decays as exp(-2 g dh / vt^2) in height.
        vt = d.vt_open
        dt = vt / GRAVITY * (math.atanh(vt / v_lim) - math.atanh(vt / v_full))
        dh = vt * vt / (2 * GRAVITY) * math.log((v_full**2 - vt * vt) / (v_lim**2 - vt * vt))
        return d.t_full + dt, float(d.h_grid[-1]) + dh
    # Under the limit once fully open (and the open canopy keeps it there, approaching its
    # terminal velocity monotonically): the last crossing down is in the unfolding, or there
    # is none (the free fall before it only speeds up, so it never got above).
    above = np.nonzero(d.v_grid > v_lim)[0]
    if len(above) == 0:
        return 0.0, 0.0
    i = int(above[-1])
    v1, v2 = float(d.v_grid[i]), float(d.v_grid[i + 1])
    frac = (v1 - v_lim) / (v1 - v2)
    step = af.unfold_time_s / (len(d.v_grid) - 1)
    h1, h2 = float(d.h_grid[i]), float(d.h_grid[i + 1])
    return d.t_unfold + step * (i + frac), h1 + (h2 - h1) * frac


def parachute_min_height(
    af: AirframeSafety,
    response_s: float,
    energy_j: float = SKULL_FRACTURE_J,
    settle_tolerance: float = SETTLE_TOLERANCE,
) -> float:
    """The smallest height (m) from which, and from every greater one, a fall with the
    parachute commanded ``response_s`` after the fault reaches the ground safely: the height
    fallen by the time the canopy has slowed the aircraft below ``energy_j`` *and* to within
    ``settle_tolerance`` of its terminal velocity (the thesis' "before the falling velocity
    converges to a stable falling speed, the UAV has been falling for at least 13.5 meters").

    ``inf`` when even the open canopy's terminal velocity carries more than ``energy_j``; 0
    when the canopy is open before the fall ever gets that fast. Below this height a parachute
    does not help (only :func:`max_termination_height`'s low band is safe).
    """
    return _safe_point(af, response_s, energy_j, settle_tolerance)[1]


def parachute_safe_time(
    af: AirframeSafety,
    response_s: float,
    energy_j: float = SKULL_FRACTURE_J,
    settle_tolerance: float = SETTLE_TOLERANCE,
) -> float:
    """Seconds from the fault until the fall is safe in the sense of
    :func:`parachute_min_height` (the thesis' "terminal velocity below the thresholds ...
    after approximately 2.1 seconds"); ``inf`` if never, 0 if from the start."""
    return _safe_point(af, response_s, energy_j, settle_tolerance)[0]


def response_budget(
    af: AirframeSafety,
    height: float,
    energy_j: float = SKULL_FRACTURE_J,
    settle_tolerance: float = SETTLE_TOLERANCE,
) -> float | None:
    """The longest fault-to-command time (s) for which the parachute still brings the
    aircraft below ``energy_j`` before it has fallen ``height`` (the thesis: 20 m gives 0.6 s).

    None when no response is fast enough (``height`` is below :func:`parachute_min_height` at
    zero response time, or the canopy is too small); ``inf`` when the height is so low that
    even a free fall stays under ``energy_j`` (:func:`max_termination_height`).
    """
    _check_nonneg("height", height)
    if height <= max_termination_height(af, energy_j):
        return math.inf
    if not af.has_parachute or parachute_min_height(af, 0.0, energy_j, settle_tolerance) > height:
        return None
    # parachute_min_height grows with the response time (a later canopy opens faster and
    # lower); bracket, then bisect to 0.1 ms.
    lo, hi = 0.0, 1.0
    while parachute_min_height(af, hi, energy_j, settle_tolerance) <= height:
        lo, hi = hi, hi * 2
        if hi > 1e4:  # pragma: no cover - the free fall reaches terminal velocity long before
            return math.inf
    while hi - lo > 1e-4:
        mid = (lo + hi) / 2
        if parachute_min_height(af, mid, energy_j, settle_tolerance) <= height:
            lo = mid
        else:
            hi = mid
    return lo


# --- the detector's delay (eqs. 21 and 18) ----------------------------------------------------


def d_filter(e_s: float, e_f: float, e_t: float, n_inpf: int) -> int | None:
    """Eq. 21: samples until an ``n_inpf``-sample moving average crosses the threshold ``e_f``
    after the error steps from the healthy level ``e_s`` to ``e_t``:
    ``ceil(n_inpf (e_f - e_s) / (e_t - e_s))``.

    None when ``e_t <= e_f``: the average of a step to ``e_t`` never exceeds the threshold.

    Raises:
        InputError: ``n_inpf < 1``, a non-finite value, or a threshold not above the healthy
            level (the healthy detector would already be alarming).
    """
    for name, value in (("e_s", e_s), ("e_f", e_f), ("e_t", e_t)):
        if not math.isfinite(value):
            raise InputError(f"{name} must be finite, got {value!r}")
    if isinstance(n_inpf, bool) or not isinstance(n_inpf, int) or n_inpf < 1:
        raise InputError(f"n_inpf must be an integer >= 1, got {n_inpf!r}")
    if e_f <= e_s:
        raise InputError(
            f"the threshold e_f ({e_f:g}) must be above the healthy level e_s ({e_s:g})"
        )
    if e_t <= e_f:
        return None
    return max(1, math.ceil(n_inpf * (e_f - e_s) / (e_t - e_s) - _CEIL_TOLERANCE))


def response_time(sample_period_s: float, d: int, confirm_samples: int = 1) -> float:
    """Eq. 18, ``t^r = t^pm d^filter``, with our confirmation: seconds from the fault's first
    sample to the confirmed fault.

    The thesis' detector decides on the sample the average crosses (``confirm_samples = 1``
    gives eq. 18 exactly). Ours confirms when ``confirm_samples`` consecutive samples are
    above the threshold, the first of them the crossing one: ``d + confirm_samples - 1``
    samples in all.
    """
    _check_pos("sample_period_s", sample_period_s)
    if d < 1 or confirm_samples < 1:
        raise InputError(f"d and confirm_samples must be >= 1, got {d} and {confirm_samples}")
    return sample_period_s * (d + confirm_samples - 1)


# --- the answer for one flight height ---------------------------------------------------------


@dataclass(frozen=True, slots=True)
class HeightAssessment:
    """What each response does from one flight height (m, s, m/s, J; ``inf`` = unbounded,
    None = impossible).

    Attributes:
        height_m: height above the people/ground at risk.
        response_s: the fault-to-command time assumed for the parachute outcome.
        energy_limit_j: the threshold judged against.
        termination_speed, termination_energy_j: free fall from ``height_m``.
        termination_safe: the free fall stays at or under ``energy_limit_j``.
        max_termination_height_m: the greatest height at which it would.
        parachute_speed, parachute_energy_j: with the canopy commanded after ``response_s``
            (None without a parachute).
        parachute_safe: that energy is at or under ``energy_limit_j``.
        parachute_min_height_m: the smallest safe height with that response time.
        response_budget_s: the longest fault-to-command time that keeps the parachute safe
            from ``height_m``.
        free_fall_to_limit_s: seconds of free fall until the aircraft carries the limit.
    """

    height_m: float
    response_s: float
    energy_limit_j: float
    termination_speed: float
    termination_energy_j: float
    termination_safe: bool
    max_termination_height_m: float
    parachute_speed: float | None
    parachute_energy_j: float | None
    parachute_safe: bool
    parachute_min_height_m: float | None
    response_budget_s: float | None
    free_fall_to_limit_s: float


def assess_height(
    af: AirframeSafety,
    height: float,
    response_s: float = THESIS_RESPONSE_S,
    energy_j: float = SKULL_FRACTURE_J,
) -> HeightAssessment:
    """Termination and parachute outcomes from ``height`` (the response stage's choice)."""
    _check_nonneg("height", height)
    _check_nonneg("response_s", response_s)
    v_term = free_fall_impact_speed(af, height)
    e_term = impact_energy(af, v_term)
    v_para = parachute_impact_speed(af, height, response_s) if af.has_parachute else None
    e_para = None if v_para is None else impact_energy(af, v_para)
    return HeightAssessment(
        height_m=height,
        response_s=response_s,
        energy_limit_j=energy_j,
        termination_speed=v_term,
        termination_energy_j=e_term,
        termination_safe=e_term <= energy_j,
        max_termination_height_m=max_termination_height(af, energy_j),
        parachute_speed=v_para,
        parachute_energy_j=e_para,
        parachute_safe=e_para is not None and e_para <= energy_j,
        parachute_min_height_m=(
            parachute_min_height(af, response_s, energy_j) if af.has_parachute else None
        ),
        response_budget_s=response_budget(af, height, energy_j),
        free_fall_to_limit_s=time_to_energy(af, energy_j),
    )


def _check_nonneg(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise InputError(f"{name} must be a finite number >= 0, got {value!r}")


def _check_pos(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise InputError(f"{name} must be a finite number > 0, got {value!r}")
