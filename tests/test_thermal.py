"""The thermal signature (companion.detect.thermal): the ESC's temperature against its losses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.detect.config import Channel, DetectorConfig
from companion.detect.diagnosis import diagnose
from companion.detect.thermal import ThermalModel, ThermalState, thermal_errors
from companion.errors import ConfigError
from companion.sim.vehicle_params import X500


def test_the_default_constants_are_the_simulated_x500s() -> None:
    esc, m = X500.esc, ThermalModel()
    assert m.resistance_k_per_w == esc.thermal_resistance_k_per_w
    assert m.capacity_j_per_k == esc.thermal_capacity_j_per_k
    assert m.loss_fraction == pytest.approx(1.0 - esc.efficiency)


def _esc(
    r_th: float, n: int = 30_000, dt: float = 0.01, power_w: float = 150.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An ESC heated by a constant bus power, integrated finely (ten steps per reading)."""
    m = ThermalModel()
    t = np.arange(n) * dt
    temp = np.empty(n)
    x = 15.0
    for k in range(n):
        temp[k] = x
        for _ in range(10):
            x += dt / 10 * (m.loss_fraction * power_w - (x - 15.0) / r_th) / m.capacity_j_per_k
    volt = np.full(n, 15.0)
    return t, volt, volt * 0 + power_w / 15.0, temp, np.ones(n, bool)


def test_a_healthy_esc_reads_zero_and_a_hot_one_warms_beyond_its_losses() -> None:
    model = ThermalModel()
    healthy = thermal_errors(*_esc(6.0), model=model)
    hot = thermal_errors(*_esc(18.0), model=model)
    # after 300 s at 150 W: 4.5 W into 6 K/W is 23 K of rise; the model explains it to 0.05 K
    assert np.nanmax(np.abs(healthy)) < 0.05
    assert healthy[-1] == pytest.approx(0.0, abs=0.02)
    # the hot ESC heats at the same rate at first (the rate is the loss over the capacity)
    # and departs as it warms: more than 10 K after 300 s
    assert abs(hot[100]) < 0.01
    assert hot[6000] > 0.5
    assert hot[-1] > 10.0
    assert np.all(np.diff(hot[1000:]) > -1e-9)


def test_one_reading_equals_the_arrays() -> None:
    rng = np.random.default_rng(3)
    n = 4000
    t = np.cumsum(rng.choice([0.01, 0.009, 0.011, 0.02], n))
    t[1500:] += 2.0  # a gap longer than reset_gap_s: the model restarts, keeps its ambient
    t[2200] = t[2199] - 0.004  # a reading stamped before the one before: no step
    volt = 15.0 + rng.normal(0, 0.2, n)
    amp = np.abs(8.0 + rng.normal(0, 2, n))
    temp = 20.0 + np.cumsum(rng.normal(0.002, 0.02, n))
    valid = rng.random(n) > 0.02
    valid[:5] = False  # before the first valid reading: NaN
    model = ThermalModel(smoothing_s=2.0)
    arrays = thermal_errors(t, volt, amp, temp, valid, model)
    assert np.isnan(arrays[:5]).all()
    state = ThermalState(model)
    one = []
    for k in range(n):
        one.append(state.push(t[k], volt[k], amp[k], temp[k]) if valid[k] else state.error)
    np.testing.assert_allclose(np.array(one), arrays, rtol=1e-9, atol=1e-9, equal_nan=True)
    # restarted at the gap: the error is 0 at the first reading after it
    first_after = 1500 + int(np.argmax(valid[1500:]))
    assert arrays[first_after] == 0.0
    assert np.isfinite(arrays[5:]).all()


def test_bad_constants_and_channels_are_refused() -> None:
    for kw in (
        {"loss_fraction": -0.1},
        {"resistance_k_per_w": 0.0},
        {"capacity_j_per_k": -1.0},
        {"smoothing_s": 0.0},
        {"reset_gap_s": 100.0},
    ):
        with pytest.raises(ConfigError, match="thermal model"):
            ThermalModel(**kw)
    with pytest.raises(ConfigError, match="thermal source"):
        Channel("thermal", "power", 50, signed=True).check()
    with pytest.raises(ConfigError, match="thermal source"):
        Channel("thermal", "temperature", 50, signed=False).check()


def test_the_thermal_constants_go_through_the_calibration_file() -> None:
    cfg = DetectorConfig(thermal=ThermalModel(resistance_k_per_w=4.0))
    again = DetectorConfig.from_json(cfg.to_json())
    assert again.thermal == cfg.thermal
    old = cfg.to_json()
    del old["thermal"]  # a file written before the thermal channel: the defaults
    assert DetectorConfig.from_json(old).thermal == ThermalModel()


def test_a_thermal_fault_is_the_escs_on_its_hot_side_only() -> None:
    chans = DetectorConfig().channels
    name = "thermal.temperature.50"
    assert name in [c.name for c in chans]
    dev = [math.nan] * len(chans)
    taus = [0.1] * len(chans)
    # whatever the load channels read at that moment (a rotor channel's rule must not win)
    dev[[c.name for c in chans].index("load.torque.150")] = 0.2
    assert diagnose(chans, name, 1, dev, taus).kind == "esc_over_temperature"
    assert diagnose(chans, name, -1, dev, taus).kind == "unknown"
