"""One flight of the campaign: the simulated aircraft on the virtual clock, the service's
decision path around it as ``companion run`` wires it, and what it did.

- the CAN bus: :class:`~companion.sitl.virtual_aircraft.SimAircraft` (DroneCAN frames from the
  simulated ESC nodes, the real TelemetryDecoder);
- the decisions: :class:`~companion.core.session.Session` around the shipped Pipeline and the
  response stage (policy ``parachute`` on the X500 v1);
- MAVLink: :class:`~companion.sitl.virtual_link.VirtualLink` (the mock PX4's bytes through the
  service's source gate; commands answered by the mock);
- MQTT: the publisher's :class:`~companion.io.mqtt.outbox.Outbox` (with its spool) drained by
  :class:`VirtualBroker` into the ground station's own state (:class:`~companion.monitor.state.
  FleetState`), each payload encoded as the publisher does;
- the disk: the service's :class:`~companion.service.recorder.FlightRecorder`, and the
  outbox's spool, made at the fork so each run writes its own files.
"""

from __future__ import annotations

import itertools
import resource
import signal
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.campaign.phases import Phase
from companion.config.airframe import X500_V1
from companion.config.response import ResponseSettings
from companion.core import payloads
from companion.core.assemble import build_stage
from companion.core.session import Session
from companion.detect.assessment import Event
from companion.detect.stream import Pipeline
from companion.io.mqtt.outbox import Outbox
from companion.io.mqtt.publisher import encode_json
from companion.kinds import ACTION_KINDS
from companion.monitor.state import FleetState
from companion.respond.stage import Action, Judgement
from companion.service.recorder import FlightRecorder
from companion.sitl.virtual_aircraft import SimAircraft
from companion.sitl.virtual_link import VirtualLink

AT = 12.0
"""The failure's onset (s): after take-off, the phase's start, the spool-up grace and the
detector's warm-up."""
FAULT_DELAY_S = 0.02
"""A real fault strikes this long after the failure's onset: within the shortest stall."""
VEHICLE = "campaign"
POLICY = "parachute"


@dataclass
class Outcome:
    """What one run did after the onset (times from the onset, s)."""

    actions: list[tuple[str, str, tuple[int, ...], float]] = field(default_factory=list)
    """(kind, trigger, motors, t) of every action attempt."""
    results: list[str] = field(default_factory=list)
    """The outcome of each attempt as the mock PX4 answered (or timeout)."""
    faults: list[tuple[int, float]] = field(default_factory=list)
    """(motor, t) of every fault event."""
    blocked: list[tuple[tuple[int, ...], str]] = field(default_factory=list)
    """(motors, interlocks) of every fault the response stage judged and would not act on."""
    kinds: Counter[str] = field(default_factory=Counter)
    """Event kinds after the onset (and ``reason:<r>`` of motor events)."""
    statustext_peak: dict[str, int] = field(default_factory=dict)
    statustexts: int = 0
    mqtt_dropped: dict[str, int] = field(default_factory=dict)
    mqtt_order_ok: bool = True
    """The kept events (faults, actions, acks, not monitoring) reached the ground in order."""
    alerts: list[str] = field(default_factory=list)
    """What the ground station's alert list shows, oldest first (kind and result)."""
    internal_errors: int = 0
    error: str = ""
    """A crash of the run itself (a bug the campaign found)."""


class VirtualBroker:
    """The broker's end: while up, takes the outbox's events in order every 50 ms, encoded as
    the publisher encodes them, and hands them to the ground station's state."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.outages: list[tuple[float, float]] = []
        self.delivered: list[Mapping[str, Any]] = []
        self.fleet = FleetState(clock=world.sim.clock.now, wall_clock=world.sim.clock.now)

    def down(self, at: float, until: float) -> None:
        self.outages.append((at, until))

    def drain(self) -> None:
        clock = self.world.sim.clock
        now = clock.now()
        outbox = self.world.outbox
        if not any(a <= now < b for a, b in self.outages):
            while outbox:
                batch = outbox.head(100)
                for item in batch:
                    body = encode_json(item.payload)
                    self.delivered.append(item.payload)
                    self.fleet.handle(f"companion/{VEHICLE}/event", body)
                outbox.sent(batch)
        clock.call_at(now + 0.05, self.drain)


class World:
    """One flight of ``phase`` at ``seed``, run to :data:`AT` by the caller, then forked."""

    def __init__(self, phase: Phase, seed: int, pipeline: Pipeline, directory: Path) -> None:
        self.phase, self.seed, self.at = phase, seed, AT
        self.directory = directory
        self.events: list[Event] = []
        self.items: list[Action | Judgement] = []
        self.statustexts: list[tuple[float, str]] = []
        self.published: list[Mapping[str, Any]] = []
        """Every event payload published, in order (kept alive: their id()s stay unique)."""
        self.outbox = Outbox(1000)
        settings = ResponseSettings(policy=POLICY)
        stage = build_stage(settings, X500_V1, pipeline.n_motors)
        self.core = Session(
            pipeline,
            stage,
            source="raw_command",
            auto_wait_s=1.0,
            observer=self,
            publish_event=self._publish,
            statustext=self._statustext,
            event_payload=lambda e: payloads.event(e, vehicle=VEHICLE),
            action_payload=lambda i, r, d: payloads.item(i, r, d, vehicle=VEHICLE),
            logger=None,
        )
        self.sim = SimAircraft(
            self.core,
            throttle=phase.throttle_at,
            seed=seed,
            link=lambda clock: VirtualLink(phase.state(seed), clock.now),
            ack_timeout_s=settings.ack_timeout_s,
        )
        assert self.sim.link is not None
        self.link: VirtualLink = self.sim.link
        self.broker = VirtualBroker(self)
        self.sim.clock.call_at(0.0, self.broker.drain)
        self.recorder: FlightRecorder | None = None
        self.recorder_failing = False

    # -- the Observer and the session's outputs ------------------------------------------

    def assessment(self, a: object) -> None:
        pass

    def event(self, e: Event) -> None:
        self.events.append(e)

    def decision(self, item: Action | Judgement) -> None:
        self.items.append(item)

    def _publish(self, payload: dict[str, Any]) -> None:
        self.published.append(payload)
        self.outbox.put(payload)

    def _statustext(self, text: str, severity: str) -> None:
        self.statustexts.append((self.sim.clock.now(), text))

    # -- at the fork ---------------------------------------------------------------------

    def forked(self, name: str) -> None:
        """In the run's own process: its own recorder and MQTT spool, as the service opens
        them (the prefix's events already reached the ground)."""
        d = self.directory / name
        d.mkdir(parents=True, exist_ok=True)
        self.outbox = Outbox(1000, spool=d / "mqtt-outbox.jsonl")
        self.recorder = FlightRecorder(
            d / "recordings", metadata={"vehicle": VEHICLE}, clock=self.sim.clock.now
        )
        self.recorder.watch_health(self._recorder_health)
        self.core.recorder = self.recorder

    def _recorder_health(self, failing: bool, text: str) -> None:
        self.recorder_failing = self.recorder_failing or failing
        self._statustext(text, "error" if failing else "notice")  # the service's one line

    def full_disk_at(self, at: float) -> None:
        """From ``at`` every write to a file fails as on a full disk (RLIMIT_FSIZE: EFBIG;
        the run's own process only, so pipes and the parent are untouched)."""

        def fill() -> None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            _, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
            resource.setrlimit(resource.RLIMIT_FSIZE, (0, hard))

        self.sim.clock.call_at(at, fill)

    def run(self, until: float, fault: str | None, motor: int) -> Outcome:
        """Run to ``until``, with ``fault`` on ``motor`` from the onset plus
        :data:`FAULT_DELAY_S`; what happened after the onset."""
        if fault is not None:
            self.sim.fault(motor, fault, self.at + FAULT_DELAY_S)
        n_events, n_items, n_texts = len(self.events), len(self.items), len(self.statustexts)
        out = Outcome()
        try:
            self.sim.run(until)
        except Exception as exc:  # a crash is a finding, reported with the scenario
            out.error = f"{type(exc).__name__}: {exc}"
        self._judge_into(out, n_events, n_items, n_texts)
        return out

    def _judge_into(self, out: Outcome, n_events: int, n_items: int, n_texts: int) -> None:
        at = self.at
        for e in self.events[n_events:]:
            out.kinds[e.kind] += 1
            if e.reason:
                out.kinds[f"reason:{e.reason}"] += 1
            if e.kind == "fault":
                out.faults.append((e.motor, e.t - at))
        for item in self.items[n_items:]:
            if isinstance(item, Judgement) and item.trigger == "fault" and item.blocked_by:
                out.blocked.append((item.motors, ", ".join(item.blocked_by)))
        r = self.sim.result
        for a, when in zip(r.actions, r.action_times, strict=True):
            if when >= at:
                out.actions.append((a.kind, a.trigger, a.motors, when - at))
        out.results = [
            p["result"]
            for p in self.broker.delivered + [i.payload for i in self.outbox.head(10**6)]
            if p.get("kind") in ACTION_KINDS and p.get("result")
        ]
        if self.recorder_failing:
            out.kinds["recorder_failing"] += 1
        state = self.core.vehicle_state
        if state is None or self.sim.clock.now() - state.t > 1.0:
            out.kinds["vehicle_stale"] += 1
        g = self.link.guard.stats
        refused = g["rx_other_source"] + g["rx_garbage"]
        if refused:
            out.kinds["mavlink_refused"] += refused
        out.statustext_peak = self.core.statustext_peak
        out.statustexts = len(self.statustexts) - n_texts
        out.mqtt_dropped = dict(self.outbox.dropped_by_kind)
        if any(a <= self.sim.clock.now() for a, _ in self.broker.outages) and not self.outbox:
            out.kinds["mqtt_kept"] += 1
        out.mqtt_order_ok = self._in_order()
        out.alerts = [str(a.get("message", "")) for a in self.broker.fleet.alerts]
        out.internal_errors = self.core.stats.internal_errors
        if self.recorder is not None:
            self.recorder.close()
        self.outbox.close()

    def _in_order(self) -> bool:
        """The events reached the ground in the order they were published, none twice."""
        where = {id(p): i for i, p in enumerate(self.published)}
        seen = [where.get(id(p), -1) for p in self.broker.delivered]
        return all(a < b for a, b in itertools.pairwise(seen)) and -1 not in seen
