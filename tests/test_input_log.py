"""The input log: full precision both ways, crash tolerance, clear errors, and the exact replay
of a simulated flight from it (the same state at every sample as the recorder's CSV holds)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.detect.arrays import MotorArrays
from companion.detect.assessment import Assessment
from companion.detect.calibration import model_fingerprint
from companion.detect.stream import Pipeline
from companion.io.logs import input_log
from companion.io.logs.flight_export import export
from companion.io.logs.input_log import (
    FORMAT,
    InputLogError,
    InputRecord,
    OtherRecord,
    read_input_log,
)
from companion.io.logs.recording import read_recording
from companion.service.recorder import FlightRecorder, RecorderError
from companion.telemetry import EscReading, Setpoint, VehicleState

AWKWARD = (0.1 + 0.2, 1 / 3, 5e-324, 1e-300, 1.7976931348623157e308, -0.0, 2.0**53 + 2)
NAN, INF = math.nan, math.inf


def wall() -> float:
    return 1_797_000_000.0  # 2026-12-11: a fixed name for the files


def text_log(rec: FlightRecorder) -> Path:
    """The recorder's file exported to the text input log (``companion-input-log/1``), the
    format these tests hold to; :mod:`tests.test_recorder_block` holds the binary file."""
    return export(rec.path, rec.path.parent / "text")[1]


def records(path: Path) -> list[InputRecord]:
    with read_input_log(path) as reader:
        return list(reader)


def same(a: object, b: object) -> bool:
    """Equal bit for bit: repr tells NaN from NaN-free, -0.0 from 0.0, every last digit."""
    return repr(a) == repr(b)


def test_round_trip_at_full_precision(tmp_path: Path) -> None:
    written: list[InputRecord] = []
    with FlightRecorder(tmp_path, metadata={"vehicle": "x500"}, clock_wall=wall) as rec:
        for k, x in enumerate((*AWKWARD, NAN, INF, -INF)):
            r = EscReading(x, k % 4, x, -x, x * 3, x / 7, 2**40 + k, 127, x + 1e-9)
            sp = Setpoint(x, k % 4, x, NAN)
            veh = VehicleState(x, k % 2 == 0, True, x, -x, "POSCTL ✈", "home", x, x / 3)
            rec.reading(r)
            rec.setpoint(sp)
            rec.vehicle(veh)
            written += [r, sp, veh]
        rec.record("event", 1.25, motor=2, kind="fault", value=0.1 + 0.2, ok=False, why=None)
        numpy_scalars: dict[str, object] = {"f32": np.float32(0.1), "i64": np.int64(7)}
        rec.record("start", 0.0, config="sha256:ab", **numpy_scalars)  # type: ignore[arg-type]
        log_path = text_log(rec)
    got = records(log_path)
    assert len(got) == len(written) + 2
    for a, b in zip(written, got, strict=False):
        assert same(a, b)
    event, start = got[-2:]
    assert event == OtherRecord(
        "event", 1.25, {"motor": 2, "kind": "fault", "value": 0.1 + 0.2, "ok": False, "why": None}
    )
    assert isinstance(start, OtherRecord)
    assert start.fields["f32"] == float(np.float32(0.1))  # widened exactly
    assert start.fields["i64"] == 7


def test_a_vehicle_line_without_the_commanded_speed_reads_as_unknown(tmp_path: Path) -> None:
    # logs written before the commanded vertical speed was logged ("vzc") still read: NaN
    with FlightRecorder(tmp_path, metadata={"vehicle": "x500"}, clock_wall=wall) as rec:
        rec.vehicle(VehicleState(1.0, True, True, 20.0, -4.0, "POSCTL", "home", 1.0, -4.0))
        log_path = text_log(rec)
    text = log_path.read_text()
    assert '"vzc":-4.0' in text
    old = log_path.with_name("old.jsonl")
    old.write_text(text.replace(',"vzc":-4.0', ""))
    new_state, old_state = records(log_path)[-1], records(old)[-1]
    assert isinstance(new_state, VehicleState)
    assert isinstance(old_state, VehicleState)
    assert new_state.commanded_vertical_speed_m_s == -4.0
    assert math.isnan(old_state.commanded_vertical_speed_m_s)


def test_header_names_format_versions_and_model(tmp_path: Path) -> None:
    meta: dict[str, str | float] = {
        "vehicle": "x500",
        "model_fingerprint": "9c1e" * 16,
        "threshold": 0.25,
    }
    with FlightRecorder(tmp_path, metadata=meta, clock_wall=wall) as rec:
        path = text_log(rec)
    with read_input_log(path) as reader:
        header = reader.header
        assert list(reader) == []
    assert header["format"] == FORMAT
    assert header["model_fingerprint"] == "9c1e" * 16
    assert header["metadata"]["threshold"] == 0.25
    assert header["metadata"]["seq"] == 0
    assert set(header["versions"]) >= {"companion", "python", "numpy"}


def write_log(tmp_path: Path, n: int) -> Path:
    with FlightRecorder(tmp_path, metadata={}, clock_wall=wall) as rec:
        for k in range(n):
            rec.setpoint(Setpoint(k * 0.01, 0, 0.5))
        return text_log(rec)


def test_a_torn_last_line_is_skipped_and_counted(tmp_path: Path) -> None:
    path = write_log(tmp_path, 5)
    data = path.read_bytes()
    path.write_bytes(data[:-7])  # a crash in the middle of the last line
    with read_input_log(path) as reader:
        got = list(reader)
        assert reader.skipped == 1
    assert [r.t for r in got] == [0.0, 0.01, 0.02, 0.03]
    path.write_bytes(data + b"\x00" * 4096)  # the zeros a power cut leaves
    with read_input_log(path) as reader:
        assert len(list(reader)) == 5
        assert reader.skipped == 1
    path.write_bytes(data)
    with read_input_log(path) as reader:
        assert len(list(reader)) == 5
        assert reader.skipped == 0


@pytest.mark.parametrize(
    ("line", "problem"),
    [
        (b"{not json\n", "line 3: not a JSON record"),
        (b"[1, 2]\n", "line 3: not a JSON object"),
        (b'{"t": 1.0}\n', "line 3: no record kind 'k'"),
        (b'{"k": "sp", "t": 1.0, "m": 0, "st": NaN}\n', "line 3: 'sp' record without 'u'"),
        (b'{"k": "sp", "t": "1", "m": 0, "u": 0.5, "st": NaN}\n', "line 3: 't' is '1'"),
        (b'{"k": "sp", "t": 1.0, "m": true, "u": 0.5, "st": NaN}\n', "not an integer"),
        (b'{"k": "event", "t": 1.0, "x": [1]}\n', "line 3: field 'x' is not a scalar"),
    ],
)
def test_a_damaged_line_before_the_last_names_the_line(
    tmp_path: Path, line: bytes, problem: str
) -> None:
    path = write_log(tmp_path, 3)
    first, second, *rest = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(first + second + line + b"".join(rest))
    with read_input_log(path) as reader, pytest.raises(InputLogError, match=problem):
        list(reader)


def test_what_is_not_an_input_log(tmp_path: Path) -> None:
    csv = tmp_path / "rec.csv"
    csv.write_text("# format: companion-recording/1\nt,motor\n")
    with pytest.raises(InputLogError, match=r"rec\.csv: not an input log"):
        read_input_log(csv)
    other = tmp_path / "other.jsonl"
    other.write_text('{"k": "sp"}\n')
    with pytest.raises(InputLogError, match="not an input log"):
        read_input_log(other)
    newer = tmp_path / "newer.jsonl"
    newer.write_text(json.dumps({"format": "companion-input-log/9"}) + "\n")
    with pytest.raises(InputLogError, match="format 'companion-input-log/9', this reader knows"):
        read_input_log(newer)
    empty = tmp_path / "empty.jsonl"
    empty.write_bytes(b"")
    with pytest.raises(InputLogError, match="empty file"):
        read_input_log(empty)
    with pytest.raises(InputLogError, match="no such file"):
        read_input_log(tmp_path / "missing.jsonl")
    with pytest.raises(InputLogError, match="a directory"):
        read_input_log(tmp_path)


def test_reserved_kinds_and_fields_are_refused(tmp_path: Path) -> None:
    with FlightRecorder(tmp_path, metadata={}, clock_wall=wall) as rec:
        for kind in ("esc", "sp", "veh", ""):
            with pytest.raises(RecorderError, match="reserved"):
                rec.record(kind, 0.0)
        with pytest.raises(RecorderError, match="field name"):
            rec.record("event", 0.0, k="x")
        with pytest.raises(RecorderError, match="cannot go into the input log"):
            rec.record("event", 0.0, x=[1, 2])  # type: ignore[arg-type]
        assert rec.stats["records"] == 0


# -- the exact replay of a simulated flight ------------------------------------------------


@pytest.fixture(scope="module")
def pipeline_factory() -> Callable[[], Pipeline]:
    base = Pipeline.from_files()
    return lambda: Pipeline(base.predictor, base.calibration)


@pytest.fixture(scope="module")
def flight() -> list[MotorArrays]:
    """An FC-like flight of 20 s, motor 1 stopping at 12 s: a fault mid-run (a stopped motor is
    confirmed within 0.25 s; a lost blade, at the shipped thresholds, can take longer than the
    8 s left)."""
    runs = simulate_batch(
        [Scenario("flight", "motor_stop", 905, 20.0, onset_s=12.0, faulty_motor=1)], seed=905
    )
    return [r.arrays for r in runs]


def live_run(
    pipeline: Pipeline, arrays: list[MotorArrays], rec: FlightRecorder
) -> Iterator[Assessment]:
    """What the service does with each input: record it, push it, record the outcome."""
    order = sorted((float(a.t[i]), m, i) for m, a in enumerate(arrays) for i in range(len(a)))
    for n, (t, m, i) in enumerate(order):
        a = arrays[m]
        if n % 40 == 0:  # the vehicle state at 10 Hz, as the MAVLink adapter would give it
            rec.vehicle(VehicleState(t, True, True, 20.0 - t * 0.1, -0.1, "POSCTL", "home"))
        sp = Setpoint(t, m, float(a.throttle[i]), t + 1000.0)
        rec.setpoint(sp)
        for e in pipeline.push_setpoint(sp):
            rec.record("event", e.t, motor=e.motor, kind=e.kind)
        rpm, v, c, temp = map(float, a.measured[i])
        reading = EscReading(t + 1e-4, m, rpm, v, c, temp, 0, 50, t + 1000.0)
        rec.reading(reading)
        out = pipeline.push(reading)
        rec.assessment(out, label="T")
        for e in out.events:
            rec.record("event", e.t, motor=e.motor, kind=e.kind, signal=e.signal)
        yield out


def replay(pipeline: Pipeline, paths: list[Path]) -> Iterator[Assessment]:
    for path in paths:
        with read_input_log(path) as reader:
            for r in reader:
                if isinstance(r, Setpoint):
                    pipeline.push_setpoint(r)
                elif isinstance(r, EscReading):
                    yield pipeline.push(r)


def test_replay_of_the_input_log_reproduces_the_run_exactly(
    tmp_path: Path, pipeline_factory: Callable[[], Pipeline], flight: list[MotorArrays]
) -> None:
    live_pipe = pipeline_factory()
    meta = {"vehicle": "x500", "model_fingerprint": model_fingerprint(live_pipe.predictor.model)}
    # small files, so that the flight spans several files and replay runs across them
    with FlightRecorder(tmp_path, metadata=meta, rotate_mb=0.5, clock_wall=wall) as rec:
        live = list(live_run(live_pipe, flight, rec))
        files = list(rec.files)
    assert len(files) >= 3
    assert "fault" in {a.state for a in live}
    assert {a.state for a in live} - {"fault", "ok", "starting", "warning"} == set()
    replayed = list(replay(pipeline_factory(), files))
    assert len(replayed) == len(live)
    # every field of every assessment, bit for bit: predictions, errors, statistics, events
    for a, b in zip(live, replayed, strict=True):
        assert same(a, b), (a, b)
    # and the states the recorder's CSV holds, at every sample
    csv_states: list[str] = []
    csv_t: list[float] = []
    for f in files:
        recording = read_recording(export(f, tmp_path / "text")[0])
        assert recording.skipped == 0
        csv_states += list(recording["state"])
        csv_t += list(recording["t"])
    assert csv_states == [b.state for b in replayed]
    assert np.allclose(csv_t, [b.t for b in replayed], rtol=0, atol=5e-7)


def test_hand_formatted_lines_are_the_json_encoders_text() -> None:
    for x in (*AWKWARD, NAN, INF, -INF, 0.0, 6012.25):
        r = EscReading(x, 3, x, x, x, x, 2**40, 127, -x)
        assert input_log.reading_line(r) == input_log.encode_line(
            {"k": "esc", "t": x, "st": -x, "i": 3, "rpm": x, "v": x, "a": x, "degc": x,
             "err": 2**40, "pwr": 127}
        )  # fmt: skip
        sp = Setpoint(x, 2, x, x)
        assert input_log.setpoint_line(sp) == input_log.encode_line(
            {"k": "sp", "t": x, "st": x, "m": 2, "u": x}
        )


def test_the_log_keeps_the_motor_in_i_and_not_the_readings_provenance(tmp_path: Path) -> None:
    # "i" has held the motor (after can.esc_to_motor) since the format's first version; the
    # index the ESC reported and its node id are the live record's, not the log's
    r = EscReading(1.0, 1, 5000.0, 16.0, 4.0, 30.0, 0, 40, 2.0, esc_index=3, node=22)
    line = input_log.reading_line(r)
    assert json.loads(line)["i"] == 1
    path = tmp_path / "one.inputs.jsonl"
    path.write_bytes(input_log.header_line({"source": "test"}) + line)
    (back,) = records(path)
    assert isinstance(back, EscReading)
    assert (back.motor, back.esc_index, back.node) == (1, -1, -1)
    assert back == EscReading(1.0, 1, 5000.0, 16.0, 4.0, 30.0, 0, 40, 2.0)
