"""The ULog reader on the real PX4 logs of ../shared/data/ulog and on broken or synthetic files.

The real logs are read in place (never copied into the repository); truncated copies are made
in tmp_path. Synthetic files come from a minimal ULog writer below, for cases no real log has.
"""

from __future__ import annotations

import functools
import random
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from companion.errors import CompanionError
from companion.io.logs.ulog import LogError, UlogData, read_ulog

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
ULOG_DIR = SHARED / "data" / "ulog"
EVENTS = "sample_px4_events.ulg"
APPENDED = "sample_appended_multiple.ulg"
EMPTY_ESC = "fmu_v5_empty_esc_status.ulg"
NO_ESC = "sample_logging_tagged_and_default_params.ulg"
NAN = float("nan")


def log_path(name: str) -> Path:
    path = ULOG_DIR / name
    if not path.is_file():
        pytest.skip(f"{path} is absent (CI lays shared/ beside the clone; the logs live there)")
    return path


@functools.cache
def _read_cached(path: Path) -> UlogData:
    return read_ulog(path)


def real_log(name: str) -> UlogData:
    return _read_cached(log_path(name))


# -- a minimal ULog writer: header, formats, subscriptions, data messages --------------------


def _message(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def write_ulog(
    path: Path,
    topics: Sequence[tuple[str, str, str, Sequence[Sequence[float]]]],
    start_us: int = 1_000_000,
    prefix: bytes = b"",
) -> Path:
    """Topics as (name, ULog field list, struct format of a row, rows); timestamp first."""
    out = bytearray(b"ULog\x01\x12\x35\x01" + struct.pack("<Q", start_us) + prefix)
    for name, fields, _, _ in topics:
        out += _message("F", f"{name}:{fields}".encode())
    for msg_id, (name, _, pack, rows) in enumerate(topics):
        out += _message("A", struct.pack("<BH", 0, msg_id) + name.encode())
        for row in rows:
            out += _message("D", struct.pack("<H", msg_id) + struct.pack(pack, *row))
    path.write_bytes(bytes(out))
    return path


MOTORS = ("actuator_motors", "uint64_t timestamp;float[12] control;", "<Q12f")
OUTPUTS = ("actuator_outputs", "uint64_t timestamp;uint32_t noutputs;float[16] output;", "<QI16f")


def motors_rows(
    controls: Sequence[Sequence[float]], start_us: int = 1_000_000
) -> list[list[float]]:
    return [[start_us + 10_000 * k, *c, *[NAN] * (12 - len(c))] for k, c in enumerate(controls)]


# -- the real logs ---------------------------------------------------------------------------


def test_events_log_overview() -> None:
    log = real_log(EVENTS)
    assert log.start_us == 1_710_773_350_346_000
    assert log.duration_s == pytest.approx(31.136)
    assert not log.truncated
    assert not log.corrupt
    assert not log.has_appended_data
    assert log.diagnostics == ()
    motors = next(i for i in log.topics if i.name == "actuator_motors")
    assert (motors.instance, motors.n_samples) == (0, 313)
    assert motors.rate_hz == pytest.approx(10.0, rel=0.01)
    esc = next(i for i in log.topics if i.name == "esc_status")
    assert esc.rate_hz == pytest.approx(4.0, rel=0.02)
    assert {"actuator_motors", "actuator_outputs", "esc_status"} <= set(log.topic_names())
    assert log.parameters["CA_ROTOR_COUNT"] == 4


def test_events_actuator_motors() -> None:
    # The data README calls this SITL vehicle a hexacopter, but it flies four motors:
    # CA_ROTOR_COUNT is 4 and control[4..11] are NaN (unused slots) throughout.
    series = real_log(EVENTS).motor_throttle()
    assert series.source == "actuator_motors"
    assert series.channels == (0, 1, 2, 3)
    assert series.throttle.shape == (313, 4)
    assert series.t.dtype == np.float64
    assert series.t[0] == pytest.approx(0.008)
    assert np.all(np.diff(series.t) > 0)
    assert series.throttle.min() >= 0.0
    assert series.throttle.max() == pytest.approx(0.55555, 1e-4)
    assert not series.stopped.any()


def test_events_extra_motor_slots_are_stopped() -> None:
    series = real_log(EVENTS).motor_throttle(n_motors=6)
    assert series.stopped[:, 4:].all()
    assert not series.stopped[:, :4].any()
    assert np.all(series.throttle[:, 4:] == 0.0)


def test_events_outputs_agree_with_motors() -> None:
    # SITL maps control u to PWM 1000 + 1000 u, 900 when disarmed: both topics say the same.
    log = real_log(EVENTS)
    motors = log.motor_throttle("actuator_motors")
    outputs = log.motor_throttle("actuator_outputs")
    assert outputs.channels == (0, 1, 2, 3)
    np.testing.assert_array_equal(outputs.t, motors.t)
    np.testing.assert_allclose(outputs.throttle, motors.throttle, atol=0.005)
    assert outputs.stopped.any()  # the 900 us disarmed pulse


def test_events_esc_status() -> None:
    esc = real_log(EVENTS).esc_status()
    assert esc is not None
    assert esc.esc_count == 6
    assert esc.rpm.shape == esc.temperature.shape == esc.error_count.shape == (126, 6)
    assert esc.actuator_function == (101, 102, 103, 104, 45, 46)
    assert esc.online.all()
    assert np.nanmax(esc.rpm[:, 0]) == 3294.0
    assert np.all(esc.rpm[:, 4:] == 0.0)  # simulated ESCs without a motor
    assert np.nanmin(esc.temperature) == 20.0  # Celsius
    assert np.nanmax(esc.temperature) == pytest.approx(42.16, abs=0.01)
    assert np.nanmin(esc.voltage) > 15.7
    assert np.nanmax(esc.voltage) < 16.3
    assert np.nanmax(esc.current) == pytest.approx(9.31, abs=0.01)


def test_appended_log_two_output_instances() -> None:
    log = real_log(APPENDED)
    assert log.has_appended_data
    assert not log.truncated
    assert log.instances("actuator_outputs") == (0, 1)
    # Instance 0: the main outputs of a vehicle that never armed, parked at 900 us.
    main = log.motor_throttle(instance=0)
    assert (main.source, main.instance, main.channels) == ("actuator_outputs", 0, (0, 1, 2, 3))
    assert main.throttle.shape == (95, 4)
    assert main.stopped.all()
    assert np.all(main.throttle == 0.0)
    assert main.t[-1] - main.t[0] > 9.0
    # Instance 1: four channels held at 1500 us are not motors; asked for, they read 0.5.
    with pytest.raises(LogError, match=r"no motor channel .* instance 1.*1500\.\.1500"):
        log.motor_throttle(instance=1)
    aux = log.motor_throttle(instance=1, n_motors=4)
    np.testing.assert_array_equal(aux.throttle, 0.5)


def test_empty_esc_status_is_none() -> None:
    log = real_log(EMPTY_ESC)
    assert log.has_topic("esc_status")
    assert log.esc_status() is None
    series = log.motor_throttle()
    assert (series.source, series.channels) == ("actuator_outputs", (0, 1, 2, 3))
    assert series.throttle.max() == pytest.approx(0.5)


def test_no_esc_status_and_no_actuator_motors() -> None:
    log = real_log(NO_ESC)
    assert not log.has_topic("esc_status")
    assert log.esc_status() is None
    with pytest.raises(LogError, match=r"no samples of actuator_motors.*actuator_outputs") as err:
        log.motor_throttle(source="actuator_motors")
    assert str(log.path) in str(err.value)
    series = log.motor_throttle()
    assert series.channels == (0, 1, 2, 3, 4, 5)  # noutputs 6, all at the disarmed 900 us
    assert series.stopped.all()


# -- broken files ----------------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no such file") as err:
        read_ulog(tmp_path / "nope.ulg")
    assert "nope.ulg" in str(err.value)
    with pytest.raises(LogError, match="not a regular file"):
        read_ulog(tmp_path)


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"", "shorter than the 16-byte header"),
        (b"ULog\x01", "shorter than the 16-byte header"),
        (random.Random(7).randbytes(5000), "does not start with the ULog magic"),
        (b"time,motor,throttle\n" * 50, "does not start with the ULog magic"),
    ],
)
def test_not_a_ulog(tmp_path: Path, content: bytes, reason: str) -> None:
    path = tmp_path / "bad.ulg"
    path.write_bytes(content)
    with pytest.raises(LogError, match=reason) as err:
        read_ulog(path)
    assert str(path) in str(err.value)
    assert err.value.__cause__ is not None  # pyulog's exception, chained, not leaked
    assert isinstance(err.value, CompanionError)
    assert isinstance(err.value, ValueError)


def test_pyulog_failure_is_wrapped(tmp_path: Path) -> None:
    # A flag-bits message with an unknown incompatible flag: pyulog refuses the file.
    flags = bytes(8) + bytes([0x80]) + bytes(7) + bytes(24)
    path = write_ulog(tmp_path / "flags.ulg", [], prefix=_message("B", flags))
    with pytest.raises(LogError, match=r"flags\.ulg: cannot parse as ULog .*incompatible flag"):
        read_ulog(path)


@pytest.mark.parametrize("length", [16, 17, 1_000, 50_000])
def test_truncated_to_nothing_usable(tmp_path: Path, length: int) -> None:
    path = tmp_path / "cut.ulg"
    path.write_bytes(log_path(EVENTS).read_bytes()[:length])
    with pytest.raises(LogError, match=rf"cut\.ulg: no logged samples in {length} bytes"):
        read_ulog(path)


@pytest.mark.parametrize("length", [100_000, 600_000, 1_563_000])
def test_truncated_gives_the_data_before_the_cut(tmp_path: Path, length: int) -> None:
    full = real_log(EVENTS)
    path = tmp_path / "cut.ulg"
    path.write_bytes(log_path(EVENTS).read_bytes()[:length])
    log = read_ulog(path)
    assert log.truncated
    assert any("cut short" in line for line in log.diagnostics)
    assert log.duration_s <= full.duration_s
    got = log.motor_throttle()
    want = full.motor_throttle()
    n = got.t.size
    assert 0 < n <= want.t.size
    np.testing.assert_array_equal(got.t, want.t[:n])
    np.testing.assert_array_equal(got.throttle, want.throttle[:n])


def test_truncated_before_a_topic_says_so(tmp_path: Path) -> None:
    path = tmp_path / "cut.ulg"
    path.write_bytes(log_path(EVENTS).read_bytes()[:100_000])
    with pytest.raises(LogError, match=r"instance 3\) \(the file is truncated"):
        read_ulog(path).motor_throttle(instance=3)


# -- synthetic logs --------------------------------------------------------------------------


def test_nan_means_stopped(tmp_path: Path) -> None:
    rows = motors_rows([[0.5, NAN], [NAN, 0.25], [1.2, -0.3]])
    series = read_ulog(write_ulog(tmp_path / "m.ulg", [(*MOTORS, rows)])).motor_throttle()
    assert series.channels == (0, 1)
    np.testing.assert_array_equal(series.stopped, [[False, True], [True, False], [False, False]])
    np.testing.assert_allclose(series.throttle, [[0.5, 0.0], [0.0, 0.25], [1.0, 0.0]])
    np.testing.assert_allclose(series.t, [0.0, 0.01, 0.02])


def test_all_nan_motors_is_an_empty_topic(tmp_path: Path) -> None:
    path = write_ulog(tmp_path / "m.ulg", [(*MOTORS, motors_rows([[NAN]] * 3))])
    with pytest.raises(LogError, match="NaN on every channel"):
        read_ulog(path).motor_throttle()
    with pytest.raises(LogError, match="asked for more"):
        read_ulog(path).motor_throttle(n_motors=13)


def test_subscribed_topic_without_samples(tmp_path: Path) -> None:
    path = write_ulog(tmp_path / "m.ulg", [(*MOTORS, motors_rows([[0.1]])), (*OUTPUTS, [])])
    log = read_ulog(path)
    assert log.topic_names() == ("actuator_motors",)
    with pytest.raises(LogError, match=r"no samples of actuator_outputs .*: actuator_motors$"):
        log.motor_throttle(source="actuator_outputs")


def test_pwm_mapping_and_channel_detection(tmp_path: Path) -> None:
    # ch0, ch1 motors (disarmed 900, then flying); ch2 a servo held at 1500; ch3 unused (0);
    # ch4 moves but lies beyond noutputs.
    values = [[900, 900, 1500, 0, 1000], [1000, 1500, 1500, 0, 1200], [2000, 2400, 1500, 0, 1300]]
    rows = [[2_000_000 + 20_000 * k, 4, *v, *[0.0] * 11] for k, v in enumerate(values)]
    log = read_ulog(write_ulog(tmp_path / "o.ulg", [(*OUTPUTS, rows)]))
    series = log.motor_throttle()
    assert series.channels == (0, 1)
    np.testing.assert_allclose(series.throttle, [[0.0, 0.0], [0.0, 0.5], [1.0, 1.0]])
    np.testing.assert_array_equal(series.stopped, [[True, True], [False, False], [False, False]])
    np.testing.assert_allclose(series.t, [1.0, 1.02, 1.04])
    custom = log.motor_throttle(pwm_min=1100, pwm_max=1900, n_motors=1)
    np.testing.assert_allclose(custom.throttle[:, 0], [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(custom.stopped[:, 0], [True, True, False])


def test_unstamped_rows_are_dropped_and_rows_sorted(tmp_path: Path) -> None:
    rows = motors_rows([[0.1], [0.2], [0.3]])
    rows[0][0], rows[2][0] = 0, 1_005_000
    series = read_ulog(write_ulog(tmp_path / "m.ulg", [(*MOTORS, rows)])).motor_throttle()
    np.testing.assert_allclose(series.t, [0.005, 0.01])
    np.testing.assert_allclose(series.throttle[:, 0], [0.3, 0.2], rtol=1e-6)


def test_bad_arguments(tmp_path: Path) -> None:
    log = read_ulog(write_ulog(tmp_path / "m.ulg", [(*MOTORS, motors_rows([[0.1]]))]))
    with pytest.raises(ValueError, match="source"):
        log.motor_throttle(source="rc_channels")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pwm_min < pwm_max"):
        log.motor_throttle(pwm_min=2000, pwm_max=1000)
    with pytest.raises(ValueError, match="n_motors"):
        log.motor_throttle(n_motors=0)
