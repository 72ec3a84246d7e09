"""The airframe's parameters (the ``[safety]`` table of params/*.toml): what the falling-object
model of :mod:`companion.respond.safety` needs of an aircraft, each field's
:class:`~companion.config.spec.Spec` (meaning, unit, range and source), and the shipped params
file. Defaults: the thesis' X500 v1. The file itself is read by
:func:`companion.config.params.load_settings` (or, its ``[safety]`` table alone,
:func:`companion.config.params.load_airframe_safety`).

Low floor (the standard library, :mod:`companion.config.spec`, :mod:`companion.errors`): the
falling-object model and the response stage import it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any, Final

from companion.config.spec import Spec, bind, check_fields, check_table
from companion.errors import ConfigError

AIR_DENSITY: Final = 1.225
"""kg/m^3, ISA sea level, the thesis' value (eq. 23)."""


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
        check_fields(self, "safety", AIRFRAME_FIELDS)
        if self.unfold_time_s > self.deploy_time_s:
            raise ConfigError(
                f"unfold_time_s ({self.unfold_time_s:g} s) cannot exceed deploy_time_s "
                f"({self.deploy_time_s:g} s): the canopy unfolds during the deployment"
            )

    @property
    def has_parachute(self) -> bool:
        return self.canopy_area_m2 > 0.0


AIRFRAME_FIELDS: Final[Mapping[str, Spec]] = bind(
    AirframeSafety,
    {
        "mass_kg": Spec(
            "float",
            "take-off mass",
            unit="kg",
            low=0.05,
            high=50.0,
            why="thesis eq. 22: X500 v1, 1.9 kg",
        ),
        "drag_coefficient": Spec(
            "float",
            "drag coefficient c_w of the falling airframe, applied to the canopy as well "
            "(thesis eq. 23)",
            low=0.1,
            high=3.0,
            why="thesis eq. 24: c_w = 2.2",
        ),
        "frontal_area_m2": Spec(
            "float",
            "area A_d the airframe presents to the fall",
            unit="m^2",
            low=1e-4,
            high=5.0,
            why="thesis eq. 24: A_d = 0.058487 m^2",
        ),
        "canopy_area_m2": Spec(
            "float",
            "area A_p of the open parachute; 0 = no parachute",
            unit="m^2",
            low=0.0,
            high=50.0,
            why="thesis eq. 26: A_p = 0.8938319931 m^2 (0 = no parachute)",
        ),
        "deploy_time_s": Spec(
            "float",
            "from the deploy command to the canopy fully open",
            unit="s",
            low=0.0,
            high=10.0,
            why="thesis 5.3, from the vendor [44]: about 1.5 s from command to open",
        ),
        "unfold_time_s": Spec(
            "float",
            "the last part of deploy_time_s during which the canopy's area grows linearly from "
            "0; at most deploy_time_s",
            unit="s",
            low=0.0,
            high=10.0,
            why="thesis 5.3 [44]: the canopy unfolds in the last 0.1 s of deployment",
        ),
        "air_density_kg_m3": Spec(
            "float",
            "air density rho; about 1.0 at 2,000 m, where the same canopy falls about 10 % faster",
            unit="kg/m^3",
            low=0.5,
            high=1.5,
            why="thesis eq. 23: 1.225 (ISA sea level)",
        ),
    },
)
"""The one place of every ``[safety]`` field's meaning, unit, range and source: the dataclass
checks against it, the params loader names it in its errors, ``companion run --help-params``,
``companion safety --help`` and the shipped params file quote it (docs/safety.md's table is
held to it by tests/test_config.py)."""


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

    Args:
        where: who gives the table (the file, an option of ``companion safety``): the errors
            start with it.

    Raises:
        ConfigError: an unknown key, a value that is not a number, or one out of its range
            (``where: safety.key ...``, with the allowed range); an unfold time longer than the
            deployment.
    """
    values = check_table(table, "safety", AIRFRAME_FIELDS, where)
    try:
        return replace(X500_V1, **values)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc
