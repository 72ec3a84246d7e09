"""The airframe's parameters (the ``[safety]`` table of params/*.toml): what the falling-object
model of :mod:`companion.respond.safety` needs of an aircraft, each field's unit, range and
source, and the shipped params file. Defaults: the thesis' X500 v1.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any, Final

from companion.errors import ConfigError

AIR_DENSITY: Final = 1.225
"""kg/m^3, ISA sea level, the thesis' value (eq. 23)."""


@dataclass(frozen=True, slots=True)
class FieldSpec:
    """One airframe parameter: unit, allowed range (inclusive) and where its default is from."""

    unit: str
    low: float
    high: float
    source: str


# The one place of every parameter's unit, range and source: the dataclass checks against it,
# the params loader names it in its errors, and the CLI's --help and docs/safety.md quote it.
AIRFRAME_FIELDS: Final[Mapping[str, FieldSpec]] = {
    "mass_kg": FieldSpec("kg", 0.05, 50.0, "thesis eq. 22: X500 v1, 1.9 kg"),
    "drag_coefficient": FieldSpec("1", 0.1, 3.0, "thesis eq. 24: c_w = 2.2"),
    "frontal_area_m2": FieldSpec("m^2", 1e-4, 5.0, "thesis eq. 24: A_d = 0.058487 m^2"),
    "canopy_area_m2": FieldSpec(
        "m^2", 0.0, 50.0, "thesis eq. 26: A_p = 0.8938319931 m^2 (0 = no parachute)"
    ),
    "deploy_time_s": FieldSpec(
        "s", 0.0, 10.0, "thesis 5.3, from the vendor [44]: about 1.5 s from command to open"
    ),
    "unfold_time_s": FieldSpec(
        "s", 0.0, 10.0, "thesis 5.3 [44]: the canopy unfolds in the last 0.1 s of deployment"
    ),
    "air_density_kg_m3": FieldSpec("kg/m^3", 0.5, 1.5, "thesis eq. 23: 1.225 (ISA sea level)"),
}


@dataclass(frozen=True, slots=True)
class AirframeSafety:
    """What the falling-object model needs of an aircraft; defaults: the thesis' X500 v1.

    Attributes:
        mass_kg: take-off mass (kg).
        drag_coefficient: c_w of the falling airframe, also applied to the canopy as the
            thesis does (eq. 23 adds the areas under one coefficient).
        frontal_area_m2: A_d, the area the airframe presents to the fall (m^2).
        canopy_area_m2: A_p of the open parachute (m^2); 0 for an aircraft without one.
        deploy_time_s: from the deploy command to the canopy fully open (s).
        unfold_time_s: the last part of ``deploy_time_s`` during which the area grows linearly
            from 0 (s); at most ``deploy_time_s``.
        air_density_kg_m3: rho (kg/m^3).
    """

    mass_kg: float = 1.9
    drag_coefficient: float = 2.2
    frontal_area_m2: float = 0.058487
    canopy_area_m2: float = 0.8938319931
    deploy_time_s: float = 1.5
    unfold_time_s: float = 0.1
    air_density_kg_m3: float = AIR_DENSITY

    def __post_init__(self) -> None:
        for name, spec in AIRFRAME_FIELDS.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{name} must be a number ({spec.unit}), got {value!r}")
            if not (math.isfinite(value) and spec.low <= value <= spec.high):
                raise ConfigError(
                    f"{name} must be {spec.low:g}..{spec.high:g} {spec.unit}, got {value!r}"
                )
        if self.unfold_time_s > self.deploy_time_s:
            raise ConfigError(
                f"unfold_time_s ({self.unfold_time_s:g} s) cannot exceed deploy_time_s "
                f"({self.deploy_time_s:g} s): the canopy unfolds during the deployment"
            )

    @property
    def has_parachute(self) -> bool:
        return self.canopy_area_m2 > 0.0


X500_V1: Final = AirframeSafety()
"""The thesis' aircraft (Holybro X500 v1) with the parachute of its section 4.1."""


SHIPPED_PARAMS: Final = "x500_v1.toml"


def shipped_params_path(name: str = SHIPPED_PARAMS) -> Path:
    """The parameters file shipped with the package (``params/`` in the repository,
    ``companion._params`` when installed).

    Raises:
        ConfigError: it is not there (a package built without its data).
    """
    try:
        path = Path(str(resources.files("companion._params") / name))
    except ModuleNotFoundError:
        # A source checkout whose editable install predates params/: the repository's copy.
        path = Path(__file__).resolve().parents[2] / "params" / name
    if not path.is_file():
        raise ConfigError(f"the parameters file {name} is not installed with this package")
    return path


def airframe_from_mapping(table: Mapping[str, Any], where: str) -> AirframeSafety:
    """An :class:`AirframeSafety` from a ``[safety]`` table; unset keys keep the X500 defaults.

    Raises:
        ConfigError: an unknown key, a value that is not a number, or one out of its range;
            the message names ``where``, the key and the allowed range.
    """
    known = {f.name for f in fields(AirframeSafety)}
    for key, value in table.items():
        if key not in known:
            raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(sorted(known))})")
        spec = AIRFRAME_FIELDS[key]
        rng = f"{spec.low:g}..{spec.high:g} {spec.unit}"
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: {key} must be a number in {rng}, got {value!r}")
        if not (math.isfinite(value) and spec.low <= value <= spec.high):
            raise ConfigError(f"{where}: {key} = {value!r} is outside {rng}")
    try:
        return replace(X500_V1, **{k: float(v) for k, v in table.items()})
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def load_airframe_safety(path: str | os.PathLike[str]) -> AirframeSafety:
    """The ``[safety]`` table of a parameters TOML file (other tables are other stages').

    Raises:
        ConfigError: the file is missing or not TOML, has no ``[safety]`` table, or a value
            in it is refused (:func:`airframe_from_mapping`).
    """
    p = Path(path)
    try:
        with p.open("rb") as f:
            doc = tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    table = doc.get("safety")
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: no [safety] table")
    return airframe_from_mapping(table, f"{p} [safety]")
