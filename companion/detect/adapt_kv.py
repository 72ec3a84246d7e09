"""The airframe's motor KV, measured on a healthy recording before an adaptation recalibrates
(:mod:`companion.detect.adapt`).

**The motors' KV is measured** before the recalibration (:func:`measured_kv`): the back-EMF
channel's common level on the recording is ``Ke_hat / Ke - 1`` of a load model whose KV is
not this airframe's, and a wrong KV is not hidden by the common-mode step (its error moves
with the load, and the motors' loads differ). The adapted calibration's load model takes
``KV / (1 + level)`` and the report says so.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Final

import numpy as np

from companion.detect.adapt_check import AdaptMotor
from companion.detect.config import DetectorConfig
from companion.detect.load import emf_errors

KV_MIN_READINGS: Final = 3000
"""A motor's back-EMF level counts toward the airframe's KV with at least this many readings
of evidence (30 s at 100 Hz)."""
KV_KEEP: Final = 0.005
"""A measured back-EMF level within this of the load model's: its KV is kept (the level of a
simulated airframe with the right constants is 0.000-0.001)."""


def measured_kv(cfg: DetectorConfig, motors: Sequence[AdaptMotor]) -> tuple[DetectorConfig, str]:
    """``cfg`` with the load model's KV measured on the recording, and a note saying so.

    The back-EMF channel compares each motor with the others, so a datasheet KV that is not
    this airframe's moves every motor alike and the common-mode step hides the level; what it
    does not hide is that the error of a wrong ``Ke`` changes with the operating point
    (the winding's ``R I_m`` against ``Ke w``), and motors in different load states then read
    differently. Measured in the benchmark's adaptation study (docs/evaluation.md: 920 KV
    motors read with the X500's 880): a common level of -0.058 and 10.8 false faults per hour
    on ``load.emf.50``, adapted or not; with the airframe's constants none. The level is
    ``Ke_hat / Ke - 1`` (:func:`companion.detect.load.emf_errors`), so the airframe's KV is
    ``KV / (1 + level)``: the median over the motors of each motor's median over its readings
    of evidence. The per-motor spread of KV stays the channel's threshold (the KV tolerance).
    Without a back-EMF channel, or with too few readings, ``cfg`` is returned unchanged.
    """
    if not any(ch.source == "load" and ch.signal == "emf" for ch in cfg.channels):
        return cfg, ""
    levels = []
    for m in motors:
        a = m.arrays
        rpm, volt, amp = a.measured[:, 0], a.measured[:, 1], a.measured[:, 2]
        e = emf_errors(rpm, volt, amp, a.throttle, cfg.load, idle_throttle=cfg.idle_throttle)
        x = e[np.isfinite(e) & (e != 0.0)]
        if x.size >= KV_MIN_READINGS:
            levels.append(float(np.median(x)))
    kv = cfg.load.kv_rpm_per_v
    if not levels:
        return cfg, (
            f"the motors' KV could not be measured (fewer than {KV_MIN_READINGS} readings of "
            f"back-EMF evidence per motor): the load model's {kv:.0f} rpm/V is kept"
        )
    level = float(np.median(levels))
    if abs(level) < KV_KEEP:
        return cfg, ""
    new = kv / (1.0 + level)
    note = (
        f"load model: the motors' back-EMF constant reads {level * 100:+.1f} % against the load "
        f"model's KV {kv:.0f} rpm/V (median of {len(levels)} motors): the adapted calibration "
        f"uses the measured KV, {new:.0f} rpm/V (a wrong KV reads differently on motors in "
        "different load states: false faults on load.emf); give --load-model with your "
        "motors' constants to check it"
    )
    return replace(cfg, load=replace(cfg.load, kv_rpm_per_v=new)), note
