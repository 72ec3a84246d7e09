"""Which action a confirmed fault gets: the fixed policies and the graded one (thesis 5.3).

Pure functions over :mod:`companion.respond.safety` (the same models ``companion safety`` reports),
so
the response stage, replay and the docs' numbers agree. docs/response.md explains the grading
with the X500's numbers.

The graded policy, by height above home ``h`` (m):

1. the airframe has a canopy and ``h >= parachute_min_height(response) + parachute_margin_m``:
   ``parachute`` (it opens and slows the fall below 19.8 J before the ground);
2. ``h <= max_termination_height``: ``terminate`` (a free fall from there hits with at most
   19.8 J: cutting the motors is harmless and stops a fly-away);
3. the vehicle is controllable: ``land`` (nothing else is safe in this band, and a vehicle that
   still flies can put itself down);
4. otherwise ``terminate``.

``response`` is the detector's fault-onset-to-command time plus the age of a fall already under
way: a vehicle descending at ``v`` has fallen for at least the free-fall time to reach ``v``
from rest (:func:`fall_age`), so the canopy opens that much later in its fall. That makes the
parachute's height conservative: it is the height the whole fall needs, asked of the height
that is left.

"Controllable" comes from the fault's :class:`Diagnosis` when it says (:func:`from_detector`:
a rotor that still turns can land, a stopped one on a quadrotor cannot), else from the vehicle
state: descending faster than ``common_cause_fall_speed_m_s`` is not controllable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from companion.config.airframe import AirframeSafety
from companion.config.response import ResponseSettings
from companion.detect.diagnosis import UNDIAGNOSED, Diagnosis
from companion.kinds import STILL_FLIES
from companion.respond.safety import (
    GRAVITY,
    SKULL_FRACTURE_J,
    max_termination_height,
    parachute_min_height,
    terminal_velocity,
)

_FALL_AGE_CAP: Final = 0.999
"""A descent at or beyond the free fall's terminal velocity has an unbounded age; cap it at the
time to reach this fraction of it (about 3.8 s for the X500: the parachute is ruled out)."""


def from_detector(kind: str, thrust_loss_pct: float, n_motors: int) -> Diagnosis:
    """The detector's diagnosis as a fault event carries it (its kind and loss of thrust:
    :mod:`companion.detect.diagnosis`), with the response's verdict on whether the vehicle is
    still controllable; :data:`~companion.detect.diagnosis.UNDIAGNOSED` without a kind.

    Controllable: yes for the classes that leave the rotor turning
    (:data:`companion.kinds.STILL_FLIES`); no for a stopped motor on a vehicle of fewer than six
    motors (a quadrotor cannot hold its attitude on three; a hexa- or octocopter can land on the
    rest); otherwise (a lost blade, unknown) the vehicle state decides. A stopped motor must not
    wait for the vehicle to be seen falling: 0.2 s after the stop it has not started to.
    """
    if not kind:
        return UNDIAGNOSED
    controllable: bool | None = None
    if kind in STILL_FLIES:
        controllable = True
    elif kind == "stopped_motor":
        controllable = n_motors >= 6
    return Diagnosis(kind, thrust_loss_pct, controllable=controllable)


@dataclass(frozen=True, slots=True)
class Choice:
    """One decision of the policy.

    Attributes:
        kind: one of :data:`companion.kinds.ACTION_KINDS`.
        reason: one line: the rule and the numbers it used.
    """

    kind: str
    reason: str


def fall_age(af: AirframeSafety, vertical_speed_m_s: float) -> float:
    """Seconds of free fall from rest that reach the vehicle's descent speed (0 when it is not
    descending or the speed is unknown): how old a fall already under way is, at least."""
    if not math.isfinite(vertical_speed_m_s) or vertical_speed_m_s >= 0.0:
        return 0.0
    vt = terminal_velocity(af)
    v = min(-vertical_speed_m_s, _FALL_AGE_CAP * vt)
    return vt / GRAVITY * math.atanh(v / vt)


def grading_heights(af: AirframeSafety, response_s: float, margin_m: float) -> tuple[float, float]:
    """(the greatest height at which termination is harmless, the smallest at which the graded
    policy opens the parachute), m; the second is ``inf`` without a canopy."""
    low = max_termination_height(af, SKULL_FRACTURE_J)
    high = parachute_min_height(af, response_s) + margin_m if af.has_parachute else math.inf
    return low, high


def graded(
    af: AirframeSafety,
    settings: ResponseSettings,
    height_m: float,
    vertical_speed_m_s: float,
    response_time_s: float,
    diagnosis: Diagnosis = UNDIAGNOSED,
) -> Choice:
    """The graded policy's action from ``height_m`` above home (module docstring).

    Args:
        af: the airframe (mass, drag, canopy).
        settings: for ``parachute_margin_m`` and ``common_cause_fall_speed_m_s``.
        height_m: m above home (finite: the caller's interlock refuses an unknown height).
        vertical_speed_m_s: m/s, positive up; NaN unknown.
        response_time_s: the detector's fault onset to command (s).
        diagnosis: the fault's kind and severity where known.
    """
    age = fall_age(af, vertical_speed_m_s)
    response = response_time_s + age
    low, high = grading_heights(af, response, settings.parachute_margin_m)
    at = f"graded at {height_m:.1f} m"
    if height_m >= high:
        return Choice(
            "parachute",
            f"{at}: parachute (safe from {high - settings.parachute_margin_m:.1f} m with "
            f"{response:.2f} s to the command, + {settings.parachute_margin_m:g} m margin)",
        )
    if height_m <= low:
        return Choice("terminate", f"{at}: terminate (a free fall from <= {low:.1f} m is harmless)")
    if diagnosis.controllable is not None:
        controllable, why = diagnosis.controllable, f"diagnosis {diagnosis.kind or 'given'}"
    elif math.isfinite(vertical_speed_m_s):
        controllable = vertical_speed_m_s >= -settings.common_cause_fall_speed_m_s
        why = f"vertical speed {vertical_speed_m_s:+.1f} m/s"
    else:
        controllable, why = True, "vertical speed unknown"
    no_chute = f"below the parachute's {high:.1f} m" if af.has_parachute else "no parachute"
    if controllable:
        return Choice("land", f"{at}: land (controllable, {why}; {no_chute})")
    return Choice("terminate", f"{at}: terminate (falling, {why}; {no_chute})")


def choose(
    af: AirframeSafety,
    settings: ResponseSettings,
    height_m: float,
    vertical_speed_m_s: float,
    response_time_s: float,
    diagnosis: Diagnosis = UNDIAGNOSED,
) -> Choice | None:
    """The policy's action (None for ``advisory``). The fixed policies do what they say; a
    parachute below its minimum height says so in the reason (the operator chose it)."""
    policy = settings.policy
    if policy == "advisory":
        return None
    if policy == "graded":
        return graded(af, settings, height_m, vertical_speed_m_s, response_time_s, diagnosis)
    reason = f"policy {policy}"
    if policy == "parachute" and math.isfinite(height_m):
        need = parachute_min_height(af, response_time_s + fall_age(af, vertical_speed_m_s))
        if height_m < need:
            reason += f" (at {height_m:.1f} m, below its safe {need:.1f} m)"
    return Choice(policy, reason)
