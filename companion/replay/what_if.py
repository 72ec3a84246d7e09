"""``--what-if``: the response stage a replay asks "what would you have done".

``--what-if policy=land,min_height_m=5,params=FILE,calibration=FILE``: every key but ``params``
and ``calibration`` is a ``[response]`` setting (companion/config/response.py, checked
as the params loader checks it); ``params`` is a params file whose ``[safety]`` table describes
the airframe (default: the X500's); ``calibration`` replays with that calibration instead of the
model's own (an adapted one, say). Replay never sends anything: an action in the report is
what the stage would have commanded, at that time of the log.
"""

from __future__ import annotations

from collections.abc import Mapping

from companion.config.airframe import AirframeSafety
from companion.config.response import response_settings_from_mapping
from companion.core.assemble import build_stage as assemble_stage
from companion.detect.stream import Pipeline
from companion.errors import ConfigError
from companion.respond.stage import ResponseStage

EXTRA_KEYS = ("params", "calibration")


def parse_what_if(text: str) -> tuple[tuple[str, str], ...]:
    """``key=value,key=value`` as pairs (an empty text: the defaults, advisory).

    Raises:
        ConfigError: a part without ``=``, an empty key, a key given twice.
    """
    pairs: list[tuple[str, str]] = []
    for part in filter(None, (x.strip() for x in text.split(","))):
        key, eq, value = part.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--what-if: {part!r} is not key=value")
        if any(k == key.strip() for k, _ in pairs):
            raise ConfigError(f"--what-if: {key.strip()!r} given twice")
        pairs.append((key.strip(), value.strip()))
    return tuple(pairs)


def _value(text: str) -> str | float | int | bool:
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def build_stage(settings: Mapping[str, str], pipeline: Pipeline) -> ResponseStage:
    """The response stage of the ``--what-if`` settings for ``pipeline``'s motors, built as
    every session's is (:func:`companion.core.assemble.build_stage`; no latch: a replayed
    log never inherits this machine's).

    Raises:
        ConfigError: an unknown setting or a value out of range (named), a params file that
            cannot be read.
    """
    table = {k: _value(v) for k, v in settings.items() if k not in EXTRA_KEYS}
    response = response_settings_from_mapping(table, "--what-if")
    airframe = AirframeSafety()
    if "params" in settings:
        from companion.config.params import load_settings  # noqa: PLC0415

        airframe = load_settings(settings["params"]).safety
    return assemble_stage(response, airframe, pipeline.n_motors)
