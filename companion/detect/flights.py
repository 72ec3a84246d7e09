"""Whole flights through the compiled engine, a vehicle's motors at once: what calibration,
adaptation and the evaluations decide with, exactly as the live session decides sample by
sample (the same engine call: :meth:`companion.detect.stream.Pipeline.run`).

A vehicle's recordings (:class:`~companion.detect.arrays.MotorArrays`, one per motor) are
interleaved in time order, as the ESCs' readings reach the live service, decided in one call,
and split back per motor into a :class:`MotorTrace`: per sample the state, its reason, the
channels' statistics and signed deviations, and what each reading was to the rules (active,
spinning, valid, ...), plus the fault, its channel, side and diagnosis.

To measure rather than decide (calibration fits thresholds to healthy statistics), the engine
is built by :func:`measuring_pipeline`: no bias and no threshold, so the deviations are the
smoothed errors themselves, common mode removed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.detect.arrays import MotorArrays
from companion.detect.calibration import Calibration, ChannelCalibration, model_fingerprint
from companion.detect.config import DetectorConfig
from companion.detect.diagnosis import UNDIAGNOSED, Diagnosis
from companion.detect.engine import (
    ACTIVE,
    CONFLICT,
    DECIDING,
    HOLD,
    IN_ENVELOPE,
    LOST,
    SPINNING,
    STALLED,
    VALID,
    sample_inputs,
)
from companion.detect.stream import Pipeline
from companion.kinds import STATES
from companion.model.predictor import Predictor

F64 = NDArray[np.float64]
B = NDArray[np.bool_]
_FAULT = STATES.index("fault")


@dataclass(frozen=True, slots=True)
class MotorTrace:
    """One motor's flight as the engine decided it.

    Attributes:
        t: (N,) the samples' times. state, reason: (N,) codes of :data:`companion.kinds.STATES`
            and ``REASONS``. stats: (C, N) the statistics compared with the thresholds (NaN
            where none). deviations: (C, N) their signed form (``raw - bias`` of a signed
            channel, common mode removed; an absolute channel's statistic). flags: (N,) the
            engine's assessment flags (``companion.detect.engine``: VALID, ACTIVE, ...).
        fault_index: the sample where the fault was confirmed, or -1. fault_channel: its
            channel (or ``stall``), "" without one. fault_side: +1 above, -1 below, 0 none.
        diagnosis: which fault and how bad.
    """

    t: F64
    state: NDArray[np.int8]
    reason: NDArray[np.int8]
    stats: F64
    deviations: F64
    flags: NDArray[np.uint32]
    fault_index: int = -1
    fault_channel: str = ""
    fault_side: int = 0
    diagnosis: Diagnosis = UNDIAGNOSED

    @property
    def fault(self) -> bool:
        return self.fault_index >= 0

    def _flag(self, bit: int) -> B:
        return np.asarray(self.flags & bit != 0, bool)

    @property
    def raw(self) -> F64:
        """The deviations, as calibration reads them: of a measuring pipeline (no bias) the
        smoothed errors themselves (:class:`companion.detect.calibration.Measured`)."""
        return self.deviations

    @property
    def active(self) -> B:
        """Samples that entered the windows (past the spool-up grace, in the envelope)."""
        return self._flag(ACTIVE)

    @property
    def spinning(self) -> B:
        """Samples of a motor to be watched (:func:`companion.detect.rules.spinning`)."""
        return self._flag(SPINNING)

    @property
    def valid(self) -> B:
        return self._flag(VALID)

    @property
    def command_lost(self) -> B:
        return self._flag(LOST)

    @property
    def in_envelope(self) -> B:
        return self._flag(IN_ENVELOPE)

    @property
    def held(self) -> B:
        return self._flag(HOLD)

    @property
    def stalled(self) -> B:
        return self._flag(STALLED)

    def monitored(self, spinning: B | None = None) -> float:
        """The fraction of spinning samples in a deciding state (NaN if none spun)."""
        spin = self.spinning if spinning is None else spinning
        n = int(np.sum(spin))
        if not n:
            return math.nan
        return float(np.sum(DECIDING[self.state] & spin)) / n


def vehicle_inputs(motors: Sequence[MotorArrays]) -> tuple[NDArray[np.void], NDArray[np.int64]]:
    """A vehicle's recordings as one engine input sequence in time order (ties: by motor, then
    by sample), and for each input the motor's sample index it came from."""
    parts = []
    index = []
    for m, a in enumerate(motors):
        rec = sample_inputs(
            a.t,
            np.full(len(a), m),
            a.throttle,
            a.measured,
            setpoint_age=a.setpoint_age,
            error_count=a.error_count,
        )
        if a.conflict is not None:
            rec["flags"][np.asarray(a.conflict, bool)] |= CONFLICT
        parts.append(rec)
        index.append(np.arange(len(a)))
    inputs = np.concatenate(parts) if parts else sample_inputs([], [], [], np.zeros((0, 4)))
    idx = np.concatenate(index) if index else np.zeros(0, np.int64)
    order = np.lexsort((idx, inputs["motor"], inputs["t"]))
    return inputs[order], idx[order]


def run_vehicle(pipeline: Pipeline, motors: Sequence[MotorArrays]) -> list[MotorTrace]:
    """Every motor of one vehicle through ``pipeline`` (fresh: one flight per Pipeline), in
    time order; one trace per motor, in the motors' order."""
    if len(motors) > pipeline.n_motors:
        raise ValueError(f"{len(motors)} motors for a pipeline of {pipeline.n_motors}")
    inputs, idx = vehicle_inputs(motors)
    result = pipeline.run(inputs, deviations=True)
    a = result.assessments
    assert result.deviations is not None  # asked for
    fault_channel: dict[int, str] = {}
    for e in result.events:
        if e.kind == "fault":
            fault_channel.setdefault(e.motor, e.signal)
    diagnoses = pipeline.diagnoses()
    out = []
    for m, arrays in enumerate(motors):
        mine = np.flatnonzero(a["motor"] == m)
        rows = np.empty(len(arrays), np.int64)
        rows[idx[mine]] = mine
        state = a["state"][rows].astype(np.int8)
        faults = np.flatnonzero(state == _FAULT)
        detail = pipeline.fault_detail(m)
        d = diagnoses[m]
        out.append(
            MotorTrace(
                t=np.asarray(arrays.t, np.float64),
                state=state,
                reason=a["reason"][rows].astype(np.int8),
                stats=result.stats[rows].T.copy(),
                deviations=result.deviations[rows].T.copy(),
                flags=a["flags"][rows].copy(),
                fault_index=int(faults[0]) if faults.size else -1,
                fault_channel=fault_channel.get(m, ""),
                fault_side=detail[1] if detail is not None else 0,
                diagnosis=d if d is not None else UNDIAGNOSED,
            )
        )
    return out


def measuring_pipeline(predictor: Predictor, config: DetectorConfig) -> Pipeline:
    """A Pipeline over ``config`` that measures: no bias and no threshold, so every deviation
    is the smoothed error itself (common mode removed) and nothing is ever confirmed: the
    statistics a calibration is fitted to."""
    chans = tuple(
        ChannelCalibration(c.name, 0.0, math.inf, 0.0, 1.0, 0.0, 0, math.inf, 0.0)
        for c in config.channels
    )
    return Pipeline(predictor, Calibration(model_fingerprint(predictor.model), config, chans))
