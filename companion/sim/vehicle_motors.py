"""The motors of one vehicle, shared by its simulated ESC nodes.

A :class:`~companion.sitl.esc_nodes.SimEscNode` steps a motor of its own on a bench supply by
default. Given a :class:`MotorSource`, the nodes of one vehicle step one shared set of
motors instead, once per ESC period, so a rig or a mock vehicle sees what
``companion dataset sim`` simulates:

- :class:`VehicleMotors`: the vehicle's motors on its one battery (the sag of one is seen by
  all), driven by the commands the nodes hear on the bus (a real or simulated flight
  controller elsewhere);
- :class:`ClosedLoopMotors`: a vehicle of a :class:`~companion.sim.closed_loop.ClosedLoop`,
  whose own flight controller flies it: the nodes report its motors and the throttles it
  commands (a mock vehicle, paced by the nodes' clock: real time on a wall clock, as fast as
  possible on a virtual one).

The first node to ask for period ``k`` steps the motors with the newest throttle of every
node (the others' from their last period, at most one period old, as on a real bus).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from companion.sim.closed_loop import ClosedLoop
from companion.sim.physics import MotorBank, Sample
from companion.sim.vehicle_params import X500, VehicleParams


class MotorSource(Protocol):
    """What an ESC node asks of shared motors."""

    def sample(self, motor: int, throttle: float, k: int) -> tuple[Sample, float]:
        """Motor ``motor``'s state at the end of period ``k`` (arrays (1, 1)) and the
        throttle it ran at, given the node's throttle for the period."""
        ...


def _column(s: Sample, v: int, m: int) -> Sample:
    def one(a: NDArray[np.generic]) -> NDArray[np.generic]:
        return a[v : v + 1, m : m + 1]

    return Sample(
        t=s.t,
        rpm=one(s.rpm),  # type: ignore[arg-type]
        voltage=one(s.voltage),  # type: ignore[arg-type]
        current=one(s.current),  # type: ignore[arg-type]
        temperature=one(s.temperature),  # type: ignore[arg-type]
        thrust=one(s.thrust),  # type: ignore[arg-type]
        faulted=one(s.faulted),  # type: ignore[arg-type]
        torque=None if s.torque is None else one(s.torque),  # type: ignore[arg-type]
    )


class VehicleMotors:
    """A vehicle's motors on its battery, driven by the throttles its nodes hear.

    Args:
        params: the vehicle (its battery, not a bench supply).
        conditions: one per motor (default all "T").
        onset_s: per motor, when its condition appears (None: from the start).
        seed: the rotors' phases.
        rate_hz: the ESC period (default the ESC parameters').
    """

    def __init__(
        self,
        params: VehicleParams = X500,
        conditions: Sequence[str] | None = None,
        *,
        onset_s: Sequence[float | None] | None = None,
        seed: int = 0,
        rate_hz: float | None = None,
    ) -> None:
        M = params.n_motors
        names = list(conditions) if conditions is not None else ["T"] * M
        onset = None
        if onset_s is not None:
            onset = np.array([[np.nan if o is None else o for o in onset_s]], np.float64)
        rate = params.esc.sample_rate_hz if rate_hz is None else rate_hz
        self.bank = MotorBank(params, [names], rate_hz=rate, onset_s=onset, seed=seed)
        self.throttle = np.zeros(M)
        self._last: Sample | None = None

    def sample(self, motor: int, throttle: float, k: int) -> tuple[Sample, float]:
        self.throttle[motor] = throttle
        while self.bank.k <= k:
            self._last = self.bank.step(self.throttle[None, :])
        assert self._last is not None
        return _column(self._last, 0, motor), throttle


class ClosedLoopMotors:
    """Vehicle ``vehicle`` of a closed loop, flown by its own controller (the throttle the
    nodes hear is ignored: the simulated flight controller is the one commanding)."""

    def __init__(self, loop: ClosedLoop, vehicle: int = 0) -> None:
        self.loop, self.vehicle = loop, vehicle
        self._last: Sample | None = None

    def sample(self, motor: int, throttle: float, k: int) -> tuple[Sample, float]:
        del throttle  # the loop's controller commands
        while self.loop.step_i <= k:
            self._last = self.loop.step()
        assert self._last is not None
        return _column(self._last, self.vehicle, motor), float(self.loop.u[self.vehicle, motor])


__all__ = ["ClosedLoopMotors", "MotorSource", "VehicleMotors"]
