"""The tlog reader: the committed fixture recorded from a pymavlink sender
(scripts/make_tlog_fixture.py), frames packed here, and broken files."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest

from companion.io.logs.detect import ESC, SETPOINT, LogError, detect_format
from companion.io.logs.tlog import (
    ESC_INFO,
    ESC_STATUS,
    esc_info_payload,
    esc_status_payload,
    message_table,
    pack_frame,
    read_tlog,
    tlog_record,
)

FIXTURE = Path(__file__).parent / "fixtures" / "sim_flight.tlog"


def test_fixture_is_read_whole() -> None:
    log = read_tlog(FIXTURE)
    assert detect_format(FIXTURE) == "tlog"
    assert log.esc is not None
    assert log.setpoints is not None
    assert sorted(set(log.esc.motor.tolist())) == [0, 1, 2, 3]
    # 100 Hz ESC_STATUS, temperatures carried from the 10 Hz ESC_INFO
    per_motor = np.diff(log.esc.t[log.esc.motor == 0])
    assert 0.008 < float(np.median(per_motor)) < 0.012
    assert np.isfinite(log.esc.temperature[20:]).all()
    assert 14.0 < float(np.nanmedian(log.esc.temperature)) < 45.0
    assert float(log.setpoints.throttle.max()) <= 1.0
    assert float(log.setpoints.throttle.max()) > 0.2
    # the ground station's heartbeats are ignored, the vehicle's say armed, in air, 20 m
    assert any("other systems" in line for line in log.provided)
    assert log.vehicle[-1].armed
    assert log.vehicle[-1].in_air
    assert log.vehicle[-1].height_m == pytest.approx(20.0)
    assert log.multicopter is True
    assert not log.truncated
    kinds = log.order[0]
    assert set(np.unique(kinds).tolist()) >= {ESC, SETPOINT}


def _status(t_us: int, rpm: int) -> bytes:
    return pack_frame(ESC_STATUS, esc_status_payload(t_us, 0, (rpm,) * 4, (16.0,) * 4, (5.0,) * 4))


def test_esc_frames_round_trip_and_mavlink1_mix(tmp_path: Path) -> None:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v10 import common as v1  # noqa: PLC0415 (after MAVLINK20)

    mav1 = v1.MAVLink(None, srcSystem=1, srcComponent=1)
    out = bytearray(
        tlog_record(1_000_000, v1.MAVLink_heartbeat_message(2, 12, 129, 0, 4, 3).pack(mav1))
    )
    for k in range(5):
        out += tlog_record(1_000_000 + 10_000 * k, _status(k, 5000 + k))
        out += tlog_record(
            1_000_000 + 10_000 * k,
            pack_frame(ESC_INFO, esc_info_payload(k, 0, 2, (3012, 3100, 0, 0), (1, 2, 0, 0))),
        )
    path = tmp_path / "x.tlog"
    path.write_bytes(bytes(out))
    log = read_tlog(path)
    assert log.esc is not None
    # ESC_INFO says two ESCs: slots 2 and 3 are dropped
    assert sorted(set(log.esc.motor.tolist())) == [0, 1]
    assert log.esc.rpm[log.esc.motor == 0].tolist() == [5000, 5001, 5002, 5003, 5004]
    assert log.esc.temperature[log.esc.motor == 1][-1] == pytest.approx(31.0)
    assert log.esc.error_count[log.esc.motor == 1][-1] == 2
    assert log.vehicle[0].armed


def test_pack_frame_refuses_wrong_lengths() -> None:
    with pytest.raises(ValueError, match="291"):
        pack_frame(ESC_STATUS, b"\x00" * 10)
    with pytest.raises(ValueError, match="MAVLink 2"):
        pack_frame(ESC_STATUS, b"\x00" * 57, v2=False)
    assert message_table()[ESC_STATUS] == (57, 10)


def test_bad_crc_costs_one_frame(tmp_path: Path) -> None:
    frames = [tlog_record(1_000_000 + 10_000 * k, _status(k, 4000)) for k in range(10)]
    broken = bytearray(frames[4])
    broken[-3] ^= 0xFF  # inside the payload
    frames[4] = bytes(broken)
    path = tmp_path / "crc.tlog"
    path.write_bytes(b"".join(frames))
    log = read_tlog(path)
    assert log.esc is not None
    assert len(log.esc.t) == 9 * 4
    assert any("CRC" in w for w in log.warnings)


def test_empty_and_garbage_files(tmp_path: Path) -> None:
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(LogError, match="no MAVLink frame"):
        read_tlog(empty)
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(struct.pack(">Q", 5) + b"\x00" * 40)
    with pytest.raises(LogError, match="no MAVLink frame"):
        read_tlog(junk)
    with pytest.raises(LogError, match="no such file"):
        read_tlog(tmp_path / "absent.tlog")


def test_truncated_fixture_keeps_what_came_before(tmp_path: Path) -> None:
    data = FIXTURE.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 2 + 7])
    log = read_tlog(cut)
    assert log.truncated
    assert any("truncated" in w for w in log.warnings)
    assert log.esc is not None
    assert len(log.esc.t) > 1000
