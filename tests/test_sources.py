"""The telemetry sources' registry (companion.io.sources): names, the error for an unknown one,
and the DroneCAN source made from params, delivering readings that say whose they are."""

from __future__ import annotations

import asyncio
import itertools
import time
from pathlib import Path

import can
import pytest

from companion.config.params import Settings, load_settings
from companion.errors import CanBusError, ConfigError, SourceError
from companion.io.dronecan import EscStatus, encode_esc_status, frame_to_message
from companion.io.dronecan.can_bus import EscBusReader, open_bus
from companion.io.dronecan.source import dronecan_source
from companion.io.sources import DEFAULT_SOURCE, SOURCES, open_source, source_factory
from companion.telemetry import EscReading, Setpoint

_names = itertools.count()


def settings_with(tmp_path: Path, can_table: str) -> Settings:
    params = tmp_path / "params.toml"
    params.write_text(f"[can]\n{can_table}\n")
    return load_settings(params, environ={"STATE_DIRECTORY": str(tmp_path / "state")})


def test_the_dronecan_source_is_registered_and_the_default() -> None:
    assert SOURCES["dronecan"] is dronecan_source
    assert source_factory("dronecan") is dronecan_source
    assert DEFAULT_SOURCE in SOURCES


def test_an_unknown_source_is_a_config_error_naming_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"'mavlink_esc'.*known: dronecan"):
        source_factory("mavlink_esc")


def test_a_can_bus_error_is_a_source_error() -> None:
    # the service reopens on SourceError: the CAN reader's failures must be among them
    assert issubclass(CanBusError, SourceError)


def test_the_dronecan_source_reads_the_params_bus_in_motor_numbers(tmp_path: Path) -> None:
    channel = f"test-sources-{next(_names)}"
    settings = settings_with(
        tmp_path, f'bus = "virtual:{channel}"\nesc_to_motor = [1, 0, 2, 3]\nfc_node_id = 9'
    )
    got: list[EscReading | Setpoint] = []
    source = open_source(settings, clock=time.monotonic, sink=got.append)
    assert isinstance(source, EscBusReader)
    assert source.shutdown_bus  # it opened the bus: it closes it
    assert source.decoder.command_node == 9
    sender = open_bus(f"virtual:{channel}")

    async def main() -> None:
        task = asyncio.create_task(source.run())
        await asyncio.wait_for(source.running.wait(), 2.0)
        status = EscStatus(7, 16.0, 3.5, 300.0, 4321, 49, 0)  # ESC 0 is motor 1
        for frame in encode_esc_status(status, node_id=21, transfer_id=0):
            sender.send(frame_to_message(frame))
        deadline = time.monotonic() + 3.0
        while not got and time.monotonic() < deadline:
            await asyncio.sleep(0.002)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    try:
        asyncio.run(main())
    finally:
        sender.shutdown()
    (reading,) = got
    assert isinstance(reading, EscReading)
    assert (reading.motor, reading.esc_index, reading.node, reading.rpm) == (1, 0, 21, 4321.0)
    assert source.stats().readings == 1


def test_an_injected_connection_is_used_and_left_open(tmp_path: Path) -> None:
    settings = settings_with(tmp_path, 'bus = "socketcan:never-opened"')
    bus = can.Bus(interface="virtual", channel=f"test-sources-{next(_names)}")
    try:
        source = open_source(settings, clock=time.monotonic, sink=lambda r: None, connection=bus)
        assert isinstance(source, EscBusReader)
        assert source.bus is bus
        assert not source.shutdown_bus
        with pytest.raises(TypeError, match="python-can bus"):
            open_source(settings, clock=time.monotonic, sink=lambda r: None, connection="can0")
    finally:
        bus.shutdown()
