"""Telemetry silence in virtual time: the scenarios of issue 27's finding 1 and the real
emergency they must not hide, deterministic and seeded, for tests/test_silence.py, the
fault-injection campaign and the counts in docs/response.md ("One ESC silent while the
others report").

Each scenario is one :class:`~companion.sitl.virtual_aircraft.SimAircraft` flight (the shipped
model and calibration, the real TelemetryDecoder, Session and response stage, policy
``parachute`` on the X500 v1) that runs healthy to :data:`AT`, then:

- ``gap``: one ESC (motor 1) is not heard for 150 ms on the bus (frames lost), healthy;
- ``stall``: the service stops for ``stall_s`` (0.2 s: SIGSTOP, a GC pause), healthy; the late
  tick runs before the queued frames are read;
- ``all_silent``: every ESC stops reporting (a dead bus, the ESCs' supply), the aircraft flies on;
- ``silent_death``: motor 2's ESC dies silently (its node stops) and the aircraft falls: from
  0.2 s after, it accelerates downwards at 0.8 g from its commanded speed (to 25 m/s).

The aircraft flies at 40 m, commanded ``-descent`` m/s (0: hover) and descending at that speed
(until a fall), with its command in the vehicle state unless ``command_known`` is False.
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from companion.config.airframe import X500_V1
from companion.config.response import ResponseSettings
from companion.core.assemble import build_stage
from companion.core.session import Session
from companion.detect.assessment import Event
from companion.detect.stream import Pipeline
from companion.sitl.virtual_aircraft import SimAircraft
from companion.telemetry import VehicleState

AT = 12.0
"""The failure's onset (s): after take-off, the spool-up grace and the warm-up."""
KINDS = ("gap", "stall", "all_silent", "silent_death")
HEALTHY = ("gap", "stall", "all_silent")
"""The scenarios in which nothing is wrong with a motor: any action is a false action."""


@dataclass
class Outcome:
    """What one run did: its actions (kind, trigger, motors, time after :data:`AT`), the
    events by kind, the motors that confirmed a fault and the session's blind-spell state."""

    actions: list[tuple[str, str, tuple[int, ...], float]] = field(default_factory=list)
    events: Counter[str] = field(default_factory=Counter)
    faults: set[int] = field(default_factory=set)
    judgements: list[str] = field(default_factory=list)
    stalls: int = 0
    bus_silences: int = 0


class _Events:
    """An Observer that keeps the events and the judgements."""

    def __init__(self, out: Outcome) -> None:
        self.out = out

    def assessment(self, a: object) -> None:
        pass

    def event(self, e: Event) -> None:
        self.out.events[e.kind] += 1
        if e.kind == "fault":
            self.out.faults.add(e.motor)

    def decision(self, item: object) -> None:
        describe = getattr(item, "describe", None)
        if describe is not None:
            self.out.judgements.append(describe())


def vehicle(
    kind: str, descent: float, *, command_known: bool = True
) -> Callable[[float], VehicleState]:
    """The flight controller's state: armed from 0, in air from 1 s at 40 m, descending at
    ``descent`` as commanded; in ``silent_death`` falling from 0.2 s after :data:`AT`."""
    cmd = -descent

    def state(t: float) -> VehicleState:
        vz = cmd
        if kind == "silent_death" and t > AT + 0.2:
            vz = max(-25.0, cmd - 0.8 * 9.81 * (t - AT - 0.2))
        in_air = t >= 1.0
        h = 40.0 if in_air else 0.0
        if not command_known:
            return VehicleState(t, True, in_air, h, vz, "AUTO_MISSION", "home")
        return VehicleState(
            t, True, in_air, h, vz, "AUTO_MISSION", "home", commanded_vertical_speed_m_s=cmd
        )

    return state


def run(
    pipeline_factory: Callable[[], Pipeline],
    kind: str,
    *,
    seed: int = 7,
    descent: float = 4.0,
    stall_s: float = 0.2,
    command_known: bool = True,
    t_end: float = AT + 3.0,
    reader: str = "python",
    **response: object,
) -> Outcome:
    """One scenario (module docstring) at ``seed``; ``response``: ``[response]`` settings
    over ``policy = "parachute"``; ``reader``: the CAN path (``python`` or ``c``, the live
    service's C intake: :class:`~companion.sitl.virtual_aircraft.SimAircraft`)."""
    if kind not in KINDS:
        raise ValueError(f"scenario must be one of {', '.join(KINDS)}: {kind!r}")
    out = Outcome()
    pipeline = pipeline_factory()
    settings = ResponseSettings(**{"policy": "parachute", **response})  # type: ignore[arg-type]
    stage = build_stage(settings, X500_V1, pipeline.n_motors)
    core = Session(
        pipeline, stage, source="raw_command", auto_wait_s=1.0, observer=_Events(out), logger=None
    )
    sim = SimAircraft(
        core,
        vehicle=vehicle(kind, descent, command_known=command_known),
        seed=seed,
        reader=reader,
    )
    try:
        if kind == "gap":
            sim.gap(1, AT, 0.15)
        elif kind == "stall":
            sim.stall(AT, stall_s)
        sim.run(AT)
        if kind == "all_silent":
            for node in sim.nodes:
                node.stop()
        elif kind == "silent_death":
            sim.nodes[2].stop()
        r = sim.run(t_end)
    finally:
        sim.close()
    for a, when in zip(r.actions, r.action_times, strict=True):
        out.actions.append((a.kind, a.trigger, a.motors, when - AT))
    out.stalls = getattr(core.stats, "service_stalls", 0)  # getattr: the legacy count
    out.bus_silences = getattr(core.stats, "bus_silences", 0)
    return out


def first_action_delay(out: Outcome) -> float:
    """Seconds from the onset to the first action (NaN: none)."""
    return out.actions[0][3] if out.actions else math.nan


# -- the counts of docs/response.md ------------------------------------------------------------

SEEDS: tuple[int, ...] = (1, 2, 3, 4, 5)
MATRIX: tuple[tuple[str, float, float, tuple[int, ...]], ...] = (
    # (scenario, commanded descent m/s, stall s, seeds)
    ("gap", 2.0, 0.0, SEEDS),
    ("gap", 4.0, 0.0, SEEDS),
    ("gap", 6.0, 0.0, SEEDS),
    ("stall", 4.0, 0.2, SEEDS),
    ("stall", 6.0, 0.5, SEEDS),
    ("all_silent", 4.0, 0.0, SEEDS),
    ("silent_death", 0.0, 0.0, SEEDS),
    ("silent_death", 4.0, 0.0, SEEDS),
    ("silent_death", 6.0, 0.0, SEEDS),
)
"""The scenarios counted: healthy (a false action is one too many) and the emergency."""


def counts(*, legacy: bool = False, **response: object) -> list[str]:
    """One table row per scenario of :data:`MATRIX`: runs, actions, delays. ``legacy``: the
    tree under test predates the commanded speed and the loop lag (the old rule, counted for
    the record): the command is left out of the state and the lag out of the tick."""
    rows = []
    factory = Pipeline.from_files
    if legacy:
        plain = Session.tick

        def tick(self: Session, t: float, loop_lag: float = 0.0) -> object:
            return plain(self, t)

        Session.tick = tick  # type: ignore[method-assign,assignment]
    for kind, descent, stall, seeds in MATRIX:
        acted, delays = 0, []
        for seed in seeds:
            out = run(
                factory, kind, seed=seed, descent=descent, stall_s=stall or 0.2,
                command_known=not legacy, **response,  # type: ignore[arg-type]
            )  # fmt: skip
            print(kind, descent, stall, seed, out.actions, file=sys.stderr, flush=True)
            if out.actions:
                acted += 1
                delays.append(first_action_delay(out))
        what = "false actions" if kind in HEALTHY else "acted"
        delay = f"{min(delays):.2f}-{max(delays):.2f} s" if delays else "-"
        label = f"{kind} ({descent:g} m/s" + (f", {stall:g} s)" if stall else ")")
        rows.append(f"| {label} | {len(seeds)} | {what}: {acted} | {delay} |")
    return rows


if __name__ == "__main__":  # python tests/silence_scenarios.py [--legacy] [--off]
    legacy = "--legacy" in sys.argv
    extra: dict[str, object] = {"silent_motor_fall": False} if "--off" in sys.argv else {}
    for row in counts(legacy=legacy, **extra):
        print(row, flush=True)
