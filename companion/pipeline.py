"""The synchronous core: ``Pipeline.push(sample) -> Assessment`` (shared/DESIGN.md).

Per motor: alignment of ESC readings with the newest set-point, the compiled one-step and
free-running streams, residuals, smoothing, thresholds and the state machine. No I/O and no
clock: time comes with the samples, so the live app, ``replay`` and the tests that feed the
same samples get the same decisions. :mod:`companion.detect.batch` is the same detector over
whole arrays; the tests hold the two together, decision for decision.
"""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass, field
from math import isnan
from statistics import median

from companion.detect.batch import FREE_RUN_OUTPUTS, MIN_OTHERS
from companion.detect.calibration import Calibration, calibration_path_for, load_calibration
from companion.detect.config import SIGNAL_INDEX, DetectorConfig
from companion.detect.residuals import POWER_FLOOR_W, RPM_FLOOR
from companion.errors import InputError
from companion.model.default import default_model_path
from companion.model.predictor import Predictor
from companion.telemetry import KELVIN_OFFSET, EscReading, MotorSample, Setpoint

NAN = float("nan")
Quad = tuple[float, float, float, float]
_NAN4: Quad = (NAN, NAN, NAN, NAN)
ALARM_STATES = ("warning", "fault", "telemetry_lost", "sensor_invalid", "out_of_envelope")
"""Entering one of these states is an :class:`Event`; ``ok`` and ``starting`` are silent."""


@dataclass(frozen=True, slots=True)
class Event:
    """A motor entering an alarm state (DESIGN.md replay report ``events``).

    Attributes:
        t: s. motor: index. kind: the state entered. signal: the channel that crossed its
        threshold (warning, fault), else "". value, threshold: the statistic and its limit
        (NaN where there is none).
    """

    t: float
    motor: int
    kind: str
    signal: str = ""
    value: float = NAN
    threshold: float = NAN


@dataclass(frozen=True, slots=True)
class Assessment:
    """What the core concluded from one ESC reading.

    Attributes:
        t: s. motor: index. state: one of :data:`companion.detect.config.STATES`.
        throttle: the set-point paired with the reading (NaN if none yet).
        measured: rpm, V, A, degC as read. predicted: the one-step prediction (NaN while
            there is too little history). free_run: the free-running prediction.
        errors: E_rpm, E_P, E_T of the one-step prediction (DESIGN.md; NaN below idle).
        stats: per channel, the statistic compared with its threshold (NaN while undefined).
        events: alarm states entered at this push (this motor's, and any other motor whose
            telemetry timed out by this sample's time).
    """

    t: float
    motor: int
    state: str
    throttle: float
    measured: Quad
    predicted: Quad
    free_run: Quad
    errors: tuple[float, float, float]
    stats: tuple[float, ...]
    events: tuple[Event, ...] = ()


def _signed(
    p: Quad,
    m: Quad,
    u: float,
    idle: float,
    rpm_floor: float = RPM_FLOOR,
    power_floor: float = POWER_FLOOR_W,
) -> tuple[float, float, float]:
    """:func:`companion.detect.residuals.signed_errors` for one sample, in plain floats
    (a NumPy call per sample would cost more than the prediction)."""
    if not u >= idle:
        return (NAN, NAN, NAN)
    p_hat = p[1] * p[2]
    return (
        (m[0] - p[0]) / max(p[0], rpm_floor) if not isnan(p[0]) else NAN,
        (m[1] * m[2] - p_hat) / max(abs(p_hat), power_floor) if not isnan(p_hat) else NAN,
        (m[3] - p[3]) / (p[3] + KELVIN_OFFSET),
    )


def _abs3(e: tuple[float, float, float]) -> tuple[float, float, float]:
    return (abs(e[0]), abs(e[1]), abs(e[2]))


@dataclass(slots=True)
class _Motor:
    rings: list[deque[float]]
    latest: list[float]
    last_t: float = NAN
    setpoint_t: float = NAN
    throttle: float = NAN
    prev_setpoint_t: float = NAN
    prev_throttle: float = NAN
    errors_seen: deque[tuple[float, int]] = field(default_factory=deque)
    defined_since: float = NAN
    counts: list[int] = field(default_factory=list)
    faulted: bool = False
    state: str = "starting"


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
        self.predictor = predictor
        self.calibration = calibration
        self.config: DetectorConfig = calibration.config
        self.n_motors = int(n_motors or self.config.n_motors)
        self.envelope = dict(predictor.model.envelope)
        cfg = self.config
        self._one_step = predictor.stream(self.n_motors, anchor_throttle=cfg.idle_throttle)
        self._free_run = predictor.stream(
            self.n_motors,
            closed_loop=FREE_RUN_OUTPUTS,
            anchor_throttle=cfg.idle_throttle,
            anchor_period=cfg.free_run_horizon,
        )
        self._bias = calibration.bias
        self._tau = calibration.thresholds
        common = self.n_motors >= 1 + MIN_OTHERS
        self._chan = [
            (
                c.source == "free_run",
                SIGNAL_INDEX[c.signal],
                c.n_filt,
                c.signed,
                c.common_mode and common,
            )
            for c in cfg.channels
        ]
        self._env = []
        for key, col in (("throttle", -1), ("voltage", 1)):
            if key in self.envelope:
                lo, hi = self.envelope[key]
                pad = cfg.envelope_margin * (hi - lo)
                self._env.append((col, lo - pad, hi + pad))
        self._motors = [self._new_motor() for _ in range(self.n_motors)]
        self._t_first = NAN
        self.rejected = 0
        """Readings refused before any processing (unknown motor index)."""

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

    def _new_motor(self) -> _Motor:
        return _Motor(
            rings=[deque(maxlen=c.n_filt) for c in self.config.channels],
            latest=[NAN] * len(self.config.channels),
            counts=[0] * len(self.config.channels),
        )

    def states(self) -> list[str]:
        """The current state of every motor."""
        return [m.state for m in self._motors]

    def push_setpoint(self, sp: Setpoint) -> tuple[Event, ...]:
        """A throttle command; ESC readings after it are paired with it."""
        if not 0 <= sp.motor < self.n_motors:
            self.rejected += 1
            raise InputError(f"set-point for motor {sp.motor}; motors are 0..{self.n_motors - 1}")
        m = self._motors[sp.motor]
        if not sp.t < m.setpoint_t:  # the newest one wins; an older one arriving late does not
            m.prev_setpoint_t, m.prev_throttle = m.setpoint_t, m.throttle
            m.setpoint_t, m.throttle = sp.t, sp.throttle
        return self.tick(sp.t)

    def tick(self, t: float) -> tuple[Event, ...]:
        """Telemetry timeouts at time ``t`` (s): the app calls this with the newest time it
        has seen from any source, so a silent ESC is noticed without a reading of its own."""
        if self._t_first != self._t_first:
            self._t_first = t
        out = []
        limit = self.config.telemetry_timeout_s
        for i, m in enumerate(self._motors):
            last = m.last_t if m.last_t == m.last_t else self._t_first
            if t - last > limit and m.state != "telemetry_lost" and not m.faulted:
                m.state = "telemetry_lost"
                out.append(Event(t, i, "telemetry_lost", "", t - last, limit))
        return tuple(out)

    def push(
        self, sample: EscReading | MotorSample, *, error_count: int | None = None
    ) -> Assessment:
        """Assess one reading: an EscReading (paired here with the motor's newest set-point)
        or an already paired MotorSample (replay, simulator; ``error_count`` optional).

        Raises:
            InputError: a motor index outside 0..n_motors-1 (counted in ``rejected``).
        """
        if isinstance(sample, EscReading):
            motor, throttle = sample.esc_index, NAN
            error_count = sample.error_count
        else:
            motor, throttle = sample.motor, sample.throttle
        if not 0 <= motor < self.n_motors:
            self.rejected += 1
            raise InputError(f"reading for motor {motor}; motors are 0..{self.n_motors - 1}")
        m = self._motors[motor]
        t = float(sample.t)
        if isinstance(sample, EscReading):
            # the newest set-point at or before the reading (one may have overtaken it)
            if m.setpoint_t <= t:
                throttle = m.throttle
            elif m.prev_setpoint_t <= t:
                throttle = m.prev_throttle
            else:
                throttle = NAN
        meas: Quad = (sample.rpm, sample.voltage, sample.current, sample.temperature)
        events = list(self.tick(t))
        m.last_t = t
        return self._assess(motor, m, t, throttle, meas, error_count, events)

    def _valid(self, m: _Motor, t: float, u: float, x: Quad, error_count: int | None) -> bool:
        cfg = self.config
        ok = math.isfinite(t) and math.isfinite(u) and all(math.isfinite(v) for v in x)
        if ok:
            for v, (lo, hi) in zip(
                x,
                (cfg.rpm_range, cfg.voltage_range, cfg.current_range, cfg.temperature_range),
                strict=True,
            ):
                ok = ok and lo <= v <= hi
        if error_count is not None:
            seen = m.errors_seen
            seen.append((t, error_count))
            while seen and seen[0][0] < t - cfg.error_window_s:
                seen.popleft()
            ok = ok and error_count - seen[0][1] < cfg.error_jump
        return ok

    def _assess(
        self,
        i: int,
        m: _Motor,
        t: float,
        u: float,
        x: Quad,
        error_count: int | None,
        events: list[Event],
    ) -> Assessment:
        cfg = self.config
        valid = self._valid(m, t, u, x, error_count)
        env = all(lo <= (u if col < 0 else x[col]) <= hi for col, lo, hi in self._env)
        gone = (NAN, NAN, NAN, NAN, NAN)
        # batch.predictions says why the free run also restarts outside the envelope
        p1: Quad = self._one_step.push(i, t, *((u, *x) if valid else gone))
        pf: Quad = self._free_run.push(i, t, *((u, *x) if valid and env else gone))
        idle, floors = cfg.idle_throttle, (cfg.rpm_floor, cfg.power_floor_w)
        e1 = _signed(p1, x, u, idle, *floors)
        ef = _signed(pf, x, u, idle, *floors)
        ready = p1[0] == p1[0] and p1[1] == p1[1] and p1[2] == p1[2] and p1[3] == p1[3]
        defined = (
            valid
            and env
            and ready
            and u >= cfg.idle_throttle
            and e1[0] == e1[0]
            and e1[1] == e1[1]
            and e1[2] == e1[2]
            and ef[0] == ef[0]
            and ef[1] == ef[1]
        )
        if not defined:
            m.defined_since = NAN
        elif m.defined_since != m.defined_since:
            m.defined_since = t
        active = defined and t - m.defined_since >= cfg.spool_up_s
        stats: list[float] = []
        over_any = False
        crossed: tuple[str, float, float] | None = None
        confirmed: tuple[str, float, float] | None = None
        for c, (free, sig, n, signed, common) in enumerate(self._chan):
            ring = m.rings[c]
            if not active:
                ring.clear()
                m.counts[c] = 0
                m.latest[c] = NAN
                stats.append(NAN)
                continue
            e = (ef if free else e1)[sig]
            ring.append(e if signed else abs(e))
            if len(ring) < n:
                m.counts[c] = 0
                m.latest[c] = NAN
                stats.append(NAN)
                continue
            raw = m.latest[c] = sum(ring) / n
            if common:
                others = [o.latest[c] for o in self._motors if o is not m]
                others = [v for v in others if not isnan(v)]
                if len(others) < MIN_OTHERS:
                    m.counts[c] = 0
                    stats.append(NAN)
                    continue
                raw -= median([*others, raw])  # batch.remove_common_mode says why
            dev = raw - self._bias[c] if signed else raw
            s = abs(dev)
            stats.append(s)
            tau = self._tau[c]
            # signed channels count each side apart (batch.decide says why): +k above, -k below
            if dev > tau:
                m.counts[c] = m.counts[c] + 1 if m.counts[c] > 0 else 1
            elif signed and dev < -tau:
                m.counts[c] = m.counts[c] - 1 if m.counts[c] < 0 else -1
            else:
                m.counts[c] = 0
                continue
            over_any = True
            name = cfg.channels[c].name
            if crossed is None:
                crossed = (name, s, tau)
            if abs(m.counts[c]) >= cfg.confirm_samples and confirmed is None:
                confirmed = (name, s, tau)
        if confirmed is not None and not m.faulted:
            m.faulted = True
        full = not any(isnan(s) for s in stats)
        if m.faulted:
            state = "fault"
        elif not valid:
            state = "sensor_invalid"
        elif not env:
            state = "out_of_envelope"
        elif over_any:  # even while a longer window is still filling (batch.decide)
            state = "warning"
        elif not (active and full):
            state = "starting"
        else:
            state = "ok"
        if state != m.state and state in ALARM_STATES:
            detail = confirmed if state == "fault" else crossed if state == "warning" else None
            if detail is not None:
                events.append(Event(t, i, state, *detail))
            else:
                events.append(Event(t, i, state))
        m.state = state
        return Assessment(
            t,
            i,
            state,
            u,
            x,
            p1,
            pf,
            _abs3(_signed(p1, x, u, idle)),
            tuple(stats),
            tuple(events),
        )
