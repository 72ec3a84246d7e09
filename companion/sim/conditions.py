"""Propeller and motor conditions, with their sizes fixed here before any training.

The thesis (2.4, 4.3) used three healthy propellers (T, S1, S2) and four damaged ones: D1 a
slightly chipped blade, D2 10 mm removed from one blade only, D3 5 mm off one blade and a chip
on the other, D4 5 mm off both blades, of a 254 mm propeller. The sizes below are those, and
they stay: an evaluation that could resize a damage after seeing detection results could
never fail. Every effect is derived from the geometry in one place (``effect``):

- Thrust and torque of a blade scale with the fourth and fifth power of its radius (the tip
  carries the load), so a shortened blade loses ((R - d)/R)^4 of its thrust share and
  ((R - d)/R)^5 of its torque share.
- The removed tip mass m at radius r leaves an imbalance m r (kg m): a rotating radial force
  m r w^2 on the bearings, and vibration.
- A blade-to-blade torque difference becomes a once-per-revolution torque ripple as each
  blade passes the arm (``VehicleParams.arm_blockage``).

For the detection benchmark's sensitivity study only, a damage can be made louder than its
geometry: ``louder("D2", 2)`` is the label ``"D2*2"``, whose every departure from a healthy
propeller (the thrust and torque lost, the ripple, the imbalance, the inertia lost) is twice
D2's. It asks "what if real damage were louder than this simulator's"; the sizes above, and
every other evaluation, stay as they are.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.sim.vehicle_params import X500, PropellerParams

HEALTHY = ("T", "S1", "S2")
DAMAGED = ("D1", "D2", "D3", "D4")
PROPELLERS = HEALTHY + DAMAGED
FAULTS = ("prop_loss", "motor_stop", "bearing_wear", "magnet_weakening", "hot_esc")
CONDITIONS = PROPELLERS + FAULTS
LOUDER_SEP = "*"
"""``"D2*2"``: D2 with every departure from a healthy propeller doubled (:func:`louder`)."""
MIN_FACTOR = 0.2
"""The smallest thrust or torque factor a louder damage may reach: below it the blade is
not damaged but gone (``prop_loss`` keeps half)."""


@dataclass(frozen=True, slots=True)
class BladeCut:
    """Span removed from each blade's tip (mm); 0 = intact."""

    blade_a_mm: float = 0.0
    blade_b_mm: float = 0.0


# Fixed before any training (issue: "never resize a damage after seeing detection results").
BLADE_CUTS: dict[str, BladeCut] = {
    "T": BladeCut(),
    "S1": BladeCut(),
    "S2": BladeCut(),
    "D1": BladeCut(2.0, 0.0),  # a 2 mm chip off one blade tip
    "D2": BladeCut(10.0, 0.0),  # 10 mm off one blade only
    "D3": BladeCut(5.0, 2.0),  # 5 mm off one blade, a chip (2 mm) on the other
    "D4": BladeCut(5.0, 5.0),  # 5 mm off both blades
}

# Manufacturing spread of healthy propellers: the +-1-2 % of the issue, fixed per label.
COEFF_SPREAD: dict[str, tuple[float, float]] = {
    "T": (1.0, 1.0),
    "S1": (1.012, 1.010),  # (thrust factor, torque factor)
    "S2": (0.986, 0.988),
}


@dataclass(frozen=True, slots=True)
class Effect:
    """What a condition does to the physics (multipliers are 1 and offsets 0 when healthy)."""

    thrust_factor: float = 1.0
    torque_factor: float = 1.0
    ripple_torque_frac: float = 0.0
    """Once-per-revolution torque ripple as a fraction of the propeller's mean torque."""
    imbalance_kg_m: float = 0.0
    """Mass times radius of the imbalance."""
    inertia_factor: float = 1.0
    friction_factor: float = 1.0
    kv_factor: float = 1.0
    thermal_resistance_factor: float = 1.0
    output_enabled: bool = True


def louder(condition: str, factor: float) -> str:
    """The label of blade damage ``condition`` (D1-D4) made ``factor`` times as loud
    (``effect`` scales each of its departures from a healthy propeller by ``factor``).

    Raises:
        ValueError: not a blade damage, a factor that is not finite and > 0, or one that takes
            the X500's thrust or torque factor below :data:`MIN_FACTOR`.
    """
    label = condition if factor == 1.0 else f"{condition}{LOUDER_SEP}{factor:g}"
    effect(label, X500.propeller, X500.arm_blockage)
    return label


def parse_condition(label: str) -> tuple[str, float]:
    """``(condition, loudness)`` of a label: ``"D2"`` -> ("D2", 1.0), ``"D2*2"`` -> ("D2", 2.0).

    Raises:
        ValueError: an unknown condition, a loudness on anything but D1-D4, or a bad factor.
    """
    name, sep, text = label.partition(LOUDER_SEP)
    if name not in CONDITIONS:
        raise ValueError(f"unknown condition {name!r}; known: {', '.join(CONDITIONS)}")
    if not sep:
        return name, 1.0
    if name not in DAMAGED:
        raise ValueError(f"{label!r}: only blade damage ({', '.join(DAMAGED)}) can be louder")
    try:
        factor = float(text)
    except ValueError:
        raise ValueError(f"{label!r}: the loudness {text!r} is not a number") from None
    if not (factor > 0.0 and factor < float("inf")):
        raise ValueError(f"{label!r}: the loudness must be finite and > 0")
    return name, factor


def is_condition(label: str) -> bool:
    """A label :func:`effect` knows the syntax of: a condition, or a blade damage made
    louder (whether it is too loud for a propeller, only :func:`effect` can say)."""
    try:
        parse_condition(label)
    except ValueError:
        return False
    return True


def _blade_share(radius_m: float, cut_mm: float, power: int) -> float:
    return ((radius_m - cut_mm / 1000.0) / radius_m) ** power


def effect(condition: str, prop: PropellerParams, arm_blockage: float) -> Effect:
    """The physical effect of ``condition`` (a label: ``D2``, or ``D2*4`` made louder) on a
    propeller ``prop``.

    Raises:
        ValueError: an unknown condition (the message lists the known ones), or a louder
            damage whose thrust or torque factor would fall below :data:`MIN_FACTOR`.
    """
    name, loudness = parse_condition(condition)
    base = _condition_effect(name, prop, arm_blockage)
    if loudness == 1.0:
        return base
    scaled = Effect(
        thrust_factor=1.0 - loudness * (1.0 - base.thrust_factor),
        torque_factor=1.0 - loudness * (1.0 - base.torque_factor),
        ripple_torque_frac=loudness * base.ripple_torque_frac,
        imbalance_kg_m=loudness * base.imbalance_kg_m,
        inertia_factor=1.0 - loudness * (1.0 - base.inertia_factor),
    )
    smallest = min(scaled.thrust_factor, scaled.torque_factor)
    if smallest < MIN_FACTOR:
        raise ValueError(
            f"{condition!r}: a thrust or torque factor of {smallest:.2f} (< {MIN_FACTOR}) "
            "is a lost blade, not a damaged one"
        )
    return scaled


def _condition_effect(condition: str, prop: PropellerParams, arm_blockage: float) -> Effect:
    if condition in BLADE_CUTS:
        cut = BLADE_CUTS[condition]
        r = prop.radius_m
        ta, tb = (_blade_share(r, c, 4) for c in (cut.blade_a_mm, cut.blade_b_mm))
        qa, qb = (_blade_share(r, c, 5) for c in (cut.blade_a_mm, cut.blade_b_mm))
        spread_t, spread_q = COEFF_SPREAD.get(condition, (1.0, 1.0))
        torque = 0.5 * (qa + qb)
        # the tip mass of each cut, at the middle of the removed span
        imb = abs(
            cut.blade_a_mm * prop.mass_per_tip_mm_kg * (r - cut.blade_a_mm / 2000.0)
            - cut.blade_b_mm * prop.mass_per_tip_mm_kg * (r - cut.blade_b_mm / 2000.0)
        )
        removed = (cut.blade_a_mm + cut.blade_b_mm) * prop.mass_per_tip_mm_kg
        return Effect(
            thrust_factor=0.5 * (ta + tb) * spread_t,
            torque_factor=torque * spread_q,
            ripple_torque_frac=arm_blockage * abs(qa - qb) / (qa + qb),
            imbalance_kg_m=imb,
            inertia_factor=1.0 - removed / prop.mass_kg,
        )
    if condition == "prop_loss":
        # one blade gone: half the thrust and torque, half the inertia, and the other
        # blade's whole mass (half the propeller at a third of the radius) unbalanced
        return Effect(
            thrust_factor=0.5,
            torque_factor=0.5,
            ripple_torque_frac=arm_blockage,
            imbalance_kg_m=0.5 * prop.mass_kg * prop.radius_m / 3.0,
            inertia_factor=0.5,
        )
    if condition == "motor_stop":
        return Effect(output_enabled=False)
    if condition == "bearing_wear":
        return Effect(friction_factor=4.0)  # worn bearings: four times the friction
    if condition == "magnet_weakening":
        return Effect(kv_factor=1.10)  # magnets at 91 %: KV up 10 %, torque per amp down
    if condition == "hot_esc":
        return Effect(thermal_resistance_factor=3.0)  # blocked cooling airflow
    raise ValueError(f"unknown condition {condition!r}; known: {', '.join(CONDITIONS)}")
