"""The fleet as the ground station knows it: every vehicle seen on the broker, built only from
validated payloads (:mod:`companion.monitor.validate`).

:class:`FleetState` is plain synchronous code with an injected clock: the MQTT subscriber, the
demo's live view and the tests feed it, and the terminal renderer and the web server read its
:meth:`FleetState.snapshot` (JSON-able, the same dict ``companion monitor --once --json``
prints) and :meth:`FleetState.vehicle_detail` (with the last minute of each motor's statistics
for the plots). A payload that fails its schema is counted per reason and per vehicle and its
line kept, never raised.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final

from companion.kinds import QUIET_STATES, SILENT_ON_GROUND, GroundState
from companion.monitor.validate import Message, Rejection, check

STALE_AFTER_S: Final = 3.0
"""A vehicle whose newest status is older than this is ``stale`` (status comes at 1-2 Hz)."""
HISTORY_S: Final = 60.0
"""How much of each motor's statistics is kept for the plots (s of the vehicle's clock)."""
EVENTS_KEPT: Final = 50
"""Events kept per vehicle (and alerts for the whole fleet)."""
SEVERE_STATES: Final = {"fault": 3, "warning": 2}
"""Motor states that make a vehicle's tile loud; any other alarm state is a health alarm (1)."""
SCHEMA_VERSION: Final = "companion.monitor-snapshot/1"


def motor_rank(state: str) -> int:
    """How loud a motor state is: fault 3, warning 2, other alarm 1, ok/starting 0."""
    return SEVERE_STATES.get(state, 0 if state in QUIET_STATES else 1)


@dataclass(slots=True)
class MotorView:
    """One motor: its latest payload, when it arrived, and the statistics' history
    (``(seq, t, values)``, ``t`` on the vehicle's clock)."""

    payload: dict[str, Any]
    received: float
    history: deque[tuple[int, float, tuple[float | None, ...]]] = field(default_factory=deque)


@dataclass(slots=True)
class VehicleView:
    """One vehicle: the retained ``online`` and ``status``, the motors, the last events."""

    vehicle: str
    online: bool | None = None
    online_received: float = float("nan")
    status: dict[str, Any] | None = None
    status_received: float = float("nan")
    motors: dict[int, MotorView] = field(default_factory=dict)
    events: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=EVENTS_KEPT))
    event_keys: deque[tuple[Any, ...]] = field(
        default_factory=lambda: deque(maxlen=4 * EVENTS_KEPT)
    )
    rejected: int = 0
    seq: int = 0
    """Counts history samples (the web pages ask for those after the last they have)."""


def _event_key(p: Mapping[str, Any]) -> tuple[Any, ...]:
    """Identity of an event: delivery is at least once (docs/mqtt.md), so a repeat is dropped."""
    return (
        p.get("schema"),
        p.get("t"),
        p.get("kind"),
        p.get("trigger"),
        p.get("motor"),
        p.get("attempt"),
        p.get("result"),
        p.get("message"),
    )


class FleetState:
    """Every vehicle seen, from validated MQTT messages.

    Args:
        stale_after_s: an online vehicle whose status is older than this is ``stale`` (s).
        history_s: seconds of each motor's statistics kept for the plots.
        clock: monotonic seconds (injected: tests advance it, never sleep).
        wall_clock: epoch seconds, for the alerts' arrival times shown to people.
    """

    def __init__(
        self,
        *,
        stale_after_s: float = STALE_AFTER_S,
        history_s: float = HISTORY_S,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.stale_after_s = float(stale_after_s)
        self.history_s = float(history_s)
        self._clock = clock
        self._wall = wall_clock
        self.vehicles: dict[str, VehicleView] = {}
        self.accepted = 0
        self.rejections: Counter[str] = Counter()
        self.last_rejections: deque[str] = deque(maxlen=5)
        self.alerts: deque[dict[str, Any]] = deque(maxlen=EVENTS_KEPT)
        self.alert_seq = 0
        """Grows by one per alert (a fault, a common cause, an action): the terminal rings
        its bell when it grows."""
        self.broker: dict[str, Any] = {
            "url": "",
            "connected": False,
            "error": "not connected yet",
            "since": self._wall(),
        }
        self.version = 0
        """Grows with every change (the web server pushes when it moves)."""

    # -- input -------------------------------------------------------------------------------

    def handle(self, topic: str, body: bytes) -> bool:
        """One MQTT message: True if taken, False if rejected (counted, never raised)."""
        result = check(topic, body)
        if isinstance(result, Rejection):
            self.reject(result, topic)
            return False
        self.ingest(result)
        return True

    def reject(self, rejection: Rejection, topic: str = "") -> None:
        """Count a bad message (per reason, and per vehicle when the topic names one)."""
        self.rejections[rejection.reason] += 1
        self.last_rejections.append(rejection.detail)
        parts = topic.split("/")
        if len(parts) >= 3 and parts[0] == "companion" and parts[1] in self.vehicles:
            self.vehicles[parts[1]].rejected += 1
        self.version += 1

    def ingest(self, message: Message) -> None:
        """A validated message (the demo's live view calls this with its own payloads)."""
        now = self._clock()
        v = self.vehicles.get(message.vehicle)
        if v is None:
            v = self.vehicles[message.vehicle] = VehicleView(message.vehicle)
        p = message.payload
        if message.kind == "online":
            v.online, v.online_received = bool(p), now
        elif message.kind == "status":
            v.status, v.status_received = p, now
        elif message.kind == "motor":
            self._motor(v, message.motor, p, now)
        else:
            self._event(v, p)
        self.accepted += 1
        self.version += 1

    def _motor(self, v: VehicleView, index: int, p: dict[str, Any], now: float) -> None:
        view = v.motors.get(index)
        if view is None:
            view = v.motors[index] = MotorView(p, now)
        view.payload, view.received = p, now
        t = float(p["t"])
        hist = view.history
        if hist and t < hist[-1][1]:
            hist.clear()  # the vehicle's clock went back: a restarted service
        v.seq += 1
        # the interval's largest where the payload has it (docs/mqtt.md): a 10 Hz payload's
        # value is a sample, and an excursion between two payloads would never reach the line
        hist.append((v.seq, t, tuple(s["max"] if "max" in s else s["value"] for s in p["stats"])))
        while hist and hist[0][1] < t - self.history_s:
            hist.popleft()

    def _event(self, v: VehicleView, p: dict[str, Any]) -> None:
        key = _event_key(p)
        if key in v.event_keys:
            return
        v.event_keys.append(key)
        v.events.append(p)
        if p.get("severity") == "critical":
            self.alert_seq += 1
            self.alerts.append(
                {
                    "seq": self.alert_seq,
                    "vehicle": v.vehicle,
                    "received": self._wall(),
                    "message": p.get("message", ""),
                    "schema": p.get("schema"),
                }
            )

    def set_broker(self, url: str, connected: bool, error: str = "") -> None:
        """The subscriber's connection: up, or down with the reason."""
        if connected != self.broker["connected"] or error != self.broker["error"]:
            self.broker = {
                "url": url,
                "connected": connected,
                "error": error,
                "since": self._wall(),
            }
            self.version += 1

    # -- output ------------------------------------------------------------------------------

    def link(self, v: VehicleView, now: float) -> str:
        """``offline`` (online false: the will or a clean stop), ``stale`` (no fresh status),
        ``online``, or ``unknown`` (nothing retained about it yet)."""
        if v.online is False:
            return "offline"
        if v.status is None or now - v.status_received > self.stale_after_s:
            return "stale" if v.online or v.status is not None else "unknown"
        return "online"

    def _motor_summary(self, v: VehicleView, now: float) -> list[dict[str, Any]]:
        """Per motor the newest of the motor payload and the status (the status also lists
        motors that publish no motor payload, e.g. not monitored ones)."""
        out: dict[int, dict[str, Any]] = {}
        if v.status is not None:
            for m in v.status["motors"]:
                out[m["motor"]] = {
                    "motor": m["motor"],
                    "state": m["state"],
                    "reason": m["reason"],
                    "age_s": now - v.status_received,
                }
        for i, view in v.motors.items():
            if i in out and view.received < v.status_received:
                out[i] |= _motor_fields(view.payload)
                continue
            p = view.payload
            out[i] = {
                "motor": i,
                "state": p["state"],
                "reason": p["reason"],
                "age_s": now - view.received,
                **_motor_fields(p),
            }
        ground = _on_ground(v.status)
        for m in out.values():
            m["shown"] = ground if ground and m["state"] in SILENT_ON_GROUND else m["state"]
        return [out[i] for i in sorted(out)]

    def vehicle_summary(self, v: VehicleView, now: float) -> dict[str, Any]:
        """One vehicle as the fleet page, the terminal and ``--json`` show it."""
        s = v.status
        vs = s["vehicle_state"] if s is not None else {}
        motors = self._motor_summary(v, now)
        latest = max((m.payload["time"] for m in v.motors.values()), default=None)
        worst = max((motor_rank(m["state"]) for m in motors), default=0)
        link = self.link(v, now)
        return {
            "vehicle": v.vehicle,
            "link": link,
            "online": v.online,
            "status_age_s": None if s is None else round(now - v.status_received, 3),
            "status_time": None if s is None else s["time"],
            "armed": vs.get("armed"),
            "in_air": vs.get("in_air"),
            "mode": vs.get("mode"),
            "height_m": vs.get("height_m"),
            "vehicle_state_stale": vs.get("stale"),
            "policy": None if s is None else s["policy"],
            "dry_run": None if s is None else s["dry_run"],
            "version": None if s is None else s["version"],
            "latched_action": None if s is None else s["latched_action"],
            "health": None if s is None else s["health"],
            # the whole vehicle's blind spell (bus_silent, service_stall, overloaded); None: none
            "not_monitoring": None if s is None else s.get("not_monitoring"),
            "motors": motors,
            "worst": worst,
            "alarm": worst >= 3 or bool(s and s["latched_action"]),
            "events": list(v.events)[-5:],
            "rejected": v.rejected,
            "latest_motor_time": latest,
        }

    def snapshot(self) -> dict[str, Any]:
        """The whole fleet (JSON-able): what ``companion monitor --once --json`` prints."""
        now = self._clock()
        return {
            "schema": SCHEMA_VERSION,
            "time": self._wall(),
            "broker": dict(self.broker),
            "accepted": self.accepted,
            "rejected": sum(self.rejections.values()),
            "rejections": dict(self.rejections),
            "last_rejections": list(self.last_rejections),
            "alert_seq": self.alert_seq,
            "alerts": list(self.alerts)[-5:],
            "vehicles": [
                self.vehicle_summary(self.vehicles[k], now) for k in sorted(self.vehicles)
            ],
        }

    def vehicle_detail(self, vehicle: str, after_seq: int = 0) -> dict[str, Any] | None:
        """One vehicle for its page: the summary, the latest motor payloads, every event
        kept, and the history samples after ``after_seq`` (all for 0). None if unknown."""
        v = self.vehicles.get(vehicle)
        if v is None:
            return None
        now = self._clock()
        history = {
            str(i): {
                "channels": [s["channel"] for s in view.payload["stats"]],
                "thresholds": [s["threshold"] for s in view.payload["stats"]],
                "samples": [
                    [t, list(values)] for seq, t, values in view.history if seq > after_seq
                ],
            }
            for i, view in sorted(v.motors.items())
        }
        return {
            **self.vehicle_summary(v, now),
            "events": list(v.events),
            "status": v.status,
            "motor_payloads": {str(i): m.payload for i, m in sorted(v.motors.items())},
            "history": history,
            "seq": v.seq,
            "history_s": self.history_s,
        }


def _on_ground(status: Mapping[str, Any] | None) -> GroundState | None:
    """``disarmed`` or ``landed`` when the newest status says so (its vehicle state not
    stale), else None: what a stopped motor's tile shows after a landing or a parachute."""
    if status is None:
        return None
    vs = status.get("vehicle_state") or {}
    if vs.get("stale"):
        return None
    if vs.get("armed") is False:
        return "disarmed"
    if vs.get("in_air") is False:
        return "landed"
    return None


def _motor_fields(p: Mapping[str, Any]) -> dict[str, Any]:
    """The numbers a motor row shows: throttle, rpm and electrical power (W) measured and
    predicted one step ahead, and the watched statistics."""
    meas, pred = p["measured"], p["predicted"]
    return {
        "throttle": p["throttle"],
        "rpm": meas["rpm"],
        "rpm_predicted": pred["rpm"],
        "power_w": _power(meas),
        "power_predicted_w": _power(pred),
        "stats": p["stats"],
        "time": p["time"],
    }


def _power(q: Mapping[str, Any]) -> float | None:
    v, a = q.get("voltage_v"), q.get("current_a")
    return None if v is None or a is None else float(v) * float(a)
