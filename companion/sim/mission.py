"""Missions of the simulated vehicle: take-off, legs (climbs, descents, forward flight, turns,
hovers), landing and disarm, with the flight's weather and sensor noise.

Both flight models fly them: the open-loop profile generator (:mod:`companion.sim.flight`)
and the closed-loop vehicle (:mod:`companion.sim.closed_loop`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

LegKind = Literal["hover", "climb", "descend", "forward", "turn"]
Phase = Literal["ground", "takeoff", "mission", "land", "landed", "disarmed"]
PHASES: tuple[Phase, ...] = ("ground", "takeoff", "mission", "land", "landed", "disarmed")
LEG_KINDS: tuple[LegKind, ...] = ("hover", "climb", "descend", "forward", "turn")


@dataclass(frozen=True)
class Weather:
    """Wind, turbulence and gusts of one flight.

    Attributes:
        wind_m_s: mean wind speed at flight altitude (m/s).
        wind_from_rad: direction the mean wind blows towards (rad, 0 = north).
        w20_m_s: wind at 20 ft, which sets the Dryden turbulence intensity (m/s);
            MIL-F-8785C: sigma_w = 0.1 W20 (light 7.7, moderate 15 m/s). 0 = no turbulence.
        reference_altitude_m: altitude for the Dryden scale lengths (m).
        gusts: discrete 1-cosine gusts, each (start s, duration s, north, east, up m/s peak).
    """

    wind_m_s: float = 0.0
    wind_from_rad: float = 0.0
    w20_m_s: float = 0.0
    reference_altitude_m: float = 10.0
    gusts: tuple[tuple[float, float, float, float, float], ...] = ()


@dataclass(frozen=True)
class Noise:
    """Sensor noise seen by the controller.

    Attributes:
        gyro_rad_s: white gyro noise before the gyro low-pass (rad/s rms, at the loop rate).
            Real X500s: 0.02-0.05 with vibration; PX4 SITL's gyro model about 0.003.
        velocity_m_s: estimated-velocity error (m/s rms), low-passed at 2 Hz like an EKF.
    """

    gyro_rad_s: float = 0.03
    velocity_m_s: float = 0.03


@dataclass(frozen=True)
class Leg:
    """One manoeuvre of a mission, flown after the previous one for ``duration_s``.

    Attributes:
        kind: what it is, for labels and tests.
        duration_s: s.
        altitude_m: target altitude above the take-off point (m).
        vertical_speed_m_s: the largest vertical speed towards ``altitude_m`` (m/s, > 0).
        forward_speed_m_s: horizontal speed along the heading (m/s; 0 holds position).
        yaw_rate_rad_s: heading change rate (rad/s, positive clockwise from above).
    """

    kind: LegKind
    duration_s: float
    altitude_m: float
    vertical_speed_m_s: float = 1.0
    forward_speed_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0


@dataclass(frozen=True)
class Mission:
    """A flight: on the ground, take-off, legs, landing, disarm.

    Attributes:
        name: short identifier.
        ground_s: disarmed on the ground before the take-off ramp (s).
        takeoff_altitude_m: take-off target altitude (m): MIS_TAKEOFF_ALT (2.5 m default).
        takeoff_speed_m_s: MPC_TKO_SPEED (1.5 m/s default).
        takeoff_ramp_s: MPC_TKO_RAMP_T (3 s default): the take-off's vertical velocity
            set-point starts at the landed one (``-land_speed_m_s``, as PX4 logs it) and rises
            at ``takeoff_speed_m_s / takeoff_ramp_s`` (0.5 m/s^2, the slope the shared SITL
            log's ``trajectory_setpoint`` shows).
        spoolup_per_s: the collective's largest rise per second on the ground before lift-off
            (1/s): PX4 ramps thrust from zero at take-off; 0.25/s is the rise of the shared
            SITL log's throttle from idle.
        takeoff_acceptance_m: the take-off ends this close below its altitude (m).
        takeoff_hold_s: time from the take-off's end to the first leg (s).
        legs: the manoeuvres.
        land_speed_m_s: MPC_LAND_SPEED (0.7 m/s default).
        maybe_landed_s: from touchdown to the land detector's "maybe landed", when PX4 drops
            the collective to its minimum (s): LNDMC_TRIG_TIME (1 s default).
        disarm_delay_s: from "maybe landed" to the motors stopping (s): COM_DISARM_LAND
            (2 s default).
        weather: wind, turbulence and gusts.
        noise: sensor noise.
        trims: draw a centre-of-gravity offset and a yaw trim for the flight.
    """

    name: str
    ground_s: float = 1.0
    takeoff_altitude_m: float = 2.5
    takeoff_speed_m_s: float = 1.5
    takeoff_ramp_s: float = 3.0
    spoolup_per_s: float = 0.25
    takeoff_acceptance_m: float = 0.1
    takeoff_hold_s: float = 1.0
    legs: tuple[Leg, ...] = ()
    land_speed_m_s: float = 0.7
    maybe_landed_s: float = 1.0
    disarm_delay_s: float = 2.0
    weather: Weather = field(default_factory=Weather)
    noise: Noise = field(default_factory=Noise)
    trims: bool = True

    def describe(self) -> dict[str, Any]:
        """A plain-data description, for profile metadata."""
        out = asdict(self)
        out["legs"] = [asdict(leg) for leg in self.legs]
        return out


def sitl_like_mission() -> Mission:
    """The shared PX4 SITL log's flight (``sample_px4_events.ulg``): take off, climb to about
    2 m, land at once, disarm.

    Each value is read from the log where it shows: the climb peaks 2.16 m above the take-off
    point (``vehicle_global_position``); the land command follows the climb's end at once
    (``vehicle_command`` 176 at 22.1 s, 2.12 m); the descent is at 0.7 m/s
    (``trajectory_setpoint``: MPC_LAND_SPEED); the throttle drops to its minimum (0.12,
    MPC_THR_MIN) 1.5 s after touchdown and the motors stop 0.7 s later (``actuator_motors``).
    Take-off speed and ramp are PX4's defaults (the log's set-point slope, 0.5 m/s^2, is
    their ratio). SITL (Gazebo without a wind world) has no wind or turbulence, a small gyro
    noise and no centre-of-gravity offset.
    """
    return Mission(
        name="sitl_like",
        ground_s=2.0,
        takeoff_altitude_m=2.2,
        takeoff_speed_m_s=1.5,
        takeoff_ramp_s=3.0,
        spoolup_per_s=0.25,
        takeoff_acceptance_m=0.1,
        takeoff_hold_s=0.0,
        legs=(),
        land_speed_m_s=0.7,
        maybe_landed_s=1.5,
        disarm_delay_s=0.7,
        weather=Weather(),
        noise=Noise(gyro_rad_s=0.003, velocity_m_s=0.01),
        trims=False,
    )


def random_mission(seed: int = 0, duration_s: float = 120.0) -> Mission:
    """A seeded, dynamic mission that fills ``duration_s``: take-off to 3-8 m, then legs drawn
    at random, then landing.

    Leg kinds and their ranges (documented choices, inside PX4's default limits): hover 3-10 s;
    climb by 2-10 m at 1-3 m/s (MPC_Z_VEL_MAX_UP 3 m/s), half of them while moving forward at
    2-5 m/s; descent by 2-10 m at 0.5-1.5 m/s (MPC_Z_VEL_MAX_DN 1.5 m/s); forward flight at
    2-8 m/s (MPC_XY_CRUISE 5 m/s, MPC_XY_VEL_MAX 12 m/s) for 5-15 s; turns at 2-5 m/s with a
    yaw rate of 15-45 deg/s for 4-10 s. Altitude stays within 3-30 m. Weather: a wind at 20 ft
    (W20) of 1-6 m/s (calm to a moderate breeze, the conditions small multicopters fly in),
    which is also the mean wind, from a random direction; one 1-cosine gust per 20 s on
    average, 1-3 m/s horizontally and up to 1 m/s vertically, lasting 1-4 s.

    Args:
        seed: the random generator's seed.
        duration_s: the whole flight, from the ground to disarmed (s).
    """
    rng = np.random.default_rng(seed)
    takeoff_alt = float(rng.uniform(3.0, 8.0))
    ground_s = 1.0
    land_speed = 0.7
    takeoff_budget = 3.0 + takeoff_alt / 1.5 + 2.0
    legs: list[Leg] = []
    altitude = takeoff_alt
    t = ground_s + takeoff_budget
    # The landing starts where the legs end; keep time for the descent from the highest
    # altitude a leg may leave, the touchdown and the disarm.
    while True:
        kind: LegKind = LEG_KINDS[int(rng.choice(5, p=[0.2, 0.15, 0.15, 0.3, 0.2]))]
        forward, yaw_rate, vspeed = 0.0, 0.0, 1.0
        if kind == "hover":
            duration = float(rng.uniform(3.0, 10.0))
        elif kind == "climb":
            if altitude > 28.0:
                continue
            target = min(altitude + float(rng.uniform(2.0, 10.0)), 30.0)
            vspeed = float(rng.uniform(1.0, 3.0))
            forward = float(rng.uniform(2.0, 5.0)) if rng.random() < 0.5 else 0.0
            duration = (target - altitude) / vspeed + 3.0
            altitude = target
        elif kind == "descend":
            if altitude < 5.0:
                continue
            target = max(altitude - float(rng.uniform(2.0, 10.0)), 3.0)
            vspeed = float(rng.uniform(0.5, 1.5))
            duration = (altitude - target) / vspeed + 3.0
            altitude = target
        elif kind == "forward":
            forward = float(rng.uniform(2.0, 8.0))
            duration = float(rng.uniform(5.0, 15.0))
        else:
            forward = float(rng.uniform(2.0, 5.0))
            yaw_rate = math.radians(float(rng.uniform(15.0, 45.0))) * float(rng.choice([-1, 1]))
            duration = float(rng.uniform(4.0, 10.0))
        land_time = altitude / land_speed + 5.0
        if t + duration + land_time > duration_s:
            break
        legs.append(Leg(kind, duration, altitude, vspeed, forward, yaw_rate))
        t += duration
    w20 = float(rng.uniform(1.0, 6.0))
    n_gusts = int(rng.poisson(duration_s / 20.0))
    gusts = []
    for _ in range(n_gusts):
        direction = float(rng.uniform(0.0, 2 * math.pi))
        amplitude = float(rng.uniform(1.0, 3.0))
        gusts.append(
            (
                float(rng.uniform(0.0, duration_s)),
                float(rng.uniform(1.0, 4.0)),
                amplitude * math.cos(direction),
                amplitude * math.sin(direction),
                float(rng.uniform(-1.0, 1.0)),
            )
        )
    return Mission(
        name="random",
        ground_s=ground_s,
        takeoff_altitude_m=takeoff_alt,
        takeoff_hold_s=1.0,
        legs=tuple(legs),
        land_speed_m_s=land_speed,
        weather=Weather(
            wind_m_s=w20,
            wind_from_rad=float(rng.uniform(0.0, 2 * math.pi)),
            w20_m_s=w20,
            reference_altitude_m=10.0,
            gusts=tuple(gusts),
        ),
        noise=Noise(),
        trims=True,
    )


__all__ = [
    "LEG_KINDS",
    "PHASES",
    "Leg",
    "LegKind",
    "Mission",
    "Noise",
    "Phase",
    "Weather",
    "random_mission",
    "sitl_like_mission",
]
