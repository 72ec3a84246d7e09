"""Simulated recordings: a profile, some conditions and a seed, in one vectorized run.

Two set-ups, as in the thesis:
- ``bench``: one motor on the test stand (a bench supply), one run per condition. The
  profile's first column drives it.
- ``vehicle``: an X500 on its battery, four motors driven by a four-column profile (a
  flight-controller-like one, or a PX4 log's); the condition is fitted to ``faulty_motor``
  and the other three keep healthy propellers ("T").

Every condition of a call runs at once (one vehicle or stand each), with the same profile
and the same seed, so their differences are the condition's alone. What comes out is one
:class:`SimRecording` per condition, in the columns of the CSV recording (DESIGN.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from companion.sim.conditions import CONDITIONS, is_condition
from companion.sim.log_profiles import ProfileError, ThrottleProfile
from companion.sim.mission import Mission
from companion.sim.physics import simulate
from companion.sim.sensors import EscTelemetry, sense
from companion.sim.vehicle_params import X500, VehicleParams

Mode = Literal["bench", "vehicle"]
BENCH_SUPPLY_V = 16.0
"""The test stand's supply (V): a 4S pack's nominal-to-full range, steady."""


@dataclass(frozen=True, eq=False)
class SimRecording:
    """One recording's rows (one per motor sample, time-ordered) and its metadata."""

    columns: Mapping[str, NDArray[Any]]
    """t, motor, throttle, rpm, voltage, current, temperature, error_count, label."""
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def motor(self, i: int) -> dict[str, NDArray[Any]]:
        """The rows of motor ``i``."""
        rows = self.columns["motor"] == i
        return {k: v[rows] for k, v in self.columns.items()}


def simulate_recordings(
    profile: ThrottleProfile,
    conditions: Sequence[str],
    *,
    mode: Mode = "bench",
    onset_s: float | None = None,
    seed: int = 0,
    params: VehicleParams = X500,
    faulty_motor: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> list[SimRecording]:
    """Simulate ``profile`` once per condition.

    Args:
        profile: set-points; ``bench`` uses its first column, ``vehicle`` needs
            ``params.n_motors`` columns.
        conditions: names from :data:`companion.sim.conditions.CONDITIONS`.
        mode: ``bench`` or ``vehicle``.
        onset_s: when the condition appears (seconds from the profile's start); None = from
            the start. Before it the motor runs a healthy propeller ("T").
        seed: physics phases, sensor noise, jitter, frame loss.
        params: the vehicle.
        faulty_motor: ``vehicle`` only: the motor that gets the condition.
        progress: passed to :func:`companion.sim.physics.simulate`.

    Raises:
        ValueError: an unknown condition, or a profile that does not fit the mode.
    """
    unknown = [c for c in conditions if not is_condition(c)]
    if unknown or not conditions:
        raise ValueError(f"unknown conditions {unknown}; known: {', '.join(CONDITIONS)}")
    V = len(conditions)
    if mode == "bench":
        M = 1
        u = np.broadcast_to(profile.throttle[:, None, :1], (profile.n_samples, V, 1))
        inflow = getattr(profile, "inflow", None)
        axial = None if inflow is None else np.broadcast_to(inflow[:, None, :1], u.shape)
        params = params.with_bench_supply(BENCH_SUPPLY_V)
        table = [[c] for c in conditions]
        onset = np.full((V, 1), np.nan if onset_s is None else onset_s)
    elif mode == "vehicle":
        M = params.n_motors
        if profile.n_motors != M:
            raise ProfileError(
                f"profile {profile.name!r} has {profile.n_motors} motors; a vehicle run needs {M}"
            )
        if not 0 <= faulty_motor < M:
            raise ValueError(f"faulty_motor must be 0..{M - 1}, got {faulty_motor}")
        u = np.broadcast_to(profile.throttle[:, None, :], (profile.n_samples, V, M))
        inflow = getattr(profile, "inflow", None)
        axial = None if inflow is None else np.broadcast_to(inflow[:, None, :], u.shape)
        table = [["T"] * M for _ in conditions]
        onset = np.full((V, M), np.nan)
        for v, c in enumerate(conditions):
            table[v][faulty_motor] = c
            onset[v, faulty_motor] = np.nan if onset_s is None else onset_s
    else:
        raise ValueError(f"mode must be 'bench' or 'vehicle', got {mode!r}")
    state = simulate(
        params,
        u,
        table,
        rate_hz=profile.rate_hz,
        onset_s=onset,
        axial_speed=axial,
        seed=seed,
        progress=progress,
    )
    tel = sense(state, params, seed=seed + 1_000_003)
    base: dict[str, Any] = {
        "source": "simulator",
        "vehicle": "X500 test stand" if mode == "bench" else "X500",
        "mode": mode,
        "profile": profile.name,
        "seed": seed,
        "rate_hz": profile.rate_hz,
        "supply": f"bench {BENCH_SUPPLY_V} V" if mode == "bench" else "4S battery",
    }
    if mode == "vehicle":
        # played set-points: the flight controller (if any) never saw the damage
        base["loop"] = "open"
    return _recordings(
        tel,
        table,
        conditions,
        base,
        t0=float(profile.t[0]),
        onset_s=onset_s,
        faulty_motor=faulty_motor if mode == "vehicle" else None,
    )


def simulate_closed_loop_recordings(
    mission: Mission,
    conditions: Sequence[str],
    *,
    duration_s: float,
    onset_s: float | None = None,
    seed: int = 0,
    params: VehicleParams = X500,
    faulty_motor: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> list[SimRecording]:
    """Fly ``mission`` closed loop once per condition (:mod:`companion.sim.closed_loop`).

    Every vehicle flies the same mission, wind and noise (``seed``); the condition is on
    ``faulty_motor``, the others keep "T". The flight controller answers the damage, so the
    set-points differ between conditions from the onset on. Arguments as
    :func:`simulate_recordings`'.

    Raises:
        ValueError: an unknown condition or motor.
    """
    from companion.sim.closed_loop import ClosedLoop  # noqa: PLC0415 (a heavy import)

    unknown = [c for c in conditions if not is_condition(c)]
    if unknown or not conditions:
        raise ValueError(f"unknown conditions {unknown}; known: {', '.join(CONDITIONS)}")
    V, M = len(conditions), params.n_motors
    if not 0 <= faulty_motor < M:
        raise ValueError(f"faulty_motor must be 0..{M - 1}, got {faulty_motor}")
    table = [["T"] * M for _ in conditions]
    onset = np.full((V, M), np.nan)
    for v, c in enumerate(conditions):
        table[v][faulty_motor] = c
        onset[v, faulty_motor] = np.nan if onset_s is None else onset_s
    loop = ClosedLoop(
        [mission] * V,
        table,
        duration_s=duration_s,
        params=params,
        onset_s=onset,
        seeds=[seed] * V,
        motor_seed=seed,
    )
    result = loop.run(round(duration_s * loop.rate_hz), progress=progress, vehicle_state=False)
    tel = sense(result.motors, params, seed=seed + 1_000_003)
    base: dict[str, Any] = {
        "source": "simulator",
        "vehicle": "X500",
        "mode": "vehicle",
        "profile": f"flight_{mission.name}",
        "seed": seed,
        "rate_hz": loop.rate_hz,
        "supply": "4S battery",
        "loop": "closed",
    }
    # a vehicle that could not fly its damage (a quadrotor's lost rotor) says when it fell
    extra = [
        {} if np.isnan(c) else {"crashed_at_s": float(c)} for c in result.crashed_at_s.tolist()
    ]
    return _recordings(
        tel,
        table,
        conditions,
        base,
        t0=0.0,
        onset_s=onset_s,
        faulty_motor=faulty_motor,
        extra=extra,
    )


def _recordings(
    tel: EscTelemetry,
    table: list[list[str]],
    conditions: Sequence[str],
    base: Mapping[str, Any],
    *,
    t0: float,
    onset_s: float | None,
    faulty_motor: int | None,
    extra: Sequence[Mapping[str, Any]] | None = None,
) -> list[SimRecording]:
    """One :class:`SimRecording` per vehicle of ``tel``, rows time-ordered."""
    M = tel.rpm.shape[2]
    out: list[SimRecording] = []
    for v, cond in enumerate(conditions):
        cols: dict[str, list[NDArray[Any]]] = {k: [] for k in _COLUMNS}
        for m in range(M):
            keep = tel.present[:, v, m]
            n = int(keep.sum())
            label = np.where(tel.faulted[keep, v, m], table[v][m], "T")
            cols["t"].append(tel.t[keep, v, m] + t0)
            cols["motor"].append(np.full(n, m, np.int64))
            cols["throttle"].append(tel.throttle[keep, v, m])
            cols["rpm"].append(tel.rpm[keep, v, m])
            cols["voltage"].append(tel.voltage[keep, v, m])
            cols["current"].append(tel.current[keep, v, m])
            cols["temperature"].append(tel.temperature[keep, v, m])
            cols["error_count"].append(tel.error_count[keep, v, m])
            cols["label"].append(label.astype("<U16"))
        merged = {k: np.concatenate(vs) for k, vs in cols.items()}
        order = np.lexsort((merged["motor"], merged["t"]))
        metadata: dict[str, Any] = dict(base)
        metadata["propeller"] = cond if faulty_motor is None else f"motor {faulty_motor}: {cond}"
        metadata["condition"] = cond
        if onset_s is not None:
            metadata["fault_onset_s"] = t0 + onset_s
        if faulty_motor is not None:
            metadata["faulty_motor"] = faulty_motor
        if extra is not None:
            metadata.update(extra[v])
        out.append(SimRecording({k: v[order] for k, v in merged.items()}, metadata))
    return out


_COLUMNS = (
    "t",
    "motor",
    "throttle",
    "rpm",
    "voltage",
    "current",
    "temperature",
    "error_count",
    "label",
)
