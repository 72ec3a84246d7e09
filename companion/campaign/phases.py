"""The five flight phases of the campaign: what the mixer commands and what the flight
controller reports, from take-off (0-3 s) through the phase (from :data:`PHASE_FROM`) to past
the failure's onset (:data:`~companion.campaign.world.AT`).

The ESC nodes spin their motors on the stand model (``companion.sitl.esc_nodes``): the phase
sets the throttle the motors follow and the state the response stage judges (height, climb,
the commanded climb, in the air or landed), which is what each phase changes for the decisions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav2

from companion.sitl.mock_px4 import MockVehicleState

PHASE_FROM = 6.0
"""Take-off and hover until here (s); the phase's throttle is reached 2 s later."""
IN_AIR_FROM = 1.0
HOVER = 0.45


@dataclass(frozen=True)
class Phase:
    """A flight phase: its throttle level and wave, and its vertical motion.

    Attributes:
        name: as in the tables. what: one line.
        throttle: the level held from PHASE_FROM + 2 s. wave: +- amplitude (a slow sine).
        climb_m_s: commanded = flown vertical speed (m/s, up; the descent's is drawn per seed).
        height_m: the height at PHASE_FROM.
        mode: the flight mode reported.
    """

    name: str
    what: str
    throttle: float
    wave: float
    climb_m_s: float
    height_m: float
    mode: str

    def climb(self, seed: int) -> float:
        """The phase's vertical speed for ``seed``: a commanded descent is 2-6 m/s."""
        if self.name != "descent":
            return self.climb_m_s
        return -(2.0 + 4.0 * ((seed * 0.618034) % 1.0))

    def throttle_at(self, t: float) -> float:
        """The mixer's output for every motor at ``t``."""
        if t < 1.0:
            return 0.08
        if t < 3.0:
            return 0.08 + (t - 1.0) / 2.0 * (HOVER - 0.08)
        if t < PHASE_FROM:
            return HOVER
        level = HOVER + (self.throttle - HOVER) * min(1.0, (t - PHASE_FROM) / 2.0)
        return level + self.wave * math.sin(2 * math.pi * (t - PHASE_FROM) / 5.0)

    def state(self, seed: int) -> Callable[[float], MockVehicleState]:
        """t -> what the flight controller reports (the mock PX4's state source)."""
        climb = self.climb(seed)

        def at(t: float) -> MockVehicleState:
            if t < IN_AIR_FROM:
                return MockVehicleState(armed=True, mode=self.mode)
            if t < PHASE_FROM:
                h = min(self.height_m, 2.0 * (t - IN_AIR_FROM) + 0.5)
                return MockVehicleState(True, mav2.MAV_LANDED_STATE_IN_AIR, h, 0.0, self.mode, 0.0)
            h = self.height_m + climb * (t - PHASE_FROM)
            if h <= 0.0:  # touched down: landed, still armed
                return MockVehicleState(
                    True, mav2.MAV_LANDED_STATE_ON_GROUND, 0.0, 0.0, self.mode, 0.0
                )
            landed = (
                mav2.MAV_LANDED_STATE_LANDING
                if self.name == "landing"
                else mav2.MAV_LANDED_STATE_IN_AIR
            )
            return MockVehicleState(True, landed, h, climb, self.mode, climb)

        return at


PHASES: dict[str, Phase] = {
    p.name: p
    for p in (
        Phase("climb", "climbing at 2 m/s", 0.58, 0.02, 2.0, 10.0, "POSCTL"),
        Phase(
            "cruise", "level flight, a slow +-0.06 throttle wave", 0.50, 0.06, 0.0, 30.0, "MISSION"
        ),
        Phase("descent", "a commanded descent at 2-6 m/s", 0.36, 0.02, math.nan, 60.0, "MISSION"),
        Phase("hover", "holding position", HOVER, 0.03, 0.0, 20.0, "POSCTL"),
        Phase("landing", "the last metres at 0.7 m/s", 0.41, 0.01, -0.7, 6.0, "LAND"),
    )
}
"""Every phase, by name."""
