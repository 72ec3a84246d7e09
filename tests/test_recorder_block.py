"""The flight recorder's block path (issue 29): a block-recorded run replays to exactly the
decisions of the same run recorded per record, exports to the same CSV and input log, loses at
most the block in flight to kill -9, and refuses what it cannot hold."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.detect.assessment import Assessment
from companion.detect.engine import (
    ASSESSMENT_DTYPE,
    CONFLICT,
    HAS_ERROR_COUNT,
    INPUT_DTYPE,
    NODE_CHANGED_FLAG,
    READING,
    SETPOINT,
    SETPOINT_ELSEWHERE,
)
from companion.detect.stream import Pipeline
from companion.io.logs.flight_export import export
from companion.io.logs.input_log import InputLogError, InputRecord, read_input_log
from companion.io.logs.recording import read_recording
from companion.service.recorder import FlightRecorder, RecorderError
from companion.telemetry import EscReading, Setpoint

NAN, INF = math.nan, math.inf


def wall() -> float:
    return 1_797_000_000.0


@pytest.fixture(scope="module")
def pipeline_factory() -> Callable[[], Pipeline]:
    base = Pipeline.from_files()
    return lambda: Pipeline(base.predictor, base.calibration)


@pytest.fixture(scope="module")
def flight() -> NDArray[np.void]:
    """16 s of an FC-like flight, motor 1 stopping at 10 s, as the live path's inputs: each
    motor's set-point then its reading, flagged as the C decoder flags them."""
    runs = simulate_batch(
        [Scenario("flight", "motor_stop", 906, 16.0, onset_s=10.0, faulty_motor=1)], seed=906
    )
    arrays = [r.arrays for r in runs]
    order = sorted((float(a.t[i]), m, i) for m, a in enumerate(arrays) for i in range(len(a)))
    x = np.zeros(2 * len(order), INPUT_DTYPE)
    for k, (t, m, i) in enumerate(order):
        a = arrays[m]
        sp, r = x[2 * k], x[2 * k + 1]
        sp["kind"], sp["t"], sp["motor"], sp["throttle"], sp["node"] = (
            SETPOINT,
            t,
            m,
            a.throttle[i],
            -1,
        )
        r["kind"], r["t"], r["motor"], r["node"] = READING, t + 1e-4, m, 10 + m
        r["rpm"], r["voltage"], r["current"], r["temperature"] = a.measured[i]
        r["error_count"], r["flags"] = k // 1000, HAS_ERROR_COUNT
    return x


def stamps(x: NDArray[np.void]) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    return x["t"] + 1000.0, np.where(x["kind"] == READING, 50 + x["motor"], -1).astype(np.int32)


def as_objects(
    x: NDArray[np.void], st: NDArray[np.float64], pwr: NDArray[np.int32]
) -> list[InputRecord]:
    out: list[InputRecord] = []
    for r, s, p in zip(x, st.tolist(), pwr.tolist(), strict=True):
        if r["kind"] == READING:
            out.append(EscReading(
                float(r["t"]), int(r["motor"]), float(r["rpm"]), float(r["voltage"]),
                float(r["current"]), float(r["temperature"]), int(r["error_count"]), p, s,
                node=int(r["node"]),
            ))  # fmt: skip
        else:
            out.append(Setpoint(float(r["t"]), int(r["motor"]), float(r["throttle"]), s))
    return out


def record_per_record(
    d: Path, pipe: Pipeline, objs: list[InputRecord]
) -> tuple[FlightRecorder, list[Assessment]]:
    out: list[Assessment] = []
    with FlightRecorder(d, metadata={"vehicle": "x500"}, rotate_mb=0.4, clock_wall=wall) as rec:
        for o in objs:
            if isinstance(o, Setpoint):
                rec.setpoint(o)
                pipe.push_setpoint(o)
            else:
                assert isinstance(o, EscReading)
                rec.reading(o)
                a = pipe.push(o)
                rec.assessment(a)
                out.append(a)
    return rec, out


def record_blocks(d: Path, pipe: Pipeline, x: NDArray[np.void], size: int) -> FlightRecorder:
    st, pwr = stamps(x)
    with FlightRecorder(d, metadata={"vehicle": "x500"}, rotate_mb=0.4, clock_wall=wall) as rec:
        for lo in range(0, len(x), 2 * size):
            part = x[lo : lo + 2 * size]
            result = pipe.step(part)
            rec.block(part, st[lo : lo + 2 * size], pwr[lo : lo + 2 * size], result.assessments)
    return rec


def replay(pipe: Pipeline, paths: list[Path]) -> list[Assessment]:
    out = []
    for p in paths:
        with read_input_log(p) as reader:
            for r in reader:
                if isinstance(r, Setpoint):
                    pipe.push_setpoint(r)
                elif isinstance(r, EscReading):
                    out.append(pipe.push(r))
    return out


def test_a_block_recorded_run_replays_and_exports_as_the_per_record_one(
    tmp_path: Path, pipeline_factory: Callable[[], Pipeline], flight: NDArray[np.void]
) -> None:
    objs = as_objects(flight, *stamps(flight))
    per, live = record_per_record(tmp_path / "per", pipeline_factory(), objs)
    blk = record_blocks(tmp_path / "blk", pipeline_factory(), flight, 10)
    assert len(per.files) >= 2
    assert len(blk.files) >= 2
    assert blk.stats["rows"] == per.stats["rows"] == len(live)
    assert blk.stats["records"] == per.stats["records"] == len(objs)
    assert "fault" in {a.state for a in live}
    # the same decisions, bit for bit, from either file
    by_block = replay(pipeline_factory(), blk.files)
    by_record = replay(pipeline_factory(), per.files)
    assert [repr(a) for a in by_block] == [repr(a) for a in by_record] == [repr(a) for a in live]
    # every record of the input log comes back, the provenance the block holds included
    back = [r for p in blk.files for r in read_input_log(p)]
    assert [repr(r) for r in back] == [repr(r) for r in objs]
    # the exported CSV: the per-record CSV's rows, the states of the live run
    csv_states: list[str] = []
    for p in blk.files:
        csv_b, log_b, skipped = export(p, tmp_path / "out_blk")
        assert skipped == 0
        q = per.files[blk.files.index(p)] if len(per.files) == len(blk.files) else None
        if q is not None:
            csv_p, log_p, _ = export(q, tmp_path / "out_per")
            assert csv_b.read_bytes() == csv_p.read_bytes()
            assert log_b.read_bytes() == log_p.read_bytes()
        csv_states += list(read_recording(csv_b)["state"])
    assert csv_states == [a.state for a in live]


def test_a_block_keeps_every_field_exactly(tmp_path: Path) -> None:
    x = np.zeros(4, INPUT_DTYPE)
    x["kind"] = [SETPOINT_ELSEWHERE, READING, READING, READING]
    x["t"] = [0.1 + 0.2, 1 / 3, 5e-324, -0.0]
    x["motor"] = [0, 1, 2, 3]
    x["throttle"] = [NAN, 0, 0, 0]
    x["rpm"] = [0, INF, -INF, 1e30]
    x["voltage"] = [0, NAN, 1.7976931348623157e308, 16.0]
    x["flags"] = [0, CONFLICT | HAS_ERROR_COUNT, NODE_CHANGED_FLAG, HAS_ERROR_COUNT]
    x["error_count"] = [0, 2**40, 7, 0]
    x["node"] = [-1, 21, 22, 23]
    a = np.zeros(3, ASSESSMENT_DTYPE)
    a["t"], a["motor"], a["state"] = x["t"][1:], x["motor"][1:], 0
    a["predicted"] = NAN
    a["errors"][2] = [1e30, -INF, NAN]
    with FlightRecorder(tmp_path, metadata={}, clock_wall=wall) as rec:
        rec.block(x, np.array([NAN, 1.0, 2.0, 3.0]), np.array([-1, 127, 0, 50], np.int32), a)
    sp, r1, r2, r3 = list(read_input_log(rec.path))
    assert repr(sp) == repr(Setpoint(0.1 + 0.2, 0, NAN, NAN))
    assert isinstance(r1, EscReading)
    assert isinstance(r2, EscReading)
    assert isinstance(r3, EscReading)
    assert (r1.rpm, repr(r1.voltage), r1.error_count, r1.power_rating_pct) == (
        INF,
        "nan",
        2**40,
        127,
    )
    assert (r1.source_check, r2.source_check, r3.source_check) == (
        "conflicting_sources",
        "node_changed",
        "",
    )
    assert (r2.t, r2.voltage, r3.t, math.copysign(1, r3.t)) == (
        5e-324,
        1.7976931348623157e308,
        0.0,
        -1.0,
    )
    assert (r1.node, r2.node, r3.node) == (21, 22, 23)
    csv, _, _ = export(rec.path)
    rows = [line.split(",") for line in csv.read_text().splitlines() if line[0].isdigit()]
    assert [(r[1], r[3], r[4], r[7]) for r in rows] == [
        ("1", "inf", "nan", str(2**40)),
        ("2", "-inf", "inf", "7"),
        ("3", "inf", "16.0000", "0"),
    ]  # 1e30 and 1.8e308: beyond the CSV's fixed point, written as the infinity
    assert rows[2][14:17] == ["inf", "-inf", "nan"]
    assert len(read_recording(csv)) == 3


def test_blocks_it_cannot_hold_are_refused_at_once(tmp_path: Path) -> None:
    x = np.zeros(2, INPUT_DTYPE)
    x["kind"] = [SETPOINT, READING]
    a = np.zeros(1, ASSESSMENT_DTYPE)
    st, pwr = np.zeros(2), np.zeros(2, np.int32)
    with FlightRecorder(tmp_path, metadata={}, clock_wall=wall) as rec:
        with pytest.raises(RecorderError, match="assessments for 1 readings"):
            rec.block(x, st, pwr, a[:0])
        with pytest.raises(RecorderError, match="stamps"):
            rec.block(x, st[:1], pwr, a)
        with pytest.raises(RecorderError, match="INPUT_DTYPE"):
            rec.block(np.zeros(2, [("t", "f8")]), st, pwr, a)
        y = x.copy()
        y["kind"][0] = 99
        with pytest.raises(RecorderError, match="readings and set-points only"):
            rec.block(y, st, pwr, a)
        rec.block(x[:0], st[:0], pwr[:0], a[:0])  # nothing to record: nothing written
        assert rec.stats["records"] == rec.stats["rows"] == 0
        rec.block(x, st, pwr, a)
        assert (rec.stats["records"], rec.stats["rows"]) == (2, 1)


def test_io_errors_of_a_block_are_counted_never_raised(tmp_path: Path) -> None:
    clock = [0.0]
    x = np.zeros(2, INPUT_DTYPE)
    x["kind"] = [SETPOINT, READING]
    a = np.zeros(1, ASSESSMENT_DTYPE)
    st, pwr = np.zeros(2), np.zeros(2, np.int32)
    d = tmp_path / "rec"
    rec = FlightRecorder(d, metadata={}, clock_wall=wall, clock=lambda: clock[0])
    rec.path.unlink()
    d.rmdir()
    (tmp_path / "rec").write_text("a file where the directory was")
    rec._close_file()  # the card went away: the next file cannot be made
    rec.seq += 1
    rec._start_file()
    rec.block(x, st, pwr, a)
    assert rec.stats["write_errors"] == 1
    assert rec.stats["dropped"] == 3
    assert rec.health["state"] == "failing"
    rec.block(x, st, pwr, a)  # within retry_s: dropped without a try
    assert rec.stats["write_errors"] == 1
    assert rec.stats["dropped"] == 6
    (tmp_path / "rec").unlink()
    clock[0] = 2.0
    rec.block(x, st, pwr, a)
    assert rec.health["state"] == "ok"
    assert rec.stats["rows"] == 1
    rec.close()


def test_a_torn_or_damaged_chunk(tmp_path: Path) -> None:
    x = np.zeros(2, INPUT_DTYPE)
    x["kind"] = [SETPOINT, READING]
    a = np.zeros(1, ASSESSMENT_DTYPE)
    with FlightRecorder(tmp_path / "r", metadata={}, clock_wall=wall) as rec:
        for k in range(3):
            x["t"] = k
            rec.block(x, np.zeros(2), np.zeros(2, np.int32), a)
    data = rec.path.read_bytes()
    chunk = (len(data) - data.index(b"\n") - 1) // 3

    def read(raw: bytes) -> tuple[int, int]:
        p = tmp_path / "x.flight"
        p.write_bytes(raw)
        with read_input_log(p) as reader:
            n = len(list(reader))
            return n, reader.skipped

    assert read(data) == (6, 0)
    assert read(data[:-1]) == (4, 1)  # the last block cut short: dropped, counted
    assert read(data[: -chunk + 10]) == (4, 1)  # its header only, in part
    assert read(data + b"\x00" * 4096) == (6, 1)  # a power cut's NUL padding
    bad = bytearray(data)
    bad[-5] ^= 0xFF  # the last chunk's payload damaged (half on the card): a torn tail
    assert read(bytes(bad)) == (4, 1)
    bad = bytearray(data)
    bad[-chunk - 5] ^= 0xFF  # one before the last: damage, named
    with pytest.raises(InputLogError, match="CRC"):
        read(bytes(bad))
    with pytest.raises(InputLogError, match="not a chunk"):
        read(data[:-chunk] + b"garbage!" * 10 + data[-chunk:])


def test_kill_9_loses_at_most_the_block_in_flight(tmp_path: Path) -> None:
    script = textwrap.dedent(
        f"""
        import sys
        import numpy as np
        from companion.detect.engine import ASSESSMENT_DTYPE, INPUT_DTYPE, READING, SETPOINT
        from companion.service.recorder import FlightRecorder
        rec = FlightRecorder({str(tmp_path)!r}, metadata={{}})
        print(rec.path, flush=True)
        x = np.zeros(80, INPUT_DTYPE)
        x["kind"][0::2], x["kind"][1::2] = SETPOINT, READING
        a = np.zeros(40, ASSESSMENT_DTYPE)
        st, pwr = np.zeros(80), np.zeros(80, np.int32)
        for k in range(1_000_000):
            x["t"] = k
            rec.block(x, st, pwr, a)
            print(k, flush=True)  # acknowledged: block() returned
        """
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, env=env, text=True
    )
    assert proc.stdout is not None
    path = Path(proc.stdout.readline().strip())
    acked = -1
    deadline = time.monotonic() + 60
    while acked < 200 and time.monotonic() < deadline:
        acked = int(proc.stdout.readline())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    for line in proc.stdout:  # acknowledged before it died
        acked = int(line)
    proc.stdout.close()
    assert acked >= 200
    with read_input_log(path) as reader:
        ts = sorted({r.t for r in reader})
    # every acknowledged block is there, whole; at most the one in flight beyond it
    assert ts[: acked + 1] == list(map(float, range(acked + 1)))
    assert len(ts) in (acked + 1, acked + 2)


def test_a_record_given_alone_is_a_block_of_one(tmp_path: Path) -> None:
    """The per-record methods' chunks, packed by hand, hold the bytes NumPy gives the same
    input, so the two paths write one format; what the layout cannot hold is refused and
    counted, never raised."""
    r = EscReading(1 / 3, 2, -INF, NAN, 5e-324, 31.5, 2**40, 127, 0.1 + 0.2, node=42,
                   source_check="node_changed")  # fmt: skip
    sp = Setpoint(0.25, 3, NAN, -0.0)
    with FlightRecorder(tmp_path, metadata={}, clock_wall=wall) as rec:
        rec.reading(r)
        rec.setpoint(sp)
        rec.reading(EscReading(0.0, 1, 0.0, 0.0, 0.0, 0.0, 2**63, 0))  # beyond <i8: refused
        rec.reading(EscReading(0.0, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, source_check="what"))
        rec.setpoint(Setpoint(0.0, 1, "half"))  # type: ignore[arg-type]
        stats = rec.stats
    assert (stats["records"], stats["rejected"], stats["dropped"]) == (2, 3, 0)
    x = np.zeros(2, INPUT_DTYPE)
    x["kind"], x["t"], x["motor"] = [READING, SETPOINT], [r.t, sp.t], [r.motor, sp.motor]
    x["rpm"][0], x["voltage"][0], x["current"][0], x["temperature"][0] = -INF, NAN, 5e-324, 31.5
    x["error_count"][0], x["flags"][0] = 2**40, NODE_CHANGED_FLAG | HAS_ERROR_COUNT
    x["node"], x["throttle"][1] = [42, -1], NAN
    expected = [
        np.concatenate([x[k : k + 1].view(np.uint8), np.array([s], "<f8").view(np.uint8),
                        np.array([p], "<i4").view(np.uint8)]).tobytes()
        for k, s, p in ((0, 0.1 + 0.2, 127), (1, -0.0, -1))
    ]  # fmt: skip
    data = rec.path.read_bytes()
    body = data[data.index(b"\n") + 1 :]
    assert [body[24:116], body[140:232]] == expected
    back = list(read_input_log(rec.path))
    assert [repr(b) for b in back] == [repr(r), repr(sp)]


def test_a_header_whose_layout_lacks_a_field_is_named(tmp_path: Path) -> None:
    with FlightRecorder(tmp_path / "r", metadata={}, clock_wall=wall) as rec:
        rec.setpoint(Setpoint(0.0, 0, 0.5))
    data = rec.path.read_bytes()
    bad = tmp_path / "bad.flight"
    bad.write_bytes(data.replace(b'["node","<i4"', b'["nodf","<i4"', 1))
    with pytest.raises(InputLogError, match="a damaged flight-log header"):
        read_input_log(bad)
