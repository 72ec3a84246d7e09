"""The CSV recording: writer and reader round trips, the exact text, torn tails, errors that
name the line, flushing while the writer is open, and random values through both paths."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.errors import CompanionError
from companion.io.logs.recording import (
    BASE_COLUMNS,
    DECIMALS,
    PREDICTION_COLUMNS,
    STREAM_COLUMNS,
    Recording,
    RecordingError,
    parse_recording,
    read_recording,
)
from companion.io.logs.recording_writer import RecordingWriter
from companion.telemetry import EscReading, MotorSample, Setpoint, celsius_from_kelvin

NAN = float("nan")
HEADER = ",".join(BASE_COLUMNS)


def columns(n: int, seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "t": np.repeat(np.arange(n // 2) * 0.01, 2)[:n],
        "motor": np.tile([0, 1], n)[:n],
        "throttle": rng.uniform(0, 1, n),
        "rpm": rng.uniform(0, 9000, n),
        "voltage": rng.uniform(14, 17, n),
        "current": rng.uniform(-1, 30, n),
        "temperature": rng.uniform(20, 60, n),
        "label": np.where(np.arange(n) < n // 2, "T", "S1"),
    }


def write(path: Path, **kwargs: Any) -> Path:
    with RecordingWriter(path, {"source": "test"}, overwrite=True) as w:
        w.write_arrays(**(columns(10) | kwargs))
    return path


def assert_close(name: str, got: np.ndarray, want: np.ndarray) -> None:
    if name in DECIMALS:
        tol = 0.5 * 10.0 ** -DECIMALS[name] * (1 + 1e-9) + 1e-12 * np.abs(want)
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        finite = np.isfinite(want)
        np.testing.assert_array_equal(
            got[~finite & ~np.isnan(want)], want[~finite & ~np.isnan(want)]
        )
        assert np.all(np.abs(got[finite] - want[finite]) <= tol[finite]), name
    else:
        np.testing.assert_array_equal(got, want)


# -- the format ------------------------------------------------------------------------------


def test_exact_text_of_the_first_lines(tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    meta: dict[str, str | float] = {
        "source": "sim",
        "vehicle": "x500",
        "propeller": "T",
        "fault_onset_s": 12.5,
        "n": 4,
    }
    with RecordingWriter(path, meta) as w:
        w.write_sample(MotorSample(0.01, 0, 0.412, 6012.34, 16.00123, 4.21, 31.254), label="T")
        w.write_arrays(
            t=[0.02, 0.02],
            motor=[0, 1],
            throttle=0.5,
            rpm=[NAN, -12.34],
            voltage=[np.inf, 15.9],
            current=[-np.inf, 0.00004],
            temperature=31.0,
            error_count=[0, 3],
            label="S1",
        )
    assert path.read_text().splitlines() == [
        "# format: companion-recording/1",
        "# source: sim",
        "# vehicle: x500",
        "# propeller: T",
        "# fault_onset_s: 12.5",
        "# n: 4",
        HEADER + ",setpoint_age",
        "0.010000,0,0.412000,6012.3,16.0012,4.2100,31.25,0,T,0.000000",
        "0.020000,0,0.500000,nan,inf,-inf,31.00,0,S1,0.000000",
        "0.020000,1,0.500000,-12.3,15.9000,0.0000,31.00,3,S1,0.000000",
    ]


def test_round_trip_with_metadata_nan_and_predictions(tmp_path: Path) -> None:
    n = 50
    cols = columns(n)
    cols["rpm"][3] = NAN
    cols["voltage"][4] = np.inf
    cols["current"][5] = -np.inf
    rng = np.random.default_rng(1)
    preds = {
        "rpm_hat": cols["rpm"] + 1,
        "voltage_hat": cols["voltage"],
        "current_hat": cols["current"],
        "temperature_hat": cols["temperature"],
        "e_rpm": rng.uniform(0, 0.2, n),
        "e_power": rng.uniform(0, 0.2, n),
        "e_temp": np.full(n, NAN),
        "state": np.where(np.arange(n) % 3 == 0, "warmup", "healthy"),
    }
    meta: dict[str, str | float] = {
        "source": "sim",
        "fault_onset_s": NAN,
        "count": 3,
        "note": "a b: c",
        "x": 1e-300,
    }
    path = tmp_path / "r.csv"
    with RecordingWriter(path, meta, predictions=True) as w:
        w.write_arrays(**cols, **preds, error_count=np.arange(n))
        w.write_row(
            t=1.0,
            motor=0,
            throttle=0.5,
            rpm=1.0,
            voltage=2.0,
            current=3.0,
            temperature=4.0,
            label="T",
            state="fault",
            e_rpm=0.5,
        )
        assert w.rows_written == n + 1
    rec = read_recording(path)
    assert list(rec.columns) == list(BASE_COLUMNS + STREAM_COLUMNS + PREDICTION_COLUMNS)
    assert rec.has_predictions
    assert rec.skipped == 0
    assert len(rec) == n + 1
    assert rec.metadata["source"] == "sim"
    assert rec.metadata["note"] == "a b: c"
    assert math.isnan(float(rec.metadata["fault_onset_s"]))
    assert rec.metadata["count"] == 3.0
    assert rec.metadata["x"] == 1e-300
    for name, want in (cols | preds).items():
        assert_close(name, rec[name][:n], np.asarray(want))
    assert rec["t"].dtype == np.float64
    assert rec["motor"].dtype == np.int64
    assert rec["label"].dtype.kind == "U"
    assert rec["state"][-1] == "fault"
    assert rec["e_rpm"][-1] == 0.5
    assert math.isnan(rec["rpm_hat"][-1])
    np.testing.assert_array_equal(rec["error_count"][:n], np.arange(n))


def test_per_motor_access_and_measured(tmp_path: Path) -> None:
    rec = read_recording(write(tmp_path / "r.csv"))
    assert rec.motors == (0, 1)
    m1 = rec.motor(1)
    assert len(m1) == 5
    assert set(m1["motor"].tolist()) == {1}
    assert m1.metadata == rec.metadata
    assert m1.measured.shape == (5, 4)
    np.testing.assert_array_equal(m1.measured[:, 0], m1["rpm"])
    np.testing.assert_array_equal(m1.measured[:, 3], m1["temperature"])
    with pytest.raises(KeyError):
        rec.motor(7)


def test_reader_takes_columns_in_any_order_crlf_and_blank_lines(tmp_path: Path) -> None:
    text = (
        "# source: hand\r\n\r\nlabel,t,motor,throttle,rpm,voltage,current,temperature,"
        "error_count\r\nT,0.01,0,0.5,100,16,1,30,0\r\n\r\nS1,0.02,0,0.5,1e3,16,1,30,0\r\n"
    )
    rec = parse_recording(text.encode())
    assert list(rec["label"]) == ["T", "S1"]
    assert list(rec["rpm"]) == [100.0, 1000.0]
    assert rec.metadata == {"source": "hand"}


def test_non_ascii_label_round_trip(tmp_path: Path) -> None:
    rec = read_recording(write(tmp_path / "r.csv", label="Schäden"))
    assert set(rec["label"].tolist()) == {"Schäden"}


def test_empty_recording_with_header_only(tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    RecordingWriter(path).close()
    rec = read_recording(path)
    assert len(rec) == 0
    assert rec.motors == ()
    assert rec["t"].dtype == np.float64


# -- crash safety ----------------------------------------------------------------------------


@pytest.mark.parametrize("cut", [1, 5, 20, -2])
def test_torn_last_line_is_skipped_and_counted(tmp_path: Path, cut: int) -> None:
    path = write(tmp_path / "r.csv")
    data = path.read_bytes()
    last = data.rstrip(b"\n").rfind(b"\n") + 1
    path.write_bytes(data[: last + cut] if cut > 0 else data[: cut + 1])
    rec = read_recording(path)
    assert len(rec) == 9
    assert rec.skipped == 1


def test_nul_padding_after_a_power_cut_is_a_torn_tail(tmp_path: Path) -> None:
    path = write(tmp_path / "r.csv")
    data = path.read_bytes()
    path.write_bytes(data[:-7] + b"\x00" * 4096)
    rec = read_recording(path)
    assert len(rec) == 9
    assert rec.skipped == 1


def test_rows_are_on_disk_while_the_writer_is_open(tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    with RecordingWriter(path, {"source": "live"}) as w:
        for i in range(3):
            w.write_sample(MotorSample(i * 0.01, 0, 0.5, 5000.0, 16.0, 4.0, 30.0), label="T")
            assert len(read_recording(path)) == i + 1  # a reader (or a crash) sees every row
        w.write_arrays(**columns(6))
        rec = read_recording(path)
        assert len(rec) == 9
        assert rec.skipped == 0
        assert rec.metadata["source"] == "live"


# -- errors ----------------------------------------------------------------------------------


def bad_file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    return path


ROW = "0.01,0,0.5,100.0,16.0,1.0,30.0,0,T\n"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty file"),
        ("\n  \n", "empty file"),
        ("# source: x\n", "no header line"),
        (ROW * 3, "line 1: no header line before the data"),
        ("# a\n" + HEADER + ",speed\n" + ROW, "line 2: unknown column(s) 'speed'"),
        (HEADER.replace(",label", "") + "\n", "line 1: missing column(s) label"),
        (HEADER + ",t\n", "duplicate column(s) t"),
        (HEADER + "\n" + ROW + ROW.replace("100.0", "1OO.0") + ROW, "line 3: rpm: '1OO.0' is not"),
        (HEADER + "\n" + ROW + "0.02,0,0.5\n" + ROW, "line 3: 3 fields, the header has 9"),
        (
            HEADER + "\n" + ROW.replace(",0,0.5", ",0.5,0.5"),
            "line 2: motor: '0.5' is not an integer",
        ),
        (HEADER + "\n" + ROW.replace("16.0", ""), "line 2: voltage: '' is not a number"),
        ("# format: companion-recording/2\n" + HEADER + "\n", "format 'companion-recording/2'"),
        (HEADER + "\n" + ROW + "# late comment\n" + ROW, "line 3: 1 fields"),
    ],
)
def test_bad_files_give_an_error_naming_file_and_line(
    tmp_path: Path, text: str, message: str
) -> None:
    path = bad_file(tmp_path, text)
    with pytest.raises(RecordingError) as info:
        read_recording(path)
    assert message in str(info.value)
    assert str(path) in str(info.value)
    assert isinstance(info.value, CompanionError)
    assert isinstance(info.value, ValueError)


def test_a_complete_bad_last_line_is_an_error_not_a_torn_one(tmp_path: Path) -> None:
    # a torn line has no newline; a finished line that is wrong is damage, not a crash
    path = bad_file(tmp_path, HEADER + "\n" + ROW + ROW.replace("30.0", "hot"))
    with pytest.raises(RecordingError, match="line 3: temperature: 'hot'"):
        read_recording(path)


def test_missing_file_and_directory(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no such file"):
        read_recording(tmp_path / "nope.csv")
    with pytest.raises(RecordingError, match="a directory"):
        read_recording(tmp_path)


def test_a_long_garbage_field_is_refused(tmp_path: Path) -> None:
    path = bad_file(tmp_path, HEADER + "\n" + ROW.replace(",T", "," + "x" * 1000))
    with pytest.raises(RecordingError, match="line 2: label: a field longer than"):
        read_recording(path)


def test_writer_refusals(tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    path.write_text("precious")
    with pytest.raises(RecordingError, match="exists"):
        RecordingWriter(path)
    assert path.read_text() == "precious"
    with pytest.raises(RecordingError, match="metadata key"):
        RecordingWriter(tmp_path / "a.csv", {"bad key": 1})
    with pytest.raises(RecordingError, match="line break"):
        RecordingWriter(tmp_path / "b.csv", {"k": "two\nlines"})
    with pytest.raises(RecordingError, match="the writer's own"):
        RecordingWriter(tmp_path / "b.csv", {"format": "mine"})
    assert not (tmp_path / "b.csv").exists()
    with RecordingWriter(tmp_path / "c.csv") as w:
        base = columns(4)
        with pytest.raises(RecordingError, match="comma"):
            w.write_arrays(**(base | {"label": "a,b"}))
        with pytest.raises(RecordingError, match="not valid Unicode"):
            w.write_arrays(**(base | {"label": "\ud800"}))
        with pytest.raises(RecordingError, match="predictions=True"):
            w.write_arrays(**base, rpm_hat=1.0)
        with pytest.raises(RecordingError, match="no value for column"):
            w.write_row(t=0.0, motor=0)
        with pytest.raises(RecordingError, match="different lengths"):
            w.write_arrays(**(base | {"rpm": [1.0, 2.0]}))
        with pytest.raises(RecordingError, match="non-integers"):
            w.write_arrays(**(base | {"motor": 0.5}))
        with pytest.raises(RecordingError, match="not an integer"):
            w.write_row(t=0.0, motor=1.5, throttle=0, rpm=0, voltage=0, current=0, temperature=0)
        with pytest.raises(RecordingError, match="too large"):
            w.write_arrays(**(base | {"t": 1e12}))
        with pytest.raises(RecordingError, match="too large"):
            w.write_row(t=0.0, motor=1, throttle=0, rpm=1e300, voltage=0, current=0, temperature=0)
    with pytest.raises(RecordingError, match="closed"):
        w.write_arrays(**base)
    assert len(read_recording(tmp_path / "c.csv")) == 0  # nothing half-written


# -- random values ---------------------------------------------------------------------------

finite = st.floats(-1e6, 1e6, allow_nan=False)
value = st.one_of(finite, st.sampled_from([NAN, np.inf, -np.inf, 0.0, -0.0]))
label = st.text(
    st.characters(blacklist_characters=',"\r\n\x00', blacklist_categories=["Cs"]), max_size=6
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    rows=st.lists(
        st.tuples(finite, st.integers(0, 11), value, value, value, value, value, label),
        min_size=1,
        max_size=30,
    ),
    bulk=st.booleans(),
)
def test_random_values_round_trip(tmp_path: Path, rows: list[tuple[Any, ...]], bulk: bool) -> None:
    names = ("t", "motor", "throttle", "rpm", "voltage", "current", "temperature", "label")
    cols = {name: np.array([r[k] for r in rows]) for k, name in enumerate(names)}
    cols["t"] = np.abs(cols["t"])
    cols["label"] = np.array([r[-1] for r in rows], dtype=np.str_)
    path = tmp_path / "h.csv"
    with RecordingWriter(path, overwrite=True) as w:
        if bulk:
            w.write_arrays(**cols)
        else:
            for i in range(len(rows)):
                w.write_row(**{name: c[i].item() for name, c in cols.items()})
    rec = read_recording(path)
    assert len(rec) == len(rows)
    assert rec.skipped == 0
    for name, want in cols.items():
        assert_close(name, rec[name], want)


numeric_text = st.one_of(
    st.from_regex(r"\A-?[0-9]{1,9}(\.[0-9]{0,7})?\Z"),
    st.from_regex(r"\A[+-]?[0-9]{0,4}\.?[0-9]{1,4}([eE][+-]?[0-9]{1,2})?\Z"),
    st.sampled_from(["nan", "-inf", "inf", "NaN", "0", "-0.0", "007.50", "1" * 17, "9" * 19]),
)


@settings(max_examples=80, deadline=None)
@given(st.lists(numeric_text, min_size=1, max_size=40))
def test_reader_numbers_equal_python_float(texts: list[str]) -> None:
    # the reader's fast fixed-point path must agree with a general parser on any number text
    body = "".join(f"0,0,0,{x},0,0,0,0,T\n" for x in texts)
    rec: Recording = parse_recording((HEADER + "\n" + body).encode())
    want = np.array([float(x) for x in texts])
    np.testing.assert_array_equal(rec["rpm"], want)
    assert list(np.signbit(rec["rpm"])) == list(np.signbit(want))


field_bytes = st.lists(st.sampled_from(list(b"0123456789.-+eE \x00naifT\xff")), max_size=24)
garbage_row = st.lists(field_bytes.map(bytes), min_size=9, max_size=9).map(b",".join)


@settings(max_examples=300, deadline=None)
@given(
    st.one_of(
        st.binary(max_size=300),
        st.lists(garbage_row, min_size=1, max_size=5).map(
            lambda rows: (HEADER + "\n").encode() + b"\n".join(rows) + b"\n"
        ),
    )
)
def test_arbitrary_bytes_give_a_recording_or_a_recording_error(data: bytes) -> None:
    try:
        rec = parse_recording(data)
    except RecordingError:
        return
    for name in ("t", "rpm", "temperature"):  # what parsed is what NumPy's parser reads
        assert rec[name].dtype == np.float64


def test_records_are_frozen_slotted_and_pair_readings_with_setpoints() -> None:
    # the records of companion.telemetry, tested here where they are written
    assert celsius_from_kelvin(303.15) == pytest.approx(30.0)
    reading = EscReading(1.0, 2, 5000.0, 16.0, 4.0, 30.0, 0, 40)
    sample = MotorSample.pair(reading, Setpoint(0.99, 2, 0.5))
    assert sample == MotorSample(1.0, 2, 0.5, 5000.0, 16.0, 4.0, 30.0, 1.0 - 0.99)
    assert sample.measured == (5000.0, 16.0, 4.0, 30.0)
    with pytest.raises(AttributeError):
        sample.rpm = 1.0  # type: ignore[misc]
    assert not hasattr(sample, "__dict__")
    with pytest.raises(ValueError, match="motor 1"):
        MotorSample.pair(reading, Setpoint(0.99, 1, 0.5))
    with pytest.raises(ValueError, match="newer"):
        MotorSample.pair(reading, Setpoint(1.5, 2, 0.5))
