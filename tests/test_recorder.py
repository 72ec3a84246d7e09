"""The flight recorder: naming, CSV rows (exported) readable by the recording reader, every
record handed to the OS as it is given, rotation and retention, kill -9, and I/O errors that
never stop the caller. The block path's own tests: tests/test_recorder_block.py."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from companion.detect.assessment import Assessment, Event
from companion.io.logs.flight_export import export
from companion.io.logs.flight_log import FlightLogReader
from companion.io.logs.input_log import read_input_log
from companion.io.logs.recording import read_recording
from companion.service.recorder import NAME_PATTERN, FlightRecorder, RecorderError
from companion.telemetry import EscReading, Setpoint

NAN, INF = math.nan, math.inf
WALL = 1_797_000_000.0  # 2026-12-11T14:40:00Z


def wall() -> float:
    return WALL


class Clock:
    """A monotonic clock the test advances."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def assessment(k: int, motor: int = 0, state: str = "ok") -> Assessment:
    t = k * 0.01
    return Assessment(
        t,
        motor,
        state,
        0.4 + motor * 0.01,
        (6000.0 + k, 16.0, 4.2, 31.5),
        (6001.0 + k, 16.01, 4.19, 31.4),
        (6002.0 + k, 16.02, 4.18, 31.3),
        (1.5e-4, 2.5e-3, 1e-3),
        (0.01, 0.02),
        (),
        "",
        0.004,
    )


def rows_of(path: Path) -> dict[str, np.ndarray]:
    """The CSV rows a flight log holds, as columns (the values exact: no CSV rounding)."""
    with FlightLogReader(path) as reader:
        parts = list(reader.rows())
    if not parts:
        return {"t": np.zeros(0)}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def records_of(path: Path) -> list[object]:
    with read_input_log(path) as reader:
        return list(reader)


def test_files_are_named_per_power_on_and_rows_read_back(tmp_path: Path) -> None:
    meta = {"vehicle": "x500", "model": "x500_v1", "model_fingerprint": "ab" * 32}
    with FlightRecorder(tmp_path / "rec", metadata=meta, clock_wall=wall) as rec:
        path = rec.path
        assert re.fullmatch("20261211T144000Z-000-[0-9a-z]{8}\\.flight", path.name)
        assert NAME_PATTERN.match(path.name)
        assert rec.files == [path]
        rec.reading(EscReading(0.0, 1, 6000.0, 16.0, 4.2, 31.5, 7, 50))
        for k in range(10):
            rec.assessment(assessment(k, k % 2), label="T")
        garbage = Assessment(
            0.2, 1, "sensor_invalid", NAN, (1e30, NAN, -INF, 31.0), (NAN,) * 4, (NAN,) * 4,
            (NAN, NAN, NAN), (), (), "", INF,
        )  # fmt: skip
        rec.assessment(garbage, label="a,b")
        stats = rec.stats
    assert stats["rows"] == 11
    assert stats["files"] == 1
    assert stats["bytes"] == path.stat().st_size
    assert stats["write_errors"] == stats["dropped"] == 0
    csv, log, skipped = export(path, tmp_path / "out")
    assert (csv.name, log.name, skipped) == (
        path.name.replace(".flight", ".csv"),
        path.name.replace(".flight", ".inputs.jsonl"),
        0,
    )
    r = read_recording(csv)
    assert len(r) == 11
    assert r.has_predictions
    assert r.metadata["vehicle"] == "x500"
    assert r.metadata["seq"] == 0.0
    assert r.metadata["input_log"] == log.name
    assert r.metadata["source"] == "live"
    assert list(r["motor"]) == [k % 2 for k in range(10)] + [1]
    assert np.allclose(r["rpm"][:10], 6000.0 + np.arange(10))
    assert np.allclose(r["rpm_hat"][:10], 6001.0 + np.arange(10))
    assert np.allclose(r["e_power"][:10], 2.5e-3)
    assert np.allclose(r["setpoint_age"][:10], 0.004)
    assert list(r["state"]) == ["ok"] * 10 + ["sensor_invalid"]
    # the ESC's error counter comes from the newest reading of that ESC
    assert list(r["error_count"]) == [0, 7] * 5 + [7]
    # a garbage frame keeps its row: too large becomes infinite, the format's text is kept
    assert r["rpm"][10] == INF
    assert math.isnan(r["voltage"][10])
    assert r["current"][10] == -INF
    assert r["setpoint_age"][10] == INF
    assert r["label"][10] == "a_b"


def test_every_record_is_written_as_it_is_given(tmp_path: Path) -> None:
    with FlightRecorder(tmp_path, metadata={}, clock_wall=wall) as rec:
        for k in range(50):
            rec.assessment(assessment(k))
            rec.setpoint(Setpoint(k * 0.01, 0, 0.5))
            rec.record("event", k * 0.01, motor=0, kind="warning")
            # read while the recorder holds the file open: everything is there already
            assert len(rows_of(rec.path)["t"]) == k + 1
            assert len(records_of(rec.path)) == 2 * (k + 1)
        with FlightLogReader(rec.path) as reader:
            assert len(list(reader)) == 100
            assert reader.skipped == 0
            assert reader.chunks == 150  # one chunk per call: nothing held back
        assert len(read_recording(export(rec.path, tmp_path / "out")[0])) == 50


def test_rotation_starts_numbered_files_with_the_metadata_repeated(tmp_path: Path) -> None:
    n = 3000
    with FlightRecorder(
        tmp_path, metadata={"vehicle": "x500"}, rotate_mb=0.1, clock_wall=wall
    ) as rec:
        for k in range(n):
            rec.setpoint(Setpoint(k * 0.01, 0, 0.5))
            rec.assessment(assessment(k))
        files = list(rec.files)
        stats = rec.stats
    assert len(files) >= 4
    total_rows, total_records = 0, 0
    for seq, path in enumerate(files):
        assert f"-{seq:03d}-" in path.name
        # a file ends at the first chunk past 0.1 MB (the size is looked at after each one)
        assert path.stat().st_size < 0.1e6 + 256
        r = read_recording(export(path, tmp_path / "out")[0])
        assert r.metadata["seq"] == seq
        assert r.metadata["vehicle"] == "x500"
        total_rows += len(r)
        with read_input_log(path) as reader:
            assert reader.header["metadata"]["seq"] == seq
            assert reader.header["metadata"]["vehicle"] == "x500"
            total_records += sum(1 for _ in reader)
    assert total_rows == total_records == n
    assert stats["files"] == len(files)
    assert stats["bytes"] == sum(p.stat().st_size for p in files)


def fake_recording(directory: Path, stamp: str, mtime: float, *, pair: bool) -> list[Path]:
    """0.4 MB of an old power-on: a CSV and input-log pair (what the recorder wrote before
    its files went binary) or a .flight file."""
    suffixes = (".csv", ".inputs.jsonl") if pair else (".flight",)
    paths = [directory / f"{stamp}-000-0badb00t{suffix}" for suffix in suffixes]
    for p in paths:
        p.write_bytes(b"x" * (400_000 // len(paths)))
        os.utime(p, (mtime, mtime))
    return paths


def test_retention_deletes_the_oldest_files_never_the_current(tmp_path: Path) -> None:
    old = [
        fake_recording(
            tmp_path, f"2026010{d}T000000Z", WALL - 86_400 * (10 - d), pair=d in (1, 3, 4)
        )
        for d in range(1, 6)
    ]  # five old power-ons, 0.4 MB each, the first the least recently written
    unrelated = tmp_path / "notes.txt"
    unrelated.write_bytes(b"y" * 3_000_000)
    with FlightRecorder(tmp_path, metadata={}, keep_mb=1.0, rotate_mb=0.2, clock_wall=wall) as rec:
        # at start: 2 MB of old recordings and a new file, 1 MB kept: the three oldest go,
        # a pair as a whole
        assert [all(p.exists() for p in rec_) for rec_ in old] == [False] * 3 + [True] * 2
        assert not any(p.exists() for rec_ in old[:3] for p in rec_)
        for k in range(10_000):  # about 2.7 MB
            rec.assessment(assessment(k))
            rec.setpoint(Setpoint(k * 0.01, 0, 0.5))
        current = rec.path
        stats = rec.stats
    assert current.exists()
    assert unrelated.exists()  # not the recorder's: never touched
    kept = [p for p in tmp_path.iterdir() if NAME_PATTERN.match(p.name)]
    assert sum(p.stat().st_size for p in kept) <= 1_000_000 + 200_000  # + the file filling up
    assert not any(p.exists() for rec_ in old for p in rec_)
    assert stats["deleted"] >= 10
    # the newest of this power-on's files survive, in order
    seqs = sorted({int(NAME_PATTERN.match(p.name).group(2)) for p in kept})  # type: ignore[union-attr]
    assert seqs == list(range(seqs[0], len(rec.files)))
    assert seqs[0] > 0  # this power-on's own first files went too
    assert all(p.suffix == ".flight" for p in kept)


def test_a_restart_in_the_same_second_continues_the_numbering(tmp_path: Path) -> None:
    with FlightRecorder(tmp_path, metadata={}, clock_wall=wall) as first:
        first.assessment(assessment(0))
    with FlightRecorder(tmp_path, metadata={}, clock_wall=wall) as second:
        second.assessment(assessment(1))
        assert second.path != first.path
        assert "-001-" in second.path.name
    assert len(rows_of(first.path)["t"]) == len(rows_of(second.path)["t"]) == 1


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    for kw, problem in [
        ({"rotate_mb": 0}, "rotate_mb 0"),
        ({"rotate_mb": math.nan}, "rotate_mb nan"),
        ({"rotate_mb": 64, "keep_mb": 10}, "keep_mb 10: at least rotate_mb"),
        ({"retry_s": 0}, "retry_s 0"),
    ]:
        with pytest.raises(RecorderError, match=problem):
            FlightRecorder(tmp_path, metadata={}, **kw)  # type: ignore[arg-type]
    for meta, problem in [
        ({"bad key": "x"}, "key 'bad key'"),
        ({"seq": 1}, "'seq' is the recorder's own"),
        ({"x": True}, "'x': a str, int or float, not bool"),
        ({"x": "a\nb"}, "line break"),
    ]:
        with pytest.raises(RecorderError, match=problem):
            FlightRecorder(tmp_path, metadata=meta)  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []  # refused before any file was made


def test_lines_after_close_are_dropped_and_counted(tmp_path: Path) -> None:
    rec = FlightRecorder(tmp_path, metadata={}, clock_wall=wall)
    rec.close()
    rec.close()
    rec.assessment(assessment(0))
    rec.setpoint(Setpoint(0.0, 0, 0.5))
    assert rec.closed
    assert (rec.stats["rows"], rec.stats["records"], rec.stats["dropped"]) == (0, 0, 2)


def test_an_unusable_directory_is_counted_retried_and_recovered(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "sd"
    blocker.write_text("a file where the directory should be")  # ENOTDIR, even for root
    clock = Clock()
    rec = FlightRecorder(blocker / "rec", metadata={}, clock=clock, retry_s=1.0, clock_wall=wall)
    for k in range(100):  # 1 s of samples: one attempt per file at start, then none
        clock.t = k * 0.01
        rec.assessment(assessment(k))
        rec.setpoint(Setpoint(k * 0.01, 0, 0.5))
    stats = rec.stats
    assert stats["write_errors"] == 1  # the file's opening, once
    assert stats["dropped"] == 1 + 200  # (the opening counts the record it was for)
    assert stats["rows"] == stats["records"] == 0
    errors = [r for r in caplog.records if "cannot write" in r.getMessage()]
    assert len(errors) == 1  # logged once, not per record
    clock.t = 1.5  # a retry is due, and still fails
    rec.assessment(assessment(150))
    assert rec.stats["write_errors"] == 2
    blocker.unlink()  # the card is back
    clock.t = 2.6
    for k in range(260, 270):
        rec.assessment(assessment(k))
        rec.setpoint(Setpoint(k * 0.01, 0, 0.5))
    rec.close()
    assert rec.stats["rows"] == rec.stats["records"] == 10
    assert len(read_recording(export(rec.path, tmp_path / "out")[0])) == 10
    assert len(records_of(rec.path)) == 10
    recovered = [r for r in caplog.records if "again after" in r.getMessage()]
    assert len(recovered) == 1


CHILD = textwrap.dedent(
    """
    import os, sys, signal, json, resource
    from pathlib import Path
    from companion.detect.assessment import Assessment
    from companion.service.recorder import FlightRecorder
    from companion.telemetry import Setpoint

    directory = Path(sys.argv[1])
    limit, n_max, ack = (int(a) for a in sys.argv[2:5])
    if limit:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of death, as a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    from companion.service.logs import setup_logging
    setup_logging("info", "json")
    q = (6000.0, 16.0, 4.2, 31.5)
    rec = FlightRecorder(directory, metadata={"vehicle": "x500"}, rotate_mb=1000, keep_mb=1000,
                         clock=lambda: k * 0.01, clock_wall=lambda: 1797000000.0)
    for k in range(n_max):  # bounded: the test kills it long before, or it ends by itself
        rec.setpoint(Setpoint(k * 0.01, 0, 0.5))
        rec.assessment(Assessment(k * 0.01, 0, "ok", 0.5, q, q, q, (0.0, 0.0, 0.0), ()))
        if ack:
            os.write(ack, k.to_bytes(4, "little"))
    rec.close()
    print(json.dumps(rec.stats))
    """
)


def run_child(directory: Path, limit: int, n_max: int, ack: int = 0) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, str(directory), str(limit), str(n_max), str(ack)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        pass_fds=(ack,) if ack else (),
    )


def test_kill_9_loses_at_most_the_last_record(tmp_path: Path) -> None:
    read_fd, write_fd = os.pipe()
    child = run_child(tmp_path, 0, 2_000_000, write_fd)
    os.close(write_fd)
    acked = b""
    try:
        deadline = time.monotonic() + 60.0  # a bound on a broken child, not a timing
        while len(acked) < 4 * 3000 and time.monotonic() < deadline:
            chunk = os.read(read_fd, 65536)
            if not chunk:
                break
            acked += chunk
        assert len(acked) >= 4 * 3000, child.stderr.read() if child.stderr else b""
        os.kill(child.pid, signal.SIGKILL)
        while chunk := os.read(read_fd, 65536):  # what it acknowledged before dying
            acked += chunk
    finally:
        os.close(read_fd)
        child.kill()
        child.communicate()
    assert child.returncode == -signal.SIGKILL
    last = int.from_bytes(acked[len(acked) // 4 * 4 - 4 : len(acked) // 4 * 4], "little")
    (path,) = tmp_path.glob("*.flight")
    t = rows_of(path)["t"]
    # every row acknowledged is on disk, and at most the one being written beyond it
    assert len(t) in (last + 1, last + 2)
    assert np.array_equal(t, np.arange(len(t)) * 0.01)  # exact: the doubles themselves
    with read_input_log(path) as reader:
        sp = list(reader)
        assert reader.skipped in (0, 1)
    assert len(sp) in (last + 1, last + 2)
    assert [s.t for s in sp] == [k * 0.01 for k in range(len(sp))]


def test_a_full_disk_is_counted_logged_once_and_never_stops_the_writer(tmp_path: Path) -> None:
    # RLIMIT_FSIZE makes every write beyond 40 kB fail as a full disk would (EFBIG)
    child = run_child(tmp_path, 40_000, 3000)
    out, err = child.communicate(timeout=120)
    assert child.returncode == 0, err.decode()
    stats = json.loads(out)
    assert stats["write_errors"] > 0
    assert stats["dropped"] > 0
    assert stats["rows"] + stats["records"] + stats["dropped"] >= 2 * 3000
    errors = [json.loads(line) for line in err.decode().splitlines()]
    # logged once per episode, not once per record: the first failure, and at most one
    # recovery and failure more (a set-point's chunk, smaller than a row's, may still fit in
    # what a row's cut-off left; then nothing fits)
    events = [e["event"] for e in errors]
    assert events in (
        ["recorder_error"],
        ["recorder_error", "recorder_recovered", "recorder_error"],
    ), events
    assert all(e["level"] == "error" for e in errors if e["event"] == "recorder_error")
    (path,) = tmp_path.glob("*.flight")
    assert path.stat().st_size <= 40_000
    # the file stops at the limit, whole chunks only: a chunk that failed half-written was cut
    # off before the next attempt (and at close), so the reader finds no torn tail
    with FlightLogReader(path) as reader:
        sp = list(reader)
        assert reader.skipped == 0
    t = rows_of(path)["t"]
    assert 0 < len(t) <= stats["rows"]
    assert np.array_equal(t, np.arange(len(t)) * 0.01)
    assert 0 < len(sp) <= stats["records"]
    # in order, each whole; the last may be the set-point that fitted after a row's failure
    ks = [round(s.t / 0.01) for s in sp]
    assert [s.t for s in sp] == [k * 0.01 for k in ks]
    assert ks[:-1] == list(range(len(sp) - 1))
    assert ks[-1] >= len(sp) - 1


def test_events_and_actions_go_to_the_input_log(tmp_path: Path) -> None:
    e = Event(3.0, 1, "fault", "e_rpm", 0.4, 0.2)
    with FlightRecorder(tmp_path, metadata={}, clock_wall=wall) as rec:
        rec.record("start", 0.0, config_sha256="cd" * 32, model="x500_v1", throttle="raw_command")
        rec.record("event", e.t, motor=e.motor, kind=e.kind, signal=e.signal, value=e.value)
        rec.record("command", 3.01, action="parachute", attempt=1, component=161)
        rec.record("ack", 3.05, action="parachute", result="accepted", attempt=1)
        path = rec.path
    with read_input_log(path) as reader:
        kinds = [(r.kind, r.fields.get("attempt")) for r in reader]  # type: ignore[union-attr]
    assert kinds == [("start", None), ("event", None), ("command", 1), ("ack", 1)]


def test_the_recorders_health_says_failing_why_and_tells_once_each_way(tmp_path: Path) -> None:
    """Issue 27, finding 5: a recorder that could not write was one journal line only (its
    stats were not in the MQTT status, no STATUSTEXT). Now :attr:`FlightRecorder.health` says
    ``failing`` with the reason, the file, lines dropped and bytes written, and the health
    callback hears the failure once (even one from the constructor's own opening) and the
    recovery once, however many lines fail meanwhile."""
    blocker = tmp_path / "sd"
    blocker.write_text("a file where the directory should be")  # ENOTDIR, even for root
    clock = Clock()
    rec = FlightRecorder(blocker / "rec", metadata={}, clock=clock, retry_s=1.0, clock_wall=wall)
    heard: list[tuple[bool, str]] = []
    rec.watch_health(lambda failing, text: heard.append((failing, text)))
    assert heard == [(True, "recorder failing: cannot write the flight log: Not a directory")]
    for k in range(300):  # 3 s of failing lines, retried every second
        clock.t = k * 0.01
        rec.assessment(assessment(k))
        rec.setpoint(Setpoint(k * 0.01, 0, 0.5))
    health = rec.health
    assert health["state"] == "failing"
    assert health["reason"] == "cannot write the flight log: Not a directory"
    assert health["file"] == str(rec.path)
    assert health["bytes"] == 0
    assert isinstance(health["dropped"], int)
    assert health["dropped"] >= 600
    assert len(heard) == 1  # not one per line, nor one per retry
    blocker.unlink()  # the card is back
    clock.t = 4.0
    for k in range(400, 410):
        rec.assessment(assessment(k))
        rec.setpoint(Setpoint(k * 0.01, 0, 0.5))
    assert rec.health["state"] == "ok"
    assert rec.health["reason"] is None
    assert isinstance(rec.health["bytes"], int)
    assert rec.health["bytes"] > 0
    assert [f for f, _ in heard] == [True, False]
    assert heard[1][1].startswith("recorder writing again (")
    rec.close()
    assert rec.health["state"] == "closed"


def test_the_status_payload_carries_the_recorders_health(tmp_path: Path) -> None:
    """Issue 27, finding 5: docs/recorder.md said the recorder's stats were in the MQTT
    status and they were not; ``health.recorder`` now is, and the schema takes it."""
    import jsonschema  # noqa: PLC0415

    from companion.core import payloads  # noqa: PLC0415

    rec = FlightRecorder(tmp_path / "x" / "y", metadata={}, clock_wall=wall)
    schema = json.loads(
        (Path(__file__).parent.parent / "docs" / "schemas" / "status.schema.json").read_text()
    )
    for health in (rec.health, None):
        status = payloads.status(
            vehicle="v", t=1.0, states=["ok"], policy="advisory", dry_run=False,
            throttle_source="raw_command", recorder=health,
        )  # fmt: skip
        jsonschema.validate(status, schema)
        assert status["health"]["recorder"] == health
    assert rec.health["state"] == "ok"
    rec.close()
