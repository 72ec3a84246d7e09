"""The DroneCAN rig: drive ESCs with RawCommand from a throttle profile, record their esc.Status.

One run plays one :class:`~companion.sim.log_profiles.ThrottleProfile` at its rate (100 Hz):
at sample ``k`` the rig sends one ``esc.RawCommand`` with ``cmd = round(throttle * 8191)`` for
every ESC, and writes every ``esc.Status`` that arrives as a row of a CSV recording
(``companion.io.logs.recording``), flushed as it goes:

- ``t``: the receive timestamp, moved so that the first command is at the profile's ``t[0]``
  (a recording of a profile slice then lines up with ``companion dataset sim``'s);
- ``motor``: the ESC index mapped by ``esc_to_motor``;
- ``throttle``: the command in force when the status arrived, i.e. the newest set-point of that
  motor at or before the reading (as :class:`~companion.telemetry.MotorSample` pairs them);
- ``label``: the node's condition (``T`` before its onset), or what the caller says the
  hardware carries.

Two set-ups:

- simulated (the default): :class:`~companion.sitl.esc_nodes.SimEscNode` s on a python-can
  virtual bus, in virtual time (:class:`~companion.sitl.esc_nodes.VirtualClock`: fast and
  deterministic) or in real time (:class:`~companion.sitl.esc_nodes.WallClock`);
- hardware: a SocketCAN or slcan bus, real time, read by
  :class:`~companion.io.dronecan.can_bus.EscBusReader`. No simulated nodes.

Either way the rig first waits for a NodeStatus of every expected node, refuses to run while
another node sends RawCommand (a flight controller must not fight the rig), and, however the
run ends (done, Ctrl-C, an error), sends zero commands so the motors stop, and closes the
recording with every row received so far.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Literal

import can

from companion.config.bus_spec import BusSpec, parse_bus_spec
from companion.errors import CompanionError
from companion.io.dronecan import CMD_MAX, RawCommand, encode_raw_command, frame_to_message
from companion.io.dronecan.can_bus import EscBusReader, ReaderStats, TelemetryDecoder, open_bus
from companion.io.logs.recording_writer import RecordingWriter
from companion.sim.log_profiles import ThrottleProfile
from companion.sim.scenario import BENCH_SUPPLY_V
from companion.sitl.esc_nodes import (
    DEFAULT_NODE_IDS,
    Clock,
    EscNodeConfig,
    SimEscNode,
    VirtualClock,
    WallClock,
    raw_command_filter,
    start_nodes,
)
from companion.telemetry import EscReading, Setpoint

ClockKind = Literal["virtual", "wall"]
RIG_NODE_ID: Final = 10
"""The rig's own DroneCAN node id (the sender of RawCommand); PX4 is usually 1, ESCs 20+."""
STOP_REPEATS: Final = 3
"""Zero commands sent when a run ends (CAN retransmits a lost frame, but a controller that
went bus-off would lose one: three consecutive transfers make a stop that sticks)."""
_channels = itertools.count()


class RigError(CompanionError):
    """A rig run that cannot start or go on: nodes silent, another commander on the bus."""


@dataclass(frozen=True, slots=True)
class RigConfig:
    """How the rig is set up.

    Attributes:
        nodes: the ESCs: node id, ESC index (RawCommand element and reported index), and, for
            simulated nodes, condition and onset. For hardware the conditions are the labels
            written (what the stand carries).
        can: the bus; None = simulated nodes on a private virtual channel. ``virtual:NAME``
            also means simulated nodes (on that channel); ``socketcan:``/``slcan:`` mean
            hardware.
        clock: ``virtual`` (simulated only) or ``wall``; hardware is always ``wall``.
        esc_to_motor: ESC index -> motor for the recording; None = the motor is the index.
        seed: of the simulated nodes (node ``i`` gets ``seed + i``).
        rig_node_id: the rig's DroneCAN node id.
        wait_for_nodes_s: how long to wait for every node's NodeStatus before driving.
        keepalive_s: the simulated nodes' command timeout.
    """

    nodes: tuple[EscNodeConfig, ...] = tuple(
        EscNodeConfig(node_id, esc_index=i) for i, node_id in enumerate(DEFAULT_NODE_IDS)
    )
    can: str | None = None
    clock: ClockKind = "virtual"
    esc_to_motor: Mapping[int, int] | None = None
    seed: int = 0
    rig_node_id: int = RIG_NODE_ID
    wait_for_nodes_s: float = 2.5
    keepalive_s: float = 0.5

    def __post_init__(self) -> None:
        if not self.nodes:
            raise RigError("no ESC nodes configured")
        ids = [n.node_id for n in self.nodes]
        if len(set(ids)) != len(ids) or self.rig_node_id in ids:
            raise RigError(f"node ids must differ from each other and the rig's: {ids}")
        indices = [n.esc_index for n in self.nodes]
        if len(set(indices)) != len(indices):
            raise RigError(f"two ESCs share an ESC index: {indices}")
        if self.hardware and self.clock != "wall":
            raise RigError(f"hardware ({self.can}) runs in real time: use clock 'wall'")

    @property
    def bus_spec(self) -> BusSpec | None:
        return None if self.can is None else parse_bus_spec(self.can)

    @property
    def hardware(self) -> bool:
        """A real bus (SocketCAN or slcan): no simulated nodes."""
        spec = self.bus_spec
        return spec is not None and spec.interface != "virtual"

    def motor(self, esc_index: int) -> int:
        if self.esc_to_motor is None:
            return esc_index
        return self.esc_to_motor[esc_index]


@dataclass(frozen=True, slots=True)
class RigResult:
    """What a run did.

    Attributes:
        path: the recording.
        rows: rows written.
        commands: RawCommand transfers sent (zero commands at the end included).
        late_commands: real time only: samples skipped because the rig fell a period behind.
        interrupted: the run was stopped early (Ctrl-C, cancellation).
        reader: the decoding counts.
        before_start: status readings that arrived before the first command (not written).
    """

    path: Path
    rows: int
    commands: int
    late_commands: int
    interrupted: bool
    reader: ReaderStats
    before_start: int = 0


@dataclass
class _Recorder:
    """Pairs readings with the set-point in force and writes the rows."""

    writer: RecordingWriter
    t0_profile: float
    labels: Mapping[int, tuple[str, float]]  # motor -> (condition, onset time on the bus clock)
    t_end: float = math.inf
    t_origin: float = math.nan
    history: dict[int, deque[Setpoint]] = field(default_factory=dict)
    rows: int = 0
    before_start: int = 0

    def command(self, sent: Sequence[Setpoint]) -> None:
        if math.isnan(self.t_origin):
            self.t_origin = sent[0].t
        for sp in sent:
            # a few periods are enough: a reading is never older than the command before it
            self.history.setdefault(sp.motor, deque(maxlen=8)).append(sp)

    def reading(self, r: EscReading) -> None:
        if r.t > self.t_end:
            return
        recent = reversed(self.history.get(r.motor, ()))
        setpoint = next((sp for sp in recent if sp.t <= r.t), None)
        if setpoint is None:
            self.before_start += 1
            return
        condition, onset = self.labels.get(r.motor, ("", -math.inf))
        self.writer.write_row(
            t=r.t - self.t_origin + self.t0_profile,
            motor=r.motor,
            throttle=setpoint.throttle,
            rpm=r.rpm,
            voltage=r.voltage,
            current=r.current,
            temperature=r.temperature,
            error_count=r.error_count,
            label=condition if r.t >= onset else "T",
        )
        self.rows += 1


class _Commander:
    """Builds and sends the RawCommand of each profile sample."""

    def __init__(self, bus: can.BusABC, clock: Clock, profile: ThrottleProfile, config: RigConfig):
        self.bus, self.clock, self.profile, self.config = bus, clock, profile, config
        self.elements = max(n.esc_index for n in config.nodes) + 1
        # element -> profile column: the ESC's motor's column, or the first (a bench profile
        # drives every stand alike)
        self.columns = {}
        for node in config.nodes:
            motor = config.motor(node.esc_index)
            self.columns[node.esc_index] = motor if motor < profile.n_motors else 0
        self.tid = 0
        self.sent = 0

    def send(self, k: int | None) -> list[Setpoint]:
        """Send sample ``k``'s command (None: all zero); the set-points as sent."""
        cmd = [0] * self.elements
        if k is not None:
            row = self.profile.throttle[k]
            for element, column in self.columns.items():
                cmd[element] = round(float(row[column]) * CMD_MAX)
        now = self.clock.now()
        frames = encode_raw_command(
            RawCommand(tuple(cmd)), node_id=self.config.rig_node_id, transfer_id=self.tid
        )
        for frame in frames:
            self.bus.send(frame_to_message(frame, timestamp=now))
        self.tid = (self.tid + 1) % 32
        self.sent += 1
        return [Setpoint(now, self.config.motor(e), cmd[e] / CMD_MAX) for e in self.columns]

    def stop(self) -> None:
        """Zero commands, :data:`STOP_REPEATS` times; errors are swallowed (best effort)."""
        for _ in range(STOP_REPEATS):
            try:
                self.send(None)
            except (can.CanError, OSError):
                return


def recording_metadata(
    profile: ThrottleProfile, config: RigConfig, bus_text: str
) -> dict[str, str | float]:
    """The ``# key: value`` lines of a rig recording."""
    conditions = [n.condition for n in config.nodes]
    meta: dict[str, str | float] = {
        "source": "DroneCAN rig",
        "vehicle": (
            "test stand (hardware)" if config.hardware else "X500 test stand, simulated ESC nodes"
        ),
        "mode": "bench",
        "propeller": ",".join(conditions),
        "condition": conditions[0] if len(set(conditions)) == 1 else ",".join(conditions),
        "can": bus_text,
        "node_ids": ",".join(str(n.node_id) for n in config.nodes),
        "esc_indices": ",".join(str(n.esc_index) for n in config.nodes),
        "motors": ",".join(str(config.motor(n.esc_index)) for n in config.nodes),
        "rig_node_id": config.rig_node_id,
        "profile": profile.name,
        "seed": config.seed,
        "rate_hz": profile.rate_hz,
        "clock": config.clock,
        "command": "RawCommand cmd = round(throttle * 8191)",
    }
    if not config.hardware:
        meta["supply"] = f"bench {BENCH_SUPPLY_V} V"
    onsets = [n.onset_s for n in config.nodes if n.onset_s is not None]
    if onsets:
        meta["fault_onset_s"] = float(profile.t[0]) + min(onsets)
    return meta


def run_rig(
    profile: ThrottleProfile,
    config: RigConfig,
    path: str | os.PathLike[str],
    *,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> RigResult:
    """Play ``profile`` on the rig and record the ESCs' status.

    Args:
        profile: the set-points (100 Hz for a Myxa-like ESC).
        config: the set-up.
        path: the CSV recording to write.
        overwrite: replace an existing file.
        progress: called with the number of samples commanded since the last call.

    Returns:
        What was done; ``interrupted`` if Ctrl-C stopped it (the recording then holds every
        row up to that point, and zero commands were sent).

    Raises:
        RigError: nodes silent, another RawCommand sender.
        CanBusError: the bus cannot be opened or failed.
        RecordingError: the file exists or cannot be written.
    """
    if config.clock == "virtual":
        return _run_virtual(profile, config, Path(path), overwrite, progress)
    # Ctrl-C makes asyncio.run cancel the run, which then ends early and says so
    return asyncio.run(run_rig_async(profile, config, path, overwrite=overwrite, progress=progress))


def _private_channel() -> str:
    return f"companion-rig-{os.getpid()}-{next(_channels)}"


def _labels(config: RigConfig, nodes: Sequence[SimEscNode]) -> dict[int, tuple[str, float]]:
    boot = {n.node_id: n.boot_t for n in nodes}
    out = {}
    for n in config.nodes:
        onset = -math.inf if n.onset_s is None else boot.get(n.node_id, 0.0) + n.onset_s
        out[config.motor(n.esc_index)] = (n.condition, onset)
    return out


def _check_foreign(out: list[Setpoint]) -> None:
    if out:
        raise RigError(
            "another node is sending esc.RawCommand on the bus (a flight controller?): the "
            "rig must be the only one commanding the ESCs; disconnect or disarm it"
        )


def _missing(config: RigConfig, decoder: TelemetryDecoder) -> list[int]:
    return [n.node_id for n in config.nodes if n.node_id not in decoder.nodes_seen]


def _silent_error(missing: list[int], config: RigConfig) -> RigError:
    return RigError(
        f"no NodeStatus from node(s) {', '.join(map(str, missing))} within "
        f"{config.wait_for_nodes_s} s: check the ESCs' power, the CAN wiring and termination, "
        "the bit rate, and their node ids (docs/rig.md)"
    )


def _run_virtual(
    profile: ThrottleProfile,
    config: RigConfig,
    path: Path,
    overwrite: bool,
    progress: Callable[[int], None] | None,
) -> RigResult:
    spec = config.bus_spec or BusSpec("virtual", _private_channel())
    clock = VirtualClock()
    nodes: list[SimEscNode] = []
    buses: list[can.BusABC] = []

    def node_bus() -> can.BusABC:
        bus = open_bus(spec, can_filters=raw_command_filter(), preserve_timestamps=True)
        buses.append(bus)
        return bus

    rig_bus = open_bus(spec, preserve_timestamps=True)
    buses.append(rig_bus)
    decoder = TelemetryDecoder(esc_to_motor=_esc_to_motor(config))
    commander = _Commander(rig_bus, clock, profile, config)
    period = 1.0 / profile.rate_hz
    n = profile.n_samples
    interrupted = False
    try:
        nodes = start_nodes(
            config.nodes, node_bus, clock, seed=config.seed, keepalive_s=config.keepalive_s
        )
        meta = recording_metadata(profile, config, str(spec))
        with RecordingWriter(path, metadata=meta, overwrite=overwrite) as writer:
            recorder = _Recorder(writer, float(profile.t[0]), _labels(config, nodes))

            def on_message(msg: can.Message) -> None:
                out = decoder.feed(msg)
                if isinstance(out, EscReading):
                    recorder.reading(out)
                elif out is not None:
                    _check_foreign(out)

            clock.attach(rig_bus, on_message)
            clock.deliver()  # the nodes' first NodeStatus
            missing = _missing(config, decoder)
            if missing:
                clock.run_until(clock.now() + config.wait_for_nodes_s)
                missing = _missing(config, decoder)
                if missing:
                    raise _silent_error(missing, config)
            t_start = clock.now()
            recorder.t_end = t_start + n * period
            done = [0]

            def tick(k: int) -> None:
                recorder.command(commander.send(k))
                done[0] = k + 1
                if k + 1 < n:
                    # from the start time, not the last tick: no drift over a long profile
                    clock.call_at(t_start + (k + 1) * period, lambda: tick(k + 1))

            clock.call_at(t_start, lambda: tick(0))
            reported = 0
            try:
                chunk = 100  # samples per progress step (1 s at 100 Hz)
                for a in range(0, n, chunk):
                    clock.run_until(t_start + min(a + chunk, n) * period)
                    if progress is not None:
                        progress(done[0] - reported)
                        reported = done[0]
            except KeyboardInterrupt:
                interrupted = True
            finally:
                commander.stop()
                clock.deliver()
    finally:
        for bus in buses:
            bus.shutdown()
    return RigResult(
        path, recorder.rows, commander.sent, 0, interrupted, decoder.stats(), recorder.before_start
    )


def _esc_to_motor(config: RigConfig) -> dict[int, int]:
    return {n.esc_index: config.motor(n.esc_index) for n in config.nodes}


async def run_rig_async(
    profile: ThrottleProfile,
    config: RigConfig,
    path: str | os.PathLike[str],
    *,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> RigResult:
    """:func:`run_rig` in real time (``config.clock`` is taken as ``wall``), on the running
    loop.

    Cancelling it (what ``asyncio.run`` does on Ctrl-C) ends the run early: zero commands are
    sent, the recording keeps every row so far, and the result comes back with
    ``interrupted`` set instead of the cancellation being raised. It is meant to be the
    top-level coroutine of a run, or a task whose owner awaits its result.

    Raises:
        RigError, CanBusError, RecordingError: as :func:`run_rig`.
    """
    path = Path(path)
    spec = config.bus_spec or BusSpec("virtual", _private_channel())
    clock = WallClock()
    bus = open_bus(spec)
    node_buses: list[can.BusABC] = []
    nodes: list[SimEscNode] = []
    # the reader stamps frames on the rig's clock, which the commands and the profile use
    reader = EscBusReader(bus, esc_to_motor=_esc_to_motor(config), queue_size=4096, clock=clock.now)
    commander = _Commander(bus, clock, profile, config)
    interrupted = False
    recorder: _Recorder | None = None
    late = [0]
    try:
        if not config.hardware:

            def node_bus() -> can.BusABC:
                b = open_bus(spec, can_filters=raw_command_filter())
                node_buses.append(b)
                return b

            nodes = start_nodes(
                config.nodes, node_bus, clock, seed=config.seed, keepalive_s=config.keepalive_s
            )
        meta = recording_metadata(profile, config, str(spec))
        with RecordingWriter(path, metadata=meta, overwrite=overwrite) as writer:
            recorder = _Recorder(writer, float(profile.t[0]), _labels(config, nodes))
            try:
                await _drive(profile, config, clock, reader, commander, recorder, progress, late)
            except asyncio.CancelledError:
                interrupted = True
                task = asyncio.current_task()
                if task is not None:
                    task.uncancel()  # handled here: the run ends early, the result says so
            except BaseExceptionGroup as group:
                raise _first_error(group) from None
            finally:
                commander.stop()
                _drain(reader, recorder, check=False)
    finally:
        clock.close()
        for b in node_buses:
            b.shutdown()
        bus.shutdown()
    rows = 0 if recorder is None else recorder.rows
    before = 0 if recorder is None else recorder.before_start
    return RigResult(path, rows, commander.sent, late[0], interrupted, reader.stats(), before)


async def _drive(
    profile: ThrottleProfile,
    config: RigConfig,
    clock: WallClock,
    reader: EscBusReader,
    commander: _Commander,
    recorder: _Recorder,
    progress: Callable[[int], None] | None,
    late: list[int],
) -> None:
    """Reader and recorder tasks, and the command loop on deadlines, in one task group."""
    period = 1.0 / profile.rate_hz
    n = profile.n_samples
    async with asyncio.TaskGroup() as tg:
        read_task = tg.create_task(reader.run(), name="can-reader")
        rec_task = tg.create_task(_record(reader, recorder), name="recorder")
        await _wait_for_nodes(config, reader, clock)
        t_start = clock.now()
        recorder.t_end = t_start + n * period
        for k in range(n):
            deadline = t_start + k * period
            if clock.now() > deadline + period:
                late[0] += 1  # a period behind: skip the sample, keep to the profile's time
                continue
            await clock.sleep_until(deadline)
            recorder.command(commander.send(k))
            if progress is not None:
                progress(1)
        await clock.sleep_until(recorder.t_end + 0.05)  # the last statuses in flight
        read_task.cancel()
        rec_task.cancel()


def _first_error(group: BaseExceptionGroup[BaseException]) -> BaseException:
    """The first leaf of a task group's errors (the one that cancelled the rest)."""
    first: BaseException = group
    while isinstance(first, BaseExceptionGroup):
        first = first.exceptions[0]
    return first


async def _wait_for_nodes(config: RigConfig, reader: EscBusReader, clock: WallClock) -> None:
    await reader.running.wait()
    deadline = clock.now() + config.wait_for_nodes_s
    while _missing(config, reader.decoder):
        if clock.now() > deadline:
            raise _silent_error(_missing(config, reader.decoder), config)
        await asyncio.sleep(0.02)


async def _record(reader: EscBusReader, recorder: _Recorder) -> None:
    while True:
        recorder.reading(await reader.readings.get())
        _drain(reader, recorder)


def _drain(reader: EscBusReader, recorder: _Recorder, *, check: bool = True) -> None:
    while not reader.readings.empty():
        recorder.reading(reader.readings.get_nowait())
    foreign: list[Setpoint] = []
    while not reader.setpoints.empty():
        foreign.append(reader.setpoints.get_nowait())
    if check:
        _check_foreign(foreign)
