"""The compiled detector engine's Python side: its configuration, parsed once from a model and
a calibration, and its records as NumPy dtypes.

The engine (``cext/cmp_engine.h``) is the one place the detector decides: the live service,
replay, the demo and the evaluations all reach it, through :class:`companion.detect.stream.Pipeline`
one input at a time or through :meth:`Pipeline.run <companion.detect.stream.Pipeline.run>` for
whole arrays. Both are the same C call; :mod:`companion.detect.oracle` is the same rules in
Python, for the tests.

The configuration is a dict of scalars by the names the engine exports
(``companion._rnn.ENGINE_PARAMS``) and a channel list; the engine gives both back as it holds
them (:func:`engine_config` and ``Engine.params()`` round-trip, a test holds them equal).
The record layouts (inputs, assessments, events) are the C structs'; their offsets come from
the module (``ENGINE_LAYOUT``), the field types are written here once, and a test checks that
the two describe the same bytes.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import _rnn
from companion.detect.arrays import FREE_RUN_OUTPUTS, MIN_OTHERS
from companion.detect.calibration import Calibration
from companion.detect.config import SIGNAL_INDEX, SOURCE_CODE
from companion.detect.load import LoadConstants
from companion.detect.thermal import step_constants
from companion.errors import InputError
from companion.kinds import DECIDING_STATES, STATES
from companion.model.predictor import Predictor, closed_loop_mask

ERROR_HISTORY_MARGIN: Final = 16.0
"""The error-counter entries kept per motor cover ``error_window_s`` at this many times the
model's reading rate (and 64 more): a faster stream drops its oldest entries early, counted in
``counters["error_history_full"]``, and is a ``rate_mismatch`` anyway."""


def _dtype(name: str, formats: dict[str, str | tuple[str, int]]) -> np.dtype[np.void]:
    size, offsets = _rnn.ENGINE_LAYOUT[name]
    names = list(offsets)
    return np.dtype(
        {
            "names": names,
            "formats": [formats[n] for n in names],
            "offsets": [offsets[n] for n in names],
            "itemsize": size,
        }
    )


INPUT_DTYPE: Final = _dtype(
    "input",
    {
        "t": "f8",
        "throttle": "f8",
        "age": "f8",
        "rpm": "f8",
        "voltage": "f8",
        "current": "f8",
        "temperature": "f8",
        "error_count": "i8",
        "kind": "i4",
        "motor": "i4",
        "flags": "u4",
        "node": "i4",
    },
)
"""One input (``cmp_input``): a reading, a paired sample, a set-point or a tick."""
ASSESSMENT_DTYPE: Final = _dtype(
    "assessment",
    {
        "t": "f8",
        "throttle": "f8",
        "age": "f8",
        "predicted": ("f8", 4),
        "free_run": ("f8", 4),
        "errors": ("f8", 3),
        "motor": "i4",
        "state": "i4",
        "reason": "i4",
        "n_events": "i4",
        "flags": "u4",
    },
)
"""What the engine concluded from one reading (``cmp_assessment``)."""
EVENT_DTYPE: Final = _dtype(
    "event",
    {
        "t": "f8",
        "value": "f8",
        "threshold": "f8",
        "motors": "u8",
        "motor": "i4",
        "kind": "i4",
        "signal": "i4",
        "reason": "i4",
    },
)
"""An event entered (``cmp_event``)."""

READING: Final = _rnn.IN_READING
SAMPLE: Final = _rnn.IN_SAMPLE
SETPOINT: Final = _rnn.IN_SETPOINT
SETPOINT_ELSEWHERE: Final = _rnn.IN_SETPOINT_ELSEWHERE
TICK: Final = _rnn.IN_TICK
HAS_ERROR_COUNT: Final = _rnn.INF_ERROR_COUNT
CONFLICT: Final = _rnn.INF_CONFLICT
NODE_CHANGED_FLAG: Final = _rnn.INF_NODE_CHANGED
BAD_COUNT: Final = _rnn.INF_BAD_COUNT
VALID: Final = _rnn.AF_VALID
"""Assessment flags: what a reading was to the rules (``cmp_engine.h`` ``CMP_AF_*``)."""
LOST: Final = _rnn.AF_LOST
IN_ENVELOPE: Final = _rnn.AF_ENVELOPE
ACTIVE: Final = _rnn.AF_ACTIVE
HOLD: Final = _rnn.AF_HOLD
SPINNING: Final = _rnn.AF_SPINNING
GAP: Final = _rnn.AF_GAP
ABSTAINED: Final = _rnn.AF_ABSTAINED
STALLED: Final = _rnn.AF_STALLED

DECIDING: Final = np.array([s in DECIDING_STATES for s in STATES])
"""By the engine's state code: a deciding state (:data:`companion.kinds.DECIDING_STATES`)."""

Params = dict[str, object]
ChannelTuple = tuple[int, int, int, bool, bool, float, float]


def engine_config(
    predictor: Predictor, calibration: Calibration, n_motors: int
) -> tuple[Params, list[ChannelTuple]]:
    """The engine's params and channels for ``predictor``'s model, ``calibration``'s detector
    and ``n_motors`` motors: every value the decisions read, parsed once here."""
    cfg = calibration.config
    model = predictor.model
    period = float(model.sample_period_s)
    common = n_motors >= 1 + MIN_OTHERS
    channels: list[ChannelTuple] = [
        (
            SOURCE_CODE[c.source],
            SIGNAL_INDEX[c.signal],
            int(c.n_filt),
            bool(c.signed),
            bool(c.common_mode and common),
            float(bias),
            float(tau),
        )
        for c, bias, tau in zip(cfg.channels, calibration.bias, calibration.thresholds, strict=True)
    ]
    envelope = dict(model.envelope)
    cols, lows, highs = [0, 0], [math.nan, math.nan], [math.nan, math.nan]
    n_env = 0
    for key, col in (("throttle", -1), ("voltage", 1)):
        if key in envelope:
            lo, hi = envelope[key]
            pad = cfg.envelope_margin * (hi - lo)
            cols[n_env], lows[n_env], highs[n_env] = col, lo - pad, hi + pad
            n_env += 1
    ranges = (cfg.rpm_range, cfg.voltage_range, cfg.current_range, cfg.temperature_range)
    load = LoadConstants.of(cfg.load)
    loss_c, inv_rc, th_tau, th_reset, th_settle = step_constants(cfg.thermal)
    history = math.ceil(cfg.error_window_s / period * ERROR_HISTORY_MARGIN) + 64
    params: Params = {
        "n_motors": int(n_motors),
        "sample_period_s": period,
        "input_filter": int(model.input_filter),
        "max_gap_s": 3.0 * period,
        "idle_throttle": float(cfg.idle_throttle),
        "rpm_floor": float(cfg.rpm_floor),
        "power_floor_w": float(cfg.power_floor_w),
        "setpoint_timeout_s": float(cfg.setpoint_timeout_s),
        "telemetry_timeout_s": float(cfg.telemetry_timeout_s),
        "not_monitoring_s": float(cfg.not_monitoring_s),
        "clock_step_s": float(cfg.clock_step_s),
        "spool_up_s": float(cfg.spool_up_s),
        "common_cause_window_s": float(cfg.common_cause_window_s),
        "stall_rpm": float(cfg.stall_rpm),
        "stall_throttle": float(cfg.stall_throttle),
        "error_window_s": float(cfg.error_window_s),
        "confirm_samples": int(cfg.confirm_samples),
        "error_jump": int(cfg.error_jump),
        "torque_smoothing": int(cfg.torque_smoothing),
        "free_run_horizon": int(cfg.free_run_horizon),
        "free_run_outputs": closed_loop_mask(FREE_RUN_OUTPUTS),
        "range_lo": tuple(float(r[0]) for r in ranges),
        "range_hi": tuple(float(r[1]) for r in ranges),
        "n_env": n_env,
        "env_col": tuple(cols),
        "env_lo": tuple(lows),
        "env_hi": tuple(highs),
        "envelope_throttle_hi": float(envelope.get("throttle", (math.nan, math.nan))[1]),
        "ld_ke": load.ke,
        "ld_resistance": load.resistance,
        "ld_efficiency": load.efficiency,
        "ld_friction": load.friction,
        "ld_viscous": load.viscous,
        "ld_inertia": load.inertia,
        "ld_k_q": load.k_q,
        "ld_floor_rad_s": load.floor_rad_s,
        "ld_min_throttle": load.min_throttle,
        "ld_period": load.period,
        "th_loss_c": loss_c,
        "th_inv_rc": inv_rc,
        "th_tau": th_tau,
        "th_reset": th_reset,
        "th_settle": th_settle,
        "error_history": int(min(history, 1 << 20)),
    }
    return params, channels


def sample_inputs(
    t: ArrayLike,
    motor: ArrayLike,
    throttle: ArrayLike,
    measured: ArrayLike,
    *,
    setpoint_age: ArrayLike | None = None,
    error_count: ArrayLike | None = None,
) -> NDArray[np.void]:
    """Paired readings (``SAMPLE`` inputs) from columns, in the order given: time (s), motor,
    the set-point, (n, 4) rpm, V, A, degC, and optionally the set-point's age (default 0, as
    the simulator's) and the ESC's error counter.

    Raises:
        InputError: the columns' lengths differ (each is named).
    """
    t_ = np.asarray(t, np.float64)
    cols = {
        "motor": np.asarray(motor),
        "throttle": np.asarray(throttle, np.float64),
        "measured": np.asarray(measured, np.float64).reshape(-1, 4),
    }
    if setpoint_age is not None:
        cols["setpoint_age"] = np.asarray(setpoint_age, np.float64)
    if error_count is not None:
        cols["error_count"] = np.asarray(error_count, np.int64)
    for name, col in cols.items():
        if len(col) != len(t_):
            raise InputError(f"sample_inputs: {name} has {len(col)} rows, t has {len(t_)}")
    out = np.zeros(len(t_), INPUT_DTYPE)
    out["kind"] = SAMPLE
    out["t"] = t_
    out["motor"] = cols["motor"]
    out["throttle"] = cols["throttle"]
    for k, name in enumerate(("rpm", "voltage", "current", "temperature")):
        out[name] = cols["measured"][:, k]
    out["age"] = cols.get("setpoint_age", 0.0)
    out["node"] = -1
    if "error_count" in cols:
        out["error_count"] = cols["error_count"]
        out["flags"] = HAS_ERROR_COUNT
    return out
