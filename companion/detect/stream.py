"""The synchronous core: ``Pipeline.push(sample) -> Assessment`` (shared/DESIGN.md), decided by
the compiled engine (``cext/cmp_engine.h``).

Every caller that decides reaches the engine through this class: the live session, replay,
``--what-if``, the demo, the campaign. One input at a time (:meth:`Pipeline.push`,
:meth:`Pipeline.push_setpoint`, :meth:`Pipeline.tick`) or a whole flight's inputs at once
(:meth:`Pipeline.run`); both are the same C call, so a flight cut into ticks decides exactly as
the flight at once. The rules, and why each is what it is, are written out in Python in
:mod:`companion.detect.oracle`, which the tests hold the engine to; the records this returns are
:mod:`companion.detect.assessment`'s. No I/O and no clock: time comes with the inputs.

Diagnosis (:mod:`companion.detect.diagnosis`) stays in Python: it runs once per confirmed fault,
on what the engine confirmed it from.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion import _rnn
from companion.detect.assessment import Assessment, Event
from companion.detect.calibration import (
    Calibration,
    calibration_path_for,
    check_motor_count,
    load_calibration,
)
from companion.detect.config import STALL, DetectorConfig
from companion.detect.diagnosis import UNDIAGNOSED, Diagnosis, diagnose
from companion.detect.engine import ASSESSMENT_DTYPE, EVENT_DTYPE, INPUT_DTYPE, engine_config
from companion.errors import InputError
from companion.kinds import CONFLICTING_SOURCES, NODE_CHANGED, REASONS, STATES
from companion.model.default import default_model_path
from companion.model.predictor import Predictor
from companion.telemetry import EscReading, MotorSample, Setpoint

NAN = float("nan")
_STATE_ENTERED = len(STATES)
"""Event kinds below this are a state entered (its code); the others are
``_rnn.ENGINE_EVENTS``'."""
_MEASURED = ("t", "rpm", "voltage", "current", "temperature")
_SOURCE_FLAG: dict[str, int] = {
    "": 0,
    CONFLICTING_SOURCES: _rnn.INF_CONFLICT,
    NODE_CHANGED: _rnn.INF_NODE_CHANGED,
}


@dataclass(frozen=True, slots=True)
class RunResult:
    """What :meth:`Pipeline.run` decided over a flight's inputs.

    Attributes:
        assessments: one ``ASSESSMENT_DTYPE`` record per reading input, in input order (state
            and reason as the codes of :data:`companion.kinds.STATES` and ``REASONS``).
        stats: (readings, channels) the statistic per channel (NaN where none).
        events: the events entered, in order (each reading's ``n_events`` of them are its).
        event_ends: per input, the number of events entered up to and including it (None
            unless asked for: which input entered which event).
        deviations: (readings, channels) the signed deviations the statistics are the
            magnitudes of (None unless asked for; ``cmp_engine_step_ex``).
    """

    assessments: NDArray[np.void]
    stats: NDArray[np.float64]
    events: tuple[Event, ...]
    event_ends: NDArray[np.int64] | None = None
    deviations: NDArray[np.float64] | None = None


class Pipeline:
    """The per-motor detector over a model and its calibration.

    Args:
        predictor: the compiled model.
        calibration: thresholds made for this model (checked by fingerprint).
        n_motors: motors 0..n-1 (default: the calibration config's).

    Raises:
        CalibrationError: the calibration belongs to another model.
    """

    def __init__(
        self, predictor: Predictor, calibration: Calibration, *, n_motors: int | None = None
    ) -> None:
        calibration.check_model(predictor.model)
        check_motor_count(calibration, int(n_motors or calibration.config.n_motors))
        self.predictor = predictor
        self.calibration = calibration
        self.config: DetectorConfig = calibration.config
        self.n_motors = int(n_motors or self.config.n_motors)
        if self.n_motors > _rnn.ENGINE_MAX_MOTORS:
            raise InputError(f"at most {_rnn.ENGINE_MAX_MOTORS} motors, got {self.n_motors}")
        self.envelope = dict(predictor.model.envelope)
        self.sample_period_s = float(predictor.model.sample_period_s)
        self.max_gap_s = 3.0 * self.sample_period_s  # the streams' default gap limit
        self.params, self.channels = engine_config(predictor, calibration, self.n_motors)
        self._engine = predictor.engine(self.params, self.channels)
        self._names = [c.name for c in self.config.channels]
        self._diagnoses: list[Diagnosis | None] = [None] * self.n_motors
        self.rejected = 0
        """Readings refused before any processing (unknown motor index)."""
        self._step_out = np.empty(0, ASSESSMENT_DTYPE)
        self._step_stats = np.empty((0, len(self.channels)))

    @classmethod
    def from_files(
        cls,
        model_path: str | os.PathLike[str] | None = None,
        calibration_path: str | os.PathLike[str] | None = None,
        **kw: int,
    ) -> Pipeline:
        """The shipped model and its calibration by default; a model's calibration is
        ``NAME.calibration.json`` beside it unless given."""
        if model_path is None:
            model_path = default_model_path()
        cal = calibration_path_for(model_path) if calibration_path is None else calibration_path
        return cls(Predictor.from_file(model_path), load_calibration(cal), **kw)

    @property
    def counters(self) -> dict[str, int]:
        """Abstentions of a common-mode channel (too few fresh motors, per motor-sample), clock
        steps re-anchored, set-points older than the newest one (ignored), error-counter
        entries dropped early (a stream far faster than the model's)."""
        return self._engine.counters()

    def states(self) -> list[str]:
        """The current state of every motor."""
        return [STATES[s] for s, _ in self._engine.states()]

    def diagnoses(self) -> list[Diagnosis | None]:
        """Each motor's diagnosis once a fault is confirmed (None before)."""
        return list(self._diagnoses)

    def reasons(self) -> list[str]:
        """Why each motor is ``not_monitoring`` ("" where it is not)."""
        return [REASONS[r] for _, r in self._engine.states()]

    def fault_detail(self, motor: int) -> tuple[str, int, tuple[float, ...]] | None:
        """What a motor's fault was confirmed from: the channel (or ``stall``), the side (+1
        above, -1 below) and per channel the deviation the diagnosis reads; None: no fault."""
        detail = self._engine.fault_detail(motor) if 0 <= motor < self.n_motors else None
        if detail is None:
            return None
        return self._signal(detail[0]), detail[1], detail[2]

    def reading_periods(self) -> list[float]:
        """Each motor's median reading period so far (s; NaN before two readings)."""
        return [self._engine.reading_period(i) for i in range(self.n_motors)]

    # -- one input at a time -----------------------------------------------------------------

    def _check_motor(self, motor: int, what: str) -> None:
        if not 0 <= motor < self.n_motors:
            self.rejected += 1
            raise InputError(f"{what} for motor {motor}; motors are 0..{self.n_motors - 1}")

    def push_setpoint(self, sp: Setpoint, *, timeouts: bool = True) -> tuple[Event, ...]:
        """A throttle command; ESC readings after it are paired with it.

        ``timeouts``: judge the telemetry timeouts at its time (a set-point on the ESCs' own
        bus, RawCommand). False for a set-point on another clock (MAVLink's, stamped on
        arrival): after a stall it can be newer than ESC frames still queued, which are late,
        not silent."""
        self._check_motor(sp.motor, "set-point")
        return self._events(self._engine.setpoint(sp.motor, sp.t, sp.throttle, timeouts))

    def resume(self, t: float) -> None:
        """The stream starts again at ``t`` after a spell its reader dropped (the live intake's
        overload, which calls the engine itself): every motor counts as heard at ``t`` and its
        next reading starts its windows again, as after a gap (``cmp_engine_resume``)."""
        self._engine.resume(t)

    def tick(self, t: float) -> tuple[Event, ...]:
        """Telemetry timeouts at time ``t`` (s): the app calls this with the newest time it
        has seen from any source, so a silent ESC is noticed without a reading of its own."""
        return self._events(self._engine.tick(t))

    def push(
        self, sample: EscReading | MotorSample, *, error_count: int | None = None
    ) -> Assessment:
        """Assess one reading: an EscReading (paired here with the motor's newest set-point)
        or an already paired MotorSample (replay, simulator; ``error_count`` optional).

        Raises:
            InputError: a motor index outside 0..n_motors-1 (counted in ``rejected``).
        """
        motor = sample.motor
        self._check_motor(motor, "reading")
        if isinstance(sample, EscReading):
            paired, throttle, age = False, NAN, NAN
            error_count = sample.error_count
            flags, node = _SOURCE_FLAG.get(sample.source_check, 0), sample.node
        else:
            paired, throttle, age = True, sample.throttle, sample.setpoint_age
            flags, node = 0, -1
        state, reason, u, age, p1, pf, errs, stats, evs = self._engine.reading(
            paired,
            motor,
            sample.t,
            throttle,
            age,
            sample.rpm,
            sample.voltage,
            sample.current,
            sample.temperature,
            error_count,
            flags,
            node,
        )
        events = self._events(evs) if evs else ()
        return Assessment(
            float(sample.t),
            motor,
            STATES[state],
            u,
            (sample.rpm, sample.voltage, sample.current, sample.temperature),
            p1,
            pf,
            errs,
            stats,
            events,
            REASONS[reason],
            age,
        )

    # -- a whole flight ----------------------------------------------------------------------

    def run(
        self, inputs: NDArray[np.void], *, attribute: bool = False, deviations: bool = False
    ) -> RunResult:
        """Every input of ``inputs`` (``INPUT_DTYPE`` records, in order) through the engine at
        once: the same decisions as pushing them one at a time, without Python per input
        (replay, calibration, the evaluations).

        Raises:
            InputError: an input's kind or motor is not one the engine takes (the record is
                named; nothing is taken), or the records are not ``INPUT_DTYPE``.

        ``attribute``: also say which input entered each event (``RunResult.event_ends``);
        ``deviations``: also keep the signed deviations (``RunResult.deviations``).
        """
        n, c = len(inputs), len(self.channels)
        out, stats = np.empty(n, ASSESSMENT_DTYPE), np.empty((n, c))
        ends = np.empty(n, np.int64) if attribute else None
        return self._run(inputs, out, stats, ends, np.empty((n, c)) if deviations else None)

    def step(self, inputs: NDArray[np.void]) -> RunResult:
        """One tick's inputs (the newest readings and set-points of every ESC) through the
        engine: :meth:`run` on buffers kept between calls (the live path's entry; the result's
        arrays are views of them, valid until the next call)."""
        n = len(inputs)
        if len(self._step_out) < n:
            self._step_out = np.empty(n, ASSESSMENT_DTYPE)
            self._step_stats = np.empty((n, len(self.channels)))
        return self._run(inputs, self._step_out, self._step_stats)

    def _run(
        self,
        inputs: NDArray[np.void],
        out: NDArray[np.void],
        stats: NDArray[np.float64],
        ends: NDArray[np.int64] | None = None,
        devs: NDArray[np.float64] | None = None,
    ) -> RunResult:
        if inputs.dtype != INPUT_DTYPE:
            raise InputError(f"run: inputs must be INPUT_DTYPE records, got {inputs.dtype}")
        if not inputs.flags.c_contiguous:
            inputs = np.ascontiguousarray(inputs)
        try:
            n_read, raw = self._engine.run(inputs, out, stats, ends, devs)
        except ValueError as e:
            raise InputError(str(e)) from None
        events = self.event_records(np.frombuffer(raw, EVENT_DTYPE)) if raw else ()
        kept = None if devs is None else devs[:n_read]
        return RunResult(out[:n_read], stats[:n_read], events, ends, kept)

    def assessments(
        self, inputs: NDArray[np.void], result: RunResult, which: list[int] | None = None
    ) -> list[Assessment]:
        """The :class:`Assessment` of each reading input of a :meth:`run` asked to
        ``attribute`` its events (or of the readings ``which``, by their order among the
        readings): what :meth:`push` would have returned for each."""
        ends = result.event_ends
        if ends is None:
            raise InputError("assessments: the run was not asked to attribute its events")
        kinds = inputs["kind"]
        rows = np.flatnonzero((kinds == _rnn.IN_READING) | (kinds == _rnn.IN_SAMPLE))
        a, st, ev = result.assessments, result.stats, result.events
        picked = range(len(rows)) if which is None else which
        cols = [inputs[c][rows[picked]].tolist() for c in _MEASURED]
        out = []
        for j, (k, row) in enumerate(zip(picked, rows[picked].tolist(), strict=True)):
            r = a[k]
            lo = int(ends[row - 1]) if row else 0
            out.append(
                Assessment(
                    cols[0][j],
                    int(r["motor"]),
                    STATES[r["state"]],
                    float(r["throttle"]),
                    (cols[1][j], cols[2][j], cols[3][j], cols[4][j]),
                    tuple(r["predicted"].tolist()),
                    tuple(r["free_run"].tolist()),
                    tuple(r["errors"].tolist()),
                    tuple(st[k].tolist()),
                    ev[lo : int(ends[row])],
                    REASONS[r["reason"]],
                    float(r["age"]),
                )
            )
        return out

    # -- events ------------------------------------------------------------------------------

    @property
    def engine(self) -> _rnn.Engine:
        """The compiled engine itself: the live intake (``companion.service.intake``) decides
        each reading with it in its own thread, under the engine's lock."""
        return self._engine

    def event_records(self, records: NDArray[np.void]) -> tuple[Event, ...]:
        """The :class:`Event` of each ``EVENT_DTYPE`` record the engine entered (in order)."""
        return self._events(
            [
                (
                    float(r["t"]),
                    int(r["motor"]),
                    int(r["kind"]),
                    int(r["signal"]),
                    float(r["value"]),
                    float(r["threshold"]),
                    int(r["reason"]),
                    int(r["motors"]),
                )
                for r in records
            ]
        )

    def _signal(self, code: int) -> str:
        return self._names[code] if code >= 0 else STALL if code == _rnn.SIG_STALL else ""

    def _events(self, raw: list[_rnn.EventTuple]) -> tuple[Event, ...]:
        out = []
        for t, motor, kind, signal, value, threshold, reason, mask in raw:
            if kind >= _STATE_ENTERED:
                name = _rnn.ENGINE_EVENTS[kind]
                if name == "common_cause":
                    motors = tuple(i for i in range(self.n_motors) if mask >> i & 1)
                    signals = tuple(self._fault_signal(i) for i in motors)
                    out.append(Event(t, -1, name, motors=motors, signals=signals))
                else:
                    out.append(Event(t, motor, name, "", value, threshold))
                continue
            state = STATES[kind]
            if state == "fault":
                d = self._diagnose(motor)
                out.append(
                    Event(
                        t,
                        motor,
                        state,
                        self._signal(signal),
                        value,
                        threshold,
                        diagnosis=d.kind,
                        thrust_loss_pct=d.thrust_loss_pct,
                    )
                )
            else:  # a warning's channel, telemetry_lost's silence and timeout, or a reason
                out.append(
                    Event(t, motor, state, self._signal(signal), value, threshold, REASONS[reason])
                )
        return tuple(out)

    def _fault_signal(self, motor: int) -> str:
        detail = self._engine.fault_detail(motor)
        return self._signal(detail[0]) if detail is not None else ""

    def _diagnose(self, motor: int) -> Diagnosis:
        """The motor's diagnosis, made once from what the engine confirmed its fault from."""
        d = self._diagnoses[motor]
        if d is None:
            detail = self._engine.fault_detail(motor)
            if detail is None:  # never: a fault event's motor has its detail
                return UNDIAGNOSED
            signal, side, devs = detail
            taus = self.calibration.thresholds
            d = diagnose(self.config.channels, self._signal(signal), side, devs, taus)
            self._diagnoses[motor] = d
        return d
