"""The ``[mqtt]`` table: the ground station's status channel (outbound only), its fields, the
name rule of a vehicle and its MQTT id, and the URL authority parser the MQTT and MAVLink
URLs' checks share."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from companion.config.spec import Spec, bind

NAME_PATTERN: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
"""A vehicle name or MQTT vehicle id: one MQTT topic level and a safe file name (no ``/``,
``+``, ``#``, spaces or NUL)."""
NAME_RULE: Final = "1..64 letters, digits, '_', '.' or '-', starting with a letter or digit"


@dataclass(frozen=True, slots=True)
class MqttSettings:
    """The ground-station status channel (outbound only)."""

    enabled: bool = True
    url: str = "mqtt://127.0.0.1:1883"
    vehicle_id: str = ""
    tls_ca: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    username: str = ""
    password_file: Path | None = None
    status_hz: float = 2.0
    motor_hz: float = 10.0
    outbox_size: int = 1000
    keepalive_s: int = 10

    @property
    def use_tls(self) -> bool:
        return self.url.startswith("mqtts://")

    @property
    def host(self) -> str:
        return split_host_port(self.url.split("://", 1)[1])[0]

    @property
    def port(self) -> int:
        """The URL's port, else 8883 for ``mqtts://`` and 1883 for ``mqtt://``."""
        port = split_host_port(self.url.split("://", 1)[1])[1]
        if port is not None:
            return port
        return 8883 if self.use_tls else 1883


MQTT_FIELDS: Final[Mapping[str, Spec]] = bind(
    MqttSettings,
    {
        "enabled": Spec(
            "bool", "publish status to an MQTT broker", why="the ground station's view"
        ),
        "url": Spec(
            "str",
            "the broker: mqtt://HOST[:PORT] (default port 1883) or mqtts://HOST[:PORT] (TLS, "
            "8883); no credentials in the URL (use username and password_file)",
            why="the mosquitto on the Pi (deploy/); use mqtts:// for a broker off the vehicle",
        ),
        "vehicle_id": Spec(
            "str",
            f'the <vehicle> of the topics companion/<vehicle>/...; {NAME_RULE}; "" = vehicle.name',
            why="one vehicle per broker needs nothing else",
            default_doc='"" (vehicle.name)',
        ),
        "tls_ca": Spec(
            "path",
            "with mqtts://, the CA certificate(s) the broker's certificate is checked against; "
            '"" = the system\'s CA store',
            why="needed only for mqtts://",
            default_doc='""',
        ),
        "tls_cert": Spec(
            "path",
            'with mqtts://, this client\'s certificate, with tls_key; "" = none',
            why="needed only when the broker asks for client certificates",
            default_doc='""',
        ),
        "tls_key": Spec(
            "path",
            'with mqtts://, the private key of tls_cert; "" = none',
            why="needed only with tls_cert",
            default_doc='""',
        ),
        "username": Spec("str", 'the broker login; "" = anonymous', why="the local broker"),
        "password_file": Spec(
            "path",
            'a file holding the password (its first line), needs username; "" = none. A file, '
            "not a value, so that the params file can be world-readable",
            why="none for the local broker",
            default_doc='""',
        ),
        "status_hz": Spec(
            "float",
            "rate of the retained companion/<vehicle>/status message",
            unit="Hz",
            low=1.0,
            high=2.0,
            why="DESIGN.md: 1-2 Hz",
        ),
        "motor_hz": Spec(
            "float",
            "rate of each companion/<vehicle>/motor/<i> message",
            unit="Hz",
            low=0.1,
            high=10.0,
            why="DESIGN.md: up to 10 Hz, enough to watch and light on a telemetry radio",
        ),
        "outbox_size": Spec(
            "int",
            "ordinary events (warnings, health) held while the broker is unreachable; beyond it "
            "the oldest are dropped and counted by kind (faults, actions, acks and "
            "not-monitoring events are kept apart, and spooled to the state directory)",
            low=1,
            high=100_000,
            why="minutes of events and the latest status without unbounded memory",
        ),
        "keepalive_s": Spec(
            "int",
            "MQTT keep-alive (whole seconds, as on the wire): a dead link is noticed within 1.5x",
            unit="s",
            low=1,
            high=600,
            why="a lost broker is noticed in seconds",
        ),
    },
)


def split_host_port(netloc: str) -> tuple[str, int | None]:
    """``HOST[:PORT]`` of a URL's authority (``[v6]:PORT`` too), the port None when absent.

    Raises:
        ValueError: a port that is not 1..65535.
    """
    if netloc.startswith("["):
        host, _, rest = netloc[1:].partition("]")
        if rest and not rest.startswith(":"):
            raise ValueError(netloc)
        port_text = rest[1:] if rest else ""
    else:
        host, colon, port_text = netloc.rpartition(":")
        if not colon:
            host, port_text = netloc, ""
    if not port_text:
        return host, None
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ValueError(netloc)
    return host, int(port_text)
