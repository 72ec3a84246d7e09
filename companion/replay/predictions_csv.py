"""``--csv``: a replay's predictions as a CSV recording with the prediction columns
(shared/DESIGN.md "CSV recording"), readable by ``companion replay`` itself and by
:func:`companion.io.logs.recording.read_recording`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.io.logs.recording_writer import RecordingWriter
from companion.replay.engine import ReplayResult


def write_predictions(r: ReplayResult, path: Path) -> int:
    """Write one row per assessment, motor by motor; the number of rows.

    Raises:
        RecordingError: the file cannot be created (an existing one is replaced).
    """
    if r.series is None:
        raise ValueError("the replay kept no series (replay with keep_series=True)")
    meta: dict[str, str | float] = {
        "source": f"replay of {r.log.path.name}",
        "log_format": r.log.format,
    }
    rows = 0
    with RecordingWriter(path, meta, predictions=True, overwrite=True) as w:
        for motor, s in sorted(r.series.items()):
            n = len(s.t)
            rows += w.write_arrays(
                t=s.t, motor=np.full(n, motor), throttle=s.throttle,
                rpm=s.measured[:, 0], voltage=s.measured[:, 1], current=s.measured[:, 2],
                temperature=s.measured[:, 3],
                rpm_hat=s.predicted[:, 0], voltage_hat=s.predicted[:, 1],
                current_hat=s.predicted[:, 2], temperature_hat=s.predicted[:, 3],
                e_rpm=s.errors[:, 0], e_power=s.errors[:, 1], e_temp=s.errors[:, 2],
                state=s.state,
            )  # fmt: skip
    return rows
