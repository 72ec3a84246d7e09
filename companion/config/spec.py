"""One :class:`Spec` type for every parameter, and the one checker of values against it.

Every table of ``params/<vehicle>.toml`` (:mod:`companion.config.fields` for ours,
:mod:`companion.config.response` for ``[response]``, :mod:`companion.config.airframe` for
``[safety]``) and the detector's configuration (:data:`companion.detect.config.DETECTOR_FIELDS`)
describe their fields with it: kind, unit, range or choices, meaning, why the default is what it
is, and (bound from the dataclass by :func:`bind`) the key and the default. The loader's errors,
``companion run --help-params``, the shipped params file and ``--check``'s printout
(:mod:`companion.config.text`) are all rendered from these, so no table can be documented one
way and checked another, and every table's errors read the same way: who gave the value (the
file, an option), ``table.key`` and what is allowed.

Low floor: the standard library and :mod:`companion.errors` only (the falling-object model,
:mod:`companion.respond.safety`, imports the ``[safety]`` table, and must stay light).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from companion.errors import ConfigError

Kind = Literal[
    "bool", "int", "float", "str", "choice", "path", "ints", "choices", "floats", "object"
]
"""``path``: a file or directory, relative to the params file's directory, ``""`` = not set.
``ints``/``choices``: a list with one element per motor; ``floats``: a list of numbers (each
within the range). ``object``: a value of its own type that checks itself (the detector's
channels, its load and thermal models), described here but not checked."""

NUMBER_KINDS = ("int", "float", "ints", "floats")
"""The kinds whose range (:attr:`Spec.low`, :attr:`Spec.high`) applies."""


@dataclass(frozen=True, slots=True)
class Spec:
    """One parameter: how it is written and checked, what it means and why its default is.

    Attributes:
        kind: how the value is written and checked (:data:`Kind`).
        doc: what the field means (one sentence or two, no trailing period needed).
        unit: SI unit, "" for none (a ratio, a count, a flag).
        low, high: the range of a number, or of each element of an ``ints``/``floats`` list;
            inclusive unless ``low_open``/``high_open``; infinite = unbounded on that side.
        choices: the allowed strings of a ``choice`` or of each element of ``choices``.
        why: why the default is what it is, with its source where it has one (the params
            file's comment; the thesis' equation for the airframe).
        default_doc: the default as the docs say it, when it is not a constant (computed at
            load, or a path's meaning when unset).
        low_open, high_open: the bound itself is refused (``> 0`` rather than ``>= 0``).
        name: the key (bound by :func:`bind`).
        default: the dataclass' default (bound by :func:`bind`).
    """

    kind: Kind
    doc: str
    unit: str = ""
    low: float = -math.inf
    high: float = math.inf
    choices: tuple[str, ...] = ()
    why: str = ""
    default_doc: str = ""
    low_open: bool = False
    high_open: bool = False
    name: str = ""
    default: Any = None

    def admits(self, number: float) -> bool:
        """``number`` is within the range (a comparison only: NaN never is; the infinite
        bound of an unbounded side is)."""
        above = number > self.low if self.low_open else number >= self.low
        below = number < self.high if self.high_open else number <= self.high
        return above and below


def bind(cls: type[Any], specs: Mapping[str, Spec]) -> Mapping[str, Spec]:
    """``specs`` with each one's :attr:`~Spec.name` and :attr:`~Spec.default` taken from the
    dataclass ``cls``, in its field order: the default is written once, in the dataclass.

    Raises:
        TypeError: ``specs`` and the dataclass' fields differ (a programming error, found at
            import).
    """
    names = [f.name for f in dataclasses.fields(cls)]
    if set(names) != set(specs):
        raise TypeError(
            f"the specs of {cls.__name__} differ from its fields: {sorted(set(names) ^ set(specs))}"
        )
    out: dict[str, Spec] = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        out[f.name] = dataclasses.replace(specs[f.name], name=f.name, default=default)
    return out


def range_text(spec: Spec) -> str:
    """The allowed values as the errors and the docs say them: ``1..2 Hz``, ``> 0 s``,
    ``[0, 1)``, ``one of a, b``."""
    unit = f" {spec.unit}" if spec.unit else ""
    if spec.kind == "bool":
        return "true or false"
    if spec.kind in ("choice", "choices"):
        return "one of " + ", ".join(spec.choices)
    if spec.kind in NUMBER_KINDS:
        return _interval(spec) + unit
    if spec.kind == "path":
        return "a path (relative to this file's directory)"
    if spec.kind == "object":
        return "checked by its own type"
    return "a string"


def _interval(spec: Spec) -> str:
    low, high = spec.low, spec.high
    if math.isinf(low) and math.isinf(high):
        return "any number"
    if math.isinf(high):
        return f"{'>' if spec.low_open else '>='} {low:g}"
    if math.isinf(low):
        return f"{'<' if spec.high_open else '<='} {high:g}"
    if spec.low_open or spec.high_open:
        return f"{'(' if spec.low_open else '['}{low:g}, {high:g}{')' if spec.high_open else ']'}"
    return f"{low:g}..{high:g}"


def check_value(spec: Spec, value: Any, where: str) -> Any:  # noqa: PLR0911 (one per kind)
    """``value`` as written (TOML, an option), type- and range-checked; ints become floats
    for floats, lists become tuples. Paths and strings are returned as given (the loader
    resolves and checks their meaning).

    Args:
        where: who gave the value and which it is, ``FILE: table.key``: the errors start
            with it.

    Raises:
        ConfigError: ``where`` is named with the allowed values.
    """
    rng = range_text(spec)
    if spec.kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if spec.kind in ("str", "path"):
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        if "\x00" in value:
            raise ConfigError(f"{where} must not contain a NUL character")
        return value
    if spec.kind == "choice":
        if not isinstance(value, str) or value not in spec.choices:
            raise ConfigError(f"{where} must be {rng}, got {value!r}")
        return value
    if spec.kind in ("int", "float"):
        return _number(spec, value, where, spec.kind == "int", rng)
    if spec.kind == "object":
        return value
    # an empty list only where the default is one (it then means "none given": can.esc_nodes)
    if not isinstance(value, list | tuple) or (not value and spec.default != ()):
        what = {"ints": "integers", "floats": "numbers"}.get(spec.kind, "strings")
        per_motor = "" if spec.kind == "floats" else ", one per motor"
        raise ConfigError(f"{where} must be a list of {what} ({rng}){per_motor}, got {value!r}")
    if spec.kind in ("ints", "floats"):
        integral = spec.kind == "ints"
        return tuple(_number(spec, v, f"{where}[{i}]", integral, rng) for i, v in enumerate(value))
    for i, v in enumerate(value):
        if not isinstance(v, str) or v not in spec.choices:
            raise ConfigError(f"{where}[{i}] must be {rng}, got {v!r}")
    return tuple(value)


def _number(spec: Spec, value: Any, where: str, integral: bool, rng: str) -> int | float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or (integral and not isinstance(value, int))
    ):
        kind = "an integer" if integral else "a number"
        raise ConfigError(f"{where} must be {kind} in {rng}, got {value!r}")
    if not (math.isfinite(value) and spec.admits(value)):
        raise ConfigError(f"{where} = {value!r} is outside {rng}")
    return int(value) if integral else float(value)


def check_table(
    table: Mapping[str, Any], name: str, specs: Mapping[str, Spec], where: str
) -> dict[str, Any]:
    """A table's values (:func:`check_value`), one by one, not yet against each other.

    Args:
        table: the keys given (any subset of ``specs``).
        name: the table's name, as in ``[name]``.
        where: who gave it: the file, an option.

    Raises:
        ConfigError: an unknown key (the known ones are listed) or a refused value, as
            ``where: unknown key name.key`` or ``where: name.key ...``.
    """
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key not in specs:
            raise ConfigError(f"{where}: unknown key {name}.{key} (known: {', '.join(specs)})")
        out[key] = check_value(specs[key], value, f"{where}: {name}.{key}")
    return out


def check_fields(obj: Any, name: str, specs: Mapping[str, Spec]) -> None:
    """Every field of a settings dataclass, wherever it was made (a test, replay, the loader):
    for a ``__post_init__``.

    Raises:
        ConfigError: the first refused value, as ``name.key ...``.
    """
    for key, spec in specs.items():
        check_value(spec, getattr(obj, key), f"{name}.{key}")
