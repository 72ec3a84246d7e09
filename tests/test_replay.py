"""``companion replay``: the real PX4 logs of ../shared/data/ulog, the committed tlog fixture,
CSV recordings and input logs; verdicts, the JSON schema, exit codes, and an input log replay
that reproduces the live run."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from conftest import require

from companion.cli import main
from companion.detect.assessment import Assessment
from companion.detect.stream import Pipeline
from companion.io.logs.detect import LogError, detect_format
from companion.io.logs.input_log import header_line, reading_line, setpoint_line, vehicle_line
from companion.io.logs.sources import load
from companion.replay.engine import replay
from companion.replay.report import to_json
from companion.replay.run import Options, replay_job
from companion.telemetry import EscReading, Setpoint, VehicleState

ROOT = Path(__file__).resolve().parents[1]
ULOG_DIR = ROOT.parent / "shared" / "data" / "ulog"
FIXTURE = ROOT / "tests" / "fixtures" / "sim_flight.tlog"
SCHEMA = json.loads((ROOT / "docs" / "replay.schema.json").read_text())


def shared(name: str) -> Path:
    p = ULOG_DIR / name
    if not p.is_file():
        pytest.skip(f"{p} is absent (CI lays shared/ beside the clone; the logs live there)")
    return p


EXPECTED = {
    "sample_px4_events.ulg": ("rate_too_low", 4),
    "sample_logging_tagged_and_default_params.ulg": ("no_telemetry", 6),
    "sample_appended_multiple.ulg": ("no_telemetry", 4),
    "fmu_v5_empty_esc_status.ulg": ("no_telemetry", 4),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_every_shared_log_gets_an_honest_verdict(name: str) -> None:
    report = replay_job(str(shared(name)), Options())
    jsonschema.validate(report, SCHEMA)
    verdict, n = EXPECTED[name]
    assert [m["verdict"] for m in report["motors"]] == [verdict] * n
    assert report["provided"], "a replay says what it took from the log"
    if verdict == "no_telemetry":
        assert any("no ESC telemetry" in w for w in report["warnings"])


def test_slow_esc_status_names_the_measured_rate() -> None:
    report = replay_job(str(shared("sample_px4_events.ulg")), Options())
    for m in report["motors"]:
        assert m["rate_hz"] == pytest.approx(4.0, abs=0.3)
        assert "4.0 Hz" in m["why"]
        assert m["first_fault_t"] is None
    assert report["px4_failure_detector"]["raised"] == []
    assert report["px4_failure_detector"]["samples"] > 0


def test_idle_and_empty_esc_logs_say_so() -> None:
    idle = load(shared("sample_appended_multiple.ulg"))
    assert any(w.startswith("idle") for w in idle.warnings)
    assert any("appended" in p for p in idle.provided)
    empty = load(shared("fmu_v5_empty_esc_status.ulg"))
    assert any("esc_count 0" in w for w in empty.warnings)


def test_tlog_fixture_is_judged_healthy() -> None:
    report = replay_job(str(FIXTURE), Options())
    jsonschema.validate(report, SCHEMA)
    assert [m["verdict"] for m in report["motors"]] == ["healthy"] * 4
    for m in report["motors"]:
        assert m["rate_hz"] == pytest.approx(100.0, rel=0.05)
        assert 0.0 < m["errors"]["rpm"]["mean"] < 0.05
        assert m["monitored_fraction"] > 0.5


def test_command_line_outputs_and_exit_codes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.json"
    csv = tmp_path / "p.csv"
    assert main(["replay", str(FIXTURE), "--json", str(out), "--csv", str(csv)]) == 0
    text = capsys.readouterr().out
    assert "healthy" in text
    assert "took: ESC_STATUS" in text
    jsonschema.validate(json.loads(out.read_text()), SCHEMA)
    # the CSV of predictions is itself a replayable recording
    assert detect_format(csv) == "csv"
    again = replay_job(str(csv), Options())
    assert "error" not in again
    assert sum(m["samples"] for m in again["motors"]) == 3196
    junk = tmp_path / "junk.ulg"
    junk.write_bytes(b"\x01\x02 not a log")
    assert main(["replay", str(junk)]) == 1
    err = capsys.readouterr().err
    assert "not a flight log" in err
    assert "Traceback" not in err


def test_nothing_judged_exit_code() -> None:
    assert main(["replay", str(shared("sample_px4_events.ulg")), "--json", "-"]) == 4


def test_what_if_asks_the_response_stage(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(FIXTURE), "--what-if", "policy=land,min_height_m=5"]) == 0
    assert "response stage: no action would have fired" in capsys.readouterr().out
    assert main(["replay", str(FIXTURE), "--what-if", "policy"]) == 1  # not key=value
    assert "not key=value" in capsys.readouterr().err
    assert main(["replay", str(FIXTURE), "--what-if", "policy=sometimes"]) == 1


def test_what_if_grades_with_the_live_service_response_time() -> None:
    # one figure for the live service, replay and the demo: a replayed flight is graded as the
    # live one was (replay once used its own, the longest window plus the confirmation: 1.6 s)
    from companion.core.assemble import detector_response_time  # noqa: PLC0415 (the service's)
    from companion.replay.what_if import build_stage  # noqa: PLC0415

    pipeline = Pipeline.from_files()
    stage = build_stage({"policy": "graded"}, pipeline)
    assert stage.response_time_s == detector_response_time() == pytest.approx(0.30)


# -- the service's input log reproduces the live run ------------------------------------------


def _live_run(tmp_path: Path) -> tuple[Path, list[Assessment]]:
    """A simulated flight fed live to a Pipeline, with the input log the recorder would
    write of it (readings restamped with jitter, set-points between them)."""
    from companion.analysis.scenarios import Scenario, simulate_batch  # noqa: PLC0415

    runs = simulate_batch([Scenario("flight", "motor_stop", 5, 10.0, onset_s=5.0)])
    rng = np.random.default_rng(1)
    pipeline = Pipeline.from_files()
    live: list[Assessment] = []
    lines = [header_line({"source": "test"})]
    n = min(len(r.arrays.t) for r in runs)
    for i in range(n):
        if i % 10 == 0:
            s = VehicleState(float(runs[0].arrays.t[i]), True, True, 20.0, 0.0, "POSCTL", "home")
            lines.append(vehicle_line(s))
        for m, r in enumerate(runs):
            t = float(r.arrays.t[i]) + float(rng.uniform(0.0, 0.002))
            sp = Setpoint(t - 0.001, m, float(r.arrays.throttle[i]))
            pipeline.push_setpoint(sp)
            lines.append(setpoint_line(sp))
            x = r.arrays.measured[i]
            reading = EscReading(t, m, float(x[0]), float(x[1]), float(x[2]), float(x[3]), 0, 0)
            live.append(pipeline.push(reading))
            lines.append(reading_line(reading))
    path = tmp_path / "run.inputs.jsonl"
    path.write_bytes(b"".join(lines))
    return path, live


def test_input_log_replay_reproduces_the_live_run(tmp_path: Path) -> None:
    path, live = _live_run(tmp_path)
    assert detect_format(path) == "input_log"
    replayed: list[Assessment] = []
    result = replay(load(path), Pipeline.from_files(), on_assessment=replayed.append)
    assert len(replayed) == len(live)
    assert [a.state for a in replayed] == [a.state for a in live]
    assert [a.events for a in replayed] == [a.events for a in live]
    same = [
        all(
            x == y or (math.isnan(x) and math.isnan(y))
            for x, y in zip(a.stats, b.stats, strict=True)
        )
        for a, b in zip(replayed, live, strict=True)
    ]
    assert all(same)
    live_faults = sorted({a.motor for a in live if a.state == "fault"})
    assert [m.motor for m in result.motors if m.verdict == "fault"] == live_faults
    assert live_faults == [0], "the stopped motor is found on replay as it was live"


def test_a_flight_recording_replays_as_its_text_input_log(tmp_path: Path) -> None:
    """The recorder's binary file (``.flight``, ``companion-input-log/2``) is found and read by
    content as the text input log is, and replays to exactly the same run."""
    from companion.io.logs.flight_export import export  # noqa: PLC0415
    from companion.io.logs.input_log import read_input_log  # noqa: PLC0415
    from companion.service.recorder import FlightRecorder  # noqa: PLC0415

    path, live = _live_run(tmp_path)
    with (
        FlightRecorder(tmp_path / "rec", metadata={"source": "test"}) as rec,
        read_input_log(path) as reader,
    ):
        for r in reader:
            if isinstance(r, EscReading):
                rec.reading(r)
            elif isinstance(r, Setpoint):
                rec.setpoint(r)
            else:
                assert isinstance(r, VehicleState)
                rec.vehicle(r)
    assert detect_format(rec.path) == "input_log"
    by_flight: list[Assessment] = []
    result = replay(load(rec.path), Pipeline.from_files(), on_assessment=by_flight.append)
    assert [repr(a) for a in by_flight] == [repr(a) for a in live]
    assert [m.motor for m in result.motors if m.verdict == "fault"] == [0]
    # and its export is the text input log again, replaying alike
    by_text: list[Assessment] = []
    replay(load(export(rec.path)[1]), Pipeline.from_files(), on_assessment=by_text.append)
    assert [repr(a) for a in by_text] == [repr(a) for a in live]


def test_a_batch_names_an_empty_or_damaged_flight_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A ``.flight`` is named as a log (:data:`LOG_SUFFIXES`): empty, cut inside its header or
    damaged mid-file, it is a FAILED row naming the file and why, and the batch exits 1."""
    from companion.service.recorder import FlightRecorder  # noqa: PLC0415

    d = tmp_path / "logs"
    d.mkdir()
    with FlightRecorder(tmp_path / "rec", metadata={}) as rec:
        for k in range(200):
            rec.setpoint(Setpoint(k * 0.01, k % 4, 0.5))
    data = rec.path.read_bytes()
    body = data.index(b"\n") + 1
    (d / "good.flight").write_bytes(data)
    (d / "empty.flight").write_bytes(b"")
    (d / "cut.flight").write_bytes(data[: body - 9])  # not even its header line whole
    cut = body + 4 * (len(data) - body) // 200  # after the 4th of 200 equal chunks
    (d / "damaged.flight").write_bytes(data[:cut] + b"garbage!" * 8 + data[cut:])
    code = main(["replay", str(d), "--quiet"])
    captured = capsys.readouterr()
    assert code == 1
    for name, why in (
        ("empty.flight", "empty file"),
        ("cut.flight", "the header line is torn"),
        ("damaged.flight", "not a chunk"),
    ):
        row = next(line for line in captured.out.splitlines() if line.startswith(name))
        assert "FAILED" in row, row
        assert why in row, row
        assert f"{d / name}:" in captured.err
    good = next(line for line in captured.out.splitlines() if line.startswith("good.flight"))
    assert "FAILED" not in good
    assert "4 files, 3 failed" in captured.out


# -- batch ----------------------------------------------------------------------------------


def test_batch_reports_failures_in_the_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = tmp_path / "logs"
    d.mkdir()
    (d / "a.tlog").write_bytes(FIXTURE.read_bytes())
    (d / "b.ulg").write_bytes(b"ULog\x01\x12\x35\x01" + b"\x00" * 5)  # cut inside the header
    (d / "notes.txt").write_text("not a log")
    out = tmp_path / "all.json"
    code = main(["replay", str(d), "--jobs", "2", "--json", str(out), "--quiet"])
    assert code == 1  # one file failed; the batch went on
    text = capsys.readouterr().out
    assert "FAILED" in text
    assert "b.ulg" in text
    assert "a.tlog" in text
    assert "1 files under" in text
    reports = json.loads(out.read_text())["reports"]
    assert len(reports) == 2
    good = next(r for r in reports if r["source"].endswith("a.tlog"))
    jsonschema.validate(good, SCHEMA)


def test_dask_local_cluster_gives_the_serial_reports(tmp_path: Path) -> None:
    distributed = require("distributed", "the fleet extra: pip install -e .[fleet]")
    from companion.replay.fleet import dask_reports  # noqa: PLC0415 (needs dask)

    cluster = distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
        dashboard_address=None,
    )  # fmt: skip
    try:
        reports = list(dask_reports([str(FIXTURE)], Options(), cluster.scheduler_address))
    finally:
        cluster.close()
    serial = replay_job(str(FIXTURE), Options())
    assert [m["verdict"] for m in reports[0]["motors"]] == [m["verdict"] for m in serial["motors"]]
    assert reports[0]["events"] == serial["events"]


def test_unknown_format_is_a_log_error(tmp_path: Path) -> None:
    p = tmp_path / "x.bin"
    p.write_bytes(bytes(range(256)))
    with pytest.raises(LogError, match="not a flight log"):
        load(p)
    report = to_json(replay(load(FIXTURE), Pipeline.from_files()))
    assert report["format"] == "tlog"


def test_a_live_recordings_times_read_as_clock_times(tmp_path: Path) -> None:
    # a live recording is stamped in Unix seconds: its first fault is a time of day, not
    # "1797541580.89 s"; a log's own clock (time since boot, the demo's) stays in seconds
    from companion.replay.replay_command import batch_table  # noqa: PLC0415
    from companion.replay.report import when  # noqa: PLC0415

    assert when(1_797_541_580.894) == "21:06:20.89 UTC"
    assert when(1_797_541_580.894, 3) == "21:06:20.894 UTC"
    assert when(12.5) == "12.50 s"
    assert when(None) == when(math.nan) == "-"
    motors = [{"motor": 0, "verdict": "fault", "first_fault_t": 1_797_541_580.894, "samples": 9}]
    live = {"source": str(tmp_path / "live.csv"), "format": "csv", "duration_s": 60.0}
    text = batch_table([{**live, "motors": motors}], tmp_path)
    assert "first fault 21:06:20.89 UTC" in text
    log = {**live, "motors": [{**motors[0], "first_fault_t": 31.25}]}
    assert "first fault 31.25 s" in batch_table([log], tmp_path)


def test_a_batch_names_every_file_it_could_not_read_and_exits_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 27, finding 8: ``companion replay DIR/`` counted an empty .ulg, a corrupt .tlog
    and an unreadable file among "files that are not flight logs" without naming them, and
    exited 0. Now each is a FAILED row naming the file and why, on stderr too, and exit 1."""
    d = tmp_path / "logs"
    d.mkdir()
    (d / "good.tlog").write_bytes(FIXTURE.read_bytes())
    (d / "empty.ulg").write_bytes(b"")
    (d / "corrupt.tlog").write_bytes(bytes(range(256)) * 4)
    (d / "flight.inputs.jsonl").write_bytes(b"\x00" * 64)
    (d / "notes.txt").write_text("not a log")  # not named as a log: counted, not a failure
    code = main(["replay", str(d), "--quiet"])
    captured = capsys.readouterr()
    assert code == 1
    for name, why in (
        ("empty.ulg", "empty file"),
        ("corrupt.tlog", "not a flight log"),
        ("flight.inputs.jsonl", "empty file"),
    ):
        row = next(line for line in captured.out.splitlines() if line.startswith(name))
        assert "FAILED" in row, row
        assert why in row, row
        assert f"{d / name}: {why}" in captured.err
    assert "4 files, 3 failed" in captured.out
    assert "1 files under" in captured.out


def test_a_batch_names_a_file_it_may_not_open(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 27, finding 8: a log the user may not read (mode 000) was counted silently as
    "not a flight log"; now it is a named failure (permission denied) and the exit is 1.
    (Root reads a mode-000 file: there, opening it is made to fail as it would for a user.)"""
    import builtins  # noqa: PLC0415
    import os  # noqa: PLC0415

    d = tmp_path / "logs"
    d.mkdir()
    (d / "good.tlog").write_bytes(FIXTURE.read_bytes())
    locked = d / "locked.bin"
    locked.write_bytes(FIXTURE.read_bytes())
    locked.chmod(0)
    if os.geteuid() == 0:
        real_open = builtins.open

        def refusing_open(file: Any, *args: Any, **kwargs: Any) -> Any:
            if str(file) == str(locked):
                raise PermissionError(13, "Permission denied", str(file))
            return real_open(file, *args, **kwargs)

        monkeypatch.setattr(builtins, "open", refusing_open)
    try:
        code = main(["replay", str(d), "--quiet"])
    finally:
        monkeypatch.undo()
        locked.chmod(0o644)
    captured = capsys.readouterr()
    assert code == 1
    assert f"{locked}: cannot read: Permission denied" in captured.err
