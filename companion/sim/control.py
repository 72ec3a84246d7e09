"""The flight controller of the simulated vehicle: PX4-shaped gains, the control allocation
(mixer) with output saturation and PX4's priorities, and the attitude and rate loops,
vectorized over vehicles.

The allocation follows PX4's ``ControlAllocationSequentialDesaturation`` with air-mode off
(``MC_AIRMODE = 0``, PX4's default): the mix is the pseudo-inverse of the rotors'
effectiveness (from their positions and spins in :class:`~companion.sim.vehicle_params.
VehicleParams`); roll and pitch are mixed with the collective first and desaturated by moving
the collective, then by shrinking roll and pitch; yaw comes last, desaturated by shrinking
yaw alone (allowed 15 % above full output) and then by lowering the collective. So a motor
that cannot give what it is asked for costs yaw first, then thrust, and roll and pitch last.
Throttle is linear in thrust (``THR_MDL_FAC = 0``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.sim.vehicle_params import VehicleParams

F64 = NDArray[np.float64]
YAW_MARGIN = 0.15
"""Headroom above full output that yaw may use before it is cut: PX4's MINIMUM_YAW_MARGIN."""


@dataclass(frozen=True)
class ControllerGains:
    """A PX4-shaped multicopter controller; values are PX4 v1.14 defaults unless noted."""

    z_p: float = 1.0
    """Altitude P (1/s): MPC_Z_P."""
    z_vel_p: float = 4.0
    """Vertical velocity P (m/s^2 per m/s): MPC_Z_VEL_P_ACC."""
    z_vel_i: float = 2.0
    """Vertical velocity I (m/s^3 per m/s): MPC_Z_VEL_I_ACC."""
    xy_p: float = 0.95
    """Horizontal position P (1/s): MPC_XY_P."""
    xy_vel_p: float = 1.8
    """Horizontal velocity P: MPC_XY_VEL_P_ACC."""
    xy_vel_i: float = 0.4
    """Horizontal velocity I: MPC_XY_VEL_I_ACC."""
    xy_vel_d: float = 0.2
    """Horizontal velocity D: MPC_XY_VEL_D_ACC."""
    tilt_max_rad: float = math.radians(45.0)
    """Largest tilt: MPC_TILTMAX_AIR."""
    att_p: float = 6.5
    """Roll and pitch angle P (1/s): MC_ROLL_P, MC_PITCH_P."""
    yaw_p: float = 2.8
    """Yaw angle P (1/s): MC_YAW_P."""
    rate_max_rad_s: float = math.radians(220.0)
    """Roll and pitch rate limit: MC_ROLLRATE_MAX."""
    yaw_rate_max_rad_s: float = math.radians(200.0)
    """Yaw rate limit: MC_YAWRATE_MAX."""
    rate_p: float = 18.0
    """Roll and pitch rate P, as angular acceleration per rate error (1/s). PX4 states it in
    normalized torque; this is the physical loop crossover, below the rotor's 1/tau (about
    17 rad/s) and about 3x the angle loop, as a tuned X500 has it; assumed."""
    rate_i: float = 24.0
    """Roll and pitch rate I (1/s^2): PX4's I/P ratio (MC_ROLLRATE_I / _P = 0.2 / 0.15)."""
    rate_d: float = 0.36
    """Roll and pitch rate D (dimensionless): PX4's D/P ratio (0.003 / 0.15 = 0.02 s)."""
    yaw_rate_p: float = 6.0
    """Yaw rate P (1/s); assumed (PX4's yaw is slower than roll and pitch)."""
    yaw_rate_i: float = 3.0
    """Yaw rate I (1/s^2): PX4's ratio MC_YAWRATE_I / _P = 0.1 / 0.2."""
    yaw_share_max: float = 0.08
    """Largest yaw differential throttle per motor: PX4 gives yaw the lowest priority and
    limits it before it can take thrust from roll and pitch; assumed."""
    thr_min: float = 0.12
    """Least collective throttle in the air and after touchdown: MPC_THR_MIN."""
    thr_max: float = 1.0
    """Most collective throttle: MPC_THR_MAX."""
    acc_hor_m_s2: float = 3.0
    """Horizontal trajectory acceleration: MPC_ACC_HOR."""
    acc_up_m_s2: float = 4.0
    """Upward trajectory acceleration: MPC_ACC_UP_MAX."""
    acc_down_m_s2: float = 3.0
    """Downward trajectory acceleration: MPC_ACC_DOWN_MAX."""
    jerk_m_s3: float = 4.0
    """Trajectory jerk limit (m/s^3): MPC_JERK_AUTO."""
    yaw_acc_rad_s2: float = math.radians(60.0)
    """Yaw-rate set-point slew (rad/s^2); assumed (PX4 auto yaw is smooth)."""
    gyro_cutoff_hz: float = 30.0
    """Gyro low-pass (Hz): IMU_GYRO_CUTOFF (30-40 Hz across PX4 versions)."""


@dataclass(frozen=True, eq=False)
class Mixer:
    """The control allocation of one airframe: throttle per unit of each demand.

    Attributes:
        roll, pitch, yaw: (M,) throttle per N m of roll, pitch and yaw torque.
        thrust: (M,) throttle per N of collective thrust.
    """

    roll: F64
    pitch: F64
    yaw: F64
    thrust: F64

    @functools.cached_property
    def inverses(self) -> tuple[F64, F64, F64, F64]:
        """:func:`_inverse` of roll, pitch, yaw and the (downward) thrust column."""
        return (
            _inverse(self.roll),
            _inverse(self.pitch),
            _inverse(self.yaw),
            _inverse(-self.thrust),
        )

    @classmethod
    def for_vehicle(
        cls, params: VehicleParams, thrust_per_throttle_n: float, yaw_moment_m: float
    ) -> Mixer:
        """The pseudo-inverse of the rotors' effectiveness at hover.

        Args:
            params: rotor positions and spins.
            thrust_per_throttle_n: dT/du of one rotor at hover (N per unit throttle).
            yaw_moment_m: reaction torque per newton of thrust (m).

        Raises:
            ValueError: positions and spins that do not match, or a geometry that cannot
                make roll, pitch, yaw and thrust independently.
        """
        pos = np.asarray(params.rotor_positions_m, np.float64)
        spin = np.asarray(params.rotor_spin, np.float64)
        if pos.shape != (spin.size, 2):
            raise ValueError("rotor_positions_m and rotor_spin must list the same rotors")
        k = thrust_per_throttle_n
        # Rows: roll (right side down is positive: a rotor at y > 0 pushing up rolls left),
        # pitch (a front rotor pitches up), yaw (reaction), thrust (up).
        effectiveness = np.stack(
            [-pos[:, 1] * k, pos[:, 0] * k, spin * yaw_moment_m * k, np.full(spin.size, k)]
        )
        if np.linalg.matrix_rank(effectiveness) < 4:
            raise ValueError("the rotors cannot control roll, pitch, yaw and thrust apart")
        mix = np.linalg.pinv(effectiveness)
        return cls(roll=mix[:, 0], pitch=mix[:, 1], yaw=mix[:, 2], thrust=mix[:, 3])


def _inverse(col: F64) -> F64:
    """1 / col, 0 where an output does not move along the column (PX4 skips those)."""
    safe = np.where(np.abs(col) > 1e-9, col, 1.0)
    out: F64 = np.where(np.abs(col) > 1e-9, 1.0 / safe, 0.0)
    return out


def desaturate(
    sp: F64,
    col: F64,
    demand: F64 | None = None,
    lo: float = 0.0,
    hi: float = 1.0,
    *,
    increase_only: bool = False,
    inverse: F64 | None = None,
) -> F64:
    """PX4's desaturateActuators along ``demand * col``: move ``sp`` (V, M) to fit [lo, hi].

    PX4's gain (computeDesaturationGain) is the sum of the largest decrease and the largest
    increase that some output needs; the move is made twice, the second time by half the
    gain, so that an output that cannot fit is shared between both limits. The direction is a
    constant mixer column ``col`` (M,) scaled per vehicle by ``demand`` (V,) (None: 1); a
    vehicle with no demand on the axis does not move. ``increase_only`` never moves against
    the demand (PX4 uses it to lower the collective, never raise it). ``inverse``: the
    column's :func:`_inverse`, if the caller keeps it.
    """
    inv = _inverse(col) if inverse is None else inverse
    for scale in (1.0, 0.5):
        k = (np.minimum(np.maximum(sp, lo), hi) - sp) * inv
        gain = scale * (np.minimum(k.min(axis=1), 0.0) + np.maximum(k.max(axis=1), 0.0))
        if demand is not None:
            gain = np.where(np.abs(demand) > 1e-12, gain, 0.0)
            if increase_only:
                gain = np.where(gain * demand >= 0.0, gain, 0.0)
        elif increase_only:
            gain = np.maximum(gain, 0.0)
        sp = sp + gain[:, None] * col
    return sp


def allocate(mixer: Mixer, torque: F64, thrust: F64) -> F64:
    """Motor throttles for torque demands (V, 3: roll, pitch, yaw, N m) and collective thrust
    (V,, N), saturated to [0, 1] with PX4's priorities (``mixAirmodeDisabled``).

    Roll, pitch and collective are mixed; a saturated output is first cured by lowering the
    collective (never raising it: air-mode off), then by cutting roll, then pitch. Yaw is
    added last and cut to fit (with 15 % headroom above full output, PX4's
    MINIMUM_YAW_MARGIN), and the collective lowered once more.

    Returns:
        (V, M) throttles in [0, 1].
    """
    down, inv = -mixer.thrust, mixer.inverses  # PX4's THRUST_Z column (z is down)
    sp = thrust[:, None] * mixer.thrust + torque[:, :1] * mixer.roll + torque[:, 1:2] * mixer.pitch
    sp = desaturate(sp, down, increase_only=True, inverse=inv[3])
    sp = desaturate(sp, mixer.roll, torque[:, 0], inverse=inv[0])
    sp = desaturate(sp, mixer.pitch, torque[:, 1], inverse=inv[1])
    sp = sp + torque[:, 2:3] * mixer.yaw
    sp = desaturate(sp, mixer.yaw, torque[:, 2], 0.0, 1.0 + YAW_MARGIN, inverse=inv[2])
    sp = desaturate(sp, down, increase_only=True, inverse=inv[3])
    out: F64 = np.minimum(np.maximum(sp, 0.0), 1.0)
    return out


__all__ = ["YAW_MARGIN", "ControllerGains", "Mixer", "allocate", "desaturate"]
