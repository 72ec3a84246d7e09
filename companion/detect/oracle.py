"""The detector's rules in readable Python: the oracle the compiled engine is held to.

No production path decides here: :class:`companion.detect.stream.Pipeline` is the compiled
engine (``cext/cmp_engine.c``) behind the same interface, and the tests feed both the same
inputs and compare every assessment and event (tests/test_engine_parity.py). A rule changes
here and in the engine together; this is where its reasons are written.

``OraclePipeline.push(sample) -> Assessment`` (shared/DESIGN.md); :mod:`companion.detect.batch`
is its array form, the rules both ask in :mod:`~companion.detect.rules`, its per-motor state in
:mod:`~companion.detect.motor_memory`.

Live streams fail in ways clean recordings do not, and none of them may become a fault or a
silent detector:
- a reading paired with a set-point older than ``setpoint_timeout_s`` (or none) is
  ``command_lost``, never assessed;
- a spinning motor that has not decided for ``not_monitoring_s`` is ``not_monitoring`` with
  the reason, and each motor's reading rate is checked against the model's after its first
  :data:`RATE_CHECK_READINGS` readings (``rate_too_low``, ``rate_mismatch`` events);
- an input more than ``clock_step_s`` behind the newest time seen is a clock step: the time
  base is re-anchored and ``time_step`` reported (a forward step looks like silence: the live
  readers restamp on a monotonic clock so that it does not happen);
- another motor's smoothed value older than the telemetry timeout never votes in the common
  mode; with too few fresh motors the channel abstains (counted);
- leaving the envelope holds a motor's windows and counts instead of clearing them, and one
  motor out of the envelope while the others are inside is an ``envelope_asymmetry`` event;
- confirmations on ceil(n/2) + 1 motors within ``common_cause_window_s`` are one
  ``common_cause`` event: the response stage judges it with the vehicle state;
- a reading whose ESC index more than one DroneCAN node claims (``conflicting_sources``) is
  ``sensor_invalid``, none of its values taken; a node accepted in place of a silent one is a
  ``node_changed`` event; after a spell the live intake dropped (:meth:`~OraclePipeline.resume`)
  every motor starts again.
"""

from __future__ import annotations

import math
import os
from math import isnan
from statistics import median

from companion.detect import rules
from companion.detect.arrays import FREE_RUN_OUTPUTS, MIN_OTHERS
from companion.detect.assessment import Assessment, Event, Quad
from companion.detect.batch import common_cause
from companion.detect.calibration import (
    Calibration,
    calibration_path_for,
    check_motor_count,
    load_calibration,
)
from companion.detect.config import SIGNAL_INDEX, SOURCE_CODE, STALL, DetectorConfig
from companion.detect.diagnosis import Diagnosis, diagnose
from companion.detect.load import LoadConstants, emf_error, load_error
from companion.detect.motor_memory import MotorMemory
from companion.detect.residuals import errors_one, signed_errors_one
from companion.errors import InputError
from companion.kinds import ALARM_STATES, CONFLICTING_SOURCES, DECIDING_STATES, NODE_CHANGED
from companion.model.default import default_model_path
from companion.model.predictor import Predictor
from companion.telemetry import EscReading, MotorSample, Setpoint

NAN = float("nan")
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1  # an ESC's error counter (DroneCAN's: 32 bits)
RATE_CHECK_READINGS = 50
"""A motor's reading period is checked once this many intervals have been seen."""
LOAD_SOURCE = SOURCE_CODE["load"]


class OraclePipeline:
    """The per-motor detector over a model and its calibration, in Python (the oracle).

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
        self.envelope = dict(predictor.model.envelope)
        cfg = self.config
        self.sample_period_s = float(predictor.model.sample_period_s)
        self.max_gap_s = 3.0 * self.sample_period_s  # the streams' default gap limit
        self._one_step = predictor.stream(
            self.n_motors, max_gap_s=self.max_gap_s, anchor_throttle=cfg.idle_throttle
        )
        self._free_run = predictor.stream(
            self.n_motors,
            max_gap_s=self.max_gap_s,
            closed_loop=FREE_RUN_OUTPUTS,
            anchor_throttle=cfg.idle_throttle,
            anchor_period=cfg.free_run_horizon,
        )
        self._bias = calibration.bias
        self._tau = calibration.thresholds
        common = self.n_motors >= 1 + MIN_OTHERS
        self._chan = [
            (
                SOURCE_CODE[c.source],
                SIGNAL_INDEX[c.signal],
                c.n_filt,
                c.signed,
                c.common_mode and common,
            )
            for c in cfg.channels
        ]
        self._ranges = (cfg.rpm_range, cfg.voltage_range, cfg.current_range, cfg.temperature_range)
        """What a valid reading's rpm, voltage, current and temperature lie within."""
        self._has_load = any(c.signal == "torque" for c in cfg.channels)
        self._has_emf = any(c.signal == "emf" for c in cfg.channels)
        self._has_thermal = any(c.source == "thermal" for c in cfg.channels)
        self._load = LoadConstants.of(cfg.load)
        self._env = []
        for key, col in (("throttle", -1), ("voltage", 1)):
            if key in self.envelope:
                lo, hi = self.envelope[key]
                pad = cfg.envelope_margin * (hi - lo)
                self._env.append((col, lo - pad, hi + pad))
        self._motors = [
            MotorMemory.new(cfg, thermal=self._has_thermal) for _ in range(self.n_motors)
        ]
        self._peers = [[(o.latest, o) for o in self._motors if o is not m] for m in self._motors]
        """Each motor's others' newest smoothed values, and the others (whose ``window_t`` says
        how fresh those are: the common-mode vote; the lists are only ever written in place, so
        these stay theirs)."""
        self._t_first = NAN
        self._t_newest = NAN
        self._offset = 0.0  # internal time = input time + offset (re-anchored on a clock step)
        self._common_cause_reported = False
        self.rejected = 0
        """Readings refused before any processing (unknown motor index)."""
        self.counters = {"common_mode_abstained": 0, "time_steps": 0, "late_setpoints": 0}
        """Abstentions of a common-mode channel (too few fresh motors, per motor-sample),
        clock steps re-anchored, set-points older than the newest one (ignored)."""

    @classmethod
    def from_files(
        cls,
        model_path: str | os.PathLike[str] | None = None,
        calibration_path: str | os.PathLike[str] | None = None,
        **kw: int,
    ) -> OraclePipeline:
        """The shipped model and its calibration by default; a model's calibration is
        ``NAME.calibration.json`` beside it unless given."""
        if model_path is None:
            model_path = default_model_path()
        cal = calibration_path_for(model_path) if calibration_path is None else calibration_path
        return cls(Predictor.from_file(model_path), load_calibration(cal), **kw)

    def states(self) -> list[str]:
        """The current state of every motor."""
        return [m.state for m in self._motors]

    def diagnoses(self) -> list[Diagnosis | None]:
        """Each motor's diagnosis once a fault is confirmed (None before)."""
        return [m.diagnosis if m.faulted else None for m in self._motors]

    def reasons(self) -> list[str]:
        """Why each motor is ``not_monitoring`` ("" where it is not)."""
        return [m.reason for m in self._motors]

    def reading_periods(self) -> list[float]:
        """Each motor's median reading period so far (s; NaN before two readings)."""
        return [median(m.intervals) if m.intervals else NAN for m in self._motors]

    # -- time ------------------------------------------------------------------------------

    def _clock(self, t: float, events: list[Event]) -> float:
        """The internal time of an input stamped ``t``; re-anchors on a backward step."""
        ti = t + self._offset
        newest = self._t_newest
        if not math.isfinite(ti):
            return ti
        if not isnan(newest) and ti < newest - self.config.clock_step_s:
            # the source's clock stepped back: continue the internal time one sample period
            # after the newest input, so every motor's history, set-point ages and timeouts
            # go on as if nothing happened (the alternative is a detector that rejects every
            # new set-point as older than the last one, i.e. blindness)
            self._offset += newest - ti + self.sample_period_s
            events.append(Event(t, -1, "time_step", "", ti - newest, self.config.clock_step_s))
            self.counters["time_steps"] += 1
            ti = t + self._offset
        if not ti <= newest:
            self._t_newest = ti
        return ti

    def push_setpoint(self, sp: Setpoint, *, timeouts: bool = True) -> tuple[Event, ...]:
        """A throttle command; ESC readings after it are paired with it.

        ``timeouts``: judge the telemetry timeouts at its time (a set-point on the ESCs' own
        bus, RawCommand). False for a set-point on another clock (MAVLink's, stamped on
        arrival): after a stall it can be newer than ESC frames still queued, which are late,
        not silent."""
        if not 0 <= sp.motor < self.n_motors:
            self.rejected += 1
            raise InputError(f"set-point for motor {sp.motor}; motors are 0..{self.n_motors - 1}")
        events: list[Event] = []
        t = self._clock(float(sp.t), events)
        m = self._motors[sp.motor]
        if not m.take_setpoint(t, sp.throttle):  # older than the newest: ignored
            self.counters["late_setpoints"] += 1
        if timeouts:
            events += self._timeouts(t, float(sp.t))
        return tuple(events)

    def resume(self, t: float) -> None:
        """The stream starts again at ``t`` after a dropped spell (``cmp_engine_resume``)."""
        for m in self._motors:
            if m.last_t == m.last_t:
                m.last_t, m.resumed = max(m.last_t, float(t) + self._offset), True

    def tick(self, t: float) -> tuple[Event, ...]:
        """Telemetry timeouts at time ``t`` (s): the app calls this with the newest time it
        has seen from any source, so a silent ESC is noticed without a reading of its own."""
        events: list[Event] = []
        ti = self._clock(float(t), events)
        events += self._timeouts(ti, float(t))
        return tuple(events)

    def _timeouts(self, t: float, t_in: float) -> list[Event]:
        if self._t_first != self._t_first:
            self._t_first = t
        out = []
        limit = self.config.telemetry_timeout_s
        for i, m in enumerate(self._motors):
            last = m.last_t if m.last_t == m.last_t else self._t_first
            if t - last > limit and m.state != "telemetry_lost" and not m.faulted:
                m.state, m.reason = "telemetry_lost", ""
                out.append(Event(t_in, i, "telemetry_lost", "", t - last, limit))
        return out

    # -- readings --------------------------------------------------------------------------

    def push(
        self, sample: EscReading | MotorSample, *, error_count: int | None = None
    ) -> Assessment:
        """Assess one reading: an EscReading (paired here with the motor's newest set-point)
        or an already paired MotorSample (replay, simulator; ``error_count`` optional).

        Raises:
            InputError: a motor index outside 0..n_motors-1 (counted in ``rejected``).
        """
        check, node = "", -1
        if isinstance(sample, EscReading):
            motor, throttle = sample.motor, NAN
            error_count = sample.error_count
            check, node = sample.source_check, sample.node
        else:
            motor, throttle = sample.motor, sample.throttle
        if not 0 <= motor < self.n_motors:
            self.rejected += 1
            raise InputError(f"reading for motor {motor}; motors are 0..{self.n_motors - 1}")
        m = self._motors[motor]
        t_in = float(sample.t)
        events: list[Event] = []
        t = self._clock(t_in, events)
        if isinstance(sample, EscReading):
            throttle, age = m.setpoint_at(t)
        else:
            age = float(sample.setpoint_age)
        meas: Quad = (sample.rpm, sample.voltage, sample.current, sample.temperature)
        events += self._timeouts(t, t_in)
        m.conflict = check == CONFLICTING_SOURCES
        if check == NODE_CHANGED:
            named = node if -(2**31) <= node < 2**31 else -1  # 32 bits, as the engine holds it
            events.append(Event(t_in, motor, NODE_CHANGED, "", float(named)))
        gap = t - m.last_t > self.max_gap_s or m.resumed  # False for the first reading (NaN)
        # two sources' readings interleaved are no reading period of the motor's
        if t - m.last_t > 0 and not m.rate_checked and not m.conflict and not m.resumed:
            m.intervals.append(t - m.last_t)
            if len(m.intervals) >= RATE_CHECK_READINGS:
                self._check_rate(motor, m, t_in, events)
        m.last_t, m.resumed = t, False
        return self._assess(motor, m, t, t_in, throttle, age, meas, error_count, gap, events)

    def _check_rate(self, i: int, m: MotorMemory, t_in: float, events: list[Event]) -> None:
        m.rate_checked = True
        period = median(m.intervals)
        if period > self.max_gap_s:
            events.append(Event(t_in, i, "rate_too_low", "", period, self.max_gap_s))
        elif not 0.5 * self.sample_period_s <= period <= 1.5 * self.sample_period_s:
            events.append(Event(t_in, i, "rate_mismatch", "", period, self.sample_period_s))

    def _valid(self, m: MotorMemory, t: float, u: float, x: Quad, error_count: int | None) -> bool:
        cfg = self.config
        isfinite = math.isfinite
        ok = isfinite(t) and isfinite(u)
        if ok:
            for v, (lo, hi) in zip(x, self._ranges, strict=True):
                if not (isfinite(v) and lo <= v <= hi):
                    ok = False
                    break
        if error_count is not None and not INT64_MIN <= error_count <= INT64_MAX:
            ok = False  # beyond int64 it is no counter: the reading is invalid, the count not kept
        elif error_count is not None:
            seen = m.errors_seen
            seen.append((t, error_count))
            while seen and seen[0][0] < t - cfg.error_window_s:
                seen.popleft()
            ok = ok and error_count - seen[0][1] < cfg.error_jump
        return ok and not m.conflict

    def _assess(
        self,
        i: int,
        m: MotorMemory,
        t: float,
        t_in: float,
        u: float,
        age: float,
        x: Quad,
        error_count: int | None,
        gap: bool,
        events: list[Event],
    ) -> Assessment:
        cfg = self.config
        valid = self._valid(m, t, u, x, error_count)
        lost = rules.command_lost(u, age, cfg.setpoint_timeout_s)
        env = True
        for col, lo, hi in self._env:  # a loop, not all() over a generator: per reading
            if not lo <= (u if col < 0 else x[col]) <= hi:
                env = False
                break
        m.in_envelope = env
        gone = (NAN, NAN, NAN, NAN, NAN)
        feed = valid and not lost
        # batch.predictions says why the free run also restarts outside the envelope
        p1: Quad = self._one_step.push(i, t, *((u, *x) if feed else gone))
        pf: Quad = self._free_run.push(i, t, *((u, *x) if feed and env else gone))
        idle, floors = cfg.idle_throttle, (cfg.rpm_floor, cfg.power_floor_w)
        e1 = signed_errors_one(p1, x, u, idle, *floors)
        ef = signed_errors_one(pf, x, u, idle, *floors)
        ready = p1[0] == p1[0] and p1[1] == p1[1] and p1[2] == p1[2] and p1[3] == p1[3]
        usable = feed and ready and u >= idle and e1[0] == e1[0] and e1[1] == e1[1]
        usable = usable and e1[2] == e1[2]
        # clear, hold or active (batch's module docstring)
        active = False
        if not usable:
            hold = False
            m.frozen = False
            m.defined_since = NAN
        elif not env:
            hold = True
            m.frozen = True
            m.defined_since = NAN
        else:
            if ef[0] == ef[0] and ef[1] == ef[1]:
                if m.defined_since != m.defined_since:
                    m.defined_since = t
                active = t - m.defined_since >= cfg.spool_up_s
            else:
                m.defined_since = NAN
            hold = not active and m.frozen
            if active:
                m.frozen = False
        n_chan = len(self._chan)
        stats = [NAN] * n_chan
        filled = 0  # channels with a statistic (NaN where none)
        over_any = False
        abstained = False
        crossed: tuple[str, float, float] | None = None
        confirmed: tuple[str, float, float] | None = None
        side = 0
        devs = [NAN] * n_chan  # per channel, what the diagnosis reads (batch.decide)
        # a load window does not outlive a hold (batch.motor_stats says why): the first active
        # reading after one restarts it
        restart_load = active and m.load_stale
        m.load_stale = hold
        el = em = NAN
        if self._has_load:
            # only an active reading that a torque window takes needs its error, and the
            # smoothing's readings are the window run's (batch.motor_stats); any other reading
            # restarts both, the window in the loop below
            recent = m.torque_recent
            if active and not restart_load:
                el = load_error(t - m.prev_t, m.prev_rpm, *x[:3], u, self._load, idle)
                recent.append(0.0 if isnan(el) else el)  # NaN: no evidence (batch says why)
                el = sum(recent) / len(recent)
            elif recent:
                recent.clear()
        if self._has_emf and active:  # no state of its own: only an active reading needs it
            em = emf_error(*x[:3], u, self._load, idle)
            if isnan(em):
                em = 0.0
        m.prev_t, m.prev_rpm = t, x[0]
        eth = NAN
        th = m.thermal
        if th is not None:  # every valid reading, whatever the detector's (batch.motor_stats)
            if m.conflict:  # what came before may not all have been this motor's
                th.restart()
            eth = th.push(t, x[1], x[2], x[3]) if valid else th.error
        errs = (e1, ef, (el, em), (NAN, NAN, eth))
        # the loop runs every channel (ten shipped) per reading: what it reads is bound to
        # locals once (an attribute lookup per use was a measurable share of the Pipeline's cost)
        rings, totals, fresh, counts, latest = m.rings, m.totals, m.fresh, m.counts, m.latest
        bias, taus, confirm = self._bias, self._tau, cfg.confirm_samples
        if not hold:
            m.window_t = t
        # the peers whose windows took a reading within the telemetry timeout (the same for
        # every channel: a window's time is its motor's), found once per reading
        limit = cfg.telemetry_timeout_s
        voters = [o_latest for o_latest, o in self._peers[i] if t - o.window_t <= limit]
        # a hold leaves every window as it was
        for c, (src, sig, n, signed, common) in enumerate(() if hold else self._chan):
            ring = rings[c]
            if not active or (restart_load and src == LOAD_SOURCE):
                ring.clear()
                totals[c] = 0.0
                fresh[c] = 0
                counts[c] = 0
                latest[c] = NAN
                continue
            e = errs[src][sig]
            v = e if signed else abs(e)
            # a running total (a window's sum each reading would cost n additions), summed
            # afresh once per window length so that rounding cannot accumulate
            # (fresh counts a filling window's readings too: it reaches n as the window fills)
            f = fresh[c] + 1
            if f >= n:
                ring.append(v)
                total = totals[c] = sum(ring)
                fresh[c] = 0
            elif len(ring) == n:
                total = totals[c] = totals[c] + (v - ring[0])
                ring.append(v)
                fresh[c] = f
            else:  # filling: no statistic yet
                totals[c] += v
                ring.append(v)
                fresh[c] = f
                counts[c] = 0
                latest[c] = NAN
                continue
            raw = latest[c] = total / n
            if common:
                votes = [raw]  # this motor's and every fresh peer's
                for o_latest in voters:
                    w = o_latest[c]
                    if w == w:  # noqa: PLR0124 (not NaN: no call)
                        votes.append(w)
                nv = len(votes)
                if nv - 1 < MIN_OTHERS:
                    counts[c] = 0
                    abstained = True
                    self.counters["common_mode_abstained"] += 1
                    continue
                # batch.remove_common_mode says why; statistics.median, inline (per channel)
                votes.sort()
                h = nv // 2
                raw -= votes[h] if nv % 2 else (votes[h - 1] + votes[h]) / 2.0
            dev = raw - bias[c] if signed else raw
            devs[c] = dev
            s = abs(dev)
            stats[c] = s
            if s == s:  # noqa: PLR0124 (not NaN)
                filled += 1
            tau = taus[c]
            # signed channels count each side apart (batch.decide says why): +k above, -k below
            k = counts[c]
            if dev > tau:
                k = counts[c] = k + 1 if k > 0 else 1
            elif signed and dev < -tau:
                k = counts[c] = k - 1 if k < 0 else -1
            else:
                counts[c] = 0
                continue
            over_any = True
            if crossed is None:
                crossed = (cfg.channels[c].name, s, tau)
            if confirmed is None and rules.confirmed(abs(k), confirm):
                confirmed = (cfg.channels[c].name, s, tau)
                side = 1 if k > 0 else -1
        # the stall rule: no model, no envelope (batch.stall_mask)
        if feed and u >= idle and cfg.stall_rpm > 0.0:
            if m.driven_since != m.driven_since:
                m.driven_since = t
            stalled = (
                t - m.driven_since >= cfg.spool_up_s
                and u >= cfg.stall_throttle
                and x[0] < cfg.stall_rpm
            )
        else:
            m.driven_since = NAN
            stalled = False
        if stalled:
            m.stall_count += 1
            over_any = True
            if crossed is None:
                crossed = (STALL, x[0], cfg.stall_rpm)
            if confirmed is None and rules.confirmed(m.stall_count, cfg.confirm_samples):
                confirmed = (STALL, x[0], cfg.stall_rpm)
                side = -1
        else:
            m.stall_count = 0
        if confirmed is not None and not m.faulted:
            m.faulted, m.fault_t, m.fault_signal = True, t, confirmed[0]
            m.diagnosis = diagnose(cfg.channels, confirmed[0], side, devs, self._tau)
            self._common_cause(t, t_in, events)
        full = filled == n_chan
        if m.conflict:  # before a lost command: the readings are not the motor's at all
            state = "sensor_invalid"
        elif lost:
            state = "command_lost"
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
        if state == "out_of_envelope" and not m.faulted:
            self._envelope_asymmetry(i, m, t, t_in, u, events)
        else:
            m.asymmetry_reported = False
        # never silently off (batch.decide)
        spinning = rules.spinning(u, x[0], lost, idle, cfg.rpm_floor)
        reason = ""
        if spinning and state not in DECIDING_STATES:
            if m.undecided_since != m.undecided_since:
                m.undecided_since = t
            if t - m.undecided_since >= cfg.not_monitoring_s:
                reason = {
                    "command_lost": "no_setpoints",
                    "sensor_invalid": "invalid_readings",
                    "out_of_envelope": "out_of_envelope",
                }.get(state, "rate_too_low" if gap else "too_few_motors" if abstained else "")
                reason = reason or "starting"
                state = "not_monitoring"
        else:
            m.undecided_since = NAN
        if m.conflict:
            reason = CONFLICTING_SOURCES
        if m.faulted:
            state, reason = "fault", ""
        changed = state != m.state or (reason != m.reason and state in ALARM_STATES)
        if changed and state in ALARM_STATES:
            detail = confirmed if state == "fault" else crossed if state == "warning" else None
            if detail is not None and state == "fault":
                d = m.diagnosis
                events.append(
                    Event(
                        t_in, i, state, *detail, diagnosis=d.kind, thrust_loss_pct=d.thrust_loss_pct
                    )
                )
            elif detail is not None:
                events.append(Event(t_in, i, state, *detail))
            else:
                events.append(Event(t_in, i, state, reason=reason))
        m.state, m.reason = state, reason
        return Assessment(
            t_in,
            i,
            state,
            u,
            x,
            p1,
            pf,
            errors_one(p1, x, u, idle),
            tuple(stats),
            tuple(events),
            reason,
            age,
        )

    def _envelope_asymmetry(
        self, i: int, m: MotorMemory, t: float, t_in: float, u: float, events: list[Event]
    ) -> None:
        """One motor out of the envelope while every other fresh motor is inside: a weak rotor
        commanded towards saturation looks like this (an event, not a fault)."""
        if m.asymmetry_reported:
            return
        limit = self.config.telemetry_timeout_s
        fresh = [o for o in self._motors if o is not m and t - o.last_t <= limit]
        if fresh and all(o.in_envelope for o in fresh):
            m.asymmetry_reported = True
            hi = self.envelope.get("throttle", (NAN, NAN))[1]
            events.append(Event(t_in, i, "envelope_asymmetry", "", u, hi))

    def _common_cause(self, t: float, t_in: float, events: list[Event]) -> None:
        if self._common_cause_reported:
            return
        found = common_cause([m.fault_t for m in self._motors], self.config.common_cause_window_s)
        if found is not None:
            self._common_cause_reported = True
            motors = found[1]
            signals = tuple(self._motors[k].fault_signal for k in motors)
            events.append(Event(t_in, -1, "common_cause", motors=motors, signals=signals))
