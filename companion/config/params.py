"""``params/<vehicle>.toml``: the onboard service's configuration, loaded once and checked.

:func:`read_toml` is the one reader of a params file (open, decode, parse, with its errors).
:func:`load_settings` checks every value of it against its :class:`~companion.config.spec.Spec`
(the tables of :data:`companion.config.fields.ALL_TABLES`: ours, ``[response]`` and
``[safety]``), then the rules between fields (one entry per motor, TLS only with ``mqtts://``,
files that must exist). Anything wrong raises :class:`~companion.errors.ConfigError` naming the
file, ``table.key`` and what is allowed, before anything connects.
:func:`load_airframe_safety` reads the ``[safety]`` table alone (``companion safety
--params``). :func:`companion.core.assemble.check_against_calibration` then holds the file
against the model and calibration it names. docs/configuration.md says why there is no
validation library.

The text forms (``companion run --help-params``, ``--check``, the shipped file) are in
:mod:`companion.config.text` and re-exported here.
"""

from __future__ import annotations

import ipaddress
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final
from urllib.parse import urlsplit

from companion.config.airframe import AirframeSafety, airframe_from_mapping, shipped_params_path
from companion.config.bus_spec import parse_bus_spec
from companion.config.fields import (
    ALL_TABLES,
    TABLES,
    CanSettings,
    LogSettings,
    MavlinkSettings,
    ModelSettings,
    RecorderSettings,
    Settings,
    ThrottleSettings,
    VehicleSettings,
)
from companion.config.mqtt import NAME_PATTERN, NAME_RULE, MqttSettings, split_host_port
from companion.config.response import ResponseSettings, response_settings_from_mapping
from companion.config.spec import check_table
from companion.config.text import effective_text, params_help, params_template
from companion.errors import CanBusError, ConfigError

__all__ = [
    "CanSettings",
    "LogSettings",
    "MavlinkSettings",
    "ModelSettings",
    "MqttSettings",
    "RecorderSettings",
    "ResponseSettings",
    "Settings",
    "ThrottleSettings",
    "VehicleSettings",
    "effective_text",
    "load_airframe_safety",
    "load_settings",
    "params_help",
    "params_template",
    "read_toml",
    "shipped_params_path",
    "state_directory",
]

STATE_FALLBACK: Final = "companion-state"
"""The state directory outside systemd, relative to the working directory."""
MAVSDK_SCHEMES: Final = ("udpin", "udpout", "tcpin", "tcpout", "serial", "serial_flowcontrol")
_REFUSED_TABLES: Final = {
    "detector": "the detector's settings come from the calibration file ([model] calibration) "
    "and are never overridden by params; recalibrate instead (companion train calibrate, or "
    "companion train adapt for a new airframe)",
}


def state_directory(environ: Mapping[str, str] | None = None) -> Path:
    """Where the service keeps its state: the first entry of ``$STATE_DIRECTORY`` (systemd sets
    it from StateDirectory=, colon-separated when there are several), else ``./companion-state``;
    absolute."""
    env = os.environ if environ is None else environ
    first = env.get("STATE_DIRECTORY", "").split(":", 1)[0]
    return Path(first or STATE_FALLBACK).absolute()


def load_settings(
    path: str | os.PathLike[str], *, environ: Mapping[str, str] | None = None
) -> Settings:
    """Read and check a params file.

    Args:
        path: the TOML file. Every table and key is optional (a missing one keeps the X500
            default); relative paths in it resolve against its directory.
        environ: the environment for ``$STATE_DIRECTORY`` (default ``os.environ``).

    Raises:
        ConfigError: the file is missing or not TOML; an unknown or refused table ([detector]);
            an unknown key; a value of the wrong type, out of range or not one of the choices;
            lists whose length is not vehicle.n_motors; a bad CAN spec, MAVSDK or MQTT URL; a
            TLS, password or model file that does not exist. The message names the file,
            ``table.key`` and what is allowed.
    """
    p = Path(path).absolute()
    doc = read_toml(p)
    known = list(ALL_TABLES)
    for name, table in doc.items():
        if name in _REFUSED_TABLES:
            raise ConfigError(f"{p}: a [{name}] table is not allowed: {_REFUSED_TABLES[name]}")
        if name not in known:
            raise ConfigError(f"{p}: unknown table [{name}] (known: {', '.join(known)})")
        if not isinstance(table, dict):
            raise ConfigError(f"{p}: {name} must be a table ([{name}]), got {table!r}")

    base = p.parent
    state = state_directory(environ)
    raw = {name: _table(p, name, doc.get(name, {})) for name in TABLES}
    vehicle = VehicleSettings(**raw["vehicle"])
    n = vehicle.n_motors
    _check_name(p, "vehicle.name", vehicle.name)
    _check_per_motor(p, "vehicle.motor_order", vehicle.motor_order, n, distinct=True)
    _check_per_motor(p, "vehicle.spin", vehicle.spin, n, distinct=False)

    can_s = CanSettings(**raw["can"])
    _check_bus(p, can_s.bus)
    _check_per_motor(p, "can.esc_to_motor", can_s.esc_to_motor, n, distinct=True)
    if sorted(can_s.esc_to_motor) != list(range(n)):
        raise ConfigError(
            f"{p}: can.esc_to_motor = {list(can_s.esc_to_motor)} must name each motor "
            f"0..{n - 1} exactly once"
        )
    if can_s.esc_nodes:
        _check_per_motor(p, "can.esc_nodes", can_s.esc_nodes, n, distinct=True)
        if can_s.fc_node_id in can_s.esc_nodes:
            raise ConfigError(
                f"{p}: can.esc_nodes = {list(can_s.esc_nodes)} names the flight controller's "
                f"node id {can_s.fc_node_id} (can.fc_node_id): an ESC has a node of its own"
            )

    throttle = ThrottleSettings(**raw["throttle"])
    _check_per_motor(p, "throttle.output_channels", throttle.output_channels, n, distinct=True)
    if throttle.output_max <= throttle.output_min:
        raise ConfigError(
            f"{p}: throttle.output_max ({throttle.output_max:g}) must be above "
            f"throttle.output_min ({throttle.output_min:g})"
        )

    mavlink = MavlinkSettings(**raw["mavlink"])
    _check_mavsdk_url(p, mavlink.url)
    _check_mavlink_source(p, mavlink.url, mavlink.source)

    model = ModelSettings(
        **{k: _path(p, base, f"model.{k}", v, must_exist=True) for k, v in raw["model"].items()}
    )

    mqtt = _mqtt(p, base, raw["mqtt"], vehicle.name)

    rec = dict(raw["recorder"])
    directory = _path(p, base, "recorder.directory", rec.pop("directory", ""), must_exist=False)
    recorder = RecorderSettings(directory=directory or state / "recordings", **rec)
    if recorder.keep_mb < recorder.rotate_mb:
        raise ConfigError(
            f"{p}: recorder.keep_mb ({recorder.keep_mb:g} MB) must be at least "
            f"recorder.rotate_mb ({recorder.rotate_mb:g} MB)"
        )

    response = response_settings_from_mapping(doc.get("response", {}), str(p))
    safety = airframe_from_mapping(doc.get("safety", {}), str(p))
    return Settings(
        path=p,
        vehicle=vehicle,
        can=can_s,
        throttle=throttle,
        mavlink=mavlink,
        model=model,
        response=response,
        mqtt=mqtt,
        recorder=recorder,
        log=LogSettings(**raw["log"]),
        safety=safety,
        state_directory=state,
    )


# --- reading ----------------------------------------------------------------------------------


def read_toml(path: Path) -> dict[str, Any]:
    """The parsed document of a params file: the one place it is opened and parsed.

    Args:
        path: the file, named in the errors as given.

    Raises:
        ConfigError: the file cannot be read, is not UTF-8 (TOML is) or not TOML.
    """
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not valid TOML: not UTF-8 text (byte {exc.start}: {exc.reason})"
        ) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


def load_airframe_safety(path: str | os.PathLike[str]) -> AirframeSafety:
    """The ``[safety]`` table of a params file alone (``companion safety --params``): the other
    tables are other stages' and are not looked at, so a file written for another computer
    (its model or TLS files elsewhere) still gives its airframe.

    Raises:
        ConfigError: the file is missing or not TOML, has no ``[safety]`` table, or a value
            in it is refused (:func:`~companion.config.airframe.airframe_from_mapping`).
    """
    p = Path(path)
    table = read_toml(p).get("safety")
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: no [safety] table")
    return airframe_from_mapping(table, str(p))


# --- helpers -----------------------------------------------------------------------------------


def _table(p: Path, name: str, table: Mapping[str, Any]) -> dict[str, Any]:
    """A table's values checked one by one (not yet against each other)."""
    return check_table(table, name, TABLES[name].fields, str(p))


def _check_name(p: Path, where: str, value: str) -> None:
    if not NAME_PATTERN.fullmatch(value):
        raise ConfigError(f"{p}: {where} = {value!r} must be {NAME_RULE}")


def _check_per_motor(
    p: Path, where: str, values: tuple[Any, ...], n_motors: int, *, distinct: bool
) -> None:
    if len(values) != n_motors:
        raise ConfigError(
            f"{p}: {where} has {len(values)} entries, vehicle.n_motors is {n_motors}: one per motor"
        )
    if distinct and len(set(values)) != len(values):
        raise ConfigError(f"{p}: {where} = {list(values)} repeats an entry: each must be distinct")


def _check_bus(p: Path, spec: str) -> None:
    # Parsed, never opened: loading the params must not touch the bus.
    try:
        parse_bus_spec(spec)
    except CanBusError as exc:
        raise ConfigError(f"{p}: can.bus: {exc}") from exc


def _check_mavsdk_url(p: Path, url: str) -> None:
    scheme, sep, rest = url.partition("://")
    where = f"{p}: mavlink.url = {url!r}"
    if not sep or scheme not in MAVSDK_SCHEMES:
        raise ConfigError(
            f"{where}: the scheme must be one of {', '.join(s + '://' for s in MAVSDK_SCHEMES)}"
        )
    if scheme.startswith("serial"):
        device, colon, baud = rest.rpartition(":") if ":" in rest else (rest, "", "")
        if not device or (colon and not (baud.isdigit() and int(baud) > 0)):
            raise ConfigError(
                f"{where}: expected {scheme}://DEVICE[:BAUD], e.g. /dev/ttyAMA0:921600"
            )
        return
    try:
        host, port = split_host_port(rest)
    except ValueError:
        host, port = "", None
    if not host or port is None or "/" in host:
        raise ConfigError(f"{where}: expected {scheme}://HOST:PORT with PORT 1..65535")


def _check_mavlink_source(p: Path, url: str, source: str) -> None:
    """``mavlink.source``: a numeric IP:PORT, on a UDP URL only (the gate pins it there)."""
    if not source:
        return
    where = f"{p}: mavlink.source = {source!r}"
    scheme = url.partition("://")[0]
    if scheme not in ("udpin", "udpout"):
        raise ConfigError(f"{where}: only a udpin:// or udpout:// URL has a source to pin")
    try:
        host, port = split_host_port(source)
    except ValueError:
        host, port = "", None
    try:
        ipaddress.ip_address(host)
    except ValueError:
        port = None
    if port is None:
        raise ConfigError(f"{where}: expected a numeric IP:PORT, e.g. 127.0.0.1:14580")
    if scheme == "udpout" and split_host_port(url.partition("://")[2]) != (host, port):
        raise ConfigError(f"{where}: a udpout:// URL's own address is the source: leave it out")


def _mqtt(p: Path, base: Path, raw: Mapping[str, Any], vehicle_name: str) -> MqttSettings:
    values = dict(raw)
    for key in ("tls_ca", "tls_cert", "tls_key", "password_file"):
        if key in values:
            values[key] = _path(p, base, f"mqtt.{key}", values[key], must_exist=True)
    values["vehicle_id"] = values.get("vehicle_id", "") or vehicle_name
    m = MqttSettings(**values)
    _check_name(p, "mqtt.vehicle_id", m.vehicle_id)
    where = f"{p}: mqtt.url = {m.url!r}"
    parts = urlsplit(m.url)
    if parts.scheme not in ("mqtt", "mqtts"):
        raise ConfigError(f"{where}: the scheme must be mqtt:// or mqtts://")
    if "@" in parts.netloc:
        raise ConfigError(
            f"{where}: no credentials in the URL; use mqtt.username and mqtt.password_file"
        )
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ConfigError(f"{where}: expected {parts.scheme}://HOST[:PORT] and nothing after it")
    try:
        host, _ = split_host_port(parts.netloc)
    except ValueError:
        raise ConfigError(f"{where}: the port must be 1..65535") from None
    if not host:
        raise ConfigError(f"{where}: no host")
    if not m.use_tls:
        given = [k for k in ("tls_ca", "tls_cert", "tls_key") if getattr(m, k) is not None]
        if given:
            raise ConfigError(
                f"{p}: mqtt.{given[0]} is set but mqtt.url is mqtt:// (plain TCP): use "
                "mqtts:// for TLS"
            )
    if (m.tls_cert is None) != (m.tls_key is None):
        raise ConfigError(f"{p}: mqtt.tls_cert and mqtt.tls_key go together: set both or neither")
    if m.password_file is not None and not m.username:
        raise ConfigError(
            f"{p}: mqtt.password_file needs mqtt.username (MQTT has no "
            "password without a user name)"
        )
    if m.password_file is not None:
        _check_password_file(p, m.password_file)
    return m


def _check_password_file(p: Path, path: Path) -> None:
    """The password file as the publisher will read it (UTF-8, a first line that is not
    empty): a bad one is a params error at start (exit 78), not a restart loop (issue 27,
    finding 7). The password itself is not kept here."""
    where = f"{p}: mqtt.password_file = {str(path)!r}"
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"{where}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{where}: not UTF-8 text (byte {exc.start}: {exc.reason})") from exc
    lines = text.splitlines()
    if not (lines and lines[0].strip()):
        raise ConfigError(f"{where}: the first line (the password) is empty")


def _path(p: Path, base: Path, where: str, value: str, *, must_exist: bool) -> Path | None:
    """A path of the file: ``""`` = None, relative = relative to ``base`` (the file's
    directory), normalized but symlinks kept (what the operator wrote)."""
    if value == "":
        return None
    path = Path(os.path.normpath(base / Path(value).expanduser()))
    if must_exist:
        if not path.is_file():
            what = "does not exist" if not path.exists() else "is not a file"
            raise ConfigError(f"{p}: {where} = {value!r}: {path} {what}")
        if not os.access(path, os.R_OK):
            raise ConfigError(f"{p}: {where} = {value!r}: {path} is not readable by this user")
    return path
