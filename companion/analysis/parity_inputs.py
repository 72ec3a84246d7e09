"""The inputs of the engine's parity check (:mod:`companion.analysis.parity`): whole flights as
lists of inputs that both detectors take, the Python oracle and the compiled engine, one at a
time or (:func:`records`) as one array for ``Pipeline.run``.

Where the flights come from:
- the detection benchmark's scenarios (:mod:`companion.analysis.detection`): its healthy
  evaluation suite (vehicle seeds from 0, stand seeds from 3,000,000) and its fault suite in
  both of its seed ranges (:data:`SEED_RANGES`: the evaluation's own and the held-apart one),
  the first few runs of each condition, kind and onset, closed loop as the benchmark flies them.
  Each is fed in two forms: paired samples with the ESC's error counter (``sample``: what a
  recording replays) and ESC readings each after its set-point, with the service's ticks
  (``live``: what the service pushes). Simulated in batches of their own, so their noise is not
  the benchmark's run for run; the scenarios are;
- the demo's flights (``companion demo``'s scenario: the mock X500, its DroneCAN ESC nodes and
  flight controller on a virtual bus, in virtual time), read through the real DroneCAN decoder
  into the service's synchronous core, whose calls into the detector are recorded: the very
  inputs the service's input log would hold. Nothing leaves the process (no network).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any, Final, Literal

import numpy as np
from numpy.typing import NDArray

from companion.analysis.detection import FAULT_CONDITIONS, Plan
from companion.analysis.scenarios import KINDS, MotorRun, Scenario, batches, simulate_batch
from companion.config.airframe import shipped_params_path
from companion.config.params import load_settings
from companion.core.session import Session
from companion.detect.assessment import Assessment, Event
from companion.detect.engine import (
    BAD_COUNT,
    CONFLICT,
    HAS_ERROR_COUNT,
    INPUT_DTYPE,
    NODE_CHANGED_FLAG,
    READING,
    SAMPLE,
    SETPOINT,
    SETPOINT_ELSEWHERE,
    TICK,
)
from companion.detect.stream import Pipeline
from companion.io.dronecan.can_bus import TelemetryDecoder
from companion.kinds import CONFLICTING_SOURCES, NODE_CHANGED
from companion.sim.vehicle_params import X500, VehicleParams
from companion.sitl.esc_nodes import VirtualClock
from companion.sitl.mock_vehicle import FC_NODE_ID, MockVehicle, VehicleBus, demo_mission
from companion.telemetry import EscReading, MotorSample, Setpoint

SEED_RANGES: Final = (4_000_000, 8_000_000)
"""The benchmark's two first fault seeds: the evaluation's own (``Plan.fault_seed0``) and the
held-apart one (``--fault-seed0 8000000``, docs/evaluation.md)."""
BENCHMARK_CLASSES: Final = ("healthy", *FAULT_CONDITIONS)
"""The benchmark's scenario classes: healthy runs and each fault condition."""
DEMO_FAULTS: Final = ("none", "prop_loss", "D2", "motor_stop")
"""The demo flights flown: healthy, and a fault on motor 1 at 20 s of each of these."""
Form = Literal["sample", "live"]
FORMS: Final[tuple[Form, ...]] = ("sample", "live")
TICK_S: Final = 0.05
"""The service's tick period (``live`` form): the timeouts judged at the newest input."""
INT64 = (-(2**63), 2**63 - 1)
INT32 = (-(2**31), 2**31 - 1)


@dataclass(frozen=True, slots=True)
class Reading:
    """An ESC reading (paired by the detector with its motor's newest set-point) or a sample
    already paired; ``error_count`` is a sample's (an EscReading carries its own)."""

    sample: EscReading | MotorSample
    error_count: int | None = None


@dataclass(frozen=True, slots=True)
class Command:
    """A set-point; ``timeouts``: on the ESCs' clock (RawCommand), so the telemetry timeouts are
    judged at its time (False: another clock's, MAVLink's)."""

    setpoint: Setpoint
    timeouts: bool = True


@dataclass(frozen=True, slots=True)
class Tick:
    """The telemetry timeouts judged at ``t``."""

    t: float


Input = Reading | Command | Tick


def stamp(x: Input) -> float:
    """The input's own time."""
    if isinstance(x, Reading):
        return x.sample.t
    return x.setpoint.t if isinstance(x, Command) else x.t


@dataclass(frozen=True, slots=True)
class Flight:
    """One flight's inputs, in order, and what the report files it under.

    Attributes:
        name: the scenario's name and the form (``flight-closed_D2_t35.1_soc0.7_s4000001/live``).
        klass: the report's class (``healthy``, a fault condition, ``demo``, ``live``).
        n_motors: the motors the detectors are made for.
        inputs: what they are fed.
    """

    name: str
    klass: str
    n_motors: int
    inputs: tuple[Input, ...]


# -- the inputs as the engine's records ---------------------------------------------------------

_SOURCE_FLAG: dict[str, int] = {CONFLICTING_SOURCES: CONFLICT, NODE_CHANGED: NODE_CHANGED_FLAG}


def _fits(x: int, bounds: tuple[int, int]) -> bool:
    return bounds[0] <= x <= bounds[1]


def records(inputs: Sequence[Input]) -> NDArray[np.void]:
    """``inputs`` as ``INPUT_DTYPE`` records for ``Pipeline.run``, as ``Pipeline.push``,
    ``push_setpoint`` and ``tick`` hand them to the engine: a source check by its flag (an
    unknown one: none), an error counter beyond int64 by its flag (no counter: the reading is
    invalid, as the oracle has it), a node beyond int32 as -1."""
    rows: list[tuple[Any, ...]] = []
    for x in inputs:
        # t, throttle, age, rpm, voltage, current, temperature, error_count, kind, motor, flags,
        # node (the dtype's field order)
        if isinstance(x, Tick):
            rows.append((x.t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, TICK, 0, 0, -1))
        elif isinstance(x, Command):
            sp = x.setpoint
            kind = SETPOINT if x.timeouts else SETPOINT_ELSEWHERE
            rows.append((sp.t, sp.throttle, 0.0, 0.0, 0.0, 0.0, 0.0, 0, kind, sp.motor, 0, -1))
        else:
            s = x.sample
            ec: int | None
            if isinstance(s, EscReading):
                kind, u, age, ec = READING, 0.0, 0.0, s.error_count
                flags, node = _SOURCE_FLAG.get(s.source_check, 0), s.node
            else:
                kind, u, age, ec = SAMPLE, s.throttle, s.setpoint_age, x.error_count
                flags, node = 0, -1
            if ec is not None and _fits(ec, INT64):
                flags |= HAS_ERROR_COUNT
            else:
                flags |= BAD_COUNT if ec is not None else 0
                ec = 0
            node = node if _fits(node, INT32) else -1
            measured = (s.rpm, s.voltage, s.current, s.temperature)
            rows.append((s.t, u, age, *measured, ec, kind, s.motor, flags, node))
    return np.array(rows, INPUT_DTYPE)


# -- the benchmark's scenarios ------------------------------------------------------------------


def _shortened(s: Scenario, duration_s: float | None) -> Scenario:
    """``s`` ``duration_s`` long, its onset at the same share of the run (None: as it is)."""
    if duration_s is None or duration_s == s.duration_s:
        return s
    onset = None if s.onset_s is None else s.onset_s * duration_s / s.duration_s
    return replace(s, duration_s=duration_s, onset_s=onset)


def benchmark_scenarios(
    seeds: int,
    classes: Sequence[str] = BENCHMARK_CLASSES,
    *,
    duration_s: float | None = None,
) -> list[Scenario]:
    """The benchmark's first ``seeds`` runs per cell of each class in ``classes``: healthy
    runs of each kind from its healthy evaluation suite, and for each of
    :data:`SEED_RANGES` the fault suite's runs per condition, kind and onset (the benchmark's
    plan: 20 seeds per cell, closed loop; more when ``seeds`` asks for more). ``duration_s``
    shortens every run (a mid-run onset at the same share of it)."""
    out: list[Scenario] = []
    if "healthy" in classes:
        per_kind: dict[str, list[Scenario]] = {}
        for s in Plan().healthy_eval_suite():
            per_kind.setdefault(s.kind, []).append(s)
        for kind in KINDS:
            out += per_kind.get(kind, [])[:seeds]
    for seed0 in SEED_RANGES:
        plan = Plan(fault_seeds=max(Plan().fault_seeds, seeds), fault_seed0=seed0)
        taken: dict[tuple[str, str, bool], int] = {}
        for s in plan.fault_eval_suite():
            cell = (s.condition, s.kind, s.onset_s is not None)
            if s.condition in classes and taken.get(cell, 0) < seeds:
                taken[cell] = taken.get(cell, 0) + 1
                out.append(s)
    return [_shortened(s, duration_s) for s in out]


def scenario_batches(scenarios: Sequence[Scenario], max_vehicles: int = 16) -> list[list[Scenario]]:
    """``scenarios`` in the groups one simulation takes (:func:`scenarios.batches`)."""
    return list(batches(scenarios, max_vehicles))


def scenario_flights(
    batch: Sequence[Scenario],
    *,
    forms: Sequence[Form] = FORMS,
    params: VehicleParams = X500,
) -> Iterator[Flight]:
    """One simulation of ``batch`` (scenarios of one group, seeded by the first, as the
    benchmark's workers do) and each scenario's flight in each of ``forms``."""
    runs = simulate_batch(batch, params, seed=batch[0].seed)
    by_name: dict[str, list[MotorRun]] = {}
    for r in runs:
        by_name.setdefault(r.scenario.name, []).append(r)
    for s in batch:
        mine = by_name[s.name]
        for form in forms:
            klass = s.condition
            yield Flight(f"{s.name}/{form}", klass, s.n_motors, tuple(run_inputs(mine, form)))


def run_inputs(runs: Sequence[MotorRun], form: Form = "sample") -> list[Input]:
    """One vehicle's motors' readings in time order (ties by motor), as inputs: ``sample``,
    each a MotorSample (set-point age 0, the simulator's) with its error counter; ``live``,
    each an EscReading after a set-point of the same time on the ESCs' clock, and a tick at
    the newest time every :data:`TICK_S`."""
    t = np.concatenate([r.arrays.t for r in runs])
    motor = np.concatenate([np.full(len(r.arrays.t), r.motor) for r in runs])
    u = np.concatenate([r.arrays.throttle for r in runs])
    x = np.concatenate([r.arrays.measured for r in runs])
    ec = np.concatenate(
        [
            r.arrays.error_count
            if r.arrays.error_count is not None
            else np.zeros(len(r.arrays.t), np.int64)
            for r in runs
        ]
    )
    order = np.lexsort((motor, t))
    out: list[Input] = []
    next_tick = -np.inf
    for tk, m, uk, (rpm, v, a, temp), e in zip(
        t[order].tolist(),
        motor[order].tolist(),
        u[order].tolist(),
        x[order].tolist(),
        ec[order].tolist(),
        strict=True,
    ):
        if form == "sample":
            out.append(Reading(MotorSample(tk, m, uk, rpm, v, a, temp, 0.0), e))
            continue
        out.append(Command(Setpoint(tk, m, uk)))
        out.append(Reading(EscReading(tk, m, rpm, v, a, temp, e, 0)))
        if tk >= next_tick:
            out.append(Tick(tk))
            next_tick = tk + TICK_S
    return out


# -- the demo's flights -------------------------------------------------------------------------


class _Recording(Pipeline):
    """A Pipeline that keeps every input it is given, in order (the demo's recorder)."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.inputs: list[Input] = []

    def push(
        self, sample: EscReading | MotorSample, *, error_count: int | None = None
    ) -> Assessment:
        self.inputs.append(Reading(sample, error_count))
        return super().push(sample, error_count=error_count)

    def push_setpoint(self, sp: Setpoint, *, timeouts: bool = True) -> tuple[Event, ...]:
        self.inputs.append(Command(sp, timeouts))
        return super().push_setpoint(sp, timeouts=timeouts)

    def tick(self, t: float) -> tuple[Event, ...]:
        self.inputs.append(Tick(t))
        return super().tick(t)


def demo_flight(
    fault: str = "prop_loss",
    *,
    motor: int = 1,
    at_s: float = 20.0,
    seed: int = 0,
    end_s: float = 32.0,
    altitude_m: float = 30.0,
) -> Flight:
    """The demo's scenario (``companion demo --fault FAULT --motor MOTOR --at AT_S``) flown
    in virtual time to ``end_s``, as :func:`companion.demo.virtual.fly_virtual` flies it but
    without a response (the flight goes on with the fault): every frame of the virtual bus
    through the DroneCAN decoder into the service's core (:class:`companion.core.session.
    Session`, throttle from esc.RawCommand, ticked every :data:`TICK_S`), and what the core
    gave the detector is the flight's inputs."""
    settings = load_settings(shipped_params_path(), environ={"STATE_DIRECTORY": "/nonexistent"})
    n = settings.vehicle.n_motors
    conditions: list[str] = ["T"] * n
    onset: list[float | None] = [None] * n
    faulty = fault not in ("none", "T")
    if faulty:
        conditions[motor], onset[motor] = fault, at_s
    pipeline = _Recording.from_files(n_motors=n)
    assert isinstance(pipeline, _Recording)
    vehicle = MockVehicle(
        demo_mission(altitude_m),
        conditions,
        onset_s=onset,
        airframe=settings.safety,
        duration_s=end_s + 20.0,
        seed=seed,
    )
    clock = VirtualClock()
    bus = VehicleBus(vehicle, clock, seed=seed, preserve_timestamps=True)
    core = Session(pipeline, None, source="raw_command", logger=None)
    decoder = TelemetryDecoder(
        esc_to_motor=dict(enumerate(settings.can.esc_to_motor)),
        n_motors=n,
        command_node=FC_NODE_ID,
    )

    def on_frame(msg: Any) -> None:
        out = decoder.feed(msg, msg.timestamp)
        if isinstance(out, list):
            for sp in out:
                core.setpoint(sp, "raw_command")
        elif out is not None:
            core.reading(out)

    def tick() -> None:
        now = clock.now()
        core.tick(now)
        clock.call_at(now + TICK_S, tick)

    clock.attach(bus.bus(), on_frame)
    clock.call_at(bus.t0, tick)
    try:
        clock.run_until(bus.t0 + end_s)
    finally:
        bus.close()
    what = f"{fault}_m{motor}_t{at_s:g}" if faulty else "healthy"
    return Flight(f"demo_{what}_s{seed}", "demo", n, tuple(pipeline.inputs))


def demo_flights(seeds: int, faults: Sequence[str] = DEMO_FAULTS) -> Iterator[Flight]:
    """:func:`demo_flight` of each of ``faults`` for seeds 0..seeds-1."""
    for seed in range(seeds):
        for fault in faults:
            yield demo_flight(fault, seed=seed)
