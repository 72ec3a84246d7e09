"""The plots of ``companion safety --plots``: the thesis' Figures 23 and 24 (velocity and impact
energy over time, free fall and with the parachute), impact energy against flight height, and
the response budget against flight height with the detector's response times. matplotlib and
NumPy are imported when they are drawn."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from companion.analysis.detector_response import FALLING_CLASSES
from companion.config import airframe
from companion.errors import CompanionError
from companion.respond import safety as sf


class PlotError(CompanionError):
    """Plotting is not possible here (matplotlib missing) or the output cannot be written."""


def _pyplot() -> Any:
    try:
        import matplotlib  # noqa: PLC0415 (the optional `plot` extra, imported on demand)

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # noqa: PLC0415
    except ImportError as exc:
        raise PlotError(
            "--plots needs matplotlib: pip install 'companion[plot]' (or pip install matplotlib)"
        ) from exc
    return plt


def _limits(ax: Any, energy_j: float) -> None:
    ax.axhline(
        sf.SKULL_FRACTURE_J, color="tab:orange", ls="--", lw=1, label="19.8 J skull fracture"
    )
    ax.axhline(sf.FATAL_J, color="tab:red", ls="--", lw=1, label="99 J fatal")
    if energy_j not in (sf.SKULL_FRACTURE_J, sf.FATAL_J):
        ax.axhline(energy_j, color="k", ls=":", lw=1, label=f"{energy_j:g} J limit")


def write_plots(
    af: airframe.AirframeSafety,
    out_dir: Path,
    *,
    height: float,
    response_s: float,
    energy_j: float,
    detector: Mapping[str, Any],
) -> list[Path]:
    """Write safety_fall.png (Figures 23 and 24: velocity and energy over time, free fall and
    with the parachute), safety_energy_height.png (impact energy against flight height) and
    safety_budget.png (the response budget against flight height, with the detector's
    response times)."""
    import numpy as np  # noqa: PLC0415

    plt = _pyplot()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PlotError(f"{out_dir}: cannot create: {exc.strerror or exc}") from exc
    written: list[Path] = []

    def save(fig: Any, name: str) -> None:
        path = out_dir / name
        try:
            fig.savefig(path, dpi=110)
        except OSError as exc:
            raise PlotError(f"{path}: cannot write: {exc.strerror or exc}") from exc
        finally:
            plt.close(fig)
        written.append(path)

    # Figures 23-24: over time, from the fault (t0 = 0, v0 = 0 as in the thesis).
    t_end = max(4.0, response_s + af.deploy_time_s + 2.0)
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    commands = sorted({sf.THESIS_RESPONSE_S, response_s})
    panels: list[tuple[str, list[float | None]]] = [("free fall (Figure 23)", [None])]
    if af.has_parachute:
        panels.append(("with the parachute (Figure 24)", list(commands)))
    for col, (title, t_cmds) in enumerate(panels):
        ax_v, ax_e = axes[0][col], axes[1][col]
        for t_cmd, style in zip(t_cmds, ("-", "--"), strict=False):
            tr = sf.simulate(af, t_end, 0.002, t_cmd)
            label = "free fall" if t_cmd is None else f"command at {t_cmd:.2f} s"
            ax_v.plot(tr.t, tr.v, color="tab:blue", ls=style, label=label)
            ax_e.plot(tr.t, tr.energy, color="tab:purple", ls=style, label=label)
            if t_cmd is not None:
                t_open = t_cmd + af.deploy_time_s
                for ax in (ax_v, ax_e):
                    ax.axvspan(t_open - af.unfold_time_s, t_open, color="tab:green", alpha=0.2)
        ax_v.set_ylabel("falling velocity (m/s)")
        ax_v.set_title(title)
        ax_v.grid(alpha=0.3)
        ax_v.legend(loc="lower right", fontsize=8)
        _limits(ax_e, energy_j)
        ax_e.set_ylabel("impact energy (J)")
        ax_e.set_xlabel("time since the fault (s); green: canopy unfolding")
        ax_e.grid(alpha=0.3)
        ax_e.legend(loc="upper left", fontsize=8)
    if len(panels) == 1:
        axes[0][1].axis("off")
        axes[1][1].axis("off")
    fig.suptitle(f"Falling {af.mass_kg:g} kg aircraft (thesis eqs. 22-26)")
    fig.tight_layout()
    save(fig, "safety_fall.png")

    # Impact energy against flight height.
    h_max = max(40.0, 2 * height)
    hs = np.linspace(0.0, h_max, 401)
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.plot(hs, [sf.free_fall_impact_energy(af, float(h)) for h in hs], label="termination")
    if af.has_parachute:
        for t_cmd, style in ((0.0, ":"), (sf.THESIS_RESPONSE_S, "--"), (response_s, "-")):
            e = [sf.parachute_impact_energy(af, float(h), t_cmd) for h in hs]
            ax.plot(hs, e, ls=style, label=f"parachute, command at {t_cmd:.2f} s")
    _limits(ax, energy_j)
    ax.axvline(height, color="gray", lw=1, label=f"--height {height:g} m")
    ax.set_yscale("log")
    ax.set_ylim(1.0, None)
    ax.set_xlabel("flight height (m)")
    ax.set_ylabel("impact energy (J, log)")
    ax.set_title("Impact energy by flight height")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, "safety_energy_height.png")

    # The response budget against flight height.
    if af.has_parachute:
        hb = np.linspace(0.0, max(60.0, 2 * height), 61)
        budget = [sf.response_budget(af, float(h), energy_j) for h in hb]
        y = [np.nan if b is None or math.isinf(b) else b for b in budget]
        fig, ax = plt.subplots(figsize=(8, 5))
        ax.plot(hb, y, color="tab:blue", label="budget: longest fault-to-command time")
        h_term = sf.max_termination_height(af, energy_j)
        if math.isfinite(h_term):
            ax.axvspan(0, h_term, color="tab:green", alpha=0.2, label="termination safe")
        colors = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"][1:])
        for fault, c in detector.items():
            if c is None or fault not in (*FALLING_CLASSES, "magnet_weakening"):
                continue
            ax.axhline(
                c["response_s"], ls="--", lw=1, color=next(colors),
                label=f"detector, {fault}: {c['response_s']:.2f} s",
            )  # fmt: skip
        ax.axvline(height, color="gray", lw=1, label=f"--height {height:g} m")
        ax.set_xlabel("flight height (m)")
        ax.set_ylabel("response budget (s)")
        ax.set_ylim(0, None)
        ax.set_title(f"Time from fault to parachute command for <= {energy_j:g} J")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
        fig.tight_layout()
        save(fig, "safety_budget.png")
    return written
