"""The one place where every field of ``params/<vehicle>.toml`` is described.

Each table of the params file is a frozen dataclass here (its defaults: the Holybro X500 v1 of
the thesis) with a :class:`~companion.config.spec.Spec` per field (kind, unit, range or choices,
meaning, and why the default is what it is). The loader (:mod:`companion.config.params`) checks
values against these specs; ``companion run --help-params``, the shipped ``params/x500_v1.toml``
and ``--check``'s printout (:mod:`companion.config.text`) are rendered from them, so the
documentation and the checks cannot drift apart. :data:`ALL_TABLES` is every table in file
order: ours, then ``[response]`` (:data:`companion.config.response.RESPONSE_FIELDS`) and
``[safety]`` (:data:`companion.config.airframe.AIRFRAME_FIELDS`), whose specs live beside the
dataclasses that the response stage and the falling-object model import.

Low floor: the standard library and the low modules of this package (:mod:`.spec`,
:mod:`.airframe`, :mod:`.response`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from companion.config.airframe import AIRFRAME_FIELDS, AirframeSafety
from companion.config.mqtt import MQTT_FIELDS, NAME_RULE, MqttSettings
from companion.config.response import RESPONSE_FIELDS, ResponseSettings
from companion.config.spec import Spec, bind

MAX_MOTORS: Final = 12
"""PX4's control allocation drives at most 12 motors (CA_ROTOR_COUNT)."""
ACTUATOR_OUTPUTS: Final = 32
"""ACTUATOR_OUTPUT_STATUS carries 32 outputs (its ``actuator`` array)."""
SPINS: Final = ("cw", "ccw")


# --- the tables --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class VehicleSettings:
    """The aircraft: its name and motors (our motor index 0..n-1 throughout the service)."""

    name: str = "x500_v1"
    n_motors: int = 4
    motor_order: tuple[int, ...] = (1, 2, 3, 4)
    spin: tuple[str, ...] = ("ccw", "ccw", "cw", "cw")


@dataclass(frozen=True, slots=True)
class CanSettings:
    """The DroneCAN bus the ESC telemetry arrives on (the service only listens)."""

    bus: str = "socketcan:can0"
    esc_to_motor: tuple[int, ...] = (0, 1, 2, 3)
    fc_node_id: int = 1
    esc_nodes: tuple[int, ...] = ()
    node_change_s: float = 3.0
    reader: str = "c"
    lag_limit_s: float = 0.1

    @property
    def esc_map(self) -> dict[int, int]:
        """``esc_to_motor`` as the mapping :class:`companion.io.dronecan.can_bus.TelemetryDecoder`
        takes."""
        return dict(enumerate(self.esc_to_motor))

    @property
    def esc_node_map(self) -> dict[int, int]:
        """``esc_nodes`` as ESC index -> expected node id ({} = learn every index)."""
        return dict(enumerate(self.esc_nodes))


@dataclass(frozen=True, slots=True)
class ThrottleSettings:
    """Where the set-points the model is fed come from."""

    source: str = "auto"
    auto_wait_s: float = 2.0
    output_channels: tuple[int, ...] = (0, 1, 2, 3)
    output_min: float = 0.0
    output_max: float = 8191.0
    rate_hz: float = 100.0


@dataclass(frozen=True, slots=True)
class MavlinkSettings:
    """The link to the flight controller (MAVSDK v4)."""

    url: str = "udpin://127.0.0.1:14540"
    system_id: int = 1
    parachute_component_id: int = 161
    statustext: bool = True
    reconnect_max_s: float = 5.0
    component_id: int = 1
    source: str = ""
    source_confirm_s: float = 1.0


@dataclass(frozen=True, slots=True)
class ModelSettings:
    """Model and calibration files; None = the shipped ones."""

    model: Path | None = None
    calibration: Path | None = None


@dataclass(frozen=True, slots=True)
class RecorderSettings:
    """The flight recorder (CSV and input log, one file per power-on)."""

    enabled: bool = True
    directory: Path = field(default=Path("companion-state") / "recordings")
    rotate_mb: float = 64.0
    keep_mb: float = 2048.0


@dataclass(frozen=True, slots=True)
class LogSettings:
    """The service's structured log on stderr (journald under systemd)."""

    level: str = "info"
    format: str = "json"


@dataclass(frozen=True, slots=True)
class Settings:
    """Everything ``companion run`` is configured with, checked (:func:`companion.config.params.
    load_settings`).

    Attributes:
        path: the params file it was loaded from (absolute).
        vehicle, can, throttle, mavlink, model, response, mqtt, recorder, log, safety: the
            tables of that name.
        state_directory: where the response latch (and by default the recorder) lives:
            ``$STATE_DIRECTORY`` (systemd's StateDirectory=) or ``./companion-state``; from the
            environment, not the file.
    """

    path: Path
    vehicle: VehicleSettings
    can: CanSettings
    throttle: ThrottleSettings
    mavlink: MavlinkSettings
    model: ModelSettings
    response: ResponseSettings
    mqtt: MqttSettings
    recorder: RecorderSettings
    log: LogSettings
    safety: AirframeSafety
    state_directory: Path


# --- the specs ---------------------------------------------------------------------------------

VEHICLE_FIELDS: Final[Mapping[str, Spec]] = bind(
    VehicleSettings,
    {
        "name": Spec(
            "str",
            f"the vehicle's name ({NAME_RULE}); the MQTT vehicle id when mqtt.vehicle_id is empty",
            why="the thesis' aircraft, a Holybro X500 v1",
        ),
        "n_motors": Spec(
            "int",
            "how many motors (and ESCs); must equal the calibration's motor count",
            low=1,
            high=MAX_MOTORS,
            why="a quadrotor; the shipped calibration is for 4 motors",
        ),
        "motor_order": Spec(
            "ints",
            "PX4's motor number (1-based, as in QGroundControl's actuator setup) of each of our "
            "motors 0..n-1, distinct, one per motor",
            low=1,
            high=MAX_MOTORS,
            why="PX4's quad-X: front right, rear left, front left, rear right",
        ),
        "spin": Spec(
            "choices",
            "spin direction seen from above of each of our motors, one per motor",
            choices=SPINS,
            why="PX4's quad-X: motors 1 and 2 counter-clockwise, 3 and 4 clockwise",
        ),
    },
)

CAN_FIELDS: Final[Mapping[str, Spec]] = bind(
    CanSettings,
    {
        "bus": Spec(
            "str",
            "the python-can bus, INTERFACE:CHANNEL[@BITRATE] as `companion dataset bench` takes it "
            "(socketcan:can0, slcan:/dev/ttyACM0@1M, virtual:NAME); opened read-only: the service "
            "never transmits",
            why="a CAN HAT or USB adapter brought up by systemd-networkd at 1 Mbit/s (deploy/)",
        ),
        "esc_to_motor": Spec(
            "ints",
            "our motor index for each ESC index 0..n-1 (the esc_index of esc.Status and the "
            "element of esc.RawCommand), each motor exactly once",
            low=0,
            high=MAX_MOTORS - 1,
            why="PX4 numbers its DroneCAN ESCs in motor order (UAVCAN_EC_FUNC1..4 = Motor 1..4)",
        ),
        "fc_node_id": Spec(
            "int",
            "the DroneCAN node id of the flight controller: esc.RawCommand from any other node is "
            "counted (foreign_commands) and ignored, never taken as a set-point",
            low=1,
            high=127,
            why="PX4's UAVCAN_NODE_ID default; a stray or corrupt frame that decodes as a "
            "RawCommand must not move the set-points (found with random traffic on the bus)",
        ),
        "esc_nodes": Spec(
            "ints",
            "the DroneCAN node id expected to report each ESC index 0..n-1 (optional): a reading "
            "of an index from any other node makes that motor sensor_invalid with reason "
            "conflicting_sources, never a fault; empty = learn each index's node from the first "
            "one heard",
            low=1,
            high=127,
            why="learnt: PX4 allocates dynamic node ids, which a reboot may change; give the ids "
            "when the ESCs have static ones, so that no other node can ever stand in for one",
        ),
        "node_change_s": Spec(
            "float",
            "with esc_nodes empty: how long an ESC index's node must have been silent before "
            "another node is accepted for it (an ESC rebooted onto a new node id: a node_changed "
            "event), and how long a conflict outlasts the second node's last reading",
            unit="s",
            low=0.1,
            high=60.0,
            why="DroneCAN's NodeStatus OFFLINE_TIMEOUT_MS (3 s): a node silent that long is "
            "offline by the standard, and an ESC reboots in longer",
        ),
        "reader": Spec(
            "choice",
            "how frames are read and decided: c = read, decoded and decided in C as they arrive "
            "(SocketCAN and socketcand in the reader's own thread; other buses in bursts), "
            "python = python-can and the Python decoder, one frame at a time (the reference, "
            "kept for comparison)",
            choices=("c", "python"),
            why="the C path needs a few percent of a Pi's core where the Python one needs a "
            "third (docs/performance.md)",
        ),
        "lag_limit_s": Spec(
            "float",
            "a frame read this long after the interface received it is stale: the service is "
            "overloaded (not_monitoring, reason overloaded), drops it and everything until "
            "frames are fresh again, and never decides on it (c reader)",
            unit="s",
            low=0.02,
            high=1.0,
            why="measured: on a loaded machine a healthy run's frames wait at most a few ms; "
            "0.1 s is far beyond that and below the telemetry timeout (docs/performance.md)",
        ),
    },
)

THROTTLE_FIELDS: Final[Mapping[str, Spec]] = bind(
    ThrottleSettings,
    {
        "source": Spec(
            "choice",
            "where the set-points come from: raw_command = the esc.RawCommand frames on the CAN "
            "bus (on the telemetry's clock), mavlink = PX4's ACTUATOR_OUTPUT_STATUS over MAVLink, "
            "auto = raw_command if it is heard within auto_wait_s, else mavlink (the log says "
            "which)",
            choices=("auto", "raw_command", "mavlink"),
            why="PX4 drives DroneCAN ESCs with RawCommand, which is then the best source",
        ),
        "auto_wait_s": Spec(
            "float",
            "with auto, how long to listen for esc.RawCommand before choosing mavlink",
            unit="s",
            low=0.1,
            high=60.0,
            why="RawCommand comes at 100 Hz or more once PX4 runs, so 2 s is ample",
        ),
        "output_channels": Spec(
            "ints",
            "with mavlink, the ACTUATOR_OUTPUT_STATUS output index (0-based) of each of our "
            "motors, distinct, one per motor",
            low=0,
            high=ACTUATOR_OUTPUTS - 1,
            why="PX4's UAVCAN outputs 1..4 carry motors 1..4",
        ),
        "output_min": Spec(
            "float",
            "with mavlink, the output value that is throttle 0",
            low=-1.0,
            high=65535.0,
            why="PX4's UAVCAN outputs are the raw command 0..8191 (a PWM output would be 1000)",
        ),
        "output_max": Spec(
            "float",
            "with mavlink, the output value that is full throttle; above output_min",
            low=-1.0,
            high=65535.0,
            why="the top of the raw command (a PWM output would be 2000)",
        ),
        "rate_hz": Spec(
            "float",
            "with mavlink, the ACTUATOR_OUTPUT_STATUS rate the service requests; at least two "
            "outputs must fall within the calibration's set-point timeout (40 Hz for 0.05 s)",
            unit="Hz",
            low=10.0,
            high=1000.0,
            why="the ESC telemetry's rate, so that every reading has a fresh set-point",
        ),
    },
)

MAVLINK_FIELDS: Final[Mapping[str, Spec]] = bind(
    MavlinkSettings,
    {
        "url": Spec(
            "str",
            "MAVSDK connection URL: udpin://HOST:PORT, udpout://HOST:PORT, tcpin://HOST:PORT, "
            "tcpout://HOST:PORT, serial://DEVICE[:BAUD] or serial_flowcontrol://DEVICE[:BAUD]",
            why="mavlink-router on the Pi forwards PX4's TELEM2 to 127.0.0.1:14540 (deploy/)",
        ),
        "system_id": Spec(
            "int",
            "the MAVLink system id of the flight controller to command",
            low=1,
            high=255,
            why="PX4's MAV_SYS_ID default",
        ),
        "parachute_component_id": Spec(
            "int",
            "the MAVLink component id MAV_CMD_DO_PARACHUTE is sent to",
            low=1,
            high=255,
            why="MAV_COMP_ID_PARACHUTE",
        ),
        "statustext": Spec(
            "bool",
            "send warnings, faults and actions as MAVLink STATUSTEXT (QGroundControl shows them)",
            why="the pilot should see a fault before anything acts",
        ),
        "reconnect_max_s": Spec(
            "float",
            "longest wait between reconnection attempts (the backoff doubles up to it)",
            unit="s",
            low=0.1,
            high=60.0,
            why="a lost link is noticed and retried within seconds; detection runs meanwhile",
        ),
        "component_id": Spec(
            "int",
            "the flight controller's MAVLink component id; 0 = learned from the first autopilot "
            "HEARTBEAT of system_id. Frames of the vehicle's system from any other component but "
            "the parachute's are ignored and counted",
            low=0,
            high=255,
            why="MAV_COMP_ID_AUTOPILOT1, PX4's",
        ),
        "source": Spec(
            "str",
            'the flight controller\'s address on a udpin:// URL, "IP:PORT" (numeric), pinned; "" = '
            "learned: the one address that speaks as the vehicle (a HEARTBEAT among it) for "
            "source_confirm_s, none other meanwhile. MAVLink with the vehicle's ids from any "
            "other address is ignored and counted (docs/mavlink.md, the source gate)",
            why="mavlink-router's Normal-mode endpoint sends from a port it does not fix, so the "
            "source is learned",
            default_doc='"" (learned)',
        ),
        "source_confirm_s": Spec(
            "float",
            "a learned source silent this long may be replaced by a new address that has spoken "
            "as the vehicle this long; the change is an event and the vehicle state is stale "
            "until the new source is confirmed",
            unit="s",
            low=0.5,
            high=60.0,
            why="PX4 streams to the companion many times a second, so a second of silence is "
            "a broken link, not a pause; longer would add to the blind time after a "
            "mavlink-router restart and to the start-up (the source is learned over it)",
        ),
    },
)

MODEL_FIELDS: Final[Mapping[str, Spec]] = bind(
    ModelSettings,
    {
        "model": Spec(
            "path",
            'the model file (companion-model/1 .npz); "" = the shipped model',
            why="the shipped 1x72 RNN (models/default/MODEL_CARD.md: simulated data only)",
            default_doc='"" (the shipped model)',
        ),
        "calibration": Spec(
            "path",
            "the calibration file (thresholds and the whole detector configuration, which params "
            'never override); "" = NAME.calibration.json beside the model',
            why="the shipped model's own calibration",
            default_doc='"" (beside the model)',
        ),
    },
)

RECORDER_FIELDS: Final[Mapping[str, Spec]] = bind(
    RecorderSettings,
    {
        "enabled": Spec("bool", "write the flight recorder", why="replay needs it after a fault"),
        "directory": Spec(
            "path",
            'where recordings go (created if missing); "" = recordings/ under $STATE_DIRECTORY '
            "(systemd's StateDirectory=) when set, else under ./companion-state",
            why="the unit's StateDirectory= (deploy/)",
            default_doc='"" ($STATE_DIRECTORY/recordings or ./companion-state/recordings)',
        ),
        "rotate_mb": Spec(
            "float",
            "a new file is started when the current one reaches this size",
            unit="MB",
            low=1.0,
            high=4096.0,
            why="files small enough to copy off the Pi; about 20 min of 4 motors at 100 Hz",
        ),
        "keep_mb": Spec(
            "float",
            "total size kept; the oldest files are deleted beyond it; at least rotate_mb",
            unit="MB",
            low=1.0,
            high=100_000.0,
            why="a few hours of flights on a small SD card",
        ),
    },
)

LOG_FIELDS: Final[Mapping[str, Spec]] = bind(
    LogSettings,
    {
        "level": Spec(
            "choice",
            "least severe level written",
            choices=("debug", "info", "warning", "error"),
            why="one line per state change, never one per sample",
        ),
        "format": Spec(
            "choice",
            "one JSON object per line (json) or key=value pairs (logfmt)",
            choices=("json", "logfmt"),
            why="journald and log shippers read JSON lines",
        ),
    },
)


@dataclass(frozen=True, slots=True)
class Table:
    """A table of the params file: its name, dataclass, specs and what it is for."""

    name: str
    cls: type[Any]
    fields: Mapping[str, Spec]
    doc: str


TABLES: Final[Mapping[str, Table]] = {
    t.name: t
    for t in (
        Table("vehicle", VehicleSettings, VEHICLE_FIELDS, "The aircraft and its motors."),
        Table("can", CanSettings, CAN_FIELDS, "The DroneCAN bus (listened to, never written)."),
        Table(
            "throttle",
            ThrottleSettings,
            THROTTLE_FIELDS,
            "Where the set-points fed to the model come from.",
        ),
        Table("mavlink", MavlinkSettings, MAVLINK_FIELDS, "The flight controller, through MAVSDK."),
        Table(
            "model",
            ModelSettings,
            MODEL_FIELDS,
            "Model and calibration. The detector's settings come from the calibration only: a "
            "[detector] table is refused.",
        ),
        Table("mqtt", MqttSettings, MQTT_FIELDS, "The ground-station status channel (outbound)."),
        Table("recorder", RecorderSettings, RECORDER_FIELDS, "The flight recorder."),
        Table("log", LogSettings, LOG_FIELDS, "The service's structured log."),
    )
}
"""Our tables in file order, read by :func:`companion.config.params.load_settings` field by
field ([response] and [safety] follow them, read by their own modules)."""

ALL_TABLES: Final[Mapping[str, Table]] = {
    **TABLES,
    "response": Table(
        "response",
        ResponseSettings,
        RESPONSE_FIELDS,
        "The response stage: what a confirmed motor fault does, and the interlocks that must all "
        "pass first (docs/response.md). advisory reports only.",
    ),
    "safety": Table(
        "safety",
        AirframeSafety,
        AIRFRAME_FIELDS,
        "The falling-object model of thesis 5.3 (eqs. 22-26), which the graded policy and "
        "`companion safety` use: what a falling aircraft hits with, and when a parachute helps "
        "(docs/safety.md).",
    ),
}
"""Every table of the params file, in file order: what ``--help-params``, the shipped file,
``--check`` and the docs' tables are rendered from or held to."""
