"""A simulated aircraft's CAN bus in real time, for the service's end-to-end tests
(tests/test_service.py) and its benchmark (companion/bench/speed/service_speed.py): ESC nodes
with the simulator's physics on a python-can virtual bus, obeying a flight controller that sends
esc.RawCommand at 100 Hz on the running loop's clock; and a params file for a service that
talks to a mock PX4 and a broker over loopback.

The virtual-time twin, for the scenario tests, is companion/sitl/virtual_aircraft.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
from collections.abc import Callable, Mapping
from pathlib import Path

import can

from companion.io.dronecan import CMD_MAX, RawCommand, encode_raw_command, frame_to_message
from companion.io.dronecan.can_bus import open_bus
from companion.sitl.esc_nodes import (
    EscNodeConfig,
    SimEscNode,
    WallClock,
    raw_command_filter,
    start_nodes,
)
from companion.sitl.virtual_aircraft import FC_NODE_ID

_channels = itertools.count()


def rt_profile(t: float) -> float:
    """Idle for 0.5 s, a 1 s ramp to 0.45, then hover with a slow wave."""
    if t < 0.5:
        return 0.08
    if t < 1.5:
        return 0.08 + (t - 0.5) * 0.37
    return 0.45 + 0.04 * math.sin(2 * math.pi * (t - 1.5) / 5.0)


class RealTimeAircraft:
    """ESC nodes and a RawCommand sender on a virtual bus, in real time, on the running loop.

    Use as ``async with RealTimeAircraft(conditions={2: ("motor_stop", 6.0)}) as ac:``; the
    service reads ``ac.channel`` (its own bus end: :meth:`companion_bus`).
    """

    def __init__(
        self,
        *,
        conditions: Mapping[int, tuple[str, float | None]] | None = None,
        throttle: Callable[[float], float] = rt_profile,
        n_motors: int = 4,
        seed: int = 11,
    ) -> None:
        self.channel = f"service-rt-{next(_channels)}"
        self.conditions = dict(conditions or {})
        self.throttle = throttle
        self.n_motors = n_motors
        self.seed = seed
        self._buses: list[can.BusABC] = []
        self.nodes: list[SimEscNode] = []
        self.commands_enabled = True
        self.t0 = math.nan
        self._task: asyncio.Task[None] | None = None

    def bus(self, *, filters: can.typechecking.CanFilters | None = None) -> can.BusABC:
        b = open_bus(f"virtual:{self.channel}", can_filters=filters)
        self._buses.append(b)
        return b

    def now(self) -> float:
        """Seconds since the aircraft started."""
        return self.clock.now() - self.t0

    async def __aenter__(self) -> RealTimeAircraft:
        self.clock = WallClock()
        self.t0 = self.clock.now()
        configs = [
            EscNodeConfig(20 + i, i, None, *self.conditions.get(i, ("T", None)))
            for i in range(self.n_motors)
        ]
        # the nodes hear RawCommand only (their notifier threads would decode everything else
        # for nothing; a filtered recv() with a timeout, as the notifier's, keeps draining)
        self.nodes = start_nodes(
            configs, lambda: self.bus(filters=raw_command_filter()), self.clock, seed=self.seed
        )
        self.fc_bus = self.bus()
        self._task = asyncio.create_task(self._commander(), name="sim-fc")
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        for node in self.nodes:
            node.stop()
        self.clock.close()
        for b in self._buses:
            b.shutdown()

    async def _commander(self) -> None:
        tid = 0
        k = 0
        while True:
            k += 1
            await self.clock.sleep_until(self.t0 + k * 0.01)
            if not self.commands_enabled:
                continue
            u = min(1.0, max(0.0, self.throttle(self.now())))
            cmd = tuple([round(u * CMD_MAX)] * self.n_motors)
            stamp = self.clock.now()
            for frame in encode_raw_command(RawCommand(cmd), node_id=FC_NODE_ID, transfer_id=tid):
                self.fc_bus.send(frame_to_message(frame, timestamp=stamp))
            tid = (tid + 1) % 32


def write_params(
    directory: Path,
    *,
    mavlink_port: int,
    mqtt_url: str | None,
    policy: str = "terminate",
    source: str = "raw_command",
    bus: str = "virtual:unused",
    extra: str = "",
) -> Path:
    """A params file for a test or benchmark service (grace 2 s so a fault at 6 s can act)."""
    mqtt = f'enabled = true\nurl = "{mqtt_url}"' if mqtt_url else "enabled = false"
    text = f"""
[vehicle]
name = "test_x500"

[can]
bus = "{bus}"

[throttle]
source = "{source}"
auto_wait_s = 1.0

[mavlink]
url = "udpin://127.0.0.1:{mavlink_port}"
reconnect_max_s = 0.5

[response]
policy = "{policy}"
spool_up_grace_s = 2.0
ack_timeout_s = 0.5

[mqtt]
{mqtt}

[recorder]
directory = "{directory / "recordings"}"

[log]
level = "info"
{extra}
"""
    path = directory / "test_x500.toml"
    path.write_text(text)
    return path
