"""The records every layer passes around (shared/DESIGN.md, "Units and records").

SI units everywhere inside the package, converted at the edge by the adapter that reads them:

- ``t``: seconds, float, monotonic: live readers restamp every frame on arrival with a
  monotonic clock (a Raspberry Pi has no RTC, and NTP steps wall time), and keep the source's
  own stamp in ``source_t`` for the record;
- ``rpm``: revolutions per minute (mechanical, as the ESC reports it);
- ``voltage``: volts; ``current``: amperes; ``temperature``: degrees Celsius (DroneCAN sends
  kelvin: use :func:`celsius_from_kelvin` at the edge);
- ``throttle``: the set-point in [0, 1] (adapters map and clip raw commands first).

A reading that an ESC marks invalid, or one with a missing field, carries NaN in that field; the
windowing restarts a motor's history on it (``companion.model.reference.build_windows``).
The records do not validate their fields: they are built at 100 Hz per motor on the onboard
computer, and the adapter that builds them is the one place that knows the raw encoding.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

#: The measurements a model predicts, in the order of the model's outputs and targets.
MEASURED_FIELDS: tuple[str, str, str, str] = ("rpm", "voltage", "current", "temperature")

#: 0 degrees Celsius in kelvin.
KELVIN_OFFSET = 273.15


def celsius_from_kelvin(kelvin: float) -> float:
    """Temperature in degrees Celsius from kelvin (DroneCAN's unit)."""
    return kelvin - KELVIN_OFFSET


@dataclass(frozen=True, slots=True)
class EscReading:
    """One ESC status report (DroneCAN ``uavcan.equipment.esc.Status`` or a log's ``esc_status``).

    Three fields say whose report it is, each one thing: ``motor`` is what every layer above the
    reader keys on; ``esc_index`` and ``node`` are the provenance, kept for the record (the
    params' ``can.esc_to_motor`` maps the one to the other, and a reading whose ``esc_index``
    the mapping does not name never becomes a record). The provenance fields come last, with
    defaults, so that a source without them (a log, the simulator, a test) builds a reading from
    its motor alone.

    Attributes:
        t: reception time in seconds, on the reader's monotonic clock.
        motor: our motor index (0-based), after the params' mapping.
        rpm: shaft speed in rpm (negative when the ESC reports reverse rotation).
        voltage: bus voltage at the ESC in volts.
        current: current drawn by the ESC in amperes.
        temperature: ESC temperature in degrees Celsius.
        error_count: the ESC's cumulative error counter (wraps as the ESC's counter does).
        power_rating_pct: the ESC's reported power rating, percent of its maximum (0-127).
        source_t: the source's own stamp (the CAN interface's receive time, a log's
            timestamp), kept for the record; NaN where it is the same as ``t``.
        esc_index: the index the ESC reported (``esc.Status``'s ``esc_index``, 0-31), before
            the mapping; -1 where the source reports none (logs, the simulator).
        node: the DroneCAN node id that sent the report (1-127); -1 where the source has no
            node (logs, the simulator).
        source_check: what the reader found of the report's source (the DroneCAN reader's
            :class:`~companion.io.dronecan.esc_sources.EscSources`): ``""`` the index's one
            node; ``"conflicting_sources"`` the index is claimed by another node as well, by a
            node other than the one expected, or by two devices with one node id: the reading
            is not the motor's and the detector takes none of its values; ``"node_changed"``
            the first reading of a node accepted in place of one that fell silent (the
            detector restarts the motor's history and reports the change).
    """

    t: float
    motor: int
    rpm: float
    voltage: float
    current: float
    temperature: float
    error_count: int
    power_rating_pct: int
    source_t: float = float("nan")
    esc_index: int = -1
    node: int = -1
    source_check: str = ""


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One throttle command to one motor.

    Attributes:
        t: time the command was sent (or logged) in seconds, on the reader's monotonic clock.
        motor: motor index (0-based).
        throttle: commanded throttle in [0, 1].
        source_t: the source's own stamp, kept for the record (NaN: the same as ``t``).
    """

    t: float
    motor: int
    throttle: float
    source_t: float = float("nan")


@dataclass(frozen=True, slots=True)
class MotorSample:
    """One ESC reading paired with the newest set-point at or before it: what the model sees.

    ``dt`` is not stored: it is the difference of consecutive samples' ``t`` of one motor.

    Attributes:
        t: time of the ESC reading in seconds.
        motor: motor index (0-based).
        throttle: the set-point in force at ``t``, in [0, 1].
        rpm: measured shaft speed in rpm.
        voltage: measured voltage in volts.
        current: measured current in amperes.
        temperature: measured ESC temperature in degrees Celsius.
        setpoint_age: how old the set-point was at ``t`` (s; 0 in the simulator, where command
            and reading are simultaneous). The detector never assesses a reading whose
            set-point is older than its set-point timeout (``command_lost``).
    """

    t: float
    motor: int
    throttle: float
    rpm: float
    voltage: float
    current: float
    temperature: float
    setpoint_age: float = 0.0

    @classmethod
    def pair(cls, reading: EscReading, setpoint: Setpoint) -> MotorSample:
        """The sample of ``reading`` under ``setpoint``.

        Args:
            reading: the ESC reading; its time and motor become the sample's.
            setpoint: the newest set-point of the same motor at or before ``reading.t``; the
                caller picks it (the aligner keeps the newest per motor).

        Raises:
            ValueError: the set-point is for another motor or is newer than the reading.
        """
        if setpoint.motor != reading.motor:
            raise ValueError(
                f"set-point of motor {setpoint.motor} paired with a reading of motor "
                f"{reading.motor}"
            )
        if setpoint.t > reading.t:
            raise ValueError(
                f"set-point at {setpoint.t} s is newer than the reading at {reading.t} s"
            )
        return cls(
            reading.t,
            reading.motor,
            setpoint.throttle,
            reading.rpm,
            reading.voltage,
            reading.current,
            reading.temperature,
            reading.t - setpoint.t,
        )

    @property
    def measured(self) -> tuple[float, float, float, float]:
        """(rpm, voltage, current, temperature), the order of :data:`MEASURED_FIELDS`."""
        return (self.rpm, self.voltage, self.current, self.temperature)


@dataclass(frozen=True, slots=True)
class VehicleState:
    """What the flight controller says of the aircraft, as the response stage needs it
    (DESIGN.md, "The response stage"): the interlocks are judged on it.

    Attributes:
        t: s, when it was received, on the same monotonic clock as the ESC readings.
        armed: the motors are armed (HEARTBEAT ``MAV_MODE_FLAG_SAFETY_ARMED``).
        in_air: the flight controller's landed state says in air, taking off or landing
            (EXTENDED_SYS_STATE; False when unknown).
        height_m: m above home (positive up; a distance sensor's reading where present).
            NaN when unknown.
        vertical_speed_m_s: m/s, positive up (NaN when unknown); a falling vehicle has a
            large negative value.
        mode: the flight mode's name as the adapter reports it ("" when unknown).
        height_source: "home" (altitude above home), "distance_sensor" or "" when unknown.
        source_t: the source's own stamp, kept for the record (NaN: none).
        commanded_vertical_speed_m_s: m/s, positive up: the vertical speed the flight
            controller is commanding (its velocity set-point, PX4's POSITION_TARGET_LOCAL_NED),
            NaN when unknown. A silent ESC acts only on a descent faster than this by
            ``[response] silent_fall_margin_m_s`` (a commanded descent is not a fall).
    """

    t: float
    armed: bool
    in_air: bool
    height_m: float = float("nan")
    vertical_speed_m_s: float = float("nan")
    mode: str = ""
    height_source: str = ""
    source_t: float = float("nan")
    commanded_vertical_speed_m_s: float = float("nan")


class SourceStats(Protocol):
    """A telemetry source's counters since it was made: what the status payload reports (its
    ``can`` object, whose keys keep their names whatever the source; the DroneCAN reader's
    :class:`companion.io.dronecan.can_bus.ReaderStats` is one)."""

    @property
    def frames(self) -> int: ...
    @property
    def readings(self) -> int: ...
    @property
    def setpoints(self) -> int: ...
    @property
    def dropped_readings(self) -> int: ...
    @property
    def dropped_setpoints(self) -> int: ...
    @property
    def rejections(self) -> Mapping[str, int]: ...
    @property
    def internal_errors(self) -> int: ...
