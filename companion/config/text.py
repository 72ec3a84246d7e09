"""The params file as text: ``--help-params``, the shipped file, and ``--check``'s printout.

All three are rendered from the one list of :class:`~companion.config.spec.Spec` tables,
:data:`companion.config.fields.ALL_TABLES` (ours, ``[response]``, ``[safety]``), which the loader
also checks against, so what is documented is what is checked.
"""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path
from typing import Any, Final

from companion.config.fields import ALL_TABLES, Settings, Table
from companion.config.spec import Spec, range_text

WIDTH: Final = 99
HEADER: Final = """\
# Parameters of `companion run` for the Holybro X500 v1, the thesis' aircraft: 2216 KV880
# motors, Zubax Myxa ESCs on DroneCAN, PX4 on the flight controller, a Raspberry Pi beside it.
#
# Every key is optional: one left out keeps the default given in its comment. Unknown tables
# and keys, wrong types and values outside their range are refused at start, naming this file,
# table.key and what is allowed. Relative paths resolve against this file's directory; a path
# of "" is unset. `companion run --help-params` lists the same fields; `companion run --check
# FILE` checks a file and prints what it amounts to. There is no [detector] table: the
# detector's settings come from the calibration file only.
#
# Generated from companion/config/fields.py (companion.config.params.params_template()): edit the
# field there, not here, and regenerate.
"""


def table_docs() -> list[Table]:
    """Every table in file order (:data:`~companion.config.fields.ALL_TABLES`)."""
    return list(ALL_TABLES.values())


def toml_value(value: Any) -> str:  # noqa: PLR0911 (one return per TOML type)
    """``value`` as TOML (bool, int, float, str, Path, None = "", tuple = array)."""
    if value is None:
        return '""'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):  # never after load_settings; TOML spells them so anyway
            return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
        return repr(value)
    if isinstance(value, tuple | list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    # A JSON string is a TOML basic string, save DEL, which TOML wants escaped.
    return json.dumps(str(value), ensure_ascii=False).replace("\x7f", "\\u007f")


def allowed_text(spec: Spec) -> str:  # noqa: PLR0911 (one return per kind)
    """What may be written, as a sentence fragment: ``Range 1..2 Hz``, ``One of a, b``."""
    match spec.kind:
        case "bool":
            return "Either true or false"
        case "int" | "float":
            return f"Range {range_text(spec)}"
        case "ints":
            return f"A list of integers, each {range_text(spec)}"
        case "floats":
            return f"A list of numbers, each {range_text(spec)}"
        case "choice":
            return "One of " + ", ".join(spec.choices)
        case "choices":
            return "A list, each one of " + ", ".join(spec.choices)
        case "path":
            return "A path"
        case _:
            return "A string"


def _default_text(spec: Spec) -> str:
    return spec.default_doc or toml_value(spec.default)


def _para(text: str) -> str:
    text = text.strip()
    return text[0].upper() + text[1:] + ("" if text.endswith(".") else ".")


def params_template() -> str:
    """The shipped ``params/x500_v1.toml``: every table and key at its default, each with its
    meaning, allowed values, default and why (tests check the shipped file is exactly this)."""
    out = [HEADER]
    for t in table_docs():
        out.append(f"\n[{t.name}]\n")
        out.extend(_comment(t.doc))
        for key, spec in t.fields.items():
            why = f": {spec.why}" if spec.why else ""
            text = f"{_para(spec.doc)} {allowed_text(spec)}. Default {_default_text(spec)}{why}."
            out.append("\n")
            out.extend(_comment(text))
            shown = '""' if spec.kind == "path" else toml_value(spec.default)
            out.append(f"{key} = {shown}\n")
    return "".join(out)


def _wrap(text: str, width: int, indent: str = "") -> list[str]:
    """Wrapped lines, never breaking between "Range" and its numbers (the shipped file's
    ranges are looked for verbatim)."""
    lines = textwrap.wrap(
        text.replace("Range ", "Range\x1f"),
        width,
        initial_indent=indent,
        subsequent_indent=indent,
        break_on_hyphens=False,
    )
    return [line.replace("\x1f", " ") for line in lines]


def _comment(text: str) -> list[str]:
    return [f"# {line}\n" for line in _wrap(text, WIDTH - 2)]


def _unset_meaning(spec: Spec) -> str:
    """What ``""`` means for a path: the parenthesis of its default_doc, else unset."""
    _, paren, rest = spec.default_doc.partition("(")
    return rest.rstrip(")") if paren else "unset"


def params_help() -> str:
    """The text of ``companion run --help-params``: every table and key with its default,
    allowed values and meaning."""
    out = [
        "companion run --params FILE: the tables and keys of a params file (TOML).",
        "Every key is optional (a missing one keeps the default shown); unknown tables and",
        "keys, wrong types and out-of-range values are refused. Relative paths resolve against",
        "the file's directory; \"\" leaves a path unset. No [detector] table: the detector's",
        "settings come from the calibration. The shipped example: params/x500_v1.toml.",
    ]
    indent = " " * 6
    for t in table_docs():
        out.append("")
        out.append(f"[{t.name}]")
        out.extend(_wrap(t.doc, WIDTH, "  "))
        for key, spec in t.fields.items():
            out.append(f"  {key} = {_default_text(spec)}")
            why = f" Default: {spec.why}." if spec.why else ""
            text = f"{allowed_text(spec)}. {_para(spec.doc)}{why}"
            out.extend(_wrap(text, WIDTH, indent))
    return "\n".join(out) + "\n"


def effective_text(settings: Settings) -> str:
    """The effective configuration as TOML (what ``companion run --check FILE`` prints): every
    table and key with the value in force, computed defaults resolved and paths absolute.
    Loading it again gives the same settings (save :attr:`Settings.path`)."""
    out = [
        f"# The effective configuration of {settings.path}\n",
        f"# state directory (from the environment): {settings.state_directory}\n",
    ]
    for t in table_docs():
        section = getattr(settings, t.name)
        out.append(f"\n[{t.name}]\n")
        for key, spec in t.fields.items():
            value = getattr(section, key)
            note = ""
            if spec.kind == "path" and value is None:
                note = f"  # {_unset_meaning(spec)}"
            elif spec.unit:
                note = f"  # {spec.unit}"
            shown = toml_value(str(value) if isinstance(value, Path) else value)
            out.append(f"{key} = {shown}{note}\n")
    return "".join(out)
