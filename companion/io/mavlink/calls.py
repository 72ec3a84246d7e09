"""One MAVSDK instance's parts (:class:`MavsdkSession`) and the blocking MAVSDK calls behind
:meth:`companion.io.mavlink.link.VehicleLink.command`, each turned into ``(result, detail)``.

Land and terminate go through the Action plugin; the parachute release is a COMMAND_LONG of
MAV_CMD_DO_PARACHUTE to the parachute's component through MavlinkDirect (the Action plugin has
no parachute command). Each runs on one of the link's command threads and never raises for
what the vehicle or MAVSDK answered; the link bounds how long it waits (:mod:`.link`), and the
pure mapping of the answers is :mod:`.commands`'.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mavsdk.logging import LogLevel, log_subscribe
from mavsdk.plugins.action import ActionError
from mavsdk.plugins.mavlink_direct import MavlinkDirectError, MavlinkMessage

from companion.io.mavlink.commands import action_result, mav_result
from companion.kinds import MAV_CMD_DO_PARACHUTE, PARACHUTE_ACTION_RELEASE


def action_call(method: Callable[[], Any]) -> tuple[str, str]:
    """Call an Action plugin command (``land``, ``terminate``): its ActionResult as a result."""
    try:
        method()
    except ActionError as exc:
        name = exc.result.name
        return action_result(name), f"MAVSDK ActionResult {name}"
    return "accepted", "MAVSDK ActionResult SUCCESS"


def send_parachute(direct: Any, system_id: int, chute_id: int) -> tuple[str, str]:
    """MAV_CMD_DO_PARACHUTE (param1 = release) to component ``chute_id`` of ``system_id``
    through the MavlinkDirect plugin ``direct``, and the COMMAND_ACK's result."""
    fields = {
        "target_system": system_id,
        "target_component": chute_id,
        "command": MAV_CMD_DO_PARACHUTE,
        "confirmation": 0,
        "param1": PARACHUTE_ACTION_RELEASE,
        **{f"param{i}": 0 for i in range(2, 8)},
    }
    message = MavlinkMessage("COMMAND_LONG", 0, 0, system_id, chute_id, json.dumps(fields))
    try:
        ack = direct.send_command(message)
    except MavlinkDirectError as exc:
        name = exc.result.name
        if name == "TIMEOUT":
            return "timeout", "MAVSDK: no COMMAND_ACK from the parachute"
        if name in ("NO_SYSTEM", "CONNECTION_ERROR"):
            return "not_connected", f"MAVSDK: {name}"
        return "failed", f"MAVSDK: {name}"
    try:
        code = int(json.loads(ack.fields_json)["result"])
    except (ValueError, KeyError, TypeError):
        return "failed", f"unreadable COMMAND_ACK: {ack.fields_json!r}"
    result, detail = mav_result(code)
    return result, f"{detail} from component {ack.component_id}"


def returning_ok(call: Callable[[], Any]) -> Callable[[], tuple[str, str]]:
    """``call`` as a call that returns ``("ok", "")`` (what the link's bounded runner takes)."""

    def run() -> tuple[str, str]:
        call()
        return "ok", ""

    return run


_mavsdk_log_routed = False


def route_mavsdk_logs(logger: logging.Logger) -> None:
    """Send the native library's log lines to ``logger`` instead of stdout (process-wide).

    MAVSDK logs from its own threads; Python's logging is thread-safe. Debug and info lines go
    out at DEBUG (MAVSDK says "new system", "component added" per connect), warnings and errors
    as such.
    """
    global _mavsdk_log_routed  # noqa: PLW0603 - the native log hook is one per process
    if _mavsdk_log_routed:
        return
    levels = {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.DEBUG,
        LogLevel.WARN: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }

    def on_log(level: Any, message: str, file: str | None, line: int) -> bool:
        logger.log(levels.get(level, logging.INFO), "mavsdk: %s (%s:%d)", message, file, line)
        return True  # handled: MAVSDK prints nothing itself

    log_subscribe(on_log)
    _mavsdk_log_routed = True


@dataclass(slots=True)
class MavsdkSession:
    """One MAVSDK instance and what hangs off it; destroyed as a whole."""

    mavsdk: Any = None
    system: Any = None
    telemetry: Any = None
    action: Any = None
    param: Any = None
    direct: Any = None
    connection_sub: Any = None
    target_sub: Any = None
    lost: asyncio.Event = field(default_factory=asyncio.Event)


def forget_when_done(inflight: set[asyncio.Future[Any]]) -> Callable[[asyncio.Future[Any]], None]:
    """A done-callback that drops a finished call from ``inflight`` and retrieves its
    exception (a late failure after a timeout is not "never seen")."""

    def done(future: asyncio.Future[Any]) -> None:
        inflight.discard(future)
        if not future.cancelled():
            future.exception()  # retrieved: a late failure after a timeout is not "never seen"

    return done
