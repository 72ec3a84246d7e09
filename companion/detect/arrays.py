"""What every detector path shares about a motor's recording: the arrays themselves
(:class:`MotorArrays`), the outputs the free run feeds back and the common mode's quorum of
other motors. The compiled engine (:mod:`companion.detect.engine`), the oracle's array
detector (:mod:`companion.detect.batch`), calibration and the evaluations all read them here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
B = NDArray[np.bool_]

FREE_RUN_OUTPUTS: Final = ("rpm", "current")
"""Outputs the free-running stream feeds back; voltage and temperature stay measured."""
MIN_OTHERS: Final = 2
"""Common-mode removal needs the smoothed errors of at least this many other motors."""


@dataclass(frozen=True, slots=True)
class MotorArrays:
    """One motor's samples, time-ordered.

    Attributes:
        t: s (N,), monotonic. throttle: [0, 1] (N,). measured: (N, 4) rpm, V, A, degC.
        error_count: (N,) the ESC's counter, or None where the source has none.
        setpoint_age: (N,) s, how old the set-point paired with each reading was (None: every
            one fresh, as in the simulator, where command and reading are simultaneous).
        conflict: (N,) the reading's ESC index was claimed by more than one source
            (``EscReading.source_check``); None: never.
    """

    t: F64
    throttle: F64
    measured: F64
    error_count: NDArray[np.int64] | None = None
    setpoint_age: F64 | None = None
    conflict: B | None = None

    @classmethod
    def from_columns(cls, cols: Mapping[str, NDArray[Any]]) -> MotorArrays:
        """From recording columns: t, throttle, rpm, voltage, current, temperature and optionally
        error_count and setpoint_age."""
        meas = np.column_stack(
            [np.asarray(cols[k], np.float64) for k in ("rpm", "voltage", "current", "temperature")]
        )
        ec = cols.get("error_count")
        age = cols.get("setpoint_age")
        return cls(
            np.asarray(cols["t"], np.float64),
            np.asarray(cols["throttle"], np.float64),
            meas,
            None if ec is None else np.asarray(ec, np.int64),
            None if age is None else np.asarray(age, np.float64),
        )

    def __len__(self) -> int:
        return len(self.t)

    @property
    def period_s(self) -> float:
        """The median sample period (s); 0.01 s with fewer than two samples."""
        return float(np.median(np.diff(self.t))) if len(self.t) > 1 else 0.01
