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

from companion.sim.conditions import CONDITIONS
from companion.sim.log_profiles import ProfileError, ThrottleProfile
from companion.sim.physics import simulate
from companion.sim.sensors import sense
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

    @property
    def n_rows(self) -> int:
        return len(self.columns["t"])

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
    unknown = [c for c in conditions if c not in CONDITIONS]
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
    t0 = float(profile.t[0])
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
        metadata: dict[str, Any] = {
            "source": "simulator",
            "vehicle": "X500 test stand" if mode == "bench" else "X500",
            "mode": mode,
            "propeller": cond if mode == "bench" else f"motor {faulty_motor}: {cond}",
            "condition": cond,
            "profile": profile.name,
            "seed": seed,
            "rate_hz": profile.rate_hz,
            "supply": f"bench {BENCH_SUPPLY_V} V" if mode == "bench" else "4S battery",
        }
        if onset_s is not None:
            metadata["fault_onset_s"] = t0 + onset_s
        if mode == "vehicle":
            metadata["faulty_motor"] = faulty_motor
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
