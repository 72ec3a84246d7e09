"""Structured logs: the two formats, journald's priority prefix, and the rule of one line per
state change, never one per sample."""

from __future__ import annotations

import io
import json
import logging
import math
import os
import shlex
from collections.abc import Iterator

import pytest

from companion.detect.assessment import Assessment, Event
from companion.errors import ConfigError
from companion.service.logs import (
    JsonFormatter,
    LogfmtFormatter,
    StateLog,
    log_action,
    log_event,
    log_fields,
    log_state_change,
    setup_logging,
)

NAN = math.nan


@pytest.fixture
def stream() -> Iterator[io.StringIO]:
    out = io.StringIO()
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    yield out
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
            h.close()
    root.setLevel(level)


def lines(out: io.StringIO) -> list[str]:
    return out.getvalue().splitlines()


def assessment(t: float, motor: int, state: str, events: tuple[Event, ...] = ()) -> Assessment:
    q = (NAN, NAN, NAN, NAN)
    return Assessment(t, motor, state, 0.5, q, q, q, (NAN, NAN, NAN), (), events)


def test_json_lines_carry_the_fields(stream: io.StringIO) -> None:
    setup_logging("info", "json", stream=stream)
    log = logging.getLogger("companion.test")
    log_fields(log, logging.WARNING, "broker lost", event="mqtt", url="mqtt://127.0.0.1:1", n=3)
    log_fields(log, logging.INFO, "odd", value=NAN, msg="not the message", flag=True, none=None)
    log_fields(log, logging.DEBUG, "below the level", x=1)
    first, second = (json.loads(line) for line in lines(stream))
    assert first["level"] == "warning"
    assert first["logger"] == "companion.test"
    assert first["msg"] == "broker lost"
    assert (first["event"], first["url"], first["n"]) == ("mqtt", "mqtt://127.0.0.1:1", 3)
    assert first["ts"].endswith("Z")
    assert first["ts"][10] == "T"
    # a field never overwrites a standard key, and NaN stays valid JSON
    assert second["msg"] == "odd"
    assert second["field_msg"] == "not the message"
    assert (second["value"], second["flag"], second["none"]) == ("nan", True, None)


def test_logfmt_quotes_what_needs_quoting(stream: io.StringIO) -> None:
    setup_logging("debug", "logfmt", stream=stream)
    log = logging.getLogger("companion.test")
    log_fields(log, logging.ERROR, 'said "no"\nthen left', mode="POSCTL", empty="", ok=False)
    (line,) = lines(stream)
    pairs = dict(item.split("=", 1) for item in shlex.split(line))
    assert pairs["level"] == "error"
    assert pairs["msg"] == 'said "no"\\nthen left'  # one line: the newline escaped
    assert pairs["mode"] == "POSCTL"
    assert pairs["ok"] == "false"
    assert pairs["empty"] == ""


def test_setup_is_idempotent_and_refuses_bad_settings(stream: io.StringIO) -> None:
    setup_logging("info", "json", stream=stream)
    setup_logging("info", "json", stream=stream)
    logging.getLogger("companion.test").info("once")
    assert len(lines(stream)) == 1
    with pytest.raises(ConfigError, match="log level 'loud'"):
        setup_logging("loud", "json", stream=stream)
    with pytest.raises(ConfigError, match="log format 'xml'"):
        setup_logging("info", "xml", stream=stream)  # type: ignore[arg-type]


def test_journald_priority_prefix(
    stream: io.StringIO, tmp_path: os.PathLike[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    setup_logging("info", "logfmt", stream=stream, priority_prefix=True)
    log = logging.getLogger("companion.test")
    log.error("e")
    log.warning("w")
    log.info("i")
    assert [line[:3] for line in lines(stream)] == ["<3>", "<4>", "<6>"]
    # automatic: only when $JOURNAL_STREAM names the very stream
    path = os.path.join(os.fspath(tmp_path), "journal")
    with open(path, "w") as f:
        st = os.fstat(f.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        formatter = setup_logging("info", "json", stream=f).formatter
        assert isinstance(formatter, JsonFormatter)
        assert formatter.priority_prefix is True
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino + 1}")
        formatter = setup_logging("info", "json", stream=f).formatter
        assert isinstance(formatter, JsonFormatter)
        assert formatter.priority_prefix is False
        setup_logging("info", "json", stream=stream)  # let go of f before it closes


def test_helpers_name_what_happened(stream: io.StringIO) -> None:
    setup_logging("info", "json", stream=stream)
    log = logging.getLogger("companion.test")
    log_event(log, Event(12.5, 2, "fault", "e_rpm", 0.4, 0.2))
    log_state_change(log, 13.0, 1, "ok", "warning", signal="e_power")
    log_action(log, "parachute", 13.1, "parachute release sent", attempt=1)
    e, s, a = (json.loads(line) for line in lines(stream))
    assert (e["level"], e["kind"], e["motor"], e["signal"]) == ("error", "fault", 2, "e_rpm")
    assert (e["value"], e["threshold"]) == (0.4, 0.2)
    assert "reason" not in e  # empty fields are left out
    assert (s["event"], s["old"], s["new"], s["level"]) == ("state", "ok", "warning", "warning")
    assert (a["event"], a["action"], a["attempt"], a["level"]) == (
        "action",
        "parachute",
        1,
        "error",
    )


def test_one_line_per_state_change_never_one_per_sample(stream: io.StringIO) -> None:
    setup_logging("info", "json", stream=stream)
    states = StateLog(logging.getLogger("companion.test"))
    t = 0.0
    for _ in range(300):  # 3 s of a steady motor at 100 Hz
        t += 0.01
        states.assessment(assessment(t, 0, "ok"))
    warn = Event(t + 0.01, 0, "warning", "e_rpm", 0.3, 0.2)
    states.assessment(assessment(t + 0.01, 0, "warning", (warn,)))
    for k in range(2, 100):
        states.assessment(assessment(t + 0.01 * k, 0, "warning"))
    states.assessment(assessment(t + 1.0, 0, "ok"))
    records = [json.loads(line) for line in lines(stream)]
    assert [(r["old"], r["new"]) for r in records] == [
        ("starting", "ok"),
        ("ok", "warning"),  # the event and the state change are one line
        ("warning", "ok"),
    ]
    assert records[1]["signal"] == "e_rpm"
    assert states.lines == 3


def test_other_motors_and_vehicle_events(stream: io.StringIO) -> None:
    setup_logging("info", "json", stream=stream)
    states = StateLog(logging.getLogger("companion.test"))
    states.assessment(assessment(1.0, 0, "ok"))
    states.assessment(assessment(1.0, 1, "ok"))
    lost = Event(1.5, 1, "telemetry_lost", "", 0.5, 0.2)
    cc = Event(1.5, -1, "common_cause", motors=(0, 2, 3), signals=("e_rpm",) * 3)
    states.assessment(assessment(1.5, 0, "ok", (lost, cc)))
    states.assessment(assessment(1.6, 1, "starting"))  # motor 1 is back
    got = [json.loads(line) for line in lines(stream)]
    assert [(g.get("motor"), g.get("old"), g.get("new"), g.get("kind")) for g in got] == [
        (0, "starting", "ok", None),
        (1, "starting", "ok", None),
        (1, "ok", "telemetry_lost", None),
        (-1, None, None, "common_cause"),
        (1, "telemetry_lost", "starting", None),
    ]
    assert got[3]["motors"] == "0,2,3"


def test_a_flapping_motor_is_bounded_and_a_fault_always_logged(stream: io.StringIO) -> None:
    setup_logging("info", "json", stream=stream)
    states = StateLog(logging.getLogger("companion.test"), max_per_s=5)
    for k in range(100):  # ok/warning every sample for one second
        states.assessment(assessment(k * 0.01, 0, "warning" if k % 2 else "ok"))
    fault = Event(0.995, 0, "fault", "e_rpm", 0.5, 0.2)
    states.assessment(assessment(0.995, 0, "fault", (fault,)))
    states.assessment(assessment(1.5, 0, "ok"))  # a new second
    got = [json.loads(line) for line in lines(stream)]
    assert len(got) == 5 + 1 + 1
    assert got[5]["new"] == "fault"  # past the bound, and carrying the count of the dropped
    assert got[5]["suppressed"] == 95
    assert "suppressed" not in got[6]
    assert states.suppressed == 95


def test_logfmt_formatter_alone() -> None:
    record = logging.LogRecord("companion.x", logging.INFO, __file__, 1, "plain", (), None)
    text = LogfmtFormatter().format(record)
    assert " msg=plain" in text
    assert text.startswith("ts=")
