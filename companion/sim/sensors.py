"""What an ESC reports of the physics: ``uavcan.equipment.esc.Status`` at 100 Hz.

The message (thesis Listing 1) carries voltage, current and temperature (in kelvin) as
float16 and rpm as int18, so those quantizations are applied exactly (float16 of a kelvin
temperature near 300 K has a step of 0.25 K; of 15 V, 0.0078 V). On top: measurement noise,
jitter of the sample instants (the imbalance's vibration is in the physics),
status frames lost on the bus, and a rarely rising error counter. Every magnitude is a
documented field of :class:`companion.sim.vehicle_params.EscParams`.

Timestamps: each ESC samples on its own clock, a fixed phase within the period plus jitter;
the physics is evaluated on the nominal grid and the value is stamped with the jittered
time. Jitter (0.5 ms) is a twentieth of the period, so the value's own change over it is
far below the noise; what matters to the model is the jittered ``dt``, and that is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.sim.physics import MotorState
from companion.sim.vehicle_params import VehicleParams

F64 = NDArray[np.float64]
KELVIN = 273.15
INT18_MAX = (1 << 17) - 1
MIN_RPM = 60.0
"""Below this mechanical speed a sensorless ESC sees no back-EMF and reports 0 rpm; assumed."""
ERROR_RATE_PER_SAMPLE = 2e-5
"""Spontaneous ESC error-counter increments per status message (about one per 80 minutes
at 100 Hz): a healthy ESC's counter rarely moves. Assumed."""


@dataclass(frozen=True, slots=True)
class EscTelemetry:
    """Reported values, shape (N, V, M); ``present`` is False where the frame was lost."""

    t: F64
    throttle: F64
    rpm: F64
    voltage: F64
    current: F64
    temperature: F64
    error_count: NDArray[np.int64]
    present: NDArray[np.bool_]
    faulted: NDArray[np.bool_]


def float16(x: F64) -> F64:
    """Round to the nearest float16, saturating at +-65504 as the dronecan package does."""
    return np.clip(x, -65504.0, 65504.0).astype(np.float16).astype(np.float64)


def sense(state: MotorState, params: VehicleParams, *, seed: int = 0) -> EscTelemetry:
    """Turn noise-free physics into what the ESCs report.

    Args:
        state: from :func:`companion.sim.physics.simulate`.
        params: the vehicle (its ``esc`` holds the noise magnitudes).
        seed: noise, jitter, frame loss and error counters.
    """
    esc = params.esc
    rng = np.random.default_rng(seed)
    N, V, M = state.rpm.shape
    shape = (N, V, M)
    period = 1.0 / esc.sample_rate_hz
    phase = rng.uniform(0.0, period, (1, V, M))
    jitter = rng.normal(0.0, esc.timing_jitter_s, shape)
    # keep every ESC's times increasing: jitter is far below the period
    jitter = np.clip(jitter, -0.4 * period, 0.4 * period)
    t = state.t + phase + jitter

    def noisy(x: F64, sd: float) -> F64:
        return x + rng.normal(0.0, sd, shape)

    # the ESC measures speed from commutation: below a few hundred electrical rpm (here
    # MIN_RPM mechanical) it sees none and reports 0, noise-free
    rpm = np.where(state.rpm < MIN_RPM, 0.0, noisy(state.rpm, esc.rpm_noise))
    current = noisy(state.current, esc.current_noise_a)  # signed: regeneration is negative
    voltage = noisy(state.voltage, esc.voltage_noise_v)
    temp_k = noisy(state.temperature + KELVIN, esc.temperature_noise_c)

    present = rng.random(shape) >= esc.frame_loss
    errors = np.cumsum(rng.random(shape) < ERROR_RATE_PER_SAMPLE, axis=0).astype(np.int64)
    return EscTelemetry(
        t=t,
        throttle=state.throttle,
        rpm=np.clip(np.rint(rpm), -INT18_MAX - 1, INT18_MAX),
        voltage=float16(voltage),
        current=float16(current),
        temperature=float16(temp_k) - KELVIN,
        error_count=errors,
        present=present,
        faulted=state.faulted,
    )
