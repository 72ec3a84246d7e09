"""Per-motor state of the streaming detector (:class:`companion.detect.stream.Pipeline`), and
the pairing of a motor's ESC readings with its set-points.

A reading is paired with the newest set-point at or before it; a set-point older than the
newest one (arriving late) is ignored, and a few older ones are kept for a reading that newer
set-points overtook (:data:`SETPOINT_HISTORY`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from companion.detect.config import DetectorConfig
from companion.detect.diagnosis import UNDIAGNOSED, Diagnosis
from companion.detect.thermal import ThermalState

NAN = float("nan")
INF = float("inf")

SETPOINT_HISTORY = 16
"""Set-points kept per motor besides the newest, for a reading that the newest ones
overtook: the reading is stamped on arrival by the CAN reader and set-points from another
source (PX4's actuator outputs over MAVLink) on theirs, and a busy loop can hand over a
reading after the next set-points (seen: two at 100 Hz overtook a reading, which found no
set-point at or before it and went command_lost, restarting the motor's streams)."""


@dataclass(slots=True)
class MotorMemory:
    """What the Pipeline remembers of one motor between its readings: the smoothing windows
    and confirmation counts per channel, the set-points to pair readings with, the timers of
    the grace, the stall rule and the not-monitoring alarm, the fault once confirmed.

    Mutable and written in place on the per-reading path (the Pipeline's peers hold each
    other's ``latest`` lists): no method of it sits in that loop but the set-point pairing.
    """

    rings: list[deque[float]]
    totals: list[float]
    """Each window's running sum."""
    fresh: list[int]
    """Readings added to each running sum since it was last summed afresh."""
    latest: list[float]
    """Each window's newest smoothed value (NaN while filling or restarted)."""
    counts: list[int]
    window_t: float = NAN
    """When the windows last took a reading (a hold leaves them, and it, as they were): the
    common-mode vote's freshness, the same for every channel of the motor."""
    last_t: float = NAN
    resumed: bool = False
    """The stream started again (:meth:`OraclePipeline.resume`): the next reading is as after a
    gap."""
    setpoint_t: float = NAN
    throttle: float = NAN
    older: deque[tuple[float, float]] = field(
        default_factory=lambda: deque(maxlen=SETPOINT_HISTORY)
    )
    """(t, throttle) of the set-points before the newest, newest last."""
    errors_seen: deque[tuple[float, int]] = field(default_factory=deque)
    defined_since: float = NAN
    driven_since: float = NAN
    """Start of the run of valid, fresh readings at or above idle (the stall rule's grace)."""
    stall_count: int = 0
    prev_t: float = NAN
    prev_rpm: float = NAN
    """The previous reading's time and rpm (the load channels' acceleration)."""
    load_stale: bool = False
    """The previous reading was held: the load windows restart at the next active one."""
    torque_recent: deque[float] = field(default_factory=deque)
    """The torque errors of the last ``torque_smoothing`` active readings (the torque windows
    take their mean: batch.motor_stats)."""
    thermal: ThermalState | None = None
    """The ESC's thermal model (the thermal channels'), fed every valid reading."""
    frozen: bool = False
    undecided_since: float = NAN
    in_envelope: bool = True
    asymmetry_reported: bool = False
    intervals: list[float] = field(default_factory=list)
    rate_checked: bool = False
    faulted: bool = False
    fault_t: float | None = None
    fault_signal: str = ""
    diagnosis: Diagnosis = UNDIAGNOSED
    state: str = "starting"
    reason: str = ""
    conflict: bool = False
    """The reading being assessed is of an ESC index more than one source claims."""

    @classmethod
    def new(cls, cfg: DetectorConfig, *, thermal: bool) -> MotorMemory:
        """A motor before its first reading: empty windows for ``cfg``'s channels (and a
        thermal model if a channel reads it)."""
        n = len(cfg.channels)
        return cls(
            rings=[deque(maxlen=c.n_filt) for c in cfg.channels],
            totals=[0.0] * n,
            fresh=[0] * n,
            latest=[NAN] * n,
            counts=[0] * n,
            torque_recent=deque(maxlen=cfg.torque_smoothing),
            thermal=ThermalState(cfg.thermal) if thermal else None,
        )

    def take_setpoint(self, t: float, throttle: float) -> bool:
        """Keep a set-point stamped ``t`` (internal time) as the newest; False (ignored) if it
        is older than the newest one: the newest wins, a late one does not replace it."""
        if t < self.setpoint_t:
            return False
        if self.setpoint_t == self.setpoint_t:  # not NaN: there was one
            self.older.append((self.setpoint_t, self.throttle))
        self.setpoint_t, self.throttle = t, throttle
        return True

    def setpoint_at(self, t: float) -> tuple[float, float]:
        """(throttle, age in s) of the newest set-point at or before ``t`` (one may have
        overtaken the reading); (NaN, inf) if there is none."""
        if self.setpoint_t <= t:
            return self.throttle, t - self.setpoint_t
        for t_sp, u in reversed(self.older):
            if t_sp <= t:
                return u, t - t_sp
        return NAN, INF
