"""Golden-vector files for the detector engine's C test, cext/tests/engine_golden_main.c.

The engine (cext/cmp_engine.h) is built for the Raspberry Pi (aarch64) in CI and run under qemu,
where neither Python nor NumPy exist; these files carry a model, an engine config, a flight's
inputs and what the Python :class:`~companion.detect.stream.Pipeline` decided from them across.
They are generated at test time (never committed) with ``write_all`` or::

    python tests/golden/make_engine_golden.py OUT_DIR

Each file is one case (:func:`default_cases`): a model, a calibration of the default
:class:`~companion.detect.config.DetectorConfig` (thresholds as tests/test_detect_core.py's
``_calibration`` builds them) and the flight of :func:`flight_inputs`: six motors, readings
paired in the engine with set-points on the ESC bus and on another clock, readings paired
already, ticks, a set-point stream that stops, a fault that confirms, a silent motor, a slow
one, NaN readings, an error-counter jump, a conflicting source and a node change, a pack
that sags out of the envelope on one motor, a clock step back and, at the end, every motor
stalled at once (a common cause).

The thresholds are moved off the statistics (:func:`robust_thresholds`): every statistic of
the flight is at least ``MARGIN (1 + |threshold|)`` from its channel's threshold, so no state
can depend on the instruction set's rounding (the statistics differ across forward passes by
about 1e-6; the C test's tolerance is explained there). The statistics do not depend on the
thresholds, which ``write_engine_golden`` checks.

Format ``CMPENGD`` version 1. Little-endian throughout, no padding between fields;
u32/i32/u64/i64 = (un)signed integers, f64 = IEEE 754 binary64.

    magic          8 bytes   b"CMPENGD\\0"
    version        u32       1
    model          the model section of make_golden.py's format (from arch to y_std)
    isa            u32 length, then ASCII: the forward pass the expected outputs ran
    n_motors       u32
    n_params       u32       the engine config's scalars, in _rnn.ENGINE_PARAMS' order:
    per param      u32 length, ASCII name, u32 count, f64[count] (integers are exact in f64)
    n_chan         u32
    per channel    i32 source, signal, n_filt, signed, common_mode; f64 bias, tau
    n_inputs       u32
    inputs         n_inputs records of 80 bytes (cmp_input's fields in order): f64 t,
                   throttle, age, rpm, voltage, current, temperature; i64 error_count;
                   i32 kind, motor; u32 flags; i32 node
    n_readings     u32
    assessments    n_readings records of 132 bytes (cmp_assessment's fields in order, without
                   its padding): f64 t, throttle, age, predicted[4], free_run[4], errors[3];
                   i32 motor, state, reason, n_events; u32 flags
    stats          f64[n_readings * n_chan]
    deviations     f64[n_readings * n_chan]  the signed deviations (cmp_engine_step_ex)
    n_events       u32
    events         n_events records of 48 bytes (cmp_event's fields in order): f64 t, value,
                   threshold; u64 motors; i32 motor, kind, signal, reason
    event_ends     i64[n_inputs]  the events entered up to and including each input
    per motor      i32 state, reason (at the end); f64 reading_period; i32 faulted, signal,
                   side; f64 deviations[n_chan] (cmp_engine_fault_detail; NaN unless faulted)
    counters       u64 common_mode_abstained, time_steps, late_setpoints, error_history_full
    margin         f64       the smallest |statistic - threshold| / (1 + |threshold|)
    end magic      8 bytes   b"CMPEEND\\0"
"""

from __future__ import annotations

import argparse
import math
import struct
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import make_golden
import numpy as np
from numpy.typing import NDArray

from companion import _rnn
from companion.analysis.scenarios import Scenario, simulate_batch
from companion.detect import engine as eng
from companion.detect.arrays import MotorArrays
from companion.detect.calibration import Calibration, ChannelCalibration, model_fingerprint
from companion.detect.config import DetectorConfig
from companion.detect.stream import Pipeline
from companion.model.default import default_model_path
from companion.model.format import Model
from companion.model.predictor import Predictor
from companion.model.randomize import random_model

MAGIC = b"CMPENGD\0"
END_MAGIC = b"CMPEEND\0"
VERSION = 1
N_MOTORS = 6
MARGIN = 1e-4
"""No statistic of a golden flight is closer than ``MARGIN (1 + |threshold|)`` to its
channel's threshold: twice the C test's tolerance of a statistic (engine_golden_main.c
STAT_TOL), so a statistic within it is on its threshold's side, and 100 times the largest
difference between forward passes measured on these flights (1e-6)."""
FLIGHT_S = 15.0

# The packed records of the file (no alignment): the C structs' fields in order.
INPUT_RECORD = np.dtype(
    [
        ("t", "<f8"),
        ("throttle", "<f8"),
        ("age", "<f8"),
        ("rpm", "<f8"),
        ("voltage", "<f8"),
        ("current", "<f8"),
        ("temperature", "<f8"),
        ("error_count", "<i8"),
        ("kind", "<i4"),
        ("motor", "<i4"),
        ("flags", "<u4"),
        ("node", "<i4"),
    ]
)
ASSESSMENT_RECORD = np.dtype(
    [
        ("t", "<f8"),
        ("throttle", "<f8"),
        ("age", "<f8"),
        ("predicted", "<f8", (4,)),
        ("free_run", "<f8", (4,)),
        ("errors", "<f8", (3,)),
        ("motor", "<i4"),
        ("state", "<i4"),
        ("reason", "<i4"),
        ("n_events", "<i4"),
        ("flags", "<u4"),
    ]
)
EVENT_RECORD = np.dtype(
    [
        ("t", "<f8"),
        ("value", "<f8"),
        ("threshold", "<f8"),
        ("motors", "<u8"),
        ("motor", "<i4"),
        ("kind", "<i4"),
        ("signal", "<i4"),
        ("reason", "<i4"),
    ]
)

F64 = NDArray[np.float64]
Records = NDArray[np.void]


@dataclass(frozen=True)
class EngineCase:
    """One golden file: a model and the thresholds wanted for its channels.

    ``thresholds`` maps the flight's statistics (readings x channels) to the thresholds
    wanted, before :func:`robust_thresholds` moves them off the statistics.
    """

    name: str
    model: Callable[[], Model]
    thresholds: Callable[[F64], Sequence[float]]
    bias: tuple[float, ...] = ()
    seed: int = 11


def _recorded(values: dict[str, float | int], kind: int, motor: int, t: float) -> dict[str, float]:
    rec: dict[str, float] = {
        "t": t,
        "throttle": math.nan,
        "age": math.nan,
        "rpm": math.nan,
        "voltage": math.nan,
        "current": math.nan,
        "temperature": math.nan,
        "error_count": 0,
        "kind": kind,
        "motor": motor,
        "flags": 0,
        "node": 10 + motor,
    }
    rec.update(values)
    return rec


def _arrays(seed: int) -> list[MotorArrays]:
    """Four motors of a simulated open-loop flight, D2 (a damaged blade) on motor 1 from 7 s."""
    runs = simulate_batch(
        [Scenario("flight", "D2", 4, FLIGHT_S, onset_s=7.0, faulty_motor=1)], seed=seed
    )
    return [r.arrays for r in runs]


def flight_inputs(seed: int = 11) -> Records:
    """A flight's inputs in time order (``companion.detect.engine.INPUT_DTYPE`` records).

    Motors 0-3 are the simulated vehicle's, 4 and 5 copies of motors 0 and 3 read slower:
    - 0 and 1: readings paired in the engine, each 2 ms after its set-point on the ESC bus;
      motor 0's set-points stop for 0.3 s at 4 s (command_lost), motor 1's come on another
      clock from 9 s to 10 s; motor 0's ESC index is claimed by two sources from 6.0 s to
      6.3 s (conflicting_sources) and then by another node (node_changed); one of motor
      0's set-points comes again after newer ones (late), and motor 1's readings from 3.0 s
      to 3.2 s arrive after the next set-point (each paired with the one before);
    - 2 and 3: readings paired already (set-point 2 ms old); motor 2 reads NaN rpm three
      times around 2.5 s and falls silent from 5.0 s to 5.5 s (telemetry_lost), motor 3 reports
      its error counter, which jumps by 6 at 8 s (sensor_invalid), and its pack sags to 12 V
      from 10.3 s to 13.8 s (out_of_envelope, envelope_asymmetry, then not_monitoring);
    - 4: at 25 Hz until 6 s, then silent for good (rate_too_low, telemetry_lost);
    - 5: at 50 Hz (rate_mismatch);
    - ticks every 50 ms; every stamp from 11 s on is 2 s early (a clock step back);
    - from 14 s every motor reads 0 rpm at the throttle it had (stalls: a common cause).
    """
    arrays = _arrays(seed)
    rows: list[tuple[float, int, dict[str, float]]] = []
    sources: list[tuple[int, MotorArrays, int]] = [(m, a, 1) for m, a in enumerate(arrays)]
    sources += [(4, arrays[0], 4), (5, arrays[3], 2)]
    for motor, a, every in sources:
        ec, node_changed = 0, False
        for k in range(0, len(a), every):
            t = float(a.t[k])
            if motor == 2 and 5.0 <= t < 5.5:
                continue
            if motor == 4 and t >= 6.0:
                break
            rpm, volt, amps, temp = (float(v) for v in a.measured[k])
            u = float(a.throttle[k])
            if motor == 2 and k in (250, 253, 259):
                rpm = math.nan
            if motor == 3 and 10.3 <= t < 13.8:
                volt = 12.0
            if t >= 14.0:
                rpm = 0.0
            x: dict[str, float | int] = {
                "rpm": rpm,
                "voltage": volt,
                "current": amps,
                "temperature": temp,
            }
            if motor <= 1:
                if not (motor == 0 and 4.0 <= t < 4.3):
                    elsewhere = motor == 1 and 9.0 <= t < 10.0
                    kind = eng.SETPOINT_ELSEWHERE if elsewhere else eng.SETPOINT
                    sp = _recorded({"throttle": u}, kind, motor, t - 0.002)
                    rows.append((t - 0.002, 0, sp))
                    if motor == 0 and k == 350:  # again, after newer ones: late
                        rows.append((t + 0.03, 0, sp))
                if motor == 0 and 6.0 <= t < 6.3:
                    x["flags"] = eng.CONFLICT
                elif motor == 0 and t >= 6.3:
                    x["node"] = 20
                    if not node_changed:
                        x["flags"], node_changed = eng.NODE_CHANGED_FLAG, True
                # motor 1's readings from 3.0 s to 3.2 s arrive just before the next
                # reading, after its set-point
                late = float(a.t[k + 1]) - t - 0.001 if motor == 1 and 3.0 <= t < 3.2 else 0.0
                rows.append((t + late, 1, _recorded(x, eng.READING, motor, t)))
            else:
                x.update(throttle=u, age=0.002)
                if motor == 3:
                    ec += k % 50 == 0
                    if k == 800:
                        ec += 6
                    x.update(error_count=ec, flags=eng.HAS_ERROR_COUNT)
                rows.append((t, 1, _recorded(x, eng.SAMPLE, motor, t)))
    for t in np.arange(0.05, FLIGHT_S, 0.05):
        rows.append((float(t), 2, _recorded({}, eng.TICK, 0, float(t))))
    rows.sort(key=lambda r: (r[0], r[1], r[2]["motor"]))
    out = np.zeros(len(rows), eng.INPUT_DTYPE)
    for i, (_, _, rec) in enumerate(rows):
        for key, value in rec.items():
            out[i][key] = value
    step = out["t"] >= 11.0
    out["t"][step] -= 2.0
    return out


def calibration(
    model: Model, thresholds: Sequence[float], bias: Sequence[float] = ()
) -> Calibration:
    """The default detector with these thresholds (tests/test_detect_core.py's way)."""
    cfg = DetectorConfig()
    bias = tuple(bias) or (0.0,) * len(cfg.channels)
    chans = tuple(
        ChannelCalibration(c.name, b, tau, 0.0, 1.0, 0.0, 100, tau, 1e-7)
        for c, b, tau in zip(cfg.channels, bias, thresholds, strict=True)
    )
    return Calibration(model_fingerprint(model), cfg, chans)


def _margin(tau: float | F64) -> float | F64:
    return MARGIN * (1.0 + np.abs(tau))


def robust_thresholds(stats: F64, wanted: Sequence[float]) -> list[float]:
    """Per channel, the threshold nearest the wanted one with no statistic within
    ``MARGIN (1 + |threshold|)`` of it."""
    out: list[float] = []
    for c, tau in enumerate(wanted):
        col = stats[:, c]
        v = np.unique(col[np.isfinite(col)])
        if not len(v) or bool(np.all(np.abs(v - tau) >= _margin(tau))):
            out.append(float(tau))
            continue
        # the midpoints of the gaps wide enough, and beyond either end
        mid = (v[:-1] + v[1:]) / 2.0
        wide = (v[1:] - v[:-1]) / 2.0 >= 1.01 * _margin(mid)
        candidates = [float(x) for x in mid[wide]]
        candidates.append(float(v[-1] + 2.0 * _margin(v[-1])))
        if (below := float(v[0] - 2.0 * _margin(v[0]))) > 0.0:
            candidates.append(below)
        out.append(min(candidates, key=lambda x: abs(x - tau)))
    return out


def smallest_margin(stats: F64, thresholds: Sequence[float]) -> float:
    """The smallest distance of a statistic from its channel's threshold, in units of
    ``1 + |threshold|`` (to compare with ``MARGIN``)."""
    taus = np.asarray(thresholds, np.float64)[None, :]
    d = np.abs(stats - taus) / (1.0 + np.abs(taus))
    return float(np.nanmin(d)) if np.isfinite(d).any() else math.inf


@dataclass(frozen=True)
class Expected:
    """What the Pipeline decided over a flight, as the engine's records."""

    assessments: Records
    stats: F64
    deviations: F64
    events: Records
    event_ends: NDArray[np.int64]
    states: list[tuple[int, int]]
    periods: list[float]
    details: list[tuple[int, int, tuple[float, ...]] | None]
    counters: dict[str, int]


def expected(predictor: Predictor, cal: Calibration, inputs: Records) -> Expected:
    """Pipeline.run over the inputs, and a twin engine of the same config for the raw event
    records and the queries after it (the Pipeline's events are named, and drop values the
    engine gives); the twin must decide bit for bit what the Pipeline did."""
    pipeline = Pipeline(predictor, cal, n_motors=N_MOTORS)
    run = pipeline.run(inputs, attribute=True, deviations=True)
    if run.deviations is None or run.event_ends is None:
        raise AssertionError("Pipeline.run gave no deviations or event ends")
    twin = predictor.engine(pipeline.params, pipeline.channels)
    out = np.zeros(len(run.assessments), eng.ASSESSMENT_DTYPE)
    stats, devs = np.empty_like(run.stats), np.empty_like(run.stats)
    ends = np.empty(len(inputs), np.int64)
    _, raw = twin.run(inputs, out, stats, ends, devs)
    same = (
        _packed(out, ASSESSMENT_RECORD) == _packed(run.assessments, ASSESSMENT_RECORD)
        and stats.tobytes() == run.stats.tobytes()
        and devs.tobytes() == run.deviations.tobytes()
        and ends.tobytes() == run.event_ends.tobytes()
    )
    if not same:
        raise AssertionError("the twin engine decided otherwise than the Pipeline")
    events = np.frombuffer(raw, eng.EVENT_DTYPE)
    if [(float(e["t"]), int(e["motor"])) for e in events] != [(e.t, e.motor) for e in run.events]:
        raise AssertionError("the twin engine's events are not the Pipeline's")
    states = _codes(pipeline.states(), _rnn.ENGINE_STATES)
    reasons = _codes(pipeline.reasons(), _rnn.ENGINE_REASONS)
    if twin.states() != list(zip(states, reasons, strict=True)):
        raise AssertionError("the twin engine's states are not the Pipeline's")
    return Expected(
        assessments=run.assessments,
        stats=run.stats,
        deviations=run.deviations,
        events=events,
        event_ends=run.event_ends,
        states=twin.states(),
        periods=[twin.reading_period(i) for i in range(N_MOTORS)],
        details=[twin.fault_detail(i) for i in range(N_MOTORS)],
        counters=twin.counters(),
    )


def _codes(names: list[str], table: tuple[str, ...]) -> list[int]:
    return [table.index(n) for n in names]


def _text(s: str) -> bytes:
    b = s.encode("ascii")
    return make_golden._u32(len(b)) + b


def _packed(records: Records, layout: np.dtype[np.void]) -> bytes:
    out = np.zeros(len(records), layout)
    for name in layout.names or ():
        out[name] = records[name]
    return out.tobytes()


def write_engine_golden(
    path: str | Path,
    predictor: Predictor,
    cal: Calibration,
    inputs: Records,
) -> Path:
    """Write one engine golden file: the Pipeline's answers over ``inputs``.

    Raises:
        ValueError: a statistic within ``MARGIN`` of its threshold (the states could depend
            on rounding), or statistics that change with the thresholds.
    """
    exp = expected(predictor, cal, inputs)
    taus = cal.thresholds
    if (gap := smallest_margin(exp.stats, taus)) < MARGIN:
        raise ValueError(f"a statistic is {gap:.3g} (1 + |tau|) from its threshold")
    # the statistics must not depend on the thresholds, or moving them proves nothing
    other = calibration(predictor.model, [2.0 * t + 1.0 for t in taus], cal.bias)
    if Pipeline(predictor, other, n_motors=N_MOTORS).run(inputs).stats.tobytes() != (
        exp.stats.tobytes()
    ):
        raise ValueError("the statistics changed with the thresholds")
    pipeline = Pipeline(predictor, cal, n_motors=N_MOTORS)
    params, channels = pipeline.params, pipeline.channels
    if tuple(params) != _rnn.ENGINE_PARAMS:
        raise ValueError("engine_config's params are not in ENGINE_PARAMS' order")

    u32, f64 = make_golden._u32, make_golden._f64
    parts = [MAGIC, u32(VERSION), make_golden.model_bytes(predictor.model), _text(predictor.isa)]
    parts += [u32(N_MOTORS), u32(len(params))]
    for name, value in params.items():
        values = value if isinstance(value, tuple) else (value,)
        floats = [float(v) for v in values]
        parts += [_text(name), u32(len(floats)), f64(np.array(floats))]
    parts.append(u32(len(channels)))
    for source, signal, n_filt, signed, common, bias, tau in channels:
        parts.append(struct.pack("<5i2d", source, signal, n_filt, signed, common, bias, tau))
    parts += [u32(len(inputs)), _packed(inputs, INPUT_RECORD)]
    parts += [u32(len(exp.assessments)), _packed(exp.assessments, ASSESSMENT_RECORD)]
    parts += [f64(exp.stats), f64(exp.deviations)]
    parts += [u32(len(exp.events)), _packed(exp.events, EVENT_RECORD)]
    parts.append(np.ascontiguousarray(exp.event_ends, "<i8").tobytes())
    nan_devs = (math.nan,) * len(channels)
    for (state, reason), period, detail in zip(exp.states, exp.periods, exp.details, strict=True):
        signal, side, devs = detail if detail is not None else (-1, 0, nan_devs)
        parts.append(struct.pack("<2id3i", state, reason, period, detail is not None, signal, side))
        parts.append(f64(np.array(devs, np.float64)))
    c = exp.counters
    parts.append(
        struct.pack(
            "<4Q",
            c["common_mode_abstained"],
            c["time_steps"],
            c["late_setpoints"],
            c["error_history_full"],
        )
    )
    parts += [struct.pack("<d", smallest_margin(exp.stats, taus)), END_MAGIC]
    p = Path(path)
    p.write_bytes(b"".join(parts))
    return p


def _default_model() -> Model:
    return Predictor.from_file(default_model_path()).model


def _random_lstm() -> Model:
    return random_model("lstm", (16,), n_hist=5, seed=5, input_filter=10)


def _quantiles(q: float) -> Callable[[F64], Sequence[float]]:
    def wanted(stats: F64) -> list[float]:
        return [float(np.nanquantile(stats[:, c], q)) for c in range(stats.shape[1])]

    return wanted


def _fixed(taus: Sequence[float]) -> Callable[[F64], Sequence[float]]:
    return lambda _stats: taus


def default_cases() -> list[EngineCase]:
    """The shipped model with tests/test_detect_core.py's thresholds (its weakened-magnet
    fault confirms on the back-EMF channel), and a random LSTM with the moving average, whose
    predictions are noise: thresholds at each channel's 99.5th percentile."""
    return [
        EngineCase(
            "engine_default_rnn_1x72",
            _default_model,
            _fixed((0.15, 0.03, 0.15, 0.12, 0.04, 0.3, 0.2, 0.08, 0.003, 0.05)),
            (0.002, -0.001, 0.0, 0.0, 0.0, 0.0, 0.0, 0.001, 0.0005, 0.001),
        ),
        EngineCase("engine_random_lstm_1x16_f10", _random_lstm, _quantiles(0.995)),
    ]


def case_setup(case: EngineCase) -> tuple[Predictor, Calibration, Records]:
    """The case's predictor, its calibration (thresholds moved off the statistics) and the
    flight's inputs."""
    predictor = Predictor(case.model())
    inputs = flight_inputs(case.seed)
    n_chan = len(DetectorConfig().channels)
    probe = calibration(predictor.model, (1.0,) * n_chan, case.bias)
    stats = Pipeline(predictor, probe, n_motors=N_MOTORS).run(inputs).stats
    taus = robust_thresholds(stats, case.thresholds(stats))
    return predictor, calibration(predictor.model, taus, case.bias), inputs


def write_case(out_dir: Path, case: EngineCase) -> Path:
    predictor, cal, inputs = case_setup(case)
    return write_engine_golden(out_dir / f"{case.name}.egold", predictor, cal, inputs)


def write_all(out_dir: str | Path) -> list[Path]:
    """The default set of engine golden files in out_dir (created if missing)."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    return [write_case(d, case) for case in default_cases()]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("out_dir", type=Path, help="directory to write the .egold files into")
    args = parser.parse_args(argv)
    for p in write_all(args.out_dir):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
