"""The compiled engine held to the Python oracle (``companion evaluate parity``).

The same inputs (:mod:`companion.analysis.parity_inputs`) go to three fresh detectors: the
oracle (:class:`companion.detect.oracle.OraclePipeline`) one at a time, the engine
(:class:`companion.detect.stream.Pipeline`) one at a time, and the engine's
:meth:`~companion.detect.stream.Pipeline.run` at once. Each gives a :class:`Trace`: per
reading every field of its Assessment, every event in input order, and at the end the motors'
states, reasons, diagnoses, reading periods and counters. The engine computes in the oracle's
float64 order, so the two must agree exactly: floats bit for bit (NaN equals NaN, whatever its
payload; 0.0 is not -0.0), every event field, every final value.

One kind of difference is allowed, and reported apart: a **tie**. Where a statistic lies within
:data:`TIE_REL` (relative) of its threshold (the stall rule's: the rpm of ``stall_rpm``) at one
of the motor's last ``confirm_samples`` readings, the two may decide one reading apart: from
the reading where they first differ, each of that motor's readings of one detector decides
(state, reason, the kinds, motors, signals and reasons of the events it entered) as the
other's reading before it did, until the two agree again, and every float of the assessments
still agrees. Such readings are ties; the diagnosis of a motor with a tie may differ too.
Anything else is a mismatch.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import astuple, dataclass, field, replace
from typing import Final, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.analysis.parity_inputs import Command, Flight, Input, Reading, records
from companion.detect.assessment import Assessment, Event
from companion.detect.calibration import Calibration, CalibrationError, check_motor_count
from companion.detect.diagnosis import Diagnosis
from companion.detect.engine import READING, SAMPLE
from companion.detect.oracle import OraclePipeline
from companion.detect.stream import Pipeline
from companion.kinds import REASONS, STATES
from companion.model.predictor import Predictor
from companion.telemetry import EscReading, MotorSample, Setpoint

TIE_REL: Final = 1e-6
"""How near its threshold (relative) a statistic must be for a one-reading shift to be a tie."""
KEPT: Final = 12
"""Differences described per comparison (the rest are counted)."""
QUAD = ("rpm", "voltage", "current", "temperature")
COLUMNS: Final = (
    "t",
    "throttle",
    "setpoint_age",
    *(f"measured.{q}" for q in QUAD),
    *(f"predicted.{q}" for q in QUAD),
    *(f"free_run.{q}" for q in QUAD),
    "errors.rpm",
    "errors.power",
    "errors.temperature",
)
"""The float columns of a trace before the statistics (one per channel, by its name)."""
RPM_COLUMN: Final = COLUMNS.index("measured.rpm")
INT_COLUMNS: Final = ("motor", "state", "reason", "n_events")
STATE_CODE: dict[str, int] = {s: k for k, s in enumerate(STATES)}
REASON_CODE: dict[str, int] = {r: k for k, r in enumerate(REASONS)}


class Detector(Protocol):
    """What both pipelines offer (the oracle's ``counters`` is an attribute, the engine's a
    property)."""

    def push(
        self, sample: EscReading | MotorSample, *, error_count: int | None = None
    ) -> Assessment: ...
    def push_setpoint(self, sp: Setpoint, *, timeouts: bool = True) -> tuple[Event, ...]: ...
    def tick(self, t: float) -> tuple[Event, ...]: ...
    def states(self) -> list[str]: ...
    def reasons(self) -> list[str]: ...
    def diagnoses(self) -> list[Diagnosis | None]: ...
    def reading_periods(self) -> list[float]: ...


@dataclass(slots=True)
class Trace:
    """What a detector made of a flight's inputs.

    Attributes:
        floats: (readings, :data:`COLUMNS` + channels) each reading's Assessment's floats.
        ints: (readings, 4) its motor, state and reason codes and how many events it entered.
        events: every event, in input order.
        before: per reading, how many events the other inputs just before it entered, then
            how many those after the last did (None: not known, as from ``Pipeline.run``).
        states, reasons, diagnoses, periods, counters: the detector's at the end.
    """

    floats: NDArray[np.float64]
    ints: NDArray[np.int64]
    events: list[Event]
    before: list[int] | None
    states: list[str]
    reasons: list[str]
    diagnoses: list[Diagnosis | None]
    periods: list[float]
    counters: dict[str, int]


def _finish(
    det: Detector | Pipeline,
    floats: NDArray[np.float64],
    ints: NDArray[np.int64],
    events: list[Event],
    before: list[int] | None,
) -> Trace:
    counters = dict(getattr(det, "counters", {}))
    return Trace(
        floats,
        ints,
        events,
        before,
        det.states(),
        det.reasons(),
        det.diagnoses(),
        det.reading_periods(),
        counters,
    )


def feed(det: Detector, inputs: Iterable[Input], n_chan: int) -> Trace:
    """``inputs`` through ``det`` one at a time (``n_chan``: its channels)."""
    rows: list[tuple[float, ...]] = []
    codes: list[tuple[int, int, int, int]] = []
    events: list[Event] = []
    before: list[int] = []
    pending = 0
    push, push_setpoint, tick = det.push, det.push_setpoint, det.tick
    for x in inputs:
        if isinstance(x, Reading):
            a = push(x.sample, error_count=x.error_count)
            rows.append(
                (
                    a.t,
                    a.throttle,
                    a.setpoint_age,
                    *a.measured,
                    *a.predicted,
                    *a.free_run,
                    *a.errors,
                    *a.stats,
                )
            )
            codes.append((a.motor, STATE_CODE[a.state], REASON_CODE[a.reason], len(a.events)))
            events += a.events
            before.append(pending)
            pending = 0
            continue
        if isinstance(x, Command):
            evs = push_setpoint(x.setpoint, timeouts=x.timeouts)
        else:
            evs = tick(x.t)
        events += evs
        pending += len(evs)
    before.append(pending)
    width = len(COLUMNS) + n_chan
    floats = np.array(rows, np.float64).reshape(len(rows), width)
    ints = np.array(codes, np.int64).reshape(len(codes), len(INT_COLUMNS))
    return _finish(det, floats, ints, events, before)


def run(pipeline: Pipeline, inputs: Sequence[Input], chunks: Sequence[int] = ()) -> Trace:
    """``inputs`` through ``pipeline.run`` at once, or cut after each of the ``chunks``'
    lengths into several calls (the rest in a last one)."""
    recs = records(inputs)
    cuts = np.cumsum(np.asarray(chunks, np.int64))
    parts = np.split(recs, cuts[cuts < len(recs)]) if len(chunks) else [recs]
    floats: list[NDArray[np.float64]] = []
    ints: list[NDArray[np.int64]] = []
    events: list[Event] = []
    for part in parts:
        res = pipeline.run(part)
        a = res.assessments
        r = part[(part["kind"] == READING) | (part["kind"] == SAMPLE)]
        floats.append(
            np.column_stack(
                [
                    a["t"],
                    a["throttle"],
                    a["age"],
                    r["rpm"],
                    r["voltage"],
                    r["current"],
                    r["temperature"],
                    a["predicted"],
                    a["free_run"],
                    a["errors"],
                    res.stats,
                ]
            ).astype(np.float64)
        )
        ints.append(np.column_stack([a["motor"], a["state"], a["reason"], a["n_events"]]))
        events += res.events
    f = np.concatenate(floats)  # parts holds one array at least (an empty one for no inputs)
    return _finish(pipeline, f, np.concatenate(ints).astype(np.int64), events, None)


# -- comparing two traces -----------------------------------------------------------------------


def same_float(a: float, b: float) -> bool:
    """Bit for bit, but any NaN equals any NaN."""
    if a != a:  # noqa: PLR0124 (NaN)
        return b != b  # noqa: PLR0124
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


def _same_values(a: object, b: object) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, int | float) and isinstance(b, int | float) and same_float(a, b)
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same_values(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def same_event(a: Event, b: Event) -> bool:
    """Every field equal (floats as :func:`same_float`)."""
    return _same_values(astuple(a), astuple(b))


def same_events(a: Sequence[Event], b: Sequence[Event]) -> bool:
    return len(a) == len(b) and all(same_event(x, y) for x, y in zip(a, b, strict=True))


def same_diagnosis(a: Diagnosis | None, b: Diagnosis | None) -> bool:
    if a is None or b is None:
        return a is b
    return _same_values(astuple(a), astuple(b))


@dataclass(frozen=True, slots=True)
class Difference:
    """One difference: where (``reading`` -1: not a reading's), what and the two values."""

    reading: int
    what: str
    expected: str
    got: str

    def __str__(self) -> str:
        where = f"reading {self.reading}: " if self.reading >= 0 else ""
        return f"{where}{self.what}: {self.expected} against {self.got}"


@dataclass(slots=True)
class Comparison:
    """Two traces compared: readings compared, mismatches and ties (counted; the first
    :data:`KEPT` of each described)."""

    readings: int = 0
    mismatches: int = 0
    ties: int = 0
    mismatch_details: list[Difference] = field(default_factory=list)
    tie_details: list[Difference] = field(default_factory=list)

    def mismatch(self, d: Difference) -> None:
        self.mismatches += 1
        if len(self.mismatch_details) < KEPT:
            self.mismatch_details.append(d)

    def tie(self, d: Difference) -> None:
        self.ties += 1
        if len(self.tie_details) < KEPT:
            self.tie_details.append(d)


@dataclass(frozen=True, slots=True)
class Limits:
    """What a tie is measured against: the thresholds, the stall rule's rpm and the
    confirmation's length."""

    taus: tuple[float, ...]
    stall_rpm: float
    confirm: int

    @classmethod
    def of(cls, calibration: Calibration) -> Limits:
        cfg = calibration.config
        taus = tuple(float(x) for x in calibration.thresholds)
        return cls(taus, float(cfg.stall_rpm), int(cfg.confirm_samples))


def _split(
    events: Sequence[Event], before: Sequence[int], n_events: Sequence[int]
) -> tuple[list[Sequence[Event]], list[Sequence[Event]]]:
    """Each reading's events and each gap's (the other inputs' before each reading, then
    after the last)."""
    readings: list[Sequence[Event]] = []
    gaps: list[Sequence[Event]] = []
    pos = 0
    for b, n in zip(before, n_events, strict=False):
        gaps.append(events[pos : pos + b])
        pos += b
        readings.append(events[pos : pos + n])
        pos += n
    gaps.append(events[pos:])
    return readings, gaps


def event_text(e: Event) -> str:
    """An event in one short line: its kind, motor, time, value and threshold, and the other
    fields that are not empty."""
    text = f"{e.kind}(motor={e.motor}, t={e.t!r}, value={e.value!r}, threshold={e.threshold!r}"
    for name in ("signal", "reason", "motors", "signals", "diagnosis"):
        if getattr(e, name):
            text += f", {name}={getattr(e, name)!r}"
    if e.kind == "fault":
        text += f", thrust_loss_pct={e.thrust_loss_pct!r}"
    return text + ")"


def _events_text(evs: Sequence[Event]) -> str:
    return "[" + "; ".join(event_text(e) for e in evs) + "]"


class _Rows:
    """The reading-by-reading comparison of two traces (:func:`compare`)."""

    def __init__(self, ref: Trace, got: Trace, names: Sequence[str], limits: Limits) -> None:
        self.ref, self.got, self.limits = ref, got, limits
        self.columns = (*COLUMNS, *(f"stats.{n}" for n in names))
        self.n = n = min(len(ref.ints), len(got.ints))
        fa, fb = ref.floats[:n], got.floats[:n]
        self.same_floats = (fa.view(np.uint64) == fb.view(np.uint64)) | (
            np.isnan(fa) & np.isnan(fb)
        )
        motors = ref.ints[:n, 0]
        self.prev = np.full(n, -1, np.int64)  # the motor's reading before (-1: none)
        for m in np.unique(motors):
            idx = np.flatnonzero(motors == m)
            self.prev[idx[1:]] = idx[:-1]
        # Pipeline.run's events are cut as the reference's other inputs entered theirs
        rb = ref.before if ref.before is not None else got.before
        rb = rb if rb is not None else [0] * (len(ref.ints) + 1)
        gb = got.before if got.before is not None else rb
        self.ref_ev, self.ref_gaps = _split(ref.events, rb, ref.ints[:, 3].tolist())
        self.got_ev, self.got_gaps = _split(got.events, gb, got.ints[:, 3].tolist())
        self.taus = np.asarray(limits.taus, np.float64)

    def decision(self, trace: Trace, evs: list[Sequence[Event]], j: int) -> tuple[object, ...]:
        kinds = tuple((e.kind, e.motor, e.signal, e.reason) for e in evs[j])
        return (int(trace.ints[j, 1]), int(trace.ints[j, 2]), kinds)

    def near_threshold(self, j: int) -> bool:
        """A statistic within TIE_REL of its threshold at one of the motor's last
        ``confirm`` readings up to ``j`` (in either trace)."""
        lim = self.limits
        k, seen = j, 0
        while k >= 0 and seen < lim.confirm:
            for f in (self.ref.floats[k], self.got.floats[k]):
                s = f[len(COLUMNS) :]
                with np.errstate(invalid="ignore"):
                    if np.any(np.abs(s - self.taus) <= TIE_REL * np.abs(self.taus)):
                        return True
                if lim.stall_rpm > 0 and abs(f[RPM_COLUMN] - lim.stall_rpm) <= (
                    TIE_REL * lim.stall_rpm
                ):
                    return True
            k, seen = int(self.prev[k]), seen + 1
        return False

    def describe(self, j: int) -> Difference:
        ref, got = self.ref, self.got
        bad = np.flatnonzero(~self.same_floats[j])
        m = int(ref.ints[j, 0])
        where = f"motor {m} t={float(ref.floats[j, 0])!r}"
        if len(bad):
            names = ", ".join(self.columns[c] for c in bad[:4])
            a = ", ".join(repr(float(ref.floats[j, c])) for c in bad[:4])
            b = ", ".join(repr(float(got.floats[j, c])) for c in bad[:4])
            return Difference(j, f"{where} {names}", a, b)
        for c, name in enumerate(INT_COLUMNS[:3]):
            x, y = int(ref.ints[j, c]), int(got.ints[j, c])
            if x != y:
                if name == "state":
                    return Difference(j, f"{where} state", STATES[x], STATES[y])
                if name == "reason":
                    return Difference(j, f"{where} reason", repr(REASONS[x]), repr(REASONS[y]))
                return Difference(j, f"{where} {name}", str(x), str(y))
        a, b = _events_text(self.ref_ev[j]), _events_text(self.got_ev[j])
        return Difference(j, f"{where} events", a, b)

    def compare(self, out: Comparison) -> set[int]:
        """Every reading; the motors with a tie."""
        ref, got, n = self.ref, self.got, self.n
        row_ok = self.same_floats.all(axis=1) & (ref.ints[:n] == got.ints[:n]).all(axis=1)
        for k in np.flatnonzero(row_ok & ((ref.ints[:n, 3] > 0) | (got.ints[:n, 3] > 0))):
            row_ok[k] = same_events(self.ref_ev[k], self.got_ev[k])
        tied_row: dict[int, int] = {}  # motor -> its last reading that was a tie
        tied: set[int] = set()
        for j in (int(k) for k in np.flatnonzero(~row_ok)):
            m, p = int(ref.ints[j, 0]), int(self.prev[j])
            d = self.describe(j)
            floats_ok = bool(self.same_floats[j].all()) and m == int(got.ints[j, 0])
            if floats_ok and p >= 0 and self._shifted(j, p, tied_row.get(m) == p):
                tied_row[m] = j
                tied.add(m)
                out.tie(d)
            else:
                out.mismatch(d)
        return tied

    def _shifted(self, j: int, p: int, open_shift: bool) -> bool:
        """One trace deciding at ``j`` as the other did at ``p``, the motor's reading before
        (a shift already open, or opened here at a statistic near its threshold)."""
        if not open_shift and not self.near_threshold(j):
            return False
        ref, got, rev, gev = self.ref, self.got, self.ref_ev, self.got_ev
        got_lags = self.decision(got, gev, j) == self.decision(ref, rev, p)
        return got_lags or self.decision(ref, rev, j) == self.decision(got, gev, p)


def compare(
    ref: Trace, got: Trace, names: Sequence[str], limits: Limits, out: Comparison | None = None
) -> Comparison:
    """``got`` against ``ref`` (module docstring): every reading, every other input's events,
    and the end. ``names``: the channels' (for the descriptions)."""
    out = out or Comparison()
    out.readings += len(ref.ints)
    if len(ref.ints) != len(got.ints):
        out.mismatch(Difference(-1, "readings assessed", str(len(ref.ints)), str(len(got.ints))))
    if len(ref.events) != len(got.events):
        out.mismatch(Difference(-1, "events", str(len(ref.events)), str(len(got.events))))
    rows = _Rows(ref, got, names, limits)
    tied = rows.compare(out)
    for j, (ga, gb) in enumerate(zip(rows.ref_gaps, rows.got_gaps, strict=False)):
        if not same_events(ga, gb):
            what = f"events of the inputs before reading {j}" if j < rows.n else "events at the end"
            out.mismatch(Difference(-1, what, _events_text(ga), _events_text(gb)))
    for what, x, y in (
        ("states()", ref.states, got.states),
        ("reasons()", ref.reasons, got.reasons),
    ):
        if x != y:
            out.mismatch(Difference(-1, what, repr(x), repr(y)))
    for m, (a, b) in enumerate(zip(ref.diagnoses, got.diagnoses, strict=False)):
        if not same_diagnosis(a, b):
            d = Difference(-1, f"diagnoses()[{m}]", repr(a), repr(b))
            out.tie(d) if m in tied else out.mismatch(d)
    if len(ref.periods) != len(got.periods) or not all(
        same_float(a, b) for a, b in zip(ref.periods, got.periods, strict=False)
    ):
        out.mismatch(Difference(-1, "reading_periods()", repr(ref.periods), repr(got.periods)))
    shared = sorted(set(ref.counters) & set(got.counters))
    if any(ref.counters[k] != got.counters[k] for k in shared):
        ca = {k: ref.counters[k] for k in shared}
        cb = {k: got.counters[k] for k in shared}
        out.mismatch(Difference(-1, "counters", repr(ca), repr(cb)))
    return out


# -- one flight ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FlightResult:
    """One flight through the three detectors: the engine one at a time (``step``) and at
    once (``run``), each against the oracle."""

    name: str
    klass: str
    readings: int
    step: Comparison
    run: Comparison

    @property
    def mismatches(self) -> int:
        return self.step.mismatches + self.run.mismatches

    @property
    def ties(self) -> int:
        return self.step.ties + self.run.ties


def for_motors(calibration: Calibration, n_motors: int) -> Calibration:
    """``calibration`` as a detector of ``n_motors`` takes it: a vehicle's thresholds on the
    test stand's one motor say it is a stand's (the common mode then is not removed). Parity
    needs the two detectors to decide alike, not the right thresholds."""
    try:
        check_motor_count(calibration, n_motors)
    except CalibrationError:
        return replace(calibration, config=replace(calibration.config, n_motors=n_motors))
    return calibration


def traces(
    flight: Flight, predictor: Predictor, calibration: Calibration
) -> tuple[Trace, Trace, Trace]:
    """The flight through a fresh oracle, a fresh Pipeline one input at a time and another's
    ``run`` (:func:`for_motors` its motors): their traces."""
    n, c = flight.n_motors, len(calibration.config.channels)
    calibration = for_motors(calibration, n)
    oracle = feed(OraclePipeline(predictor, calibration, n_motors=n), flight.inputs, c)
    step = feed(Pipeline(predictor, calibration, n_motors=n), flight.inputs, c)
    at_once = run(Pipeline(predictor, calibration, n_motors=n), flight.inputs)
    return oracle, step, at_once


def check_flight(flight: Flight, predictor: Predictor, calibration: Calibration) -> FlightResult:
    """The flight's traces (:func:`traces`), the engine's two against the oracle's."""
    oracle, step, at_once = traces(flight, predictor, calibration)
    names = [ch.name for ch in calibration.config.channels]
    limits = Limits.of(calibration)
    return FlightResult(
        flight.name,
        flight.klass,
        len(oracle.ints),
        compare(oracle, step, names, limits),
        compare(oracle, at_once, names, limits),
    )
