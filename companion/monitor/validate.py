"""Checking what arrives from the broker against the payload schemas (docs/schemas/).

The schemas ship inside this package (``companion/monitor/schemas/``, byte-identical copies of
docs/schemas/: tests/test_monitor_state.py fails when they drift) so an installed monitor needs
no checkout. Anything that fails is a :class:`Rejection` with a short reason that the state
model counts and shows; nothing here raises for bad input.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any, Final

import fastjsonschema

from companion.errors import CompanionError

KINDS: Final = ("online", "status", "motor", "event", "action", "judgement")
EVENT_KINDS: Final = ("event", "action", "judgement")
"""Payload kinds carried on ``companion/<vehicle>/event``."""
MAX_PAYLOAD_BYTES: Final = 256 * 1024
"""Bigger payloads are rejected unread (a status is about 2 kB)."""
TOPIC: Final = re.compile(r"companion/([A-Za-z0-9_.-]{1,64})/(online|status|event|motor/(\d{1,2}))")


class MonitorError(CompanionError, ValueError):
    """Monitor settings that cannot be used (address, password file, broker settings)."""


@dataclass(frozen=True, slots=True)
class Rejection:
    """Why a message was not taken: ``reason`` is a short key for counting
    (``topic``, ``json``, ``schema``, ``mismatch``, ``size``), ``detail`` a line for a person."""

    reason: str
    detail: str


@dataclass(frozen=True, slots=True)
class Message:
    """A message that passed: its vehicle, its kind (one of :data:`KINDS`), the motor index of
    a ``motor/<i>`` topic (-1 otherwise) and the decoded payload."""

    vehicle: str
    kind: str
    motor: int
    payload: Any  # JSON: a bool for online, a dict otherwise


def schema_text(kind: str) -> str:
    """The JSON Schema of one payload kind, as shipped in the package."""
    path = resources.files("companion.monitor").joinpath(f"schemas/{kind}.schema.json")
    return path.read_text(encoding="utf-8")


@cache
def validator(kind: str) -> Callable[[Any], Any]:
    """The compiled validator of one payload kind. fastjsonschema turns the schema into Python
    code: about 50 us a motor payload here against about 550 us for jsonschema's interpreter,
    which matters at 20 vehicles x 42 messages/s (tests/test_monitor_state.py holds the two to
    the same verdicts)."""
    return fastjsonschema.compile(json.loads(schema_text(kind)))


def _first_error(kind: str, payload: Any) -> str | None:
    try:
        validator(kind)(payload)
    except fastjsonschema.JsonSchemaValueException as exc:
        return f"{kind} schema: {exc.message[:160]}"
    return None


def _no_constant(name: str) -> Any:
    """NaN and Infinity are not JSON (the builders send null): Python's parser would take them."""
    raise ValueError(f"{name} is not JSON")


def check(topic: str, body: bytes) -> Message | Rejection:  # noqa: PLR0911 (one per reason)
    """Parse and validate one MQTT message of the companion's topics.

    The payload's ``vehicle`` must match the topic's, and a ``motor/<i>`` payload's ``motor``
    its ``<i>``: a payload on the wrong topic would show one aircraft's fault on another.
    """
    m = TOPIC.fullmatch(topic)
    if m is None:
        return Rejection("topic", f"{topic}: not a companion topic")
    vehicle, leaf, motor_text = m.group(1), m.group(2), m.group(3)
    if len(body) > MAX_PAYLOAD_BYTES:
        return Rejection("size", f"{topic}: {len(body)} bytes (limit {MAX_PAYLOAD_BYTES})")
    try:
        payload = json.loads(body, parse_constant=_no_constant)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        return Rejection("json", f"{topic}: not JSON ({exc})")
    if leaf == "online":
        error = _first_error("online", payload)
        if error is not None:
            return Rejection("schema", f"{topic}: {error}")
        return Message(vehicle, "online", -1, payload)
    kind = leaf if motor_text is None else "motor"
    if not isinstance(payload, dict):
        return Rejection("schema", f"{topic}: not a JSON object")
    tag = payload.get("schema")
    allowed = EVENT_KINDS if kind == "event" else (kind,)
    found = None
    if isinstance(tag, str) and tag.startswith("companion.") and "/" in tag:
        found = tag[len("companion.") :].split("/", 1)[0]
    if found not in allowed:
        return Rejection("schema", f"{topic}: schema {tag!r} does not belong on this topic")
    assert found is not None
    error = _first_error(found, payload)
    if error is not None:
        return Rejection("schema", f"{topic}: {error}")
    if payload["vehicle"] != vehicle:
        return Rejection("mismatch", f"{topic}: payload of vehicle {payload['vehicle']!r}")
    index = -1
    if motor_text is not None:
        index = int(motor_text)
        if payload["motor"] != index:
            return Rejection("mismatch", f"{topic}: payload of motor {payload['motor']}")
    return Message(vehicle, found, index, payload)
