"""Pictures of simulated recordings in the manner of the thesis' Figures 7-11: the input
profile, the rpm and the power of every propeller over the whole run, and a zoomed view
where the differences between propellers become visible.

matplotlib is the ``plot`` extra, not a runtime dependency of the Raspberry Pi: it is
imported here only, when a plot is asked for.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import CompanionError
from companion.sim.scenario import SimRecording


class PlotError(CompanionError):
    """Plotting is not possible here (matplotlib missing) or the output cannot be written."""


def _pyplot() -> Any:
    try:
        import matplotlib  # noqa: PLC0415 (optional dependency, imported on demand)

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # noqa: PLC0415
    except ImportError as exc:
        raise PlotError(
            "plots need matplotlib: pip install 'companion[plot]' (or pip install matplotlib)"
        ) from exc
    return plt


def _series(rec: SimRecording, motor: int, key: str) -> tuple[Any, Any]:
    rows = rec.motor(motor)
    if key == "power":
        return rows["t"], rows["voltage"] * rows["current"]
    return rows["t"], rows[key]


def plot_sweep(
    recordings: Sequence[SimRecording],
    out_dir: Path,
    *,
    motor: int = 0,
    zoom_s: tuple[float, float] | None = None,
    stem: str = "sweep",
) -> list[Path]:
    """Write ``{stem}_profile.png``, ``_rpm.png``, ``_power.png``, ``_rpm_zoom.png`` and
    ``_power_zoom.png`` for one motor of several recordings of the same profile.

    Args:
        recordings: typically one per propeller, same profile and seed.
        out_dir: created if missing.
        motor: which motor of each recording.
        zoom_s: the zoomed time span (s); default a 5 s span in the middle.
        stem: file name prefix.

    Raises:
        PlotError: matplotlib is missing or the directory cannot be written.
    """
    if not recordings:
        raise PlotError("nothing to plot: no recordings")
    plt = _pyplot()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PlotError(f"cannot create {out_dir}: {exc}") from exc
    first = recordings[0].motor(motor)
    t_all = first["t"]
    if zoom_s is None:
        mid = float(t_all[len(t_all) // 2])
        zoom_s = (mid - 2.5, mid + 2.5)
    profile_name = str(recordings[0].metadata.get("profile", ""))
    written: list[Path] = []

    def save(fig: Any, name: str) -> None:
        path = out_dir / f"{stem}_{name}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    fig, ax = plt.subplots(figsize=(10, 3.2))
    ax.plot(t_all, first["throttle"], lw=0.8, color="black")
    ax.set(xlabel="time (s)", ylabel="throttle set-point", title=f"Input profile {profile_name}")
    ax.grid(alpha=0.3)
    save(fig, "profile")

    for key, unit in (("rpm", "rpm"), ("power", "power (W)")):
        for zoomed in (False, True):
            fig, ax = plt.subplots(figsize=(10, 4))
            for rec in recordings:
                t, y = _series(rec, motor, key)
                if zoomed:
                    keep = (t >= zoom_s[0]) & (t <= zoom_s[1])
                    t, y = t[keep], y[keep]
                label = str(rec.metadata.get("condition", "?"))
                ax.plot(t, y, lw=0.6 if not zoomed else 0.9, label=label)
            span = f", {zoom_s[0]:.1f}-{zoom_s[1]:.1f} s" if zoomed else ""
            ax.set(xlabel="time (s)", ylabel=unit, title=f"{unit} by propeller{span}")
            ax.grid(alpha=0.3)
            ax.legend(ncol=min(len(recordings), 7), fontsize=8, loc="upper right")
            save(fig, f"{key}_zoom" if zoomed else key)
    return written


def steady_stats(rec: SimRecording, motor: int = 0, t_from: float = 1.0) -> dict[str, float]:
    """Mean and standard deviation of rpm and power after ``t_from`` seconds."""
    t, rpm = _series(rec, motor, "rpm")
    _, power = _series(rec, motor, "power")
    keep = t >= t_from
    return {
        "rpm_mean": float(np.mean(rpm[keep])),
        "rpm_std": float(np.std(rpm[keep])),
        "power_mean": float(np.mean(power[keep])),
        "power_std": float(np.std(power[keep])),
    }
