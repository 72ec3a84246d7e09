"""One ESC index, one node (issue 27, deliverable 2): the parts, without a flight.

The decoder's :class:`~companion.io.dronecan.esc_sources.EscSources` on real DroneCAN frames
(the project's encoders), the params' ``can.esc_nodes`` and ``can.node_change_s``, the MQTT
payloads, and the stream and batch detectors held equal over a conflict
(tests/test_esc_sources.py has the scenarios in flight).
"""

from __future__ import annotations

import json
from pathlib import Path

import can
import numpy as np
import pytest
from test_core_hardening import Fed, batch_decisions

from companion.analysis.scenarios import Scenario, simulate_batch
from companion.config import params as cfg
from companion.core import payloads
from companion.detect.arrays import MotorArrays
from companion.detect.assessment import Assessment, Event
from companion.detect.stream import Pipeline
from companion.errors import ConfigError
from companion.io.dronecan import EscStatus, encode_esc_status, frame_to_message
from companion.io.dronecan.can_bus import TelemetryDecoder
from companion.io.dronecan.esc_sources import TID_CLASH_COUNT, EscSources
from companion.io.logs import input_log
from companion.kinds import REASONS
from companion.telemetry import EscReading, Setpoint

SCHEMAS = Path(__file__).resolve().parents[1] / "companion" / "monitor" / "schemas"


def status_frames(node: int, esc_index: int, tid: int, t: float) -> list[can.Message]:
    msg = EscStatus(
        error_count=0,
        voltage=15.5,
        current=4.0,
        temperature_k=310.0,
        rpm=5000,
        power_rating_pct=40,
        esc_index=esc_index,
    )
    return [
        frame_to_message(f, timestamp=t)
        for f in encode_esc_status(msg, node_id=node, transfer_id=tid)
    ]


def readings(decoder: TelemetryDecoder, frames: list[can.Message]) -> list[EscReading]:
    out = []
    for f in frames:
        r = decoder.feed(f)
        if isinstance(r, EscReading):
            out.append(r)
    return out


def test_the_decoder_learns_each_index_and_marks_a_second_node() -> None:
    d = TelemetryDecoder(esc_to_motor={0: 0, 1: 1})
    got = readings(d, status_frames(20, 0, 0, 0.00) + status_frames(21, 1, 0, 0.001))
    assert [r.source_check for r in got] == ["", ""]
    assert d.sources.owners() == {0: 20, 1: 21}
    # node 30 claims ESC 0: its readings and node 20's are both conflicting, for 3 s after
    got = readings(d, status_frames(30, 0, 0, 0.01) + status_frames(20, 0, 1, 0.011))
    assert [(r.node, r.motor, r.source_check) for r in got] == [
        (30, 0, "conflicting_sources"),
        (20, 0, "conflicting_sources"),
    ]
    got = readings(d, status_frames(21, 1, 1, 0.012))
    assert got[0].source_check == ""  # the other ESC is untouched
    got = readings(d, status_frames(20, 0, 2, 3.02))  # node 30 silent for 3 s: resolved
    assert got[0].source_check == ""
    assert d.sources.owners()[0] == 20
    stats = d.stats()
    assert stats.conflicting_readings == 2
    assert stats.node_changes == 0
    assert "nodes 20, 30 report ESC 0" in stats.last_conflict
    assert "conflicting_sources" in stats.health_alarms()


def test_a_new_node_is_accepted_only_after_the_old_one_is_silent() -> None:
    d = TelemetryDecoder(esc_to_motor={0: 0}, node_change_s=1.0)
    readings(d, status_frames(20, 0, 0, 0.0))
    early = readings(d, status_frames(40, 0, 0, 0.5))
    assert early[0].source_check == "conflicting_sources"
    # node 20 last heard at 0.0: node 40 is accepted at its first reading 1 s after that
    late = readings(d, status_frames(40, 0, 1, 0.99))
    assert late[0].source_check == "conflicting_sources"
    late = readings(d, status_frames(40, 0, 2, 1.01))
    assert late[0].source_check == "node_changed"
    assert readings(d, status_frames(40, 0, 3, 1.61))[0].source_check == ""
    assert d.sources.owners() == {0: 40}
    assert d.stats().node_changes == 1


def test_expected_node_ids_refuse_any_other_node_even_alone() -> None:
    d = TelemetryDecoder(esc_to_motor={0: 0, 1: 1}, esc_nodes={0: 20, 1: 21})
    assert readings(d, status_frames(20, 0, 0, 0.0))[0].source_check == ""
    # ESC 1 from node 31 only (a misconfigured ESC): never accepted, never a motor reading
    for k in range(5):
        r = readings(d, status_frames(31, 1, k, 10.0 * k))
        assert r[0].source_check == "conflicting_sources"
    assert "node 31 reports ESC 1, expected node 21" in d.stats().last_conflict


def test_two_devices_with_one_node_id_are_told_by_their_transfer_ids() -> None:
    """The same node id reused (finding 2): two counters under node 20, interleaved at 100 Hz.
    The DroneCAN decoder refuses one sender's transfers as stale; after TID_CLASH_COUNT of
    them every reading of node 20 is conflicting. One sender losing transfers is not."""
    d = TelemetryDecoder(esc_to_motor={0: 0})
    checks = []
    for k in range(40):
        t = 0.01 * k
        tids = [k % 32] + ([(k + 20) % 32] if k >= 10 else [])  # the twin from 0.1 s
        for j, tid in enumerate(tids):
            checks += [r.source_check for r in readings(d, status_frames(20, 0, tid, t + j * 1e-3))]
    assert "conflicting_sources" not in checks[:10]
    assert checks[-1] == "conflicting_sources"
    assert "two devices with node id 20" in d.stats().last_conflict
    # one sender, every other transfer lost: never a clash
    d = TelemetryDecoder(esc_to_motor={0: 0})
    got = [readings(d, status_frames(20, 0, (2 * k) % 32, 0.01 * k))[0] for k in range(300)]
    assert {r.source_check for r in got} == {""}
    assert TID_CLASH_COUNT > 1


def test_sources_refuse_a_window_that_is_not_positive() -> None:
    with pytest.raises(ValueError, match="change_after_s"):
        EscSources(change_after_s=0.0)


def write(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "v.toml"
    p.write_text(body)
    return p


def test_the_params_take_expected_node_ids_and_check_them(tmp_path: Path) -> None:
    env = {"STATE_DIRECTORY": str(tmp_path / "state")}
    s = cfg.load_settings(write(tmp_path, "[can]\n"), environ=env)
    assert s.can.esc_nodes == ()
    assert s.can.esc_node_map == {}
    assert s.can.node_change_s == 3.0
    s = cfg.load_settings(
        write(tmp_path, "[can]\nesc_nodes = [20, 21, 22, 23]\nnode_change_s = 5.0\n"), environ=env
    )
    assert s.can.esc_node_map == {0: 20, 1: 21, 2: 22, 3: 23}
    assert s.can.node_change_s == 5.0
    for body, match in (
        ("esc_nodes = [20, 21, 22]", r"can\.esc_nodes has 3 entries"),
        ("esc_nodes = [20, 21, 22, 22]", r"can\.esc_nodes = .* repeats an entry"),
        ("esc_nodes = [1, 21, 22, 23]", r"names the flight controller's node id 1"),
        ("esc_nodes = [0, 21, 22, 23]", r"can\.esc_nodes\[0\]"),
        ("esc_nodes = [20, 21, 22, 128]", r"can\.esc_nodes\[3\]"),
        ("node_change_s = 0.0", r"can\.node_change_s"),
        ("esc_to_motor = []", r"can\.esc_to_motor must be a list"),  # still refused empty
    ):
        with pytest.raises(ConfigError, match=match):
            cfg.load_settings(write(tmp_path, f"[can]\n{body}\n"), environ=env)


def test_the_payloads_carry_the_reason_the_event_and_the_counts() -> None:
    jsonschema = pytest.importorskip("jsonschema")
    schema = {
        name: jsonschema.Draft202012Validator(
            json.loads((SCHEMAS / f"{name}.schema.json").read_text())
        )
        for name in ("status", "event", "motor")
    }
    d = TelemetryDecoder(esc_to_motor={0: 0})
    readings(d, status_frames(20, 0, 0, 0.0) + status_frames(30, 0, 0, 0.001))
    p = payloads.status(
        vehicle="x",
        t=1.0,
        states=["sensor_invalid", "ok", "ok", "ok"],
        reasons=["conflicting_sources", "", "", ""],
        policy="advisory",
        dry_run=False,
        throttle_source="raw_command",
        reader=d.stats(),
    )
    schema["status"].validate(p)
    assert p["health"]["can"]["conflicting_readings"] == 1
    assert p["motors"][0]["reason"] == "conflicting_sources"
    for e in (
        Event(1.0, 0, "sensor_invalid", reason="conflicting_sources"),
        Event(2.0, 0, "node_changed", "", 42.0),
    ):
        ev = payloads.event(e, vehicle="x")
        schema["event"].validate(ev)
        assert ev["severity"] == "warning"
    assert (
        "conflicting sources"
        in Event(1.0, 0, "sensor_invalid", reason="conflicting_sources").describe()
    )
    assert "node 42" in Event(2.0, 0, "node_changed", "", 42.0).describe()
    assert REASONS[-1] == "conflicting_sources"  # appended: the batch codes keep their numbers


class ConflictFed(Fed):
    """A pipeline run whose motor-1 readings were conflicting between two times."""

    conflict: list[list[bool]]

    def arrays(self, motor: int) -> MotorArrays:
        a = super().arrays(motor)
        return MotorArrays(
            a.t,
            a.throttle,
            a.measured,
            a.error_count,
            a.setpoint_age,
            np.array(self.conflict[motor], bool),
        )


def test_stream_and_batch_decide_alike_over_a_conflict() -> None:
    """A healthy flight whose motor 1 is conflicting from 20 to 24 s: the Pipeline and the
    batch detector give the same state and reason at every sample (sensor_invalid, then
    not_monitoring, both conflicting_sources; monitoring again after), and no fault."""
    runs = simulate_batch([Scenario("flight", "healthy", 902, 40.0)], seed=902)
    flight = [r.arrays for r in runs]
    base = Pipeline.from_files()
    p = Pipeline(base.predictor, base.calibration)
    order = sorted((float(a.t[i]), m, i) for m, a in enumerate(flight) for i in range(len(a)))
    out: list[list[Assessment]] = [[] for _ in flight]
    conflict: list[list[bool]] = [[] for _ in flight]
    events: list[Event] = []
    for t, m, i in order:
        a = flight[m]
        events += p.push_setpoint(Setpoint(t, m, float(a.throttle[i])))
        bad = m == 1 and 20.0 <= t < 24.0
        rpm, v, c, temp = map(float, a.measured[i])
        r = p.push(
            EscReading(
                t, m, rpm, v, c, temp, 0, 50, source_check="conflicting_sources" if bad else ""
            )
        )
        out[m].append(r)
        conflict[m].append(bad)
        events += r.events
    fed = ConflictFed(out, events)
    fed.conflict = conflict
    for m, (states, reasons) in enumerate(batch_decisions(p, fed)):
        assert fed.states(m) == states, m
        assert [x.reason for x in out[m]] == reasons, m
    s1 = fed.states(1)
    during = [x for x in out[1] if 20.0 <= x.t < 24.0]
    assert {x.reason for x in during} == {"conflicting_sources"}
    assert {x.state for x in during} <= {"sensor_invalid", "not_monitoring"}
    assert "fault" not in s1
    assert "ok" in {x.state for x in out[1] if x.t > 30.0}  # monitored again
    conflict_events = [e for e in events if e.reason == "conflicting_sources"]
    assert conflict_events[0].kind == "sensor_invalid"
    assert conflict_events[0].motor == 1
    assert "fault" not in {e.kind for e in events}


def test_the_input_log_keeps_the_source_check_for_replay(tmp_path: Path) -> None:
    """A conflict is replayed as it was decided live: the input log's ``src``; a healthy
    reading's line is the one every earlier log holds."""
    plain = EscReading(1.0, 1, 5000.0, 16.0, 4.0, 30.0, 0, 40, 2.0)
    marked = EscReading(1.01, 1, 5000.0, 16.0, 4.0, 30.0, 0, 40, 2.01, 0, 30, "conflicting_sources")
    assert b"src" not in input_log.reading_line(plain)
    path = tmp_path / "one.inputs.jsonl"
    path.write_bytes(
        input_log.header_line({"source": "test"})
        + input_log.reading_line(plain)
        + input_log.reading_line(marked)
    )
    back = [r for r in input_log.read_input_log(path) if isinstance(r, EscReading)]
    assert [r.source_check for r in back] == ["", "conflicting_sources"]
    bad = tmp_path / "bad.inputs.jsonl"
    bad.write_bytes(
        input_log.header_line({"source": "test"})
        + input_log.reading_line(plain).replace(b"}\n", b',"src":"maybe"}\n')
        + input_log.reading_line(plain)
    )
    with (
        input_log.read_input_log(bad) as reader,
        pytest.raises(input_log.InputLogError, match="'src' must be one of"),
    ):
        list(reader)
