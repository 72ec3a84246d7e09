"""Can this machine hold the demo's ``--speed``? Measured, not assumed.

The simulated aircraft runs on timers in the demo's own process, beside the service: its
flight controller's command of control period ``k`` is due at ``t0 + k * 10 ms`` of the
demo's clock (:class:`~companion.sitl.mock_vehicle.VehicleBus` records how late each one ran:
:attr:`~companion.sitl.mock_vehicle.VehicleBus.lags`). On a machine too slow for the speed
asked, that lag grows without bound (the simulator computes less vehicle time per second
than the clock advances); a pause of the whole process (a garbage collection, another job
taking the CPU for a moment) makes it jump and come back.

Each run probes the stretch :data:`PROBE_FROM_S` .. :data:`PROBE_TO_S` of vehicle time (the
motors spinning up and the climb, the service deciding on every reading: the work of the rest
of the flight), and :func:`decide` holds the result against :data:`LAG_BOUND_S`:

- held: the run goes on;
- not held: the run is discarded and flown again from the start at the speed the machine was
  measured to hold, times :data:`MARGIN` (saying what was asked, what was measured, what is
  used instead); after :data:`MAX_ATTEMPTS` probes none of which held, the demo refuses.

There is no fixed speed limit: a fast idle machine holds more than a loaded one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

PROBE_FROM_S: Final = 2.0
"""Vehicle time the probe starts at (s): after the service's start-up burst and the take-off
(1.5 s), so the motors spin and the detector decides on every reading, as in the rest of the
flight (on the ground it does less, and the probe would overrate the machine)."""
PROBE_TO_S: Final = 4.0
"""Vehicle time the probe ends at (s): 2 s of flight, 200 control periods."""
SETTLE_S: Final = 0.5
"""The probe's last stretch (vehicle s) whose smallest lag is the sustained one: a pause of
the process (a garbage collection: 30-120 ms measured here) has recovered within it, a
machine too slow for the speed has not."""
LAG_BOUND_S: Final = 0.05
"""The most the simulator may run behind its clock (s) and the run still count. Every
second it runs behind is added to the onset-to-command delay the demo reports (the frames
that show the fault leave that much late), and the target is the same flight's virtual-time
delay within 0.1 s (issue 29): the simulator takes at most half of that, the service's own
path the rest. It is also half the detector's telemetry timeout (0.1 s): a simulator further
behind starves the service's silence rule on a loop that keeps time."""
MARGIN: Final = 0.8
"""A lowered speed is this fraction of the speed measured: the probe measured the simulator
and the service flat out, with no room for the fault, the command, the fall and another
job's burst; 20 % room."""
MAX_ATTEMPTS: Final = 3
"""Probes before the demo refuses (the machine's load may change between them)."""


@dataclass(frozen=True, slots=True)
class LagProbe:
    """What the probe measured at one speed.

    Attributes:
        speed: the speed flown (simulated s per wall s).
        vehicle_s: vehicle time the probe covered (s).
        clock_s: the demo's clock time that took (s on the scaled clock; wall s x speed).
        lag_s: the simulator's sustained lag at the probe's end (s): the smallest over its
            last :data:`SETTLE_S`.
        lag_max_s: the largest lag in the probe (s).
    """

    speed: float
    vehicle_s: float
    clock_s: float
    lag_s: float
    lag_max_s: float

    @property
    def held_speed(self) -> float:
        """The speed the simulator kept up (simulated s per wall s): ``speed`` when it kept
        pace, less when its lag grew over the probe."""
        if not self.clock_s > 0.0:
            return 0.0
        return self.speed * min(1.0, self.vehicle_s / self.clock_s)

    def to_json(self) -> dict[str, float]:
        return {
            "speed": self.speed,
            "vehicle_s": round(self.vehicle_s, 4),
            "clock_s": round(self.clock_s, 4),
            "lag_s": round(self.lag_s, 4),
            "lag_max_s": round(self.lag_max_s, 4),
            "held_speed": round(self.held_speed, 3),
        }


@dataclass(frozen=True, slots=True)
class SpeedDecision:
    """:func:`decide`'s answer.

    Attributes:
        held: the speed was held: the run goes on.
        speed: the speed to fly (the same when held; None: refused).
        message: for the user (what was asked, measured, used); "" when held.
    """

    held: bool
    speed: float | None
    message: str


def measure(lags: Sequence[tuple[float, float]], speed: float) -> LagProbe | None:
    """The probe over ``lags`` ((vehicle time s, lag s) of each control period, in order),
    or None while they do not reach :data:`PROBE_TO_S` (or the simulator recorded nothing
    from :data:`PROBE_FROM_S` on)."""
    window = [(t, lag) for t, lag in lags if t >= PROBE_FROM_S]
    if not window or window[-1][0] < PROBE_TO_S:
        return None
    window = [(t, lag) for t, lag in window if t <= PROBE_TO_S + 1e-9] or window[:1]
    (t_a, lag_a), (t_b, lag_b) = window[0], window[-1]
    vehicle_s = t_b - t_a
    settled = [lag for t, lag in window if t >= t_b - SETTLE_S]
    return LagProbe(
        speed=speed,
        vehicle_s=vehicle_s,
        clock_s=vehicle_s + lag_b - lag_a,
        lag_s=max(0.0, min(settled)),
        lag_max_s=max(0.0, *(lag for _, lag in window)),
    )


def decide(
    asked: float,
    probe: LagProbe,
    *,
    attempt: int = 1,
    bound_s: float = LAG_BOUND_S,
    margin: float = MARGIN,
    max_attempts: int = MAX_ATTEMPTS,
) -> SpeedDecision:
    """Hold, lower or refuse ``probe.speed`` (module docstring). ``asked`` is the user's
    ``--speed`` (for the message), ``attempt`` the probe's number (1-based)."""
    if probe.lag_s <= bound_s:
        return SpeedDecision(True, probe.speed, "")
    what = (
        f"--speed {asked:g}: at {probe.speed:g}x the simulated aircraft fell "
        f"{probe.lag_s:.2f} s behind the clock in {probe.vehicle_s:.1f} s of flight (it may "
        f"be {bound_s:g} s behind, or the delays the demo reports would be the simulator's); "
        f"this machine held {probe.held_speed:.2f}x"
    )
    lower = _round_down(min(probe.held_speed, probe.speed) * margin)
    if attempt >= max_attempts or not lower > 0.0:
        return SpeedDecision(
            False,
            None,
            f"{what}. Refused after {attempt} measurement{'s' if attempt > 1 else ''}: the "
            "demo would show this machine's load, not the detector; try again when it is "
            "less busy, or a lower --speed",
        )
    return SpeedDecision(
        False,
        lower,
        f"{what}. Flying at {lower:g}x instead ({margin:.0%} of what it held), from the start",
    )


def _round_down(x: float) -> float:
    """``x`` rounded down to two significant digits (a speed a person reads)."""
    if not math.isfinite(x) or x <= 0.0:
        return 0.0
    scale = 10.0 ** (math.floor(math.log10(x)) - 1)
    return round(math.floor(x / scale + 1e-9) * scale, 12)


def summary(asked: float, used: float, checks: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The timeline's ``speed`` entry: asked, used, the bound, every probe and its verdict."""
    return {
        "asked": asked,
        "used": used,
        "lag_bound_s": LAG_BOUND_S,
        "checks": list(checks),
        "lowered": used != asked,
    }


__all__ = [
    "LAG_BOUND_S",
    "MARGIN",
    "MAX_ATTEMPTS",
    "PROBE_FROM_S",
    "PROBE_TO_S",
    "LagProbe",
    "SpeedDecision",
    "decide",
    "measure",
    "summary",
]
