"""The replay engine: a log's records through the live :class:`~companion.detect.stream.Pipeline`
(and, where given, the response stage) on the log's own clock, as fast as the machine allows.

Nothing here decides anything: the records go, in the log's order (:attr:`FlightLog.order`),
through the service's own loop (:class:`~companion.core.session.Session`: the same Pipeline,
the same response stage, asked in the same order on the same ticks), so a replay of the
service's input log reproduces the live run sample for sample. The engine only counts, and
turns what the Pipeline said into a verdict per motor that never claims more than the log
allows (:func:`verdict_of`):

- ``no_telemetry``: the log holds no ESC reading of the motor;
- ``fault``: the Pipeline confirmed a fault;
- ``rate_too_low``: the readings come further apart than the model's gap limit (3 sample
  periods; PX4 logs ``esc_status`` at a few Hz by default): nothing can be judged, either way;
- ``not_judged``: readings at a usable rate, but the motor never spun above idle, or never
  reached a deciding state (set-points missing, readings invalid, out of the envelope);
- ``healthy``: judged (the share of spinning samples in a deciding state is reported) and no
  fault.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.core.session import Session
from companion.detect.assessment import Assessment, Event
from companion.detect.config import DetectorConfig
from companion.detect.engine import HAS_ERROR_COUNT, INPUT_DTYPE, READING, SETPOINT_ELSEWHERE
from companion.detect.engine import SAMPLE as SAMPLE_IN
from companion.detect.engine import SETPOINT as SETPOINT_IN
from companion.detect.rules import command_lost, spinning
from companion.detect.stream import Pipeline, RunResult
from companion.io.logs.detect import (
    ESC,
    SAMPLE,
    SETPOINT,
    TICK,
    VEHICLE,
    EscTable,
    FlightLog,
    SampleTable,
    SetpointTable,
)
from companion.kinds import DECIDING_STATES, STATES
from companion.respond.stage import Action, Judgement, ResponseStage

SIGNALS: Final = ("rpm", "power", "temperature")
STAGE_TICK_S: Final = 0.1
"""The session's tick on the log's clock where the log records no ticks and a response stage
is asked (the service ticks a few times a second)."""
_CHUNK: Final = 65_536
_STATE_NAMES: Final = np.array(STATES)


@dataclass(frozen=True)
class StageOutput:
    """An action or a judgement of the response stage: time (s), what (the action's kind or
    the judgement's trigger), whether it is an action, and its sentence."""

    t: float
    kind: str
    action: bool
    text: str


@dataclass(frozen=True)
class MotorResult:
    """One motor's replay summary (the JSON report's ``motors`` entries).

    Attributes:
        samples: ESC readings of this motor. rate_hz: their median rate.
        errors: per signal (rpm, power, temperature), max/mean/std of the per-sample one-step
            errors where defined (the thesis' Table 7 layout); NaN where none is.
        verdict: one of :data:`companion.kinds.VERDICTS`. why: a sentence on what could and
            could not be judged. first_fault_t: s, or None. fault_signal: the channel that
            confirmed it.
        monitored_fraction: spinning samples in a deciding state (NaN if it never spun).
        judged_s: s of readings in a deciding state. states: samples per state.
    """

    motor: int
    samples: int
    rate_hz: float
    errors: dict[str, dict[str, float]]
    verdict: str
    why: str
    first_fault_t: float | None
    fault_signal: str
    monitored_fraction: float
    judged_s: float
    states: dict[str, int]


@dataclass
class Series:
    """Per motor, what the plots and ``--csv`` need, one row per assessment (arrays)."""

    t: NDArray[np.float64]
    throttle: NDArray[np.float64]
    measured: NDArray[np.float64]
    predicted: NDArray[np.float64]
    errors: NDArray[np.float64]
    stats: NDArray[np.float64]
    state: NDArray[np.str_]


@dataclass
class ReplayResult:
    """What a replay found (the report renders it).

    Attributes:
        log: the log replayed. motors: per motor. events: every Pipeline event, in order.
        stage: the response stage's actions and judgements (empty without a stage).
        wall_s: s the replay took. motor_samples: readings pushed.
        ignored: readings and set-points of motors beyond the Pipeline's, or with no time.
        series: per motor, when asked for (plots, CSV).
        thresholds: the channels' names and thresholds (for the plots).
    """

    log: FlightLog
    motors: list[MotorResult]
    events: list[Event]
    stage: list[StageOutput]
    wall_s: float
    motor_samples: int
    ignored: int
    series: dict[int, Series] | None = None
    thresholds: list[tuple[str, float]] = field(default_factory=list)

    @property
    def action(self) -> StageOutput | None:
        """The first action the response stage would have taken (None: none)."""
        return next((s for s in self.stage if s.action), None)


def replay(
    log: FlightLog,
    pipeline: Pipeline,
    *,
    stage: ResponseStage | None = None,
    keep_series: bool = False,
    on_assessment: Callable[[Assessment], None] | None = None,
) -> ReplayResult:
    """Feed ``log`` to ``pipeline`` (fresh: one replay per Pipeline) and summarise.

    The records go through a :class:`~companion.core.session.Session` as the live service's
    would: readings (or a CSV recording's paired samples), set-points, vehicle states and the
    log's ticks, in the log's order. A log that records no ticks, replayed with a response
    stage, is ticked every :data:`STAGE_TICK_S` of its clock (at the first record past each
    multiple), as the service's periodic task ticks it.

    Args:
        stage: the response stage, asked what it would have done (None: the detector only).
        keep_series: keep the per-motor series for plots and the CSV of predictions.
        on_assessment: called with every assessment (tests compare them with a live run).
    """
    n_motors = pipeline.n_motors
    kinds, rows = log.order
    kinds, rows = np.asarray(kinds), np.asarray(rows)
    source = log_source(log)
    inputs, pos, t_rec = _engine_inputs(log, kinds, rows, source)
    vehicle = log.vehicle
    ticks = log.ticks.tolist()
    acc = _Accumulator(n_motors, keep_series, on_assessment, pipeline)
    session = Session(pipeline, stage, source=source, logger=None, observer=acc)
    t0 = time.perf_counter()
    asked = stage is not None
    motor = np.zeros(len(kinds), np.int64)  # each record's motor (0 where it has none)
    motor[pos[1:] > pos[:-1]] = inputs["motor"]
    cuts = _cuts(kinds, motor, t_rec, n_motors, synthesise=asked and not ticks, vehicles=asked)

    def block(lo: int, hi: int) -> None:
        a, b = int(pos[lo]), int(pos[hi])
        if b > a:
            session.block(inputs[a:b], source)

    lo = 0
    for k, tick_after in cuts:
        kind = int(kinds[k])
        if kind == TICK or (asked and kind == VEHICLE):
            block(lo, k)
            if kind == TICK:
                session.tick(ticks[rows[k]])
            else:
                session.vehicle(vehicle[rows[k]])
            lo = k + 1
        if tick_after:  # the periodic tick a stage is asked at (after record k)
            block(lo, k + 1)
            session.tick(float(t_rec[k]))
            lo = k + 1
    block(lo, len(kinds))
    if not asked:  # the vehicle states only the stage judges by: the session keeps the newest
        for r in rows[kinds == VEHICLE].tolist():
            session.vehicle(vehicle[r])
    stats = session.stats
    wall = time.perf_counter() - t0
    cfg = pipeline.config
    motors = [acc.result(m, pipeline.max_gap_s, cfg, _rates(log, m)) for m in range(n_motors)]
    signal: dict[int, str] = {}
    for e in acc.events:
        if e.kind == "fault":
            signal.setdefault(e.motor, e.signal)
    motors = [replace(m, fault_signal=signal.get(m.motor, "")) for m in motors]
    return ReplayResult(
        log=log,
        motors=motors,
        events=acc.events,
        stage=acc.stage,
        wall_s=wall,
        motor_samples=acc.total,
        ignored=stats.rejected,
        series=acc.series() if keep_series else None,
        thresholds=[
            (c.name, float(tau))
            for c, tau in zip(cfg.channels, pipeline.calibration.thresholds, strict=True)
        ],
    )


def _engine_inputs(
    log: FlightLog, kinds: NDArray[np.integer[Any]], rows: NDArray[np.int64], source: str
) -> tuple[NDArray[np.void], NDArray[np.int64], NDArray[np.float64]]:
    """The log's readings, samples and set-points as engine inputs, in the log's order; for
    every record of the order how many of them come before it (a block of records ``lo:hi``
    is the inputs ``pos[lo]:pos[hi]``); and every record's time."""
    tables = ((ESC, log.esc), (SETPOINT, log.setpoints), (SAMPLE, log.samples))
    taken = np.zeros(len(kinds), bool)
    for kind, table in tables:
        if table is not None:
            taken |= kinds == kind
    pos = np.zeros(len(kinds) + 1, np.int64)
    np.cumsum(taken, out=pos[1:])
    out = np.zeros(int(pos[-1]), INPUT_DTYPE)
    out["node"] = -1
    t_rec = np.full(len(kinds), math.nan)
    sp_kind = SETPOINT_IN if source == "raw_command" else SETPOINT_ELSEWHERE
    measured = ("rpm", "voltage", "current", "temperature")
    for kind, table in tables:
        if table is None:
            continue
        at = np.flatnonzero(kinds == kind)
        r, k = rows[at], pos[at]
        t = table.t[r]
        out["t"][k], out["motor"][k], t_rec[at] = t, table.motor[r], t
        out["kind"][k] = {ESC: READING, SETPOINT: sp_kind, SAMPLE: SAMPLE_IN}[kind]
        if isinstance(table, SetpointTable | SampleTable):
            out["throttle"][k] = table.throttle[r]
        if isinstance(table, EscTable | SampleTable):
            for name in measured:
                out[name][k] = getattr(table, name)[r]
            out["error_count"][k], out["flags"][k] = table.error_count[r], HAS_ERROR_COUNT
        if isinstance(table, SampleTable):
            out["age"][k] = table.setpoint_age[r]
    at = np.flatnonzero(kinds == TICK)
    t_rec[at] = log.ticks[rows[at]]
    at = np.flatnonzero(kinds == VEHICLE)
    if len(at):
        t_rec[at] = [log.vehicle[r].t for r in rows[at].tolist()]
    return out, pos, t_rec


def _cuts(
    kinds: NDArray[np.integer[Any]],
    motor: NDArray[np.int64],
    t_rec: NDArray[np.float64],
    n_motors: int,
    *,
    synthesise: bool,
    vehicles: bool,
) -> list[tuple[int, bool]]:
    """Where the replay leaves the engine's blocks: every tick of the log, every vehicle state
    (``vehicles``: a stage judges by them; without one nothing reads them between records),
    and (``synthesise``: a stage asked of a log without ticks) the records after which the
    periodic tick runs, at the first record past each multiple of :data:`STAGE_TICK_S` that
    was not refused (a motor beyond the model's), as the service's periodic task ticks."""
    special = (kinds == TICK) | ((kinds == VEHICLE) if vehicles else False)
    if not synthesise:
        return [(int(k), False) for k in np.flatnonzero(special)]
    refused = (~special & ((motor < 0) | (motor >= n_motors))).tolist()
    known = np.isin(kinds, (ESC, SETPOINT, SAMPLE, VEHICLE, TICK)).tolist()
    out = []
    next_tick = -math.inf
    for k, (t, is_special) in enumerate(zip(t_rec.tolist(), special.tolist(), strict=True)):
        if not known[k]:
            continue
        after = t >= next_tick and not refused[k]
        if after:
            next_tick = (t // STAGE_TICK_S + 1) * STAGE_TICK_S
        if is_special or after:
            out.append((k, after))
    return out


def log_source(log: FlightLog) -> str:
    """The throttle source a log's set-points reach the session as (every one is taken: a log
    holds the set-points of one source): PX4's actuator outputs in a ULog or a tlog
    (``mavlink``), the recorded run's commands in an input log (``raw_command``, which the
    session takes as the live service takes RawCommand; the name is all that differs)."""
    return "mavlink" if log.format in ("ulog", "tlog") else "raw_command"


def _columns(table: Any, names: tuple[str, ...]) -> list[list[Any]]:
    if table is None:
        return [[] for _ in names]
    return [getattr(table, n).tolist() for n in names]


def _rates(log: FlightLog, motor: int) -> float:
    """The median reading rate of one motor in the log (Hz; NaN below two readings)."""
    table = log.samples if log.samples is not None else log.esc
    if table is None:
        return math.nan
    t = np.sort(table.t[table.motor == motor])
    d = np.diff(t)
    d = d[d > 0]
    return float(1.0 / np.median(d)) if d.size else math.nan


class _Accumulator:
    """The session's observer (:class:`companion.core.session.Observer`): every event and
    every decision of the response stage in order, and per-motor lists of what each
    assessment said, turned into arrays in chunks."""

    def __init__(
        self,
        n_motors: int,
        keep_series: bool,
        on_assessment: Callable[[Assessment], None] | None = None,
        pipeline: Pipeline | None = None,
    ) -> None:
        self.n = n_motors
        self._pipeline = pipeline
        self.keep = keep_series
        self.total = 0
        self.events: list[Event] = []
        self.stage: list[StageOutput] = []
        self._on_assessment = on_assessment
        self._rows: list[Assessment] = []
        self._chunks: list[dict[str, NDArray[Any]]] = []

    def assessment(self, a: Assessment) -> None:
        self._rows.append(a)
        self.total += 1
        if len(self._rows) >= _CHUNK:
            self._flush()
        if self._on_assessment is not None:
            self._on_assessment(a)

    def block(self, inputs: NDArray[np.void], result: RunResult) -> None:
        """A block's readings at once (:class:`companion.core.session_block.BlockObserver`)."""
        a = result.assessments
        if not len(a):
            return
        self._flush()
        kinds = inputs["kind"]
        rows = np.flatnonzero((kinds == READING) | (kinds == SAMPLE_IN))
        mine = inputs[rows]
        chunk: dict[str, NDArray[Any]] = {
            "t": mine["t"].copy(),
            "motor": a["motor"].astype(np.int64),
            "throttle": a["throttle"].copy(),
            "errors": a["errors"].copy(),
            "state": _STATE_NAMES[a["state"]],
            "rpm": mine["rpm"].copy(),
            "age": a["age"].copy(),
        }
        if self.keep:
            cols = ("rpm", "voltage", "current", "temperature")
            chunk["measured"] = np.stack([mine[c] for c in cols], axis=1)
            chunk["predicted"] = a["predicted"].copy()
            chunk["stats"] = result.stats.copy()
        self._chunks.append(chunk)
        self.total += len(a)
        if self._on_assessment is not None and self._pipeline is not None:
            for one in self._pipeline.assessments(inputs, result):
                self._on_assessment(one)

    def event(self, e: Event) -> None:
        self.events.append(e)

    def decision(self, item: Action | Judgement) -> None:
        if isinstance(item, Action):
            self.stage.append(StageOutput(item.t, item.kind, True, item.describe()))
        else:
            self.stage.append(StageOutput(item.t, item.trigger, False, item.describe()))

    def _flush(self) -> None:
        rows = self._rows
        if not rows:
            return
        chunk: dict[str, NDArray[Any]] = {
            "t": np.array([a.t for a in rows]),
            "motor": np.array([a.motor for a in rows], np.int64),
            "throttle": np.array([a.throttle for a in rows]),
            "errors": np.array([a.errors for a in rows], np.float64).reshape(-1, 3),
            "state": np.array([a.state for a in rows]),
            "rpm": np.array([a.measured[0] for a in rows]),
            "age": np.array([a.setpoint_age for a in rows]),
        }
        if self.keep:
            chunk["measured"] = np.array([a.measured for a in rows], np.float64).reshape(-1, 4)
            chunk["predicted"] = np.array([a.predicted for a in rows], np.float64).reshape(-1, 4)
            chunk["stats"] = np.array([a.stats for a in rows], np.float64).reshape(len(rows), -1)
        self._chunks.append(chunk)
        self._rows = []

    def _all(self) -> dict[str, NDArray[Any]]:
        self._flush()
        if not self._chunks:
            return {}
        return {k: np.concatenate([c[k] for c in self._chunks]) for k in self._chunks[0]}

    def series(self) -> dict[int, Series]:
        cols = self._all()
        out = {}
        for m in range(self.n):
            if not cols:
                break
            mine = cols["motor"] == m
            if not mine.any():
                continue
            out[m] = Series(
                cols["t"][mine], cols["throttle"][mine], cols["measured"][mine],
                cols["predicted"][mine], cols["errors"][mine], cols["stats"][mine],
                cols["state"][mine],
            )  # fmt: skip
        return out

    def result(self, motor: int, max_gap_s: float, cfg: DetectorConfig, rate: float) -> MotorResult:
        cols = self._all()
        mine = cols["motor"] == motor if cols else np.zeros(0, bool)
        n = int(mine.sum())
        errors = {name: _table(cols["errors"][mine, j] if n else np.zeros(0)) for j, name in
                  enumerate(SIGNALS)}  # fmt: skip
        if not n:
            v, why = verdict_of(0, rate, max_gap_s, None, 0, 0, Counter())
            return MotorResult(motor, 0, math.nan, errors, v, why, None, "", math.nan, 0.0, {})
        t, u, state = cols["t"][mine], cols["throttle"][mine], cols["state"][mine]
        rpm, age = cols["rpm"][mine], cols["age"][mine]
        # the detector's rules: the motor to be watched, a set-point within the timeout or not
        lost = command_lost(u, age, cfg.setpoint_timeout_s)
        spins_now = spinning(u, rpm, lost, cfg.idle_throttle, cfg.rpm_floor)
        deciding = np.isin(state, DECIDING_STATES)
        counts = Counter(state.tolist())
        fault = np.flatnonzero(state == "fault")
        first_fault = float(t[fault[0]]) if fault.size else None
        spins = int(spins_now.sum())
        decided = int((deciding & spins_now).sum())
        judged_s = float(np.sum(deciding)) / rate if rate > 0 else 0.0
        v, why = verdict_of(n, rate, max_gap_s, first_fault, spins, decided, counts)
        return MotorResult(
            motor, n, rate, errors, v, why, first_fault, "",
            decided / spins if spins else math.nan, judged_s, dict(counts),
        )  # fmt: skip


def _table(e: NDArray[np.float64]) -> dict[str, float]:
    e = e[np.isfinite(e)]
    if not e.size:
        return {"max": math.nan, "mean": math.nan, "std": math.nan}
    return {"max": float(e.max()), "mean": float(e.mean()), "std": float(e.std())}


def verdict_of(
    n: int,
    rate: float,
    max_gap_s: float,
    first_fault: float | None,
    spinning: int,
    deciding: int,
    states: Counter[str],
) -> tuple[str, str]:
    """The verdict and its sentence (module docstring)."""
    if n == 0:
        return "no_telemetry", "no ESC reading of this motor in the log: nothing can be judged"
    if first_fault is not None:
        return "fault", f"fault confirmed at {first_fault:.2f} s"
    need = 1.0 / max_gap_s
    if not rate >= need:
        return "rate_too_low", (
            f"ESC readings at {rate:.1f} Hz; the model needs at least {need:.0f} Hz (a reading "
            f"every {max_gap_s * 1e3:.0f} ms): no fault can be detected or ruled out here"
        )
    if spinning == 0:
        return "not_judged", "the motor never ran above idle throttle: nothing to judge"
    if deciding == 0:
        blocking = [s for s, _ in states.most_common() if s not in DECIDING_STATES]
        what = blocking[0].replace("_", " ") if blocking else "starting"
        return "not_judged", f"never in a deciding state while spinning (mostly {what})"
    return (
        "healthy",
        f"no fault in {deciding} judged samples ({deciding / spinning:.0%} of spinning)",
    )
