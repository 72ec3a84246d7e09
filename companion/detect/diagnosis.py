"""Which fault, how bad: a confirmed fault's diagnosis and severity, from documented rules.

A confirmed fault says *that* a motor misbehaves; an operator and the response stage also
need to know *what*: a lost blade and a worn bearing call for different haste. The rules read
the detector's own statistics at the confirming reading, so the pipeline and the batch
detector give the same diagnosis (the tests hold them together), and need no model of their
own (no torch, no classifier file).

The physics (docs/evaluation.md, "Which fault"): at a given throttle and voltage,

- a **stopped motor** does not turn while commanded to (the stall rule, ``stall``);
- a **lost blade** halves the rotor's torque and thrust and leaves the other blade's mass
  unbalanced: the motor unloads (rpm up, power down against the free-running model) and the
  rpm ripples once per revolution (the one-step rpm channels: reading-to-reading errors a
  healthy rotor never shows);
- **blade damage** (a chipped or shortened blade) lowers the torque coefficient less and
  vibrates less: rpm up a little, power down;
- **weakened magnets** raise the KV: the motor spins faster at the same throttle and draws
  more current (rpm up, power up);
- **bearing wear** adds friction: more current for slightly fewer rpm (rpm down, power up);
- with a **load** channel (the propeller's torque at its measured speed, from the current,
  :mod:`companion.detect.load`), the torque-coefficient deviation is measured directly: less
  torque is blade damage or, from :data:`LOST_BLADE_LOSS`, a lost blade; more torque is worn
  bearings (or weakened magnets, where the free run has rpm and power both up); a shaking rotor
  (the rpm's reading-to-reading ripple, or the shortest load window below minus its own
  threshold: the unbalanced rotor's measured rpm swings) is a lost blade whatever the
  confirming sign; a rotor braked far beyond its drag (:data:`BRAKED_TORQUE`, on any load
  window) is a stopped motor. These rules come first where
  a load channel has a value;
- with a **back-EMF** channel (the motor's ``Ke`` from its drive voltage, current and speed,
  :mod:`companion.detect.load`), weakened magnets are measured directly: ``Ke`` below the
  other motors' by more than the threshold is weakened magnets (after the stopped-motor and
  shaking rules: a lost blade's ripple moves it too);
- an **ESC over temperature** shows in the temperature channel; none is watched yet, so it
  is never diagnosed (``unknown`` at most).

Severity is the estimated loss of thrust in per cent, for the rotor classes (stopped motor:
100; lost blade: 50, one blade of two; blade damage: from the torque-coefficient ratio, below);
NaN for the motor classes, where thrust is not what is lost. With a load channel the ratio is
measured directly (:func:`loss_from_torque`), on its shortest window: the longer window that
confirms a slow fault still holds readings from before the onset at that moment (measured on
D2-D4 in closed-loop flight: within 4 points of the simulated loss, against up to 5 below it
from the confirming window).

The torque-coefficient estimate: the free-running model predicts the healthy rotor's rpm and
power at this throttle, so the signed smoothed errors ``dr`` (rpm) and ``dp`` (power) give the
propeller's torque coefficient against the healthy one's as ``(1 + dp) / (1 + dr)^3`` (torque
``Q = P / omega``, ``Q = k_Q omega^2``). A blade cut at radius ``r - c`` keeps ``((r-c)/r)^5``
of the torque and ``((r-c)/r)^4`` of the thrust coefficient (blade-element scaling, the
simulator's too), so the thrust coefficient ratio is the torque one to the power 4/5. The
bounded free run shows only part of a steady offset (it restarts from measurements every
``free_run_horizon`` readings; about 0.6 of it, docs/evaluation.md), which
:data:`FREE_RUN_SHARE` undoes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from companion.detect.config import STALL, Channel

FREE_RUN_SHARE: Final = 0.6
"""The share of a steady offset the bounded free run shows (docs/evaluation.md, "Bounded free
run": a D4 propeller's median error -0.086 bounded against -0.144 unbounded)."""

LOST_BLADE_LOSS: Final = 35.0
"""An estimated thrust loss (per cent) from which a rotor fault without ripple is called a lost
blade rather than blade damage (a lost blade takes half the thrust; the thesis' worst damage,
D4, about a fifth)."""


BRAKED_TORQUE: Final = 2.0
"""A load deviation above this (three times a healthy propeller's torque at that speed), with
the rpm not above the model's, is a rotor slowing far faster than its propeller's drag
explains: a motor whose ESC stopped driving it and brakes it (measured on stopped motors in
closed-loop flight: +6.6 over 0.1 s; worn bearings +0.16, a lost blade's swings up to +0.5)."""

LOST_BLADE_THRUST_LOSS: Final = 50.0
"""A lost blade's loss of thrust (per cent): one of a two-blade propeller's two."""


@dataclass(frozen=True, slots=True)
class Diagnosis:
    """What is known of a confirmed fault beyond "confirmed": the detector's finding
    (:func:`diagnose`) and, once the response stage has judged it
    (:func:`companion.respond.policy.from_detector`), whether the vehicle still flies with it.
    One record for both, so that a diagnosis has one shape from the detector to the command.

    Attributes:
        kind: one of :data:`companion.kinds.DIAGNOSES` ("" where an event carried none).
        thrust_loss_pct: estimated loss of thrust in per cent (0-100), NaN where not estimated.
        basis: one line for a person: which evidence decided ("" where not known: a fault
            event carries the kind and the loss only).
        controllable: the vehicle can still fly with it; None where not judged (the detector
            never judges it: the response stage does, and without a verdict it judges from the
            vehicle state).
    """

    kind: str
    thrust_loss_pct: float = math.nan
    basis: str = ""
    controllable: bool | None = None

    def to_json(self) -> dict[str, object]:
        """The detector's finding as reports write it (``controllable`` is the response's)."""
        return {
            "diagnosis": self.kind,
            "thrust_loss_pct": None
            if math.isnan(self.thrust_loss_pct)
            else round(self.thrust_loss_pct, 1),
            "basis": self.basis,
        }


UNDIAGNOSED: Final = Diagnosis("unknown", math.nan, "")


def _first(channels: Sequence[Channel], values: Sequence[float], source: str, signal: str) -> float:
    for c, v in zip(channels, values, strict=True):
        if c.source == source and c.signal == signal and c.signed:
            return float(v)
    return math.nan


def _ripple(
    channels: Sequence[Channel], deviations: Sequence[float], thresholds: Sequence[float]
) -> bool:
    """A one-step rpm channel over its threshold: the rpm ripples reading to reading."""
    return any(
        c.source == "one_step" and c.signal == "rpm" and v > tau
        for c, v, tau in zip(channels, deviations, thresholds, strict=True)
    )


def thrust_loss(dr: float, dp: float) -> float:
    """Estimated loss of thrust coefficient (per cent) from the free run's signed rpm and power
    errors (module docstring); NaN if either is undefined."""
    if not (math.isfinite(dr) and math.isfinite(dp)):
        return math.nan
    r = 1.0 + dr / FREE_RUN_SHARE
    p = 1.0 + dp / FREE_RUN_SHARE
    if r <= 0.0 or p <= 0.0:
        return 100.0
    return loss_from_torque(p / r**3 - 1.0)


def loss_from_torque(dq: float) -> float:
    """Estimated loss of thrust (per cent) from the propeller's torque-coefficient deviation
    ``dq`` (the load channels': ``k_Q / k_Q,healthy - 1``), by blade-element scaling."""
    if not math.isfinite(dq):
        return math.nan
    k_q = 1.0 + dq
    if k_q <= 0.0:
        return 100.0
    return float(min(100.0, max(0.0, 100.0 * (1.0 - k_q**0.8))))


def _emf_rule(
    channels: Sequence[Channel],
    signal: str,
    side: int,
    deviations: Sequence[float],
    thresholds: Sequence[float],
) -> Diagnosis | None:
    """The back-EMF constant's rule: the confirming channel if it is a back-EMF one, else any
    back-EMF channel beyond its threshold; None where none is. Below (the magnets' flux, the
    KV up) is weakened magnets; above is a motor turning slower than its drive voltage
    explains, which no simulated fault gives (``unknown``)."""
    for c, v, tau in zip(channels, deviations, thresholds, strict=True):
        if c.source != "load" or c.signal != "emf" or not math.isfinite(v):
            continue
        below = side < 0 if c.name == signal else v < -tau
        above = side > 0 if c.name == signal else v > tau
        if below:
            why = f"back-EMF constant {v:+.1%} against the others' ({c.name}): KV up"
            return Diagnosis("weakened_magnets", math.nan, why)
        if above:
            why = f"back-EMF constant {v:+.1%} against the others' ({c.name}): slower than driven"
            return Diagnosis("unknown", math.nan, why)
    return None


def _load_rule(  # noqa: PLR0911 (one return per rule of the table)
    channels: Sequence[Channel],
    signal: str,
    side: int,
    deviations: Sequence[float],
    thresholds: Sequence[float],
) -> Diagnosis | None:
    """The rules over the load signature (a direct estimate of the propeller's torque
    coefficient, :mod:`companion.detect.load`), where a load channel has a value: the
    confirming one if it is a load channel, else the longest defined one. None: no value."""
    emf = _emf_rule(channels, signal, side, deviations, thresholds)
    loads = [
        (c, v)
        for c, v in zip(channels, deviations, strict=True)
        if c.source == "load" and c.signal == "torque" and math.isfinite(v)
    ]
    if not loads:
        return emf
    conf = next(((c, v) for c, v in loads if c.name == signal), None)
    ch, dq = conf if conf is not None else max(loads, key=lambda cv: cv[0].n_filt)
    if conf is not None:
        dq = math.copysign(max(abs(dq), 1e-9), side)
    ripple = _ripple(channels, deviations, thresholds)
    dr = _first(channels, deviations, "free_run", "rpm")
    top_ch, top = max(loads, key=lambda cv: cv[1])
    if top > BRAKED_TORQUE and not dr > 0.0:
        why = f"slowing far faster than its propeller's drag: braked ({top_ch.name} {top:+.1f})"
        return Diagnosis("stopped_motor", 100.0, why)
    # the shaking: the shortest configured load window below minus its own threshold (a lost
    # blade's swings reach past it mostly downwards; a step of friction, upwards, is not one)
    k = min(
        (i for i, c in enumerate(channels) if c.source == "load"), key=lambda i: channels[i].n_filt
    )
    short_ch, short = channels[k], float(deviations[k])
    if ripple or short < -thresholds[k]:
        what = (
            "rpm ripples reading to reading" if ripple else f"{short_ch.name} swings {short:+.2f}"
        )
        return Diagnosis("lost_blade", LOST_BLADE_THRUST_LOSS, f"a shaking rotor: {what}")
    if emf is not None:
        return emf
    if dq < 0.0:
        if loss_from_torque(dq) >= LOST_BLADE_LOSS:
            why = f"half the torque at its speed: {ch.name} {dq:+.2f}"
            return Diagnosis("lost_blade", LOST_BLADE_THRUST_LOSS, why)
        # severity from the shortest window: the longer one that confirmed still holds
        # readings from before the onset, so at confirmation it shows part of the loss only
        first = min(loads, key=lambda cv: cv[0].n_filt)[1]
        loss = loss_from_torque(first if first < 0.0 else dq)
        return Diagnosis("blade_damage", loss, f"less torque at its speed: {ch.name} {dq:+.2f}")
    dp = _first(channels, deviations, "free_run", "power")
    if dr > 0.0 and dp > 0.0:
        return Diagnosis("weakened_magnets", math.nan, "more current, rpm and power up (higher KV)")
    return Diagnosis("bearing_wear", math.nan, f"more torque at its speed: {ch.name} {dq:+.2f}")


def diagnose(  # noqa: PLR0911 (one return per rule of the table)
    channels: Sequence[Channel],
    signal: str,
    side: int,
    deviations: Sequence[float],
    thresholds: Sequence[float],
) -> Diagnosis:
    """The diagnosis of a fault confirmed on ``signal`` (a channel's name or ``stall``).

    Args:
        channels: the detector's channels.
        signal: the confirming channel's name, or :data:`~companion.detect.config.STALL`.
        side: +1 if the confirming statistic was above (measured more than predicted), -1 if
            below; absolute channels +1.
        deviations: per channel at the confirming reading, the signed deviation (``raw -
            bias``, common mode removed) for a signed channel and the statistic for an
            absolute one; NaN where undefined.
        thresholds: per channel.
    """
    if signal == STALL:
        return Diagnosis("stopped_motor", 100.0, "stopped while commanded to turn")
    # a temperature channel's fault is the ESC's, whatever the rotor's channels read
    if any(c.name == signal and c.signal == "temperature" for c in channels):
        if side < 0:  # cooler than its losses explain: a sensor or a model, not a hot ESC
            return Diagnosis("unknown", math.nan, f"{signal} below its threshold (cooler)")
        return Diagnosis("esc_over_temperature", math.nan, f"{signal} above its threshold")
    load = _load_rule(channels, signal, side, deviations, thresholds)
    if load is not None:
        return load
    dr = _first(channels, deviations, "free_run", "rpm")
    dp = _first(channels, deviations, "free_run", "power")
    ripple = _ripple(channels, deviations, thresholds)
    conf = next((c for c in channels if c.name == signal), None)
    # the signs of the free run's rpm and power errors (the confirming side where that is one)
    if conf is not None and conf.source == "free_run" and conf.signed:
        if conf.signal == "rpm":
            dr = math.copysign(max(abs(dr), 1e-9) if math.isfinite(dr) else 1e-9, side)
        else:
            dp = math.copysign(max(abs(dp), 1e-9) if math.isfinite(dp) else 1e-9, side)
    if math.isfinite(dr) and math.isfinite(dp):
        if dp < 0.0 <= dr:
            loss = thrust_loss(dr, dp)
            if ripple:
                why = "unloaded (rpm up, power down) and its rpm ripples: an unbalanced rotor"
                return Diagnosis("lost_blade", loss, why)
            kind = "lost_blade" if loss >= LOST_BLADE_LOSS else "blade_damage"
            return Diagnosis(kind, loss, "unloaded: rpm up, power down (less torque)")
        if dp >= 0.0 and dr >= 0.0:
            return Diagnosis("weakened_magnets", math.nan, "rpm and power up (higher KV)")
        if dp >= 0.0 > dr:
            return Diagnosis("bearing_wear", math.nan, "power up, rpm down (more friction)")
        if ripple:
            why = "rpm and power down, the rpm falling faster than a healthy rotor's: no drive"
            return Diagnosis("stopped_motor", 100.0, why)
        return Diagnosis("unknown", math.nan, "rpm and power both down")
    if ripple:
        return Diagnosis("lost_blade", 50.0, "rpm ripple reading to reading (an unbalanced rotor)")
    if conf is not None and conf.source == "one_step" and conf.signal == "power":
        return Diagnosis("blade_damage", math.nan, "power ripple (an uneven rotor)")
    return Diagnosis("unknown", math.nan, f"{signal}: no rule")
