"""``--plot``: one PNG per motor in the layout of the thesis' Figure 26: throttle; measured and
predicted rpm; measured and predicted electrical power; the watched statistics with their
thresholds; events marked on every panel. Needs matplotlib (the ``plot`` extra).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.errors import CompanionError
from companion.replay.engine import ReplayResult

_EVENT_COLOURS = {"fault": "red", "warning": "orange", "common_cause": "purple"}


class PlotError(CompanionError, RuntimeError):
    """Plots cannot be drawn: matplotlib is missing, or the directory cannot be written."""


def write_plots(r: ReplayResult, directory: Path, stem: str) -> list[Path]:
    """``STEM.motorN.png`` in ``directory`` for each motor with readings; the paths.

    Raises:
        PlotError: matplotlib is not installed, or a file cannot be written.
    """
    try:
        import matplotlib as mpl  # noqa: PLC0415 (a PC's tool, not the Pi's)

        mpl.use("Agg")
        import matplotlib.pyplot as plt  # noqa: PLC0415
    except ImportError as exc:
        raise PlotError("--plot needs matplotlib (pip install 'companion[plot]')") from exc
    if r.series is None:
        raise PlotError("the replay kept no series (replay with keep_series=True)")
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for motor, s in sorted(r.series.items()):
        fig, ax = plt.subplots(4, 1, sharex=True, figsize=(10, 9))
        ax[0].plot(s.t, s.throttle, lw=0.8)
        ax[0].set_ylabel("throttle")
        ax[1].plot(s.t, s.measured[:, 0], lw=0.8, label="measured")
        ax[1].plot(s.t, s.predicted[:, 0], lw=0.8, label="predicted")
        ax[1].set_ylabel("rpm")
        ax[1].legend(loc="upper right", fontsize=8)
        ax[2].plot(s.t, s.measured[:, 1] * s.measured[:, 2], lw=0.8, label="measured")
        ax[2].plot(s.t, s.predicted[:, 1] * s.predicted[:, 2], lw=0.8, label="predicted")
        ax[2].set_ylabel("power (W)")
        ax[2].legend(loc="upper right", fontsize=8)
        for c, (name, tau) in enumerate(r.thresholds):
            if c < s.stats.shape[1]:
                (line,) = ax[3].plot(s.t, s.stats[:, c], lw=0.8, label=name)
                ax[3].axhline(tau, color=line.get_color(), ls="--", lw=0.8)
        ax[3].set_ylabel("statistic")
        ax[3].set_xlabel("t (s)")
        if r.thresholds:
            ax[3].legend(loc="upper right", fontsize=7)
        for e in r.events:
            if e.motor in (motor, -1) and e.kind in _EVENT_COLOURS:
                for a in ax:
                    a.axvline(e.t, color=_EVENT_COLOURS[e.kind], lw=0.8, alpha=0.7)
        verdict = next((m.verdict for m in r.motors if m.motor == motor), "")
        fig.suptitle(f"{r.log.path.name}: motor {motor} ({verdict})")
        if not np.isfinite(s.predicted).any():
            ax[1].text(0.5, 0.5, "no prediction (too little history)", transform=ax[1].transAxes,
                       ha="center")  # fmt: skip
        path = directory / f"{stem}.motor{motor}.png"
        try:
            fig.savefig(path, dpi=90)
        except OSError as exc:
            raise PlotError(f"{path}: cannot write: {exc.strerror or exc}") from exc
        finally:
            plt.close(fig)
        out.append(path)
    return out
