"""The response stage's settings: the ``[response]`` table of ``params/<vehicle>.toml``.

Low floor (standard library, :mod:`companion.config.spec` and :mod:`companion.kinds` only)
so that the params loader (:mod:`companion.config.params`), the response stage
(:mod:`companion.respond.stage`), the mock vehicle and replay all read the same definition.
Every field's meaning, unit and range is in :data:`RESPONSE_FIELDS` (a
:class:`~companion.config.spec.Spec` each), its default in :class:`ResponseSettings`: the
loader's errors, ``companion run --help-params`` and the shipped params file quote them;
docs/response.md explains what each one does to a decision.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

from companion.config.spec import Spec, bind, check_fields, check_table
from companion.kinds import FALLBACKS, POLICIES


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
    silent_fall_margin_m_s: float = 2.0
    silent_fall_confirm_s: float = 0.3
    common_cause_hold_s: float = 1.0
    parachute_margin_m: float = 2.0
    dry_run: bool = False

    def __post_init__(self) -> None:
        check_fields(self, "response", RESPONSE_FIELDS)


RESPONSE_FIELDS: Final[Mapping[str, Spec]] = bind(
    ResponseSettings,
    {
        "policy": Spec("choice", "what a confirmed motor fault does", choices=POLICIES),
        "min_height_m": Spec(
            "float",
            "no action below this height above home (interlock)",
            unit="m",
            low=0.0,
            high=500.0,
        ),
        "spool_up_grace_s": Spec(
            "float",
            "no action for this long after arming (motors spool up)",
            unit="s",
            low=0.0,
            high=60.0,
        ),
        "stale_state_s": Spec(
            "float",
            "vehicle state older than this cannot pass the interlocks",
            unit="s",
            low=0.05,
            high=10.0,
        ),
        "ack_timeout_s": Spec(
            "float", "per attempt, for the COMMAND_ACK", unit="s", low=0.05, high=10.0
        ),
        "max_attempts": Spec("int", "attempts of one action before fallback", low=1, high=20),
        "fallback": Spec(
            "choice", "sent when the action is denied or never acknowledged", choices=FALLBACKS
        ),
        "common_cause_fall_speed_m_s": Spec(
            "float",
            "a common cause or a silent ESC acts only while descending faster than this",
            unit="m/s",
            low=0.5,
            high=50.0,
        ),
        "fall_window_s": Spec(
            "float",
            "a common cause or a silent ESC is judged for this long: the fall must start in it",
            unit="s",
            low=0.1,
            high=30.0,
        ),
        "silent_motor_fall": Spec(
            "bool",
            "one ESC silent while the others report and the vehicle falls beyond its command "
            "acts (a stopped motor); false: never",
        ),
        "silent_fall_margin_m_s": Spec(
            "float",
            "a silent ESC acts only while descending this much faster than commanded",
            unit="m/s",
            low=0.5,
            high=20.0,
        ),
        "silent_fall_confirm_s": Spec(
            "float",
            "a silent ESC acts only on a fall the flight controller reports for this long",
            unit="s",
            low=0.1,
            high=5.0,
        ),
        "common_cause_hold_s": Spec(
            "float",
            "a motor fault while most other motors warn waits this long for a common cause",
            unit="s",
            low=0.0,
            high=2.0,
        ),
        "parachute_margin_m": Spec(
            "float",
            "graded: parachute only this far above its minimum height",
            unit="m",
            low=0.0,
            high=100.0,
        ),
        "dry_run": Spec("bool", "decide and report, never send a command"),
    },
)
"""Every ``[response]`` field's meaning, unit and range (docs/response.md's table is held to it
by tests/test_config.py)."""


def response_settings_from_mapping(table: Mapping[str, Any], where: str) -> ResponseSettings:
    """A :class:`ResponseSettings` from a ``[response]`` table; unset keys keep the defaults.

    Args:
        where: who gives the table (the params file, ``--what-if``): the errors start with it.

    Raises:
        ConfigError: an unknown key, a wrong type or a value out of range, as
            ``where: response.key ...`` with what is allowed.
    """
    return ResponseSettings(**check_table(table, "response", RESPONSE_FIELDS, where))
