"""Every vocabulary of the companion, written once: states, reasons, events, actions, results.

The detector, the response stage, the service, replay, the MQTT payloads, the monitor and the
demo all speak these words; each list is declared here and imported everywhere else (a test,
tests/test_kinds.py, fails when a copy appears in another module). Each vocabulary is a
``Literal`` type, for mypy, and a tuple of its values in a fixed order, for code (the order of
:data:`STATES` and :data:`REASONS` is the numbering of the batch detector's state and reason
codes: append, never reorder). The MQTT schemas under ``companion/monitor/schemas/`` list the
same words for ground stations; the test holds them to these.

The MAVLink ids the response stage sends are here too, by their names in MAVLink's
``common.xml``, so that no module writes a command as a bare number.

Floor 1: the standard library only.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final, Literal, get_args

# --- per-motor states ------------------------------------------------------------------------

QuietState = Literal["starting", "ok"]
"""States that raise no event: ``starting`` (below idle, in the spool-up grace, or too little
history yet) and ``ok`` (watched, nothing wrong)."""
AlarmState = Literal[
    "warning",
    "fault",
    "telemetry_lost",
    "sensor_invalid",
    "out_of_envelope",
    "command_lost",
    "not_monitoring",
]
"""States whose entry is an event. ``warning``: a statistic above its threshold, not yet
confirmed; ``fault``: confirmed (latched), the only motor fault; ``telemetry_lost``: no reading
for longer than the timeout; ``sensor_invalid``: NaN, out of physical range or a jumping error
counter; ``out_of_envelope``: outside the range the model was trained on (the detector abstains,
never alarms); ``command_lost``: the set-point paired with the reading is older than the
set-point timeout, or there is none; ``not_monitoring``: a spinning motor has not been in a
deciding state for longer than ``not_monitoring_s`` (with a :data:`Reason`). Every alarm state
but ``fault`` is a health alarm about the data or the detector."""
MotorState = Literal[QuietState, AlarmState]
"""A motor's state in an Assessment: a quiet or an alarm state."""

STATES: Final[tuple[MotorState, ...]] = get_args(MotorState)
"""Every per-motor state, in the order of the batch detector's state codes."""
QUIET_STATES: Final[tuple[QuietState, ...]] = get_args(QuietState)
"""The states that are neither alarms nor health alarms (``starting``, ``ok``)."""
ALARM_STATES: Final[tuple[AlarmState, ...]] = get_args(AlarmState)
"""Entering one of these states is an event; entering ``ok`` or ``starting`` is silent."""
DECIDING_STATES: Final[tuple[MotorState, ...]] = ("ok", "warning", "fault")
"""States in which the detector watches the motor: every other state is abstention."""

GroundState = Literal["disarmed", "landed"]
"""What a ground station shows for a stopped motor once its vehicle is down (not a motor
state: no Assessment carries it; :mod:`companion.monitor.state` derives it from the status'
vehicle state)."""
GROUND_STATES: Final[tuple[GroundState, ...]] = get_args(GroundState)
SILENT_ON_GROUND: Final[tuple[MotorState, ...]] = (
    "starting",
    "ok",
    "command_lost",
    "not_monitoring",
)
"""Motor states that say nothing about a motor once its vehicle is down: a stopped motor is
``starting`` again, without set-points or below idle it is not monitored. A ground station
shows a :data:`GroundState` for these; ``fault``, ``warning``, ``telemetry_lost`` and
``sensor_invalid`` stay as they are."""

# --- why a motor is not monitored ------------------------------------------------------------

Reason = Literal[
    "",
    "no_setpoints",
    "invalid_readings",
    "out_of_envelope",
    "rate_too_low",
    "too_few_motors",
    "starting",
    "conflicting_sources",
]
"""Why a motor is ``not_monitoring`` (``""`` in every other state but one): its set-points are
stale or missing (``no_setpoints``); its readings are NaN, impossible or under a jumping error
counter (``invalid_readings``); its throttle or voltage is outside the model's envelope
(``out_of_envelope``); its readings arrive further apart than the model's gap limit, so its
history restarts at every reading (``rate_too_low``); a common-mode channel has too few fresh
motors to compare with (``too_few_motors``); or it is still warming up (``starting``: the grace
and the smoothing windows keep restarting); or its ESC index is claimed by more than one
DroneCAN node, by a node id other than the one expected, or by two devices with one node id
(``conflicting_sources``: the one reason a ``sensor_invalid`` state carries from its first
reading, since a conflict is not visible in the values themselves; none of the readings is
the motor's until it is resolved)."""
REASONS: Final[tuple[Reason, ...]] = get_args(Reason)
"""Every reason, ``""`` first, in the order of the batch detector's reason codes."""

# --- events ------------------------------------------------------------------------------------

HealthEvent = Literal["rate_too_low", "rate_mismatch", "envelope_asymmetry", "node_changed"]
"""Per-motor events that are not states: readings further apart than the model's gap limit
(``rate_too_low``), a reading period other than the model's (``rate_mismatch``), one motor out
of the envelope while the others are inside (``envelope_asymmetry``), its ESC index now
reported by another DroneCAN node, accepted because the old one has been silent for
``can.node_change_s`` (``node_changed``: an ESC rebooted onto a new dynamic node id; the
motor's history restarts)."""
VehicleEvent = Literal[
    "common_cause",
    "time_step",
    "vehicle_source_changed",
    "vehicle_source_confirmed",
    "bus_silent",
    "service_stall",
    "overloaded",
]
"""Events about the vehicle or the stream as a whole (motor -1): confirmations on most motors at
once, judged as one (``common_cause``); an input behind the newest time seen (``time_step``);
the flight controller's MAVLink messages coming from another address, the vehicle state stale
until it is confirmed (``vehicle_source_changed``), and that new address confirmed as the
vehicle (``vehicle_source_confirmed``: :mod:`companion.io.mavlink.gate`); every ESC silent
together on a loop that kept time, so the bus, the reader or the ESCs' supply (``bus_silent``: a
common cause, not monitoring, never a motor fault); the service's own loop late by more than the
telemetry timeout (``service_stall``: it read nothing meanwhile, so nothing was monitored; never
a silence, never a motor fault); the service falling behind the bus (``overloaded``: frames read
later than ``can.lag_limit_s`` after they arrived, or its loop that late; the stale frames are
dropped, never decided, and the windows start again on fresh data). None ever acts."""
EventKind = Literal[AlarmState, HealthEvent, VehicleEvent]
"""What a detector Event reports: the alarm state a motor entered, or the event's name."""

EVENT_KINDS: Final[tuple[EventKind, ...]] = get_args(EventKind)
"""Every kind of event the detector reports."""
HEALTH_EVENTS: Final[tuple[HealthEvent, ...]] = get_args(HealthEvent)
"""The per-motor events that are not states."""
VEHICLE_EVENTS: Final[tuple[VehicleEvent, ...]] = get_args(VehicleEvent)
"""The events about the vehicle or the stream as a whole (motor -1)."""
TRIGGERS: Final[tuple[EventKind, ...]] = ("fault", "common_cause", "telemetry_lost")
"""Events that can lead to an action: a fault by itself, the other two only with a fall."""
NOT_MONITORING_EVENTS: Final[tuple[VehicleEvent, ...]] = (
    "bus_silent",
    "service_stall",
    "overloaded",
)
"""Vehicle events that say nothing was monitored for a while, for a common reason (the bus or
the service): never a motor fault, never an action."""
FALL_TRIGGERS: Final[tuple[EventKind, ...]] = ("common_cause", "telemetry_lost")
"""The triggers that act only when the vehicle is seen falling."""
NOT_A_FAULT: Final[tuple[EventKind, ...]] = (
    "command_lost",
    "sensor_invalid",
    "not_monitoring",
    "out_of_envelope",
)
"""Alarm states about the data or the detector: judged ``not_a_fault``, never acted on."""
STATUSTEXT_EVENTS: Final[frozenset[EventKind]] = frozenset(
    (
        "fault",
        "telemetry_lost",
        "not_monitoring",
        "common_cause",
        "time_step",
        "rate_too_low",
        "vehicle_source_changed",
        "vehicle_source_confirmed",
        "node_changed",
        "bus_silent",
        "overloaded",
    )
)
"""Events worth a line on the pilot's screen (QGroundControl shows STATUSTEXT); warnings and
the rest go to the log, the recorder and MQTT only."""
STATUSTEXT_REASONS: Final[frozenset[Reason]] = frozenset(("conflicting_sources",))
"""Reasons that put an event of any kind on the pilot's screen: a second node on an ESC's index
is a wiring or configuration fault to be fixed before the next flight."""
CONFLICTING_SOURCES: Final[Reason] = "conflicting_sources"
"""The reason, and :attr:`companion.telemetry.EscReading.source_check`'s word, for a reading
whose ESC index is claimed by more than one source."""
NODE_CHANGED: Final[EventKind] = "node_changed"
"""The event, and ``source_check``'s word, for the first reading of a node accepted for an
ESC index in place of one that fell silent."""
STATUSTEXT_UNLIMITED: Final[frozenset[EventKind]] = frozenset(("fault", "common_cause"))
"""STATUSTEXT events never rate-limited nor delayed (a confirmed fault, of one motor or many):
every other kind of :data:`STATUSTEXT_EVENTS` is a state message, at most one a second per kind
(:mod:`companion.core.statustext`: a flapping state becomes one line with a count)."""
KEPT_EVENTS: Final[frozenset[EventKind]] = frozenset(
    (
        "fault",
        "common_cause",
        "telemetry_lost",
        "not_monitoring",
        "sensor_invalid",
        *NOT_MONITORING_EVENTS,
    )
)
"""Events the operator must not lose (a fault, a motor or the whole bus no longer watched, a
sensor not believed: a second node on its index): the MQTT outbox keeps them (with every
action, ack and judgement of one of them) ahead of the rest, bounded and spooled to disk
(:mod:`companion.io.mqtt.outbox`); every other event is dropped first when the outbox is full."""

# --- what a fault is -------------------------------------------------------------------------

DiagnosisKind = Literal[
    "stopped_motor",
    "lost_blade",
    "blade_damage",
    "bearing_wear",
    "weakened_magnets",
    "esc_over_temperature",
    "unknown",
]
"""Which fault a confirmed ``fault`` event is (:mod:`companion.detect.diagnosis` has the rules);
``unknown`` when no class fits."""
DIAGNOSES: Final[tuple[DiagnosisKind, ...]] = get_args(DiagnosisKind)
"""Every diagnosis."""
STILL_FLIES: Final[tuple[DiagnosisKind, ...]] = (
    "blade_damage",
    "bearing_wear",
    "weakened_magnets",
    "esc_over_temperature",
)
"""Diagnoses whose rotor still gives most of its thrust: the vehicle can land itself."""

# --- the response: actions, policies, results --------------------------------------------------

ActionKind = Literal["land", "terminate", "parachute"]
"""The commands the response stage can give: ``land`` (MAV_CMD_NAV_LAND), ``terminate``
(MAV_CMD_DO_FLIGHTTERMINATION: the motors are cut), ``parachute`` (MAV_CMD_DO_PARACHUTE,
release)."""
Policy = Literal["advisory", ActionKind, "graded"]
"""What a confirmed motor fault does: ``advisory`` (the default) reports only; ``land``,
``terminate`` and ``parachute`` always give that action; ``graded`` chooses one by the fault and
the height (:mod:`companion.respond.policy`)."""
Fallback = Literal["none", "land", "terminate"]
"""What to send when the vehicle denies the action or never acknowledges it (``none``:
nothing)."""
CommandResult = Literal["accepted", "denied", "timeout", "failed", "not_connected"]
"""What the shell reports of a command: acknowledged (``accepted``), refused by the vehicle
(``denied``), no answer in time (``timeout``), an error sending it (``failed``), no link to send
it on, so it never left (``not_connected``)."""

ACTION_KINDS: Final[tuple[ActionKind, ...]] = get_args(ActionKind)
"""Every command the response stage can give."""
POLICIES: Final[tuple[Policy, ...]] = get_args(Policy)
"""Every value of ``[response] policy``."""
FALLBACKS: Final[tuple[Fallback, ...]] = get_args(Fallback)
"""Every value of ``[response] fallback``."""
RESULTS: Final[tuple[CommandResult, ...]] = get_args(CommandResult)
"""Every result of a command attempt."""
ReportedResult = Literal["decided", CommandResult]
"""An action's result as the service publishes it (MQTT, the recorder): ``decided`` when the
stage gives it (about to be sent, or never in a dry run), then the attempt's result."""
REPORTED_RESULTS: Final[tuple[ReportedResult, ...]] = get_args(ReportedResult)
"""Every result an action payload can carry."""

# --- replay ------------------------------------------------------------------------------------

Verdict = Literal["healthy", "fault", "no_telemetry", "rate_too_low", "not_judged"]
"""Replay's one-word answer for each motor of a log: no ESC reading of it (``no_telemetry``), a
confirmed fault (``fault``), readings too far apart for the model to rule a fault in or out
(``rate_too_low``), never spinning or never in a deciding state while spinning (``not_judged``),
else no fault in the samples judged (``healthy``)."""
VERDICTS: Final[tuple[Verdict, ...]] = get_args(Verdict)
"""Every replay verdict."""

# --- the flight recorder -----------------------------------------------------------------------

RecorderState = Literal["ok", "failing", "closed"]
"""The recorder's health in the MQTT status (``health.recorder.state``): writing (``ok``), a
file that cannot be written (``failing``: lines are dropped and counted), or stopped."""
RECORDER_STATES: Final[tuple[RecorderState, ...]] = get_args(RecorderState)
"""Every recorder state."""

# --- MAVLink ids (common.xml) --------------------------------------------------------------

MAV_CMD_NAV_LAND: Final = 21
"""common.xml MAV_CMD_NAV_LAND: land at the current position."""
MAV_CMD_DO_FLIGHTTERMINATION: Final = 185
"""common.xml MAV_CMD_DO_FLIGHTTERMINATION: param1 > 0.5 cuts the motors."""
MAV_CMD_DO_PARACHUTE: Final = 208
"""common.xml MAV_CMD_DO_PARACHUTE: param1 a PARACHUTE_ACTION."""
PARACHUTE_ACTION_RELEASE: Final = 2
"""common.xml PARACHUTE_ACTION PARACHUTE_RELEASE: MAV_CMD_DO_PARACHUTE's param1 to release."""
MAV_RESULT_ACCEPTED: Final = 0
"""common.xml MAV_RESULT_ACCEPTED: COMMAND_ACK's result for a command carried out."""
MAV_RESULT_DENIED: Final = 2
"""common.xml MAV_RESULT_DENIED: COMMAND_ACK's result for a command refused."""

ACTION_COMMANDS: Final[Mapping[str, int]] = {
    "land": MAV_CMD_NAV_LAND,
    "terminate": MAV_CMD_DO_FLIGHTTERMINATION,
    "parachute": MAV_CMD_DO_PARACHUTE,
}
"""The MAV_CMD on the wire for each action kind (``land`` and ``terminate`` go through MAVSDK's
Action plugin, which sends these)."""
