"""Simulated ESC nodes on a python-can virtual bus: timing, keep-alive, index mapping, clocks.

Virtual-time tests run the discrete-event clock (no sleeping); a monitor end of the bus
decodes everything the nodes send with the DroneCAN decoder.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
from typing import Any

import can
import numpy as np
import pytest

from companion.io.dronecan import (
    ESC_STATUS_ID,
    NODE_STATUS_ID,
    Decoder,
    EscStatus,
    NodeStatus,
    RawCommand,
    Transfer,
    encode_raw_command,
    feed_message,
    frame_to_message,
)
from companion.io.dronecan.can_bus import open_bus
from companion.sitl.esc_nodes import (
    HEALTH_OK,
    HEALTH_WARNING,
    MODE_OPERATIONAL,
    EscNodeConfig,
    LocalChannel,
    SimEscNode,
    VirtualClock,
    WallClock,
    bench_params,
    raw_command_filter,
    start_nodes,
)

_names = itertools.count()
LOSSLESS = dataclasses.replace(
    bench_params(), esc=dataclasses.replace(bench_params().esc, frame_loss=0.0)
)


class Monitor:
    """The test's end of the bus: every transfer the nodes send, and a command sender."""

    def __init__(self, channel: str, clock: VirtualClock | WallClock) -> None:
        self.bus = open_bus(f"virtual:{channel}", preserve_timestamps=True)
        self.clock = clock
        self.decoder = Decoder()
        self.transfers: list[Transfer] = []
        self.tid = 0
        clock.attach(self.bus, self.on_message)

    def on_message(self, msg: can.Message) -> None:
        tr = feed_message(self.decoder, msg)
        if tr is not None:
            self.transfers.append(tr)

    def command(self, *cmd: int) -> None:
        now = self.clock.now()
        for frame in encode_raw_command(RawCommand(cmd), node_id=10, transfer_id=self.tid):
            self.bus.send(frame_to_message(frame, timestamp=now))
        self.tid += 1

    def statuses(self, node_id: int) -> list[tuple[float, int, EscStatus]]:
        """(time, transfer id, message) of every esc.Status of ``node_id``."""
        out = []
        for tr in self.transfers:
            if tr.type_id == ESC_STATUS_ID and tr.source_node == node_id:
                assert isinstance(tr.message, EscStatus)
                out.append((tr.t, tr.transfer_id, tr.message))
        return out

    def node_statuses(self, node_id: int) -> list[tuple[float, int, NodeStatus]]:
        """The same for NodeStatus."""
        out = []
        for tr in self.transfers:
            if tr.type_id == NODE_STATUS_ID and tr.source_node == node_id:
                assert isinstance(tr.message, NodeStatus)
                out.append((tr.t, tr.transfer_id, tr.message))
        return out


@pytest.fixture
def channel() -> str:
    return f"test-esc-nodes-{next(_names)}"


def virtual_setup(
    channel: str, configs: list[EscNodeConfig], *, seed: int = 0
) -> tuple[VirtualClock, Monitor, list[SimEscNode]]:
    clock = VirtualClock()
    monitor = Monitor(channel, clock)
    nodes = start_nodes(
        configs,
        lambda: open_bus(
            f"virtual:{channel}", can_filters=raw_command_filter(), preserve_timestamps=True
        ),
        clock,
        params=LOSSLESS,
        seed=seed,
    )
    return clock, monitor, nodes


def shutdown(monitor: Monitor, nodes: list[SimEscNode]) -> None:
    monitor.bus.shutdown()
    for node in nodes:
        node.bus.shutdown()


def drive(
    clock: VirtualClock, monitor: Monitor, cmd: tuple[int, ...], t0: float, t1: float
) -> None:
    """Send ``cmd`` at 100 Hz from t0 to t1 (exclusive)."""
    for k in range(round((t1 - t0) * 100)):
        clock.call_at(t0 + k / 100, lambda: monitor.command(*cmd))


def test_node_status_at_1_hz_with_uptime_health_and_mode(channel: str) -> None:
    clock, monitor, nodes = virtual_setup(channel, [EscNodeConfig(20), EscNodeConfig(21, 1)])
    clock.run_until(5.5)
    for node_id in (20, 21):
        beats = monitor.node_statuses(node_id)
        assert [t for t, _, _ in beats] == pytest.approx([0, 1, 2, 3, 4, 5])
        assert [m.uptime_sec for _, _, m in beats] == [0, 1, 2, 3, 4, 5]
        assert {(m.health, m.mode) for _, _, m in beats} == {(HEALTH_OK, MODE_OPERATIONAL)}
        assert [tid for _, tid, _ in beats] == [0, 1, 2, 3, 4, 5]
    shutdown(monitor, nodes)


def test_health_warning_while_hot(channel: str) -> None:
    clock = VirtualClock()
    monitor = Monitor(channel, clock)
    node = SimEscNode(
        EscNodeConfig(20),
        open_bus(f"virtual:{channel}", preserve_timestamps=True),
        clock,
        params=LOSSLESS,
        warn_temperature_c=-50.0,
    )
    node.start()
    clock.run_until(2.5)
    beats = monitor.node_statuses(20)
    assert len(beats) == 3
    assert {m.health for _, _, m in beats} == {HEALTH_WARNING}
    shutdown(monitor, [node])


def test_status_at_100_hz_with_transfer_ids_mod_32(channel: str) -> None:
    clock, monitor, nodes = virtual_setup(channel, [EscNodeConfig(20), EscNodeConfig(23, 3)])
    clock.run_until(4.0)
    for node_id, index in ((20, 0), (23, 3)):
        statuses = monitor.statuses(node_id)
        assert len(statuses) in (399, 400)  # the phase decides whether the 400th is due yet
        dt = np.diff([t for t, _, _ in statuses])
        assert dt.mean() == pytest.approx(0.01, rel=1e-3)
        assert dt.min() > 0.006  # jittered, and in order
        assert dt.max() < 0.014
        assert [tid for _, tid, _ in statuses] == [k % 32 for k in range(len(statuses))]
        assert {m.esc_index for _, _, m in statuses} == {index}
        assert {m.rpm for _, _, m in statuses} == {0}  # no command yet: the motor stands still
    shutdown(monitor, nodes)


def _by_time(statuses: list[tuple[float, int, EscStatus]], t0: float, t1: float) -> list[EscStatus]:
    return [m for t, _, m in statuses if t0 <= t < t1]


def test_keepalive_stops_the_motor_half_a_second_after_the_last_command(channel: str) -> None:
    clock, monitor, nodes = virtual_setup(channel, [EscNodeConfig(20)])
    drive(clock, monitor, (4096,), 0.0, 2.0)  # the last command at 1.99 s
    clock.run_until(4.0)
    statuses = monitor.statuses(20)
    running = _by_time(statuses, 0.5, 2.45)
    assert {m.power_rating_pct for m in running} == {50}
    assert min(m.rpm for m in running[50:]) > 5000
    stopped = _by_time(statuses, 2.5, 4.0)
    assert {m.power_rating_pct for m in stopped} == {0}
    assert stopped[-1].rpm < 0.3 * running[-1].rpm  # spinning down, unpowered
    assert nodes[0].keepalive_stops == 1
    assert nodes[0].commands_heard == 200
    shutdown(monitor, nodes)


def test_each_node_obeys_its_command_element_and_reports_its_index(channel: str) -> None:
    configs = [
        EscNodeConfig(20, esc_index=3, command_index=1),
        EscNodeConfig(21, esc_index=0),  # obeys element 0
        EscNodeConfig(22, esc_index=5),  # element 5: beyond the command, not for it
    ]
    clock, monitor, nodes = virtual_setup(channel, configs)
    drive(clock, monitor, (0, 8191, 0, 0), 0.0, 1.0)
    clock.run_until(1.0)
    pct = {
        node_id: {m.power_rating_pct for m in _by_time(monitor.statuses(node_id), 0.1, 1.0)}
        for node_id in (20, 21, 22)
    }
    assert pct == {20: {100}, 21: {0}, 22: {0}}
    indices = {n: {m.esc_index for m in _by_time(monitor.statuses(n), 0, 1)} for n in (20, 21, 22)}
    assert indices == {20: {3}, 21: {0}, 22: {5}}
    assert [n.commands_heard for n in nodes] == [100, 100, 0]
    shutdown(monitor, nodes)


def test_virtual_time_is_deterministic(channel: str) -> None:
    def run(name: str) -> list[tuple[float, int, float]]:
        clock, monitor, nodes = virtual_setup(name, [EscNodeConfig(20, condition="D2")], seed=3)
        drive(clock, monitor, (5000,), 0.0, 1.0)
        clock.run_until(1.0)
        shutdown(monitor, nodes)
        return [(t, m.rpm, m.current) for t, _, m in monitor.statuses(20)]

    assert run(channel + "-a") == run(channel + "-b")


def test_the_same_nodes_run_on_the_wall_clock(channel: str) -> None:
    async def main() -> tuple[list[tuple[float, int, EscStatus]], list[Any]]:
        clock = WallClock()
        monitor = Monitor(channel, clock)
        nodes = start_nodes(
            [EscNodeConfig(20)],
            lambda: open_bus(f"virtual:{channel}", can_filters=raw_command_filter()),
            clock,
            params=LOSSLESS,
        )
        t0 = clock.now()
        for k in range(30):
            await clock.sleep_until(t0 + k / 100)
            monitor.command(8191)
        await clock.sleep_until(t0 + 0.3)
        clock.close()
        shutdown(monitor, nodes)
        return monitor.statuses(20), monitor.node_statuses(20)

    statuses, beats = asyncio.run(main())
    assert 20 <= len(statuses) <= 40  # about 30 in 0.3 s, give or take a loaded machine
    assert len(beats) == 1
    assert max(m.power_rating_pct for _, _, m in statuses) == 100


def test_a_local_channel_is_a_virtual_bus_without_the_copies() -> None:
    """SimAircraft's bus: a frame reaches every other end's queue in order, a copy with the
    sender's stamp; never the sender's own end, nor an end that only sends; a closed end
    refuses."""
    local = LocalChannel("test")
    sender, a, b, quiet = local.end(), local.end(), local.end(), local.end(receives=False)
    frames = [
        can.Message(timestamp=1.5 + k, arbitration_id=0x100 + k, data=[k, 2]) for k in range(3)
    ]
    for f in frames:
        sender.send(f)
    quiet.send(can.Message(timestamp=9.0, arbitration_id=0x7, data=b"q"))
    for end in (a, b):
        got = [m for _ in range(4) if (m := end.recv(0.0)) is not None]
        assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in got] == [
            (f.timestamp, f.arbitration_id, bytes(f.data)) for f in frames
        ] + [(9.0, 0x7, b"q")]
        assert all(m is not f and m.data is not f.data for m, f in zip(got, frames, strict=False))
        assert end.recv(0.0) is None  # nothing waits, nothing blocks
    assert sender.recv(0.0) is not None  # the quiet end's frame
    assert sender.recv(0.0) is None
    assert quiet.recv(0.0) is None
    b.shutdown()
    sender.send(frames[0])
    assert a.recv(0.0) is not None
    with pytest.raises(can.CanOperationError):
        b.send(frames[0])
    for end in (sender, a, quiet):
        end.shutdown()
    assert local.queues == []


def test_node_configs_are_checked() -> None:
    with pytest.raises(ValueError, match="node id"):
        EscNodeConfig(0)
    with pytest.raises(ValueError, match="esc_index"):
        EscNodeConfig(20, esc_index=32)
    with pytest.raises(ValueError, match="differ"):
        start_nodes(
            [EscNodeConfig(20), EscNodeConfig(20, 1)],
            lambda: open_bus("virtual:never-opened"),
            VirtualClock(),
        )


def test_nodes_share_the_vehicles_motors_and_battery(channel: str) -> None:
    """Four nodes on one VehicleMotors: one battery, so the nodes report one sagging voltage,
    and a command to one motor loads the bus voltage all of them see."""
    from companion.sim.vehicle_motors import VehicleMotors  # noqa: PLC0415

    clock = VirtualClock()
    monitor = Monitor(channel, clock)
    lossless = dataclasses.replace(
        bench_params(), battery=dataclasses.replace(bench_params().battery, bench_supply_v=None)
    )
    lossless = dataclasses.replace(lossless, esc=dataclasses.replace(lossless.esc, frame_loss=0.0))
    motors = VehicleMotors(lossless, seed=0)
    configs = [EscNodeConfig(20 + i, esc_index=i, command_index=i) for i in range(4)]
    nodes = start_nodes(
        configs,
        lambda: open_bus(
            f"virtual:{channel}", can_filters=raw_command_filter(), preserve_timestamps=True
        ),
        clock,
        params=lossless,
        motors=motors,
    )
    drive(clock, monitor, (0, 0, 0, 0), 0.0, 1.0)
    drive(clock, monitor, (6000, 0, 0, 0), 1.0, 3.0)
    clock.run_until(3.0)
    idle = [
        np.mean([m.voltage for m in _by_time(monitor.statuses(20 + i), 0.5, 1.0)]) for i in range(4)
    ]
    loaded = [
        np.mean([m.voltage for m in _by_time(monitor.statuses(20 + i), 2.5, 3.0)]) for i in range(4)
    ]
    assert max(idle) - min(idle) < 0.05  # one battery
    assert max(loaded) - min(loaded) < 0.05
    assert np.mean(loaded) < np.mean(idle) - 0.2  # motor 0's current sags it for all
    rpm = [np.mean([m.rpm for m in _by_time(monitor.statuses(20 + i), 2.5, 3.0)]) for i in range(4)]
    assert rpm[0] > 5000
    assert max(rpm[1:]) < 100
    shutdown(monitor, nodes)


def test_nodes_report_a_mock_vehicle_flying_closed_loop(channel: str) -> None:
    """ClosedLoopMotors: the simulated flight controller flies; the nodes report its motors
    (power rating = the throttle it commands) at their clock's pace."""
    from companion.sim.closed_loop import ClosedLoop  # noqa: PLC0415
    from companion.sim.mission import Leg, Mission  # noqa: PLC0415
    from companion.sim.vehicle_motors import ClosedLoopMotors  # noqa: PLC0415

    mission = Mission(name="hover", takeoff_altitude_m=5.0, legs=(Leg("hover", 30.0, 5.0),))
    loop = ClosedLoop([mission], [["T"] * 4], duration_s=20.0)
    clock = VirtualClock()
    monitor = Monitor(channel, clock)
    configs = [EscNodeConfig(20 + i, esc_index=i, command_index=i) for i in range(4)]
    nodes = start_nodes(
        configs,
        lambda: open_bus(
            f"virtual:{channel}", can_filters=raw_command_filter(), preserve_timestamps=True
        ),
        clock,
        params=loop.params,
        motors=ClosedLoopMotors(loop),
    )
    clock.run_until(12.0)
    assert loop.traj.phase[0] == 2  # in its mission: took off on the nodes' clock
    assert abs(-loop.pos[0, 2] - 5.0) < 0.3
    pct = [m.power_rating_pct for m in _by_time(monitor.statuses(20), 10.0, 12.0)]
    assert 35 <= np.mean(pct) <= 55  # hover throttle
    rpm = [m.rpm for m in _by_time(monitor.statuses(21), 10.0, 12.0)]
    assert 4000 < np.mean(rpm) < 7000
    shutdown(monitor, nodes)
