"""A synthetic fleet: schema-valid payloads for the monitor's tests, its scale benchmark and a
stand-in until the SITL demo publishes: ``python -m companion.sitl.fleet --broker
mqtt://127.0.0.1:1883 --vehicles 3 --fault-vehicle x500-01 --fault-at 10``.

Each :class:`SyntheticVehicle` makes hand-made :class:`~companion.detect.stream.Assessment` and
:class:`~companion.detect.stream.Event` values from a small deterministic model (a hovering
quadcopter, noisy statistics well below the shipped calibration's thresholds) and builds every
payload with the service's own builders (:mod:`companion.core.payloads`), so what it sends is
exactly what ``companion run`` would send. Each motor is assessed :data:`SAMPLES_PER_PAYLOAD`
times per motor payload (50 Hz telemetry under a 10 Hz topic) and its payload carries the
interval's extremes, as the service's (:meth:`companion.core.session.Session.motor_payloads`).
An optional fault makes one motor's ``one_step.power.50`` climb to 0.95x its threshold and then
cross it, at 1.03x, on one reading in the middle of each payload interval (a D2 confirmed just
over its threshold: the payload's ``value`` never shows it, its ``max`` always does): a
``warning`` event at the first crossing, a ``fault`` at a crossing :data:`CONFIRM_S` later, then the
response stage's ``parachute`` action (decided, then accepted) and a latched action in the
status; :data:`LANDED_AFTER_S` later the vehicle is down and disarmed, its healthy motors
``starting`` again (as a stopped motor's are). :func:`publish_fleet` sends a fleet through one
real :class:`~companion.io.mqtt.publisher.MqttPublisher` per vehicle (topics, retained status, last
will).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import random
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final

from companion.core import payloads
from companion.detect.assessment import Assessment, Event
from companion.detect.calibration import calibration_path_for, load_calibration
from companion.io.mqtt.publisher import MqttPublisher
from companion.model.default import default_model_path
from companion.telemetry import VehicleState

CONFIRM_S: Final = 0.5
"""A statistic over its threshold again this long after its first crossing (with no clear
between) is a confirmed fault (the synthetic rule)."""
CLEAR_S: Final = 1.0
"""A warning with no reading over the threshold this long is ``ok`` again."""
FAULT_CHANNEL: Final = "one_step.power.50"
FAULT_RAMP_PER_S: Final = 2.0
"""How fast the faulty statistic climbs, in thresholds per second (up to :data:`FAULT_HOLD`)."""
FAULT_HOLD: Final = 0.95
"""Where the faulty statistic stays between its crossings (thresholds)."""
FAULT_PEAK: Final = 1.03
"""The faulty statistic on its crossing readings (thresholds): a D2 confirmed just over."""
SAMPLES_PER_PAYLOAD: Final = 5
"""Assessments per motor per motor payload (50 Hz telemetry under the 10 Hz motor topic)."""
SAMPLE_DT_S: Final = 0.02
LANDED_AFTER_S: Final = 4.0
"""From the parachute to the vehicle on the ground and disarmed (18 m at about 5 m/s)."""


def default_watched() -> tuple[payloads.Watched, ...]:
    """The shipped calibration's channels and thresholds (what a real vehicle would watch)."""
    return payloads.watched(load_calibration(calibration_path_for(default_model_path())))


@dataclass(slots=True)
class _MotorSim:
    state: str = "ok"
    first_over: float = math.nan
    last_over: float = math.nan


class SyntheticVehicle:
    """One vehicle's payloads over time (``t`` in s of its own clock, from 0).

    Args:
        vehicle: the vehicle id. motors: how many. seed: the noise.
        fault_motor, fault_at_s: the motor whose statistic starts climbing at that time
            (None: a healthy flight). policy: the status' policy name.
        channels: the watched channels (default: the shipped calibration's).
        samples: assessments per motor per payload (:data:`SAMPLES_PER_PAYLOAD`; 1: the
            payload's own reading only, a fifth of the CPU for a big fleet's benchmark).
    """

    def __init__(
        self,
        vehicle: str,
        *,
        motors: int = 4,
        seed: int = 0,
        fault_motor: int | None = None,
        fault_at_s: float | None = None,
        policy: str = "parachute",
        channels: Sequence[payloads.Watched] | None = None,
        samples: int = SAMPLES_PER_PAYLOAD,
    ) -> None:
        if samples < 1:
            raise ValueError(f"samples per payload must be >= 1, got {samples}")
        self.vehicle = vehicle
        self.samples = int(samples)
        self.channels = tuple(channels) if channels is not None else default_watched()
        self.fault_motor = fault_motor
        self.fault_at_s = fault_at_s
        self.policy = policy
        self._rng = random.Random(seed)
        self._motors = [_MotorSim() for _ in range(motors)]
        self._fault_index = [c.channel for c in self.channels].index(FAULT_CHANNEL)
        self.latched: str | None = None
        self.action_t: float | None = None
        """When the parachute was accepted (None: not yet): the descent and landing follow."""
        self._peaks = payloads.IntervalPeaks(motors)
        self.pending_events: list[dict[str, Any]] = []
        """Events, actions and judgements made by :meth:`motor_payloads`, for the caller to
        publish (and clear)."""

    def landed(self, t: float) -> bool:
        """On the ground and disarmed: :data:`LANDED_AFTER_S` after the parachute."""
        return self.action_t is not None and t >= self.action_t + LANDED_AFTER_S

    def _stats(self, motor: int, t: float, crossing: bool) -> tuple[float, ...]:
        if self.landed(t):  # stopped: below idle the statistics are undefined
            return (math.nan,) * len(self.channels)
        out = []
        for k, w in enumerate(self.channels):
            base = w.threshold * (0.25 + 0.1 * math.sin(0.7 * t + motor + k))
            value = base * (1.0 + 0.2 * self._rng.uniform(-1.0, 1.0))
            if (
                motor == self.fault_motor
                and self.fault_at_s is not None
                and t >= self.fault_at_s
                and k == self._fault_index
            ):
                value = w.threshold * min(
                    FAULT_HOLD, 0.3 + FAULT_RAMP_PER_S * (t - self.fault_at_s)
                )
                if crossing and value >= FAULT_HOLD * w.threshold:
                    value = FAULT_PEAK * w.threshold
            out.append(value)
        return tuple(out)

    def assessment(self, motor: int, t: float, *, crossing: bool = False) -> Assessment:
        """Motor ``motor`` at time ``t``: its statistics, and its state as the synthetic
        rule decides (events it causes go to :attr:`pending_events`). ``crossing``: the
        reading on which a faulty statistic crosses its threshold."""
        down = self.landed(t)
        throttle = 0.0 if down else 0.5 + 0.05 * math.sin(0.5 * t + motor)
        rpm = max(0.0, 9000.0 * throttle + self._rng.gauss(0.0, 20.0))
        current = 24.0 * throttle**1.5
        measured = (rpm, 15.8, current, 35.0 + 0.01 * t)
        predicted = (rpm * 1.01, 15.82, current * 1.02, 35.1)
        free_run = (rpm * 0.99, 15.85, current * 0.98, 35.05)
        stats = self._stats(motor, t, crossing)
        self._advance(motor, t, stats)
        if down and self._motors[motor].state != "fault":
            self._motors[motor].state = "starting"  # a stopped motor starts over
        return Assessment(
            t=t,
            motor=motor,
            state=self._motors[motor].state,
            throttle=throttle,
            measured=measured,
            predicted=predicted,
            free_run=free_run,
            errors=(0.01, 0.03, 0.001),
            stats=stats,
            setpoint_age=0.004,
        )

    def _advance(self, motor: int, t: float, stats: tuple[float, ...]) -> None:
        m = self._motors[motor]
        if m.state in ("fault", "starting"):
            return  # latched, as the Pipeline's fault is; or stopped on the ground
        k = self._fault_index
        w = self.channels[k]
        if stats[k] > w.threshold:
            m.last_over = t
            if m.state == "ok":
                m.state, m.first_over = "warning", t
                self._emit(Event(t, motor, "warning", w.channel, stats[k], w.threshold))
            elif t - m.first_over >= CONFIRM_S - 1e-9:
                m.state = "fault"
                self._emit(Event(t, motor, "fault", w.channel, stats[k], w.threshold))
                self._act(motor, t, f"motor {motor}: fault on {w.channel} at 18 m")
        elif m.state == "warning" and t - m.last_over >= CLEAR_S:
            m.state = "ok"
            self._emit(Event(t, motor, "ok"))

    def _emit(self, e: Event) -> None:
        self.pending_events.append(payloads.event(e, vehicle=self.vehicle))

    def _act(self, motor: int, t: float, reason: str) -> None:
        v = self.vehicle
        self.pending_events.append(
            payloads.judgement(
                vehicle=v, t=t, trigger="fault", motors=[motor], action="parachute", blocked_by=[]
            )
        )
        for attempt, result in ((1, "decided"), (1, "accepted")):
            self.pending_events.append(
                payloads.action(
                    vehicle=v,
                    t=t + 0.01 * (result == "accepted"),
                    kind="parachute",
                    reason=reason,
                    motors=[motor],
                    attempt=attempt,
                    result=result,
                    trigger="fault",
                )
            )
        self.latched = "parachute"
        self.action_t = t

    def motor_payloads(self, t: float) -> list[tuple[int, dict[str, Any]]]:
        """Every motor's payload at ``t``: :attr:`samples` assessments, the last at ``t``,
        with the interval's extremes (the middle one is the crossing)."""
        n = self.samples
        out = []
        for i in range(len(self._motors)):
            for j in range(n):
                a = self.assessment(i, t - (n - 1 - j) * SAMPLE_DT_S, crossing=j == n // 2)
                self._peaks.add(a)
            peaks = self._peaks.take(i)
            out.append((i, payloads.motor(a, self.channels, vehicle=self.vehicle, peaks=peaks)))
        return out

    def status_payload(self, t: float) -> dict[str, Any]:
        """The status at ``t`` (the motors' states as of their last assessment)."""
        return payloads.status(
            vehicle=self.vehicle,
            t=t,
            states=[m.state for m in self._motors],
            policy=self.policy,
            dry_run=False,
            throttle_source="raw_command",
            vehicle_state=self.vehicle_state(t),
            latched_action=self.latched,
            latched_acknowledged=self.latched is not None,
            loop_lag_ms=0.3,
            loop_lag_max_ms=2.0,
            cpu_percent=6.0,
            rss_mb=80.0,
            monitored_fraction=1.0,
        )

    def vehicle_state(self, t: float) -> VehicleState:
        """Hovering at about 18 m; under the parachute, descending at 4.5 m/s; then landed
        and disarmed."""
        if self.landed(t):
            return VehicleState(
                t=t - 0.1,
                armed=False,
                in_air=False,
                height_m=0.0,
                vertical_speed_m_s=0.0,
                mode="LAND",
                height_source="home",
            )
        fall_s = None if self.action_t is None else t - self.action_t
        return VehicleState(
            t=t - 0.1,
            armed=True,
            in_air=True,
            height_m=18.0 + math.sin(0.1 * t) - (0.0 if fall_s is None else 4.5 * fall_s),
            vertical_speed_m_s=0.1 * math.cos(0.1 * t) if fall_s is None else -4.5,
            mode="MISSION",
            height_source="home",
        )


@dataclass(frozen=True, slots=True)
class FleetRun:
    """What :func:`publish_fleet` sent (its publishers' counters, summed)."""

    ticks: int
    status_sent: int
    motor_sent: int
    events_sent: int


async def publish_fleet(
    url: str,
    vehicles: Sequence[SyntheticVehicle],
    *,
    duration_s: float,
    motor_hz: float = 10.0,
    status_hz: float = 2.0,
    clock: Callable[[], float] = time.monotonic,
    stop: asyncio.Event | None = None,
    **publisher_kw: Any,
) -> FleetRun:
    """Publish ``vehicles`` for ``duration_s`` (or until ``stop`` is set) at their full rates:
    every motor at ``motor_hz``, the status at ``status_hz``, events as they happen. Each
    vehicle has its own :class:`MqttPublisher` (``publisher_kw`` go to it); at the end each
    says goodbye (``online`` false), as a stopped service does."""
    pubs = [
        MqttPublisher(url, v.vehicle, motor_period_s=0.9 / motor_hz, **publisher_kw)
        for v in vehicles
    ]
    tasks = [asyncio.create_task(p.run(), name=f"synthetic-{p.vehicle_id}") for p in pubs]
    start = clock()
    ticks = 0
    next_status = 0.0
    try:
        while (t := clock() - start) < duration_s and not (stop is not None and stop.is_set()):
            for v, pub in zip(vehicles, pubs, strict=True):
                for i, payload in v.motor_payloads(t):
                    pub.publish_motor(i, payload)
                for e in v.pending_events:
                    pub.publish_event(e)
                changed = bool(v.pending_events)
                v.pending_events.clear()
                if t >= next_status or changed:  # a new state shows at once
                    pub.publish_status(v.status_payload(t))
            if t >= next_status:
                next_status += 1.0 / status_hz
            ticks += 1
            # ticks on a fixed grid, so a slow tick does not slow the rate
            await asyncio.sleep(max(0.0, start + ticks / motor_hz - clock()))
        await asyncio.sleep(0.3)  # let the last payloads and events leave
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    stats = [p.stats for p in pubs]
    return FleetRun(
        ticks,
        sum(s["status_sent"] for s in stats),
        sum(s["motor_sent"] for s in stats),
        sum(s["events_sent"] for s in stats),
    )


def fleet(
    n: int,
    *,
    prefix: str = "x500-",
    fault_vehicle: str | None = None,
    fault_motor: int = 2,
    fault_at_s: float | None = None,
    motors: int = 4,
    samples: int = SAMPLES_PER_PAYLOAD,
) -> list[SyntheticVehicle]:
    """``n`` vehicles ``x500-01`` ... (one calibration load for all)."""
    channels = default_watched()
    out = []
    for i in range(n):
        name = f"{prefix}{i + 1:02d}"
        faulty = name == fault_vehicle and fault_at_s is not None
        out.append(
            SyntheticVehicle(
                name,
                motors=motors,
                seed=i,
                channels=channels,
                fault_motor=fault_motor if faulty else None,
                fault_at_s=fault_at_s if faulty else None,
                samples=samples,
            )
        )
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.sitl.fleet", description=__doc__)
    ap.add_argument("--broker", default="mqtt://127.0.0.1:1883")
    ap.add_argument("--vehicles", type=int, default=1)
    ap.add_argument("--duration", type=float, default=60.0, help="s (default 60)")
    ap.add_argument("--fault-vehicle", default="x500-01")
    ap.add_argument("--fault-motor", type=int, default=2)
    ap.add_argument("--fault-at", type=float, default=None, help="s; none: a healthy fleet")
    ap.add_argument(
        "--samples",
        type=int,
        default=SAMPLES_PER_PAYLOAD,
        help=f"assessments per motor payload (default {SAMPLES_PER_PAYLOAD}: 50 Hz under 10 Hz)",
    )
    args = ap.parse_args(argv)
    if args.samples < 1:
        ap.error(f"--samples must be >= 1, got {args.samples}")
    vs = fleet(
        args.vehicles,
        fault_vehicle=args.fault_vehicle,
        fault_motor=args.fault_motor,
        fault_at_s=args.fault_at,
        samples=args.samples,
    )
    with contextlib.suppress(KeyboardInterrupt):
        run = asyncio.run(publish_fleet(args.broker, vs, duration_s=args.duration))
        print(f"sent {run.motor_sent} motor, {run.status_sent} status, {run.events_sent} events")
    return 0


if __name__ == "__main__":
    sys.exit(main())
