"""One session loop for the live service, replay and the demo (companion/core/session.py), and
the places where the copies it replaced disagreed, each resolved to the live service's rule:

- replay's tick order: on a tick the Pipeline's timeouts, then the stage's judgement of their
  events, then the stage's own tick (replay used to tick the stage first); and replay's
  synthesised ticks (a log without tick records, with a response stage) are whole session
  ticks, so a silent ESC is reported at the first tick past its timeout, as live;
- "spinning" (the status' and replay's monitored fraction): the detector's rule, a set-point
  older than the calibration's timeout counts as none;
- the virtual-time demo: its params checked against the calibration, the latch of its state
  directory honoured, and "in air" by the MAVLink adapter's rule (unknown is not in the air).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.config.airframe import X500_V1
from companion.config.response import ResponseSettings
from companion.core.assemble import assemble, build_stage, detector_response_time
from companion.core.session import Session
from companion.demo.virtual import fly_virtual, virtual_settings
from companion.detect.assessment import Event
from companion.detect.stream import Pipeline
from companion.errors import ConfigError
from companion.io.logs.detect import (
    ESC,
    SAMPLE,
    SETPOINT,
    TICK,
    VEHICLE,
    EscTable,
    FlightLog,
    LogFormat,
    SampleTable,
    SetpointTable,
)
from companion.io.mavlink.state import landed_in_air
from companion.replay.engine import replay
from companion.respond.latch import Latch
from companion.respond.stage import Output, ResponseStage
from companion.telemetry import EscReading, Setpoint, VehicleState

RPM, VOLTS, AMPS, DEG_C = 5000.0, 16.0, 4.0, 40.0


class SpyStage(ResponseStage):
    """The response stage, with the order it is asked in (``events`` and ``tick``)."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.calls: list[tuple[str, float]] = []

    def events(self, t: float, events: Sequence[Event]) -> Output:
        self.calls.append(("events", t))
        return super().events(t, events)

    def tick(self, t: float) -> Output:
        self.calls.append(("tick", t))
        return super().tick(t)


def spy_stage() -> SpyStage:
    return SpyStage(ResponseSettings(policy="land"), X500_V1, n_motors=4, response_time_s=0.3)


def make_log(records: list[tuple[str, Any]], fmt: LogFormat = "input_log") -> FlightLog:
    """A FlightLog of ("esc", EscReading), ("sp", Setpoint), ("veh", VehicleState),
    ("tick", t) and ("sample", (t, motor, u, rpm, age)) records, in this order."""
    esc: list[EscReading] = []
    sps: list[Setpoint] = []
    veh: list[VehicleState] = []
    ticks: list[float] = []
    samples: list[tuple[float, int, float, float, float]] = []
    kinds: list[int] = []
    rows: list[int] = []
    tables: dict[str, list[Any]] = {
        "esc": esc, "sp": sps, "veh": veh, "tick": ticks, "sample": samples
    }  # fmt: skip
    for kind, rec in records:
        table = tables[kind]
        code = {"esc": ESC, "sp": SETPOINT, "veh": VEHICLE, "tick": TICK, "sample": SAMPLE}[kind]
        kinds.append(code)
        rows.append(len(table))
        table.append(rec)

    def col(items: list[Any], name: str, dtype: Any = np.float64) -> Any:
        return np.array([getattr(x, name) for x in items], dtype)

    f = np.float64
    e = None
    if esc:
        e = EscTable(*(col(esc, n, d) for n, d in (
            ("t", f), ("motor", np.int64), ("rpm", f), ("voltage", f), ("current", f),
            ("temperature", f), ("error_count", np.int64), ("source_t", f))))  # fmt: skip
    s = None
    if sps:
        s = SetpointTable(col(sps, "t"), col(sps, "motor", np.int64), col(sps, "throttle"),
                          col(sps, "source_t"))  # fmt: skip
    m = None
    if samples:
        a = np.array(samples, np.float64)
        n = len(a)
        m = SampleTable(
            t=a[:, 0], motor=a[:, 1].astype(np.int64), throttle=a[:, 2], rpm=a[:, 3],
            voltage=np.full(n, VOLTS), current=np.full(n, AMPS), temperature=np.full(n, DEG_C),
            error_count=np.zeros(n, np.int64), setpoint_age=a[:, 4],
        )  # fmt: skip
    times = [r.t for _, r in records if hasattr(r, "t")]
    return FlightLog(
        path=Path("<test>"), format=fmt, esc=e, setpoints=s, samples=m, vehicle=tuple(veh),
        order=(np.array(kinds, np.int8), np.array(rows, np.int64)),
        duration_s=max(times) - min(times) if times else 0.0, n_motors=4,
        ticks=np.array(ticks, np.float64),
    )  # fmt: skip


def flying(t: float) -> VehicleState:
    return VehicleState(t, True, True, 20.0, 0.0, "POSCTL", "home")


def readings_then_silence(
    *, until_s: float, silent_to_s: float, tick_s: float | None
) -> list[tuple[str, Any]]:
    """Set-points and readings of 4 motors at 100 Hz to ``until_s``, then nothing but the
    vehicle state (and ticks every ``tick_s`` where given) to ``silent_to_s``."""
    out: list[tuple[str, Any]] = []
    next_tick = 0.0
    for k in range(round(silent_to_s / 0.01)):
        t = k * 0.01
        if k % 10 == 0:
            out.append(("veh", flying(t)))
        if t < until_s:
            for motor in range(4):
                out.append(("sp", Setpoint(t - 0.001, motor, 0.45)))
                out.append(("esc", EscReading(t, motor, RPM, VOLTS, AMPS, DEG_C, 0, 0)))
        if tick_s is not None and t >= next_tick:
            out.append(("tick", t))
            next_tick += tick_s
    return out


# -- replay drives the live loop ------------------------------------------------------------


def test_replay_ticks_in_the_live_order() -> None:
    # a log with tick records in which the ESCs fall silent: at the tick that notices it, the
    # stage judges the telemetry_lost events first, then ticks (replay used to tick first)
    records = readings_then_silence(until_s=1.0, silent_to_s=1.5, tick_s=0.05)
    stage = spy_stage()
    result = replay(make_log(records), Pipeline.from_files(n_motors=4), stage=stage)
    lost = [e for e in result.events if e.kind == "telemetry_lost"]
    assert {e.motor for e in lost} == {0, 1, 2, 3}
    t_lost = lost[0].t
    assert [c for c in stage.calls if c[1] == t_lost] == [("events", t_lost), ("tick", t_lost)]

    # and the very calls, in the very order, of the live loop fed the same records
    live = spy_stage()
    session = Session(Pipeline.from_files(n_motors=4), live, source="raw_command", logger=None)
    for kind, rec in records:
        if kind == "esc":
            session.reading(rec)
        elif kind == "sp":
            session.setpoint(rec, "raw_command")
        elif kind == "veh":
            session.vehicle(rec)
        else:
            session.tick(rec)
    assert stage.calls == live.calls


def test_replay_synthesised_ticks_are_session_ticks() -> None:
    # no tick records: with a response stage, replay ticks the session every 0.1 s of the log
    # (the Pipeline's timeouts included, as the live service's periodic task does), so the
    # silence is reported at the first tick past the telemetry timeout; replay used to tick
    # the stage alone, and the silence went unreported with no set-point or reading after it
    records = readings_then_silence(until_s=1.0, silent_to_s=2.0, tick_s=None)
    log = make_log(records, fmt="ulog")
    result = replay(log, Pipeline.from_files(n_motors=4), stage=spy_stage())
    lost = [e for e in result.events if e.kind == "telemetry_lost"]
    assert {e.motor for e in lost} == {0, 1, 2, 3}
    assert all(1.09 < e.t <= 1.25 for e in lost)
    assert [s.kind for s in result.stage].count("telemetry_lost") == 4  # judged, not acted on
    # without a stage no tick is made up (the report of the detector alone is unchanged)
    alone = replay(log, Pipeline.from_files(n_motors=4))
    assert not any(e.kind == "telemetry_lost" for e in alone.events)


def test_replay_keeps_what_the_session_is_told() -> None:
    records = readings_then_silence(until_s=1.0, silent_to_s=1.2, tick_s=None)
    seen: list[Any] = []
    result = replay(make_log(records), Pipeline.from_files(n_motors=4), on_assessment=seen.append)
    assert len(seen) == result.motor_samples == 400
    assert result.events == [e for a in seen for e in a.events]
    assert result.ignored == 0


# -- "spinning": the detector's rule ----------------------------------------------------------


def test_status_counts_spinning_by_the_detectors_rule() -> None:
    pipeline = Pipeline.from_files(n_motors=4)
    cfg = pipeline.config
    assert cfg.setpoint_timeout_s == pytest.approx(0.05)
    session = Session(pipeline, build_stage(ResponseSettings(), X500_V1, 4), source="raw_command")
    # motor 0: below idle, but its set-point is older than the timeout (command lost) and it
    # turns at 5000 rpm: watched. Motor 1: at hover throttle on a stale set-point, turning
    # below the rpm floor: not. (The status used to trust any set-point, however old.)
    session.setpoint(Setpoint(0.0, 0, 0.05), "raw_command")
    session.setpoint(Setpoint(0.0, 1, 0.45), "raw_command")
    session.reading(EscReading(0.08, 0, RPM, VOLTS, AMPS, DEG_C, 0, 0))
    session.reading(EscReading(0.08, 1, 500.0, VOLTS, AMPS, DEG_C, 0, 0))
    assert session.stats.spinning_samples[:2] == [1, 0]
    # fresh set-points: the throttle decides, as before
    session.setpoint(Setpoint(0.09, 0, 0.05), "raw_command")
    session.setpoint(Setpoint(0.09, 1, 0.45), "raw_command")
    session.reading(EscReading(0.1, 0, RPM, VOLTS, AMPS, DEG_C, 0, 0))
    session.reading(EscReading(0.1, 1, 500.0, VOLTS, AMPS, DEG_C, 0, 0))
    assert session.stats.spinning_samples[:2] == [1, 1]


def test_replay_counts_spinning_by_the_detectors_rule() -> None:
    # a recording whose motor 0 runs at 5000 rpm below idle on set-points 80 ms old: command
    # lost, so the rpm says it spins, and it is never judged while spinning (replay used to
    # read the stale throttle: "never ran above idle")
    rows = [("sample", (k * 0.01, m, 0.05, RPM, 0.08)) for k in range(300) for m in range(4)]
    result = replay(make_log(rows, fmt="csv"), Pipeline.from_files(n_motors=4))
    m0 = result.motors[0]
    assert m0.verdict == "not_judged"
    assert m0.monitored_fraction == 0.0
    assert "never in a deciding state while spinning" in m0.why


# -- one assembly ---------------------------------------------------------------------------


def test_every_caller_gets_the_same_response_time() -> None:
    s = virtual_settings()
    parts = assemble(s)
    assert parts.stage.response_time_s == detector_response_time() == pytest.approx(0.30)
    assert parts.previous_latch is None
    assert parts.pipeline.n_motors == s.vehicle.n_motors


def test_demo_checks_its_params_against_the_calibration() -> None:
    # 10 Hz of actuator outputs cannot fit two in the calibration's 50 ms set-point timeout:
    # the service refuses such params at start, and so does the demo now (it used to fly)
    s = virtual_settings()
    slow = dataclasses.replace(
        s, throttle=dataclasses.replace(s.throttle, source="mavlink", rate_hz=10.0)
    )
    with pytest.raises(ConfigError, match=r"throttle\.rate_hz"):
        fly_virtual(["T"] * 4, [None] * 4, end_s=1.0, settings=slow)


PROP_LOSS: tuple[list[str], list[float | None]] = (
    ["T", "T", "prop_loss", "T"],
    [None, None, 14.0, None],
)


def test_demo_honours_the_latch_of_its_state_directory(tmp_path: Path) -> None:
    # a previous run latched a parachute: nothing is sent again (the demo used to ignore it)
    latch = Latch(3.0, "parachute", "motor 1: fault", acknowledged=True, motors=(1,))
    (tmp_path / "latch.json").write_text(latch.to_json())
    s = dataclasses.replace(virtual_settings(), state_directory=tmp_path)
    r = fly_virtual(*PROP_LOSS, end_s=20.0, seed=3, settings=s)
    assert r.fault_motors[:1] == [2]
    assert r.actions == []


def test_landed_state_in_air_is_one_rule() -> None:
    for value, name, in_air in (
        (0, "UNKNOWN", False),
        (1, "ON_GROUND", False),
        (2, "IN_AIR", True),
        (3, "TAKING_OFF", True),
        (4, "LANDING", True),
    ):
        assert landed_in_air(value) is in_air
        assert landed_in_air(name) is in_air
    assert landed_in_air(7) is False
    assert landed_in_air("") is False


def test_demo_takes_an_unknown_landed_state_as_on_the_ground(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # the flight controller reports MAV_LANDED_STATE_UNDEFINED throughout: the service's
    # adapter says "not in the air", so the landed interlock holds the parachute; the demo
    # used to read anything but ON_GROUND as in the air, and opened it
    from companion.sitl.mock_vehicle import MockVehicle  # noqa: PLC0415

    real: Callable[..., Any] = MockVehicle.state

    def undefined(self: MockVehicle, t: float = 0.0) -> Any:
        return dataclasses.replace(real(self, t), landed_state=0)

    monkeypatch.setattr(MockVehicle, "state", undefined)
    r = fly_virtual(*PROP_LOSS, end_s=20.0, seed=3)
    assert r.fault_motors[:1] == [2]
    assert r.actions == []
