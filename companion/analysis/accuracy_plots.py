"""The figures of the accuracy study (thesis Figures 25 and 26): each (case, propeller)'s
smoothed error series of an :class:`~companion.analysis.accuracy.AccuracyReport`, one line per
propeller. Apart from the study so that it is read (and matplotlib brought in) only for
``--plots``."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Final

from companion.analysis.accuracy import BENCH_CASES, FLIGHT_CASE, SMOOTH_N, AccuracyReport
from companion.detect.residuals import SIGNALS
from companion.sim.plots import PlotError, _pyplot

_COLORS: Final = {
    "T": "#1a9641",
    "S1": "#66bd63",
    "S2": "#a6d96a",
    "D1": "#fdae61",
    "D2": "#d7191c",
    "D3": "#7b3294",
    "D4": "#2c7bb6",
}


def plot_errors(report: AccuracyReport, out_dir: Path) -> list[Path]:
    """Figure 25 (``eval_accuracy_bench.png``: rows rpm / power / temperature, columns
    constant / ramp / step) and Figure 26 (``eval_accuracy_flight.png``: three rows) of the
    thesis: each (case, propeller)'s smoothed error series, one line per propeller.

    Raises:
        PlotError: matplotlib is missing or ``out_dir`` cannot be written.
    """
    plt = _pyplot()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PlotError(f"cannot create {out_dir}: {exc}") from exc
    written: list[Path] = []
    names = {"rpm": "E_rpm", "power": "E_P", "temperature": "E_T"}
    caption = f"smoothed: trailing mean of {SMOOTH_N} samples"

    def save(fig: Any, name: str) -> None:
        path = out_dir / name
        fig.tight_layout()
        try:
            fig.savefig(path, dpi=110)
        except OSError as exc:
            raise PlotError(f"cannot write {path}: {exc}") from exc
        finally:
            plt.close(fig)
        written.append(path)

    bench = [c for c in BENCH_CASES if c in report.series]
    if bench:
        fig, axes = plt.subplots(3, len(bench), figsize=(5 * len(bench), 9), squeeze=False)
        for col, case in enumerate(bench):
            for row, sig in enumerate(SIGNALS):
                ax = axes[row][col]
                first = ""
                for prop, s in report.series[case].items():
                    ax.plot(s.t, s.values[:, row], lw=0.6, color=_COLORS.get(prop), label=prop)
                    first = f"{s.profile}, seed {s.seed}"
                ax.set(xlabel="time (s)", ylabel=names[sig])
                ax.set_title(f"{case}: {names[sig]} ({first})", fontsize=9)
                ax.grid(alpha=0.3)
        axes[0][0].legend(ncol=4, fontsize=7, loc="upper right")
        fig.suptitle(f"Normalized errors on the test stand (thesis Figure 25); {caption}")
        save(fig, "eval_accuracy_bench.png")
    if FLIGHT_CASE in report.series:
        fig, axes = plt.subplots(3, 1, figsize=(11, 9), squeeze=False)
        for row, sig in enumerate(SIGNALS):
            ax = axes[row][0]
            first = ""
            for prop, s in report.series[FLIGHT_CASE].items():
                ax.plot(s.t, s.values[:, row], lw=0.6, color=_COLORS.get(prop), label=prop)
                first = f"{s.profile}, seed {s.seed}, motor 0"
            ax.set(xlabel="time (s)", ylabel=names[sig], title=f"flight: {names[sig]} ({first})")
            ax.grid(alpha=0.3)
        axes[0][0].legend(ncol=7, fontsize=7, loc="upper right")
        fig.suptitle(f"Normalized errors in flight (thesis Figure 26); {caption}")
        save(fig, "eval_accuracy_flight.png")
    return written
