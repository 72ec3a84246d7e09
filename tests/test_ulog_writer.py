"""The replay benchmark's ULog writer (companion/bench/speed/ulog_writer.py) and its flight files:
what it writes, the project's reader (pyulog, companion.io.logs) reads back, value for value; and
the benchmark's new path (the compiled engine over the log's arrays) decides what the old path
(each record through the session loop) decides, on both files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.bench.speed.replay_files import FlightFiles, copies, csv_head, flight_files
from companion.bench.speed.replay_speed import engine_inputs, session_loop
from companion.bench.speed.ulog_writer import PX4_FORMATS, UlogWriter, px4_flight
from companion.core.assemble import build_pipeline
from companion.io.logs.recording import read_recording
from companion.io.logs.sources import load
from companion.io.logs.ulog import read_ulog
from companion.kinds import STATES

SHARED_LOG = Path(__file__).resolve().parents[1].parent / "shared/data/ulog/sample_px4_events.ulg"


def _flight(n: int = 500, motors: int = 4) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    t = 0.5 + 0.01 * np.arange(n)
    u = np.clip(np.linspace(0.0, 0.8, n)[:, None] + 0.01 * np.arange(motors), 0.0, 1.0)
    esc = {
        "rpm": 8000.0 * u,
        "voltage": 16.0 - u,
        "current": 20.0 * u,
        "temperature": 30.0 + u,
        "error_count": np.tile(np.arange(n)[:, None] // 100, (1, motors)).astype(np.float64),
    }
    return t, u, esc


def _writer() -> UlogWriter:
    w = UlogWriter()
    for name, fields in PX4_FORMATS.items():
        w.format(name, fields)
    return w


def test_records_leave_out_the_trailing_padding() -> None:
    w = _writer()
    # PX4 v1.14's sizes: esc_status 16 + 8 x 40 (the nested padding stays), actuator_motors
    # 8 + 8 + 48 + 2 (its 6 trailing padding bytes are not logged)
    assert w.dtype("esc_status").itemsize == 336
    assert w.dtype("esc_report", strip=False).itemsize == 40
    assert w.dtype("actuator_motors").itemsize == 66
    with pytest.raises(ValueError, match="records are"):
        w.add("esc_status", np.zeros(3, w.dtype("actuator_motors")))


def test_the_reader_reads_back_what_was_written(tmp_path: Path) -> None:
    t, u, esc = _flight()
    log = read_ulog(px4_flight(tmp_path / "f.ulg", t, u, esc, start_us=5_000_000))
    assert (log.start_us, log.truncated, log.corrupt, log.diagnostics) == (
        5_000_000,
        False,
        False,
        (),
    )
    assert dict(log.parameters) == {"MAV_TYPE": 2, "CA_ROTOR_COUNT": 4}
    assert log.multicopter() is True
    rates = {i.name: i.rate_hz for i in log.topics}
    assert rates["esc_status"] == pytest.approx(100.0)
    assert rates["vehicle_local_position"] == pytest.approx(10.0)
    s = log.esc_status()
    assert s is not None
    assert (s.esc_count, s.actuator_function) == (4, (101, 102, 103, 104))
    np.testing.assert_allclose(s.t, t)
    np.testing.assert_array_equal(s.rpm, np.round(esc["rpm"]))
    np.testing.assert_allclose(s.voltage, esc["voltage"], rtol=1e-6)
    np.testing.assert_allclose(s.current, esc["current"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(s.temperature, esc["temperature"], rtol=1e-6)
    np.testing.assert_array_equal(s.error_count, esc["error_count"])
    assert s.online.all()
    th = log.motor_throttle()
    assert (th.source, th.channels) == ("actuator_motors", (0, 1, 2, 3))
    np.testing.assert_allclose(th.t, t - 0.002)
    np.testing.assert_allclose(th.throttle, u, atol=1e-6)
    pwm = log.motor_throttle("actuator_outputs")
    assert pwm.channels == (0, 1, 2, 3)
    np.testing.assert_allclose(pwm.throttle, u, atol=1e-5)
    states = log.vehicle_states()
    assert all(v.armed for v in states)
    in_air = [v.t for v in states if v.in_air]
    assert in_air
    takeoff = t[np.argmax(u.mean(axis=1) > 0.3)]
    assert takeoff <= min(in_air) < takeoff + 1.0  # vehicle_land_detected at 1 Hz


def test_data_messages_are_in_time_order(tmp_path: Path) -> None:
    w = _writer()
    late = w.records("vehicle_land_detected", 2)
    late["timestamp"] = [3_000_000, 4_000_000]
    early = w.records("vehicle_land_detected", 1)
    early["timestamp"] = [2_000_000]
    w.add("vehicle_land_detected", late)
    w.add("vehicle_land_detected", early, multi_id=1)
    log = read_ulog(w.write(tmp_path / "o.ulg"))
    assert log.instances("vehicle_land_detected") == (0, 1)
    assert log.duration_s == pytest.approx(3.0)


def test_the_format_matches_px4s_own_log() -> None:
    if not SHARED_LOG.is_file():
        pytest.skip(f"{SHARED_LOG} is absent (CI lays shared/ beside the clone)")
    real = read_ulog(SHARED_LOG)._ulog
    w = _writer()
    for topic in ("esc_status", "actuator_motors"):
        data = next(d for d in real.data_list if d.name == topic)
        ours = np.zeros(1, w.dtype(topic))
        flat = _flat_names(ours.dtype)
        assert flat == [f.field_name for f in data.field_data], topic


def _flat_names(dtype: np.dtype, prefix: str = "") -> list[str]:
    """Field names as pyulog flattens them: ``esc[0].esc_rpm``, ``control[3]``."""
    out: list[str] = []
    assert dtype.names is not None
    for name in dtype.names:
        sub = dtype.fields[name][0]  # type: ignore[index]
        base, shape = (sub.base, sub.shape) if sub.shape else (sub, ())
        keys = [f"{prefix}{name}[{i}]" for i in range(shape[0])] if shape else [prefix + name]
        for key in keys:
            out += _flat_names(base, key + ".") if base.names else [key]
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> FlightFiles:
    return flight_files(tmp_path_factory.mktemp("flight"), 6.0)


def test_the_benchmark_flight_files(tmp_path: Path, files: FlightFiles) -> None:
    assert files.simulate_s > 0
    again = flight_files(files.csv.parent, 6.0)
    assert (again.csv, again.simulate_s) == (files.csv, 0.0)  # found, not simulated again
    rec = read_recording(files.csv)
    assert rec.motors == (0, 1, 2, 3)
    assert np.all(np.diff(rec["t"]) >= 0)
    csv, ulog = load(files.csv), load(files.ulog)
    assert (csv.n_motors, ulog.n_motors) == (4, 4)
    assert ulog.esc is not None
    assert csv.samples is not None
    # one esc_status per 10 ms: every motor in each
    assert len(ulog.esc) == 4 * len(np.unique(ulog.esc.t))
    assert abs(len(ulog.esc) - len(csv.samples)) < 0.05 * len(csv.samples)
    # the ULog's readings are the CSV's newest reading of the motor at each tick
    for m in range(4):
        mine = csv.samples.motor == m
        tc, rc = csv.samples.t[mine], csv.samples.rpm[mine]
        te, re_ = ulog.esc.t[ulog.esc.motor == m], ulog.esc.rpm[ulog.esc.motor == m]
        k = np.searchsorted(tc, te + 5e-7, side="right") - 1
        np.testing.assert_allclose(re_, np.round(rc[k]), atol=1.0)
    batch = copies(files.csv, tmp_path / "batch", 3)
    assert len(list(batch.iterdir())) == 3
    head = read_recording(csv_head(files.csv, tmp_path / "head.csv", 40))
    assert len(head) == 40


@pytest.mark.parametrize("fmt", ["csv", "ulog"])
def test_the_new_path_decides_as_the_old(files: FlightFiles, fmt: str) -> None:
    log = load(files.csv if fmt == "csv" else files.ulog)
    old = session_loop(log, build_pipeline(None, None, log.n_motors))
    run = build_pipeline(None, None, log.n_motors).run(engine_inputs(log))
    assert len(old) > 2000
    assert [STATES[c] for c in run.assessments["state"].tolist()] == old
