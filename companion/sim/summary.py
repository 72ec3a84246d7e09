"""Tables of what every condition does, for docs/simulator.md.

``python -m companion.sim.summary`` prints, in Markdown, the geometry-derived effect of each
condition and the steady state of every condition on the test stand (bench supply) at a few
throttles, from the reported (sensor) telemetry. The doc holds its output verbatim.
"""

from __future__ import annotations

import sys

import numpy as np

from companion.sim.conditions import BLADE_CUTS, CONDITIONS, effect
from companion.sim.physics import simulate
from companion.sim.scenario import BENCH_SUPPLY_V
from companion.sim.sensors import sense
from companion.sim.vehicle_params import X500, VehicleParams


def _f(x: float, digits: int) -> str:
    """Fixed-point text without a "-0.0" for values that round to zero."""
    text = f"{x:.{digits}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text


def effects_table(params: VehicleParams = X500) -> str:
    rows = [
        "| condition | cut, blade a / b (mm) | thrust x | torque x | ripple (of mean torque) "
        "| imbalance (g mm) | other |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for c in CONDITIONS:
        e = effect(c, params.propeller, params.arm_blockage)
        cut = BLADE_CUTS.get(c)
        other = []
        if e.inertia_factor != 1:
            other.append(f"inertia x{e.inertia_factor:.3f}")
        if e.friction_factor != 1:
            other.append(f"friction x{e.friction_factor:g}")
        if e.kv_factor != 1:
            other.append(f"KV x{e.kv_factor:g}")
        if e.thermal_resistance_factor != 1:
            other.append(f"ESC thermal resistance x{e.thermal_resistance_factor:g}")
        if not e.output_enabled:
            other.append("ESC output off")
        rows.append(
            f"| {c} | {f'{cut.blade_a_mm:g} / {cut.blade_b_mm:g}' if cut else '-'} "
            f"| {e.thrust_factor:.3f} | {e.torque_factor:.3f} | {e.ripple_torque_frac * 100:.2f} % "
            f"| {e.imbalance_kg_m * 1e6:.1f} | {', '.join(other)} |"
        )
    return "\n".join(rows)


def steady_table(throttle: float, seconds: float = 30.0, seed: int = 1) -> str:
    """Mean and spread of reported rpm and power over the last half of ``seconds`` at a
    constant ``throttle``, and the ESC temperature at the end."""
    conds = list(CONDITIONS)
    n = int(seconds * 100)
    params = X500.with_bench_supply(BENCH_SUPPLY_V)
    state = simulate(params, np.full((n, 1, len(conds)), throttle), [conds], seed=seed)
    tel = sense(state, params, seed=seed)
    late = slice(n // 2, None)
    power = tel.voltage * tel.current
    rows = [
        f"| condition (throttle {throttle:g}) | rpm mean | rpm sd | power mean (W) "
        "| power sd (W) | ESC temp at end (degC) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for j, c in enumerate(conds):
        rows.append(
            f"| {c} | {_f(tel.rpm[late, 0, j].mean(), 0)} | {tel.rpm[late, 0, j].std():.1f} "
            f"| {_f(power[late, 0, j].mean(), 1)} | {power[late, 0, j].std():.2f} "
            f"| {tel.temperature[-1, 0, j]:.1f} |"
        )
    return "\n".join(rows)


def main() -> int:
    print("### Effects\n")
    print(effects_table())
    for u in (0.3, 0.5, 0.7):
        print(f"\n### Steady state at throttle {u:g} (test stand, {BENCH_SUPPLY_V:g} V)\n")
        print(steady_table(u))
    return 0


if __name__ == "__main__":
    sys.exit(main())
