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

from companion.sim.physics import MotorState, Sample
from companion.sim.vehicle_params import EscParams, VehicleParams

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

    rpm, voltage, current, temp_c = _measure(
        rng, esc, state.rpm, state.voltage, state.current, state.temperature
    )
    present = rng.random(shape) >= esc.frame_loss
    errors = np.cumsum(rng.random(shape) < ERROR_RATE_PER_SAMPLE, axis=0).astype(np.int64)
    return EscTelemetry(
        t=t,
        throttle=state.throttle,
        rpm=rpm,
        voltage=voltage,
        current=current,
        temperature=temp_c,
        error_count=errors,
        present=present,
        faulted=state.faulted,
    )


def _measure(
    rng: np.random.Generator, esc: EscParams, rpm: F64, voltage: F64, current: F64, temp_c: F64
) -> tuple[F64, F64, F64, F64]:
    """Noise and the message's quantization: rpm int18, the rest float16 (kelvin)."""

    def noisy(x: F64, sd: float) -> F64:
        return x + rng.normal(0.0, sd, x.shape)

    # the ESC measures speed from commutation: below a few hundred electrical rpm (here
    # MIN_RPM mechanical) it sees none and reports 0, noise-free
    rpm_m = np.where(rpm < MIN_RPM, 0.0, noisy(rpm, esc.rpm_noise))
    current_m = noisy(current, esc.current_noise_a)  # signed: regeneration is negative
    voltage_m = noisy(voltage, esc.voltage_noise_v)
    temp_k = noisy(temp_c + KELVIN, esc.temperature_noise_c)
    return (
        np.clip(np.rint(rpm_m), -INT18_MAX - 1, INT18_MAX),
        float16(voltage_m),
        float16(current_m),
        float16(temp_k) - KELVIN,
    )


class SensorBank:
    """The ESCs' measurements one sample at a time, for simulated ESC nodes on a bus
    (:func:`sense` is the same over a whole run). Lost frames and timing are the bus's
    business there, so this gives values and error counters only."""

    def __init__(self, params: VehicleParams, shape: tuple[int, int], *, seed: int = 0) -> None:
        self.esc = params.esc
        self.rng = np.random.default_rng(seed)
        self.error_count = np.zeros(shape, np.int64)

    def read(self, sample: Sample) -> tuple[F64, F64, F64, F64, NDArray[np.int64]]:
        """rpm (int18 values), voltage, current (float16 values), temperature (degC of a
        float16 kelvin) and the error counters, each (V, M)."""
        self.error_count += self.rng.random(self.error_count.shape) < ERROR_RATE_PER_SAMPLE
        rpm, voltage, current, temp_c = _measure(
            self.rng, self.esc, sample.rpm, sample.voltage, sample.current, sample.temperature
        )
        return rpm, voltage, current, temp_c, self.error_count.copy()

    def read_one(self, sample: Sample) -> tuple[float, float, float, float, int]:
        """:meth:`read` for one ESC (a (1, 1) bank) on floats, as a simulated ESC node reads
        its motor: the same draws in the same order, the same roundings, so the same values
        (tests/test_sim_physics.py holds it to :meth:`read`); a fifth of read's time."""
        if self.error_count.shape != (1, 1):
            raise ValueError(f"read_one reads one ESC, this bank has {self.error_count.shape}")
        rng, esc = self.rng, self.esc
        if rng.random() < ERROR_RATE_PER_SAMPLE:
            self.error_count[0, 0] += 1
        rpm = float(sample.rpm[0, 0])
        rpm_m = rpm + rng.normal(0.0, esc.rpm_noise)  # drawn below MIN_RPM too, as _measure
        if rpm < MIN_RPM:
            rpm_m = 0.0
        current_m = float(sample.current[0, 0]) + rng.normal(0.0, esc.current_noise_a)
        voltage_m = float(sample.voltage[0, 0]) + rng.normal(0.0, esc.voltage_noise_v)
        temp_k = float(sample.temperature[0, 0]) + KELVIN + rng.normal(0.0, esc.temperature_noise_c)
        return (
            min(max(float(np.rint(rpm_m)), -INT18_MAX - 1.0), float(INT18_MAX)),
            _float16_one(voltage_m),
            _float16_one(current_m),
            _float16_one(temp_k) - KELVIN,
            int(self.error_count[0, 0]),
        )


def _float16_one(x: float) -> float:
    """:func:`float16` of one value."""
    return float(np.float16(min(max(x, -65504.0), 65504.0)))
