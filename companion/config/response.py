"""The response stage's settings: the ``[response]`` table of ``params/<vehicle>.toml``.

Low floor (standard library and :mod:`companion.errors` only) so that the params loader
(:mod:`companion.config.params`), the response stage (:mod:`companion.respond.stage`), the mock
vehicle and
replay all read the same definition. Every field's unit, range and default is in
:data:`RESPONSE_FIELDS`: the loader's errors, ``companion run --help-params`` and the shipped
params file quote it; docs/response.md explains what each one does to a decision.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Final

from companion.errors import ConfigError

POLICIES: Final = ("advisory", "land", "terminate", "parachute", "graded")
"""``advisory`` (the default) reports only; the others command the flight controller."""
FALLBACKS: Final = ("none", "land", "terminate")
"""What to send when the vehicle denies the action, or never acknowledges it."""


@dataclass(frozen=True, slots=True)
class ResponseFieldSpec:
    """One setting: unit, allowed range or choices, and what it means."""

    unit: str
    low: float = -math.inf
    high: float = math.inf
    choices: tuple[str, ...] = ()
    doc: str = ""


RESPONSE_FIELDS: Final[Mapping[str, ResponseFieldSpec]] = {
    "policy": ResponseFieldSpec("", choices=POLICIES, doc="what a confirmed motor fault does"),
    "min_height_m": ResponseFieldSpec(
        "m", 0.0, 500.0, doc="no action below this height above home (interlock)"
    ),
    "spool_up_grace_s": ResponseFieldSpec(
        "s", 0.0, 60.0, doc="no action for this long after arming (motors spool up)"
    ),
    "stale_state_s": ResponseFieldSpec(
        "s", 0.05, 10.0, doc="vehicle state older than this cannot pass the interlocks"
    ),
    "ack_timeout_s": ResponseFieldSpec("s", 0.05, 10.0, doc="per attempt, for the COMMAND_ACK"),
    "max_attempts": ResponseFieldSpec("1", 1, 20, doc="attempts of one action before fallback"),
    "fallback": ResponseFieldSpec(
        "", choices=FALLBACKS, doc="sent when the action is denied or never acknowledged"
    ),
    "common_cause_fall_speed_m_s": ResponseFieldSpec(
        "m/s",
        0.5,
        50.0,
        doc="a common cause or a silent ESC acts only while descending faster than this",
    ),
    "fall_window_s": ResponseFieldSpec(
        "s",
        0.1,
        30.0,
        doc="a common cause or a silent ESC is judged for this long: the fall must start in it",
    ),
    "silent_motor_fall": ResponseFieldSpec(
        "bool", doc="one ESC silent while the vehicle falls acts (a stopped motor); false: never"
    ),
    "common_cause_hold_s": ResponseFieldSpec(
        "s",
        0.0,
        2.0,
        doc="a motor fault while most other motors warn waits this long for a common cause",
    ),
    "parachute_margin_m": ResponseFieldSpec(
        "m", 0.0, 100.0, doc="graded: parachute only this far above its minimum height"
    ),
    "dry_run": ResponseFieldSpec("bool", doc="decide and report, never send a command"),
}


@dataclass(frozen=True, slots=True)
class ResponseSettings:
    """The response stage's policy and interlocks (docs/response.md explains each).

    Raises:
        ConfigError: a value of the wrong type or outside its range (:data:`RESPONSE_FIELDS`).
    """

    policy: str = "advisory"
    min_height_m: float = 2.0
    spool_up_grace_s: float = 5.0
    stale_state_s: float = 1.0
    ack_timeout_s: float = 0.5
    max_attempts: int = 5
    fallback: str = "none"
    common_cause_fall_speed_m_s: float = 3.0
    fall_window_s: float = 2.0
    silent_motor_fall: bool = True
    common_cause_hold_s: float = 1.0
    parachute_margin_m: float = 2.0
    dry_run: bool = False

    def __post_init__(self) -> None:
        for f in fields(self):
            problem = _check(f.name, getattr(self, f.name), f.default)
            if problem:
                raise ConfigError(f"response settings: {problem}")


def _check(key: str, value: Any, default: Any) -> str:
    """What is wrong with ``value`` for ``key`` ("" if nothing)."""
    spec = RESPONSE_FIELDS[key]
    if spec.choices:
        if not isinstance(value, str) or value not in spec.choices:
            return f"{key} must be one of {', '.join(spec.choices)}, got {value!r}"
        return ""
    if isinstance(default, bool):
        return "" if isinstance(value, bool) else f"{key} must be true or false, got {value!r}"
    unit = "" if spec.unit in ("", "1") else f" {spec.unit}"
    rng = f"{spec.low:g}..{spec.high:g}{unit}"
    integral = isinstance(default, int)
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or (integral and not isinstance(value, int))
    ):
        kind = "an integer" if integral else "a number"
        return f"{key} must be {kind} in {rng}, got {value!r}"
    if not (math.isfinite(value) and spec.low <= value <= spec.high):
        return f"{key} = {value!r} is outside {rng}"
    return ""


def response_settings_from_mapping(table: Mapping[str, Any], where: str) -> ResponseSettings:
    """A :class:`ResponseSettings` from a ``[response]`` table; unset keys keep the defaults.

    Raises:
        ConfigError: an unknown key, a wrong type or a value out of range; the message names
            ``where``, the key and what is allowed.
    """
    known = {f.name: f for f in fields(ResponseSettings)}
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key not in known:
            raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(sorted(known))})")
        default = known[key].default
        problem = _check(key, value, default)
        if problem:
            raise ConfigError(f"{where}: {problem}")
        if isinstance(default, bool | str):
            values[key] = value
        else:
            values[key] = int(value) if isinstance(default, int) else float(value)
    return ResponseSettings(**values)
