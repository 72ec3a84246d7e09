"""One ESC index, one node (issue 27, finding 2 and deliverable 2), in virtual time.

Readings used to be keyed by ESC index alone: a second DroneCAN node reporting an index already
in use (node 30 claiming ESC 0), or a second device with the node id of an ESC, had its
readings interleaved with the motor's, and the detector confirmed a fault that was never there
(with policy ``terminate``: TERMINATE 56 ms after the node appeared). Each scenario runs the
shipped model on DroneCAN frames from the simulated ESC nodes through the real
TelemetryDecoder, the Session and the response stage (sitl/virtual_aircraft.py), deterministic and
seeded, so that the fault-injection campaign can reuse them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping

import pytest

from companion.config.airframe import X500_V1
from companion.config.response import ResponseSettings
from companion.core.assemble import build_stage
from companion.core.session import Session
from companion.detect.assessment import Event
from companion.detect.stream import Pipeline
from companion.sitl.esc_nodes import EscNodeConfig
from companion.sitl.virtual_aircraft import SimAircraft

APPEARS_AT = 12.0
"""When the second node appears (s): in flight, past the warm-up."""


class Events:
    """The Session's observer: every event, in order."""

    def __init__(self) -> None:
        self.events: list[Event] = []

    def assessment(self, a: object) -> None:
        pass

    def event(self, e: Event) -> None:
        self.events.append(e)

    def decision(self, item: object) -> None:
        pass


@pytest.fixture(scope="module")
def pipeline_factory() -> Callable[[], Pipeline]:
    Pipeline.from_files()
    return Pipeline.from_files


@pytest.fixture
def aircraft(pipeline_factory: Callable[[], Pipeline]) -> Iterator[Callable[..., SimAircraft]]:
    made: list[SimAircraft] = []

    def make(*, decoder: Mapping[str, object] | None = None, seed: int = 7) -> SimAircraft:
        pipeline = pipeline_factory()
        stage = build_stage(ResponseSettings(policy="terminate"), X500_V1, pipeline.n_motors)
        texts: list[str] = []
        core = Session(
            pipeline,
            stage,
            source="raw_command",
            observer=Events(),
            statustext=lambda text, severity: texts.append(text),
        )
        sim = SimAircraft(core, decoder=decoder, seed=seed)
        sim.texts = texts  # type: ignore[attr-defined]
        made.append(sim)
        return sim

    yield make
    for sim in made:
        sim.close()


def events(sim: SimAircraft) -> list[Event]:
    observer = sim.core.observer
    assert isinstance(observer, Events)
    return observer.events


def test_a_second_node_claiming_esc_0_in_flight_is_conflicting_sources_never_an_action(
    aircraft: Callable[..., SimAircraft],
) -> None:
    """Finding 2: node 30 claiming ESC 0 in flight, policy terminate: on the old code a false
    TERMINATE (a fault on motor 0 within a second); now ``sensor_invalid`` with reason
    ``conflicting_sources`` on motor 0, an event and a STATUSTEXT line, and no action."""
    sim = aircraft()
    sim.add_node(EscNodeConfig(30, 0), APPEARS_AT)
    r = sim.run(APPEARS_AT + 10.0)
    assert r.actions == [], [a.describe() for a in r.actions]
    assert "fault" not in sim.core.pipeline.states()
    assert not [e for e in events(sim) if e.kind in ("fault", "warning") and e.motor == 0]
    conflict = [e for e in events(sim) if e.reason == "conflicting_sources"]
    assert conflict
    assert conflict[0].motor == 0
    assert conflict[0].kind == "sensor_invalid"
    assert APPEARS_AT <= conflict[0].t < APPEARS_AT + 0.05
    assert sim.core.pipeline.reasons()[0] == "conflicting_sources"
    assert any("conflicting" in text for text in sim.texts)  # type: ignore[attr-defined]
    # the other motors go on being monitored
    assert sim.core.pipeline.states()[1:] == ["ok", "ok", "ok"]


def test_a_second_device_with_the_node_id_of_esc_0_is_conflicting_sources_never_a_fault(
    aircraft: Callable[..., SimAircraft],
) -> None:
    """Finding 2, "the same node id reused": a second device with node id 20 (ESC 0's) also
    reporting ESC 0. On the old code its readings were the motor's (a false fault, and with
    policy terminate a TERMINATE); now its transfer ids, a second counter under one node id,
    make it ``conflicting_sources``; when it leaves, the motor is monitored again."""
    sim = aircraft()
    twin = sim.add_node(EscNodeConfig(20, 0), APPEARS_AT)
    sim.stop_node(twin, APPEARS_AT + 6.0)
    r = sim.run(APPEARS_AT + 6.0)
    assert r.actions == [], [a.describe() for a in r.actions]
    assert not [e for e in events(sim) if e.kind in ("fault", "warning") and e.motor == 0]
    conflict = [e for e in events(sim) if e.reason == "conflicting_sources"]
    assert conflict
    assert conflict[0].motor == 0
    assert APPEARS_AT <= conflict[0].t < APPEARS_AT + 0.1, conflict[0].t
    assert sim.core.pipeline.reasons()[0] == "conflicting_sources"
    assert "two devices with node id 20" in sim.decoder.stats().last_conflict
    # the twin gone: after node_change_s and the warm-up, motor 0 is watched again
    r = sim.run(APPEARS_AT + 20.0)
    assert r.actions == []
    assert sim.core.pipeline.states() == ["ok", "ok", "ok", "ok"]


def test_expected_node_ids_given_and_violated_is_conflicting_sources(
    aircraft: Callable[..., SimAircraft],
) -> None:
    """``can.esc_nodes`` given: node 30 reporting ESC 1, expected from node 21, is a conflict
    from its first reading, and stays one after the real node falls silent (no change is
    accepted with expected ids); the expected nodes alone raise nothing."""
    sim = aircraft(decoder={"esc_nodes": {0: 20, 1: 21, 2: 22, 3: 23}})
    r = sim.run(APPEARS_AT)
    assert sim.core.pipeline.states() == ["ok", "ok", "ok", "ok"]
    assert not [e for e in events(sim) if e.reason == "conflicting_sources"]
    sim.add_node(EscNodeConfig(30, 1), APPEARS_AT)
    sim.stop_node(sim.nodes[1], APPEARS_AT + 1.0)
    r = sim.run(APPEARS_AT + 10.0)
    assert r.actions == []
    conflict = [e for e in events(sim) if e.reason == "conflicting_sources"]
    assert conflict
    assert {e.motor for e in conflict} == {1}
    assert sim.core.pipeline.reasons()[1] == "conflicting_sources"
    assert not [e for e in events(sim) if e.kind == "node_changed"]
    stats = sim.decoder.stats()
    assert "node 30 reports ESC 1, expected node 21" in stats.last_conflict
    assert "conflicting_sources" in stats.health_alarms()


def test_an_esc_rebooted_onto_a_new_node_id_is_accepted_once_the_old_one_is_silent(
    aircraft: Callable[..., SimAircraft],
) -> None:
    """ESC 2's node 22 falls silent (a reboot) and the ESC comes back as node 42 half a second
    later: a conflict until node 22 has been silent for ``node_change_s`` (3 s), then accepted
    with a ``node_changed`` event (and a STATUSTEXT line); never an action, and the motor is
    monitored again on the new node."""
    sim = aircraft()
    sim.run(APPEARS_AT)
    sim.stop_node(sim.nodes[2], APPEARS_AT)
    sim.add_node(EscNodeConfig(42, 2), APPEARS_AT + 0.5)
    r = sim.run(APPEARS_AT + 15.0)
    assert r.actions == [], [a.describe() for a in r.actions]
    changed = [e for e in events(sim) if e.kind == "node_changed"]
    assert len(changed) == 1
    assert changed[0].motor == 2
    assert changed[0].value == 42
    assert APPEARS_AT + 2.98 <= changed[0].t < APPEARS_AT + 3.1, changed[0].t  # last heard 11.99x
    assert any("node 42" in text for text in sim.texts)  # type: ignore[attr-defined]
    assert sim.decoder.sources.owners()[2] == 42
    assert sim.decoder.stats().node_changes == 1
    assert "fault" not in sim.core.pipeline.states()
    assert sim.core.pipeline.states()[2] == "ok"
