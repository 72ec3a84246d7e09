"""Thresholds with a known false-alarm rate, set from healthy data (the calibration file).

Method (docs/evaluation.md has the derivation and its check on independent data):

1. Run the detector without thresholds over healthy recordings (:mod:`companion.detect.batch`).
   A signed channel's bias is the median of its smoothed error over all active samples (the
   model's own offset on this airframe); its statistic is ``|smoothed - bias|``.
2. A channel confirms a fault when its statistic stays above the threshold for
   ``confirm_samples`` samples, i.e. when the minimum over the last ``confirm_samples``
   samples exceeds it. That rolling minimum is the *confirmation statistic*.
3. Per motor, the active time is cut into blocks of ``block_s`` (10 s); each block's maximum
   confirmation statistic is one observation. Block maxima follow a generalized extreme-value
   law; its parameters are estimated by probability-weighted moments (Hosking, Wallis and
   Wood 1985), with the shape clamped to the Gumbel case when the fit says the tail is
   bounded: the fit may make the tail heavier, never lighter than exponential.
4. The target (default one confirmed false fault per 1,000 flight hours per vehicle) is shared
   equally among the vehicle's motors and the channels (a union bound), giving a per-block
   exceedance probability ``p = rate * block_h / (motors * channels)``; the threshold is the
   fitted law's ``1 - p`` quantile.
5. A back-EMF channel's threshold (``load.emf.N``) is at least the airframe's KV tolerance
   (``LoadModel.kv_tolerance``, :func:`channel_floor`): healthy motors of one airframe differ
   in KV by a few per cent, which a channel that compares motors reads as a steady offset,
   and simulated motors do not differ at all (their fitted threshold is a tenth of it).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.detect.arrays import MIN_OTHERS, MotorArrays
from companion.detect.config import DetectorConfig
from companion.errors import CompanionError
from companion.model.format import Model

CALIBRATION_FORMAT: Final = "companion-calibration/1"
OBSERVED_CAP_RATIO: Final = 5.0
"""A vehicle calibration's threshold is at most this many times the largest healthy
confirmation statistic of its stratum (``CalibrationData.fit``'s ``cap_ratio``): beyond it the
probability-weighted-moment fit is extrapolating a tail so heavy (shape at or near the
estimator's limit, -0.5) that its quantile says more about the estimator than the data; the
false-fault rate then rests on the cap, and the benchmark on independent hours is its check.
With a light tail (Gumbel) over thousands of blocks the quantile is 2-4 times the maximum, so
the cap binds only heavy fits."""
MIN_BLOCKS: Final = 100
"""Fewer healthy blocks than this (1,000 s of active motor time at 10 s) cannot be fitted."""
F64 = NDArray[np.float64]


class CalibrationError(CompanionError, ValueError):
    """A calibration file or calibration data that cannot be used; the message says why."""


def channel_floor(cfg: DetectorConfig, signal: str) -> float:
    """The smallest threshold a channel of this signal may have (module docstring, 5): the
    KV tolerance for ``emf``, else 0."""
    return cfg.load.kv_tolerance if signal == "emf" else 0.0


def model_fingerprint(model: Model) -> str:
    """sha256 of the model's weights, standardization and shape: what thresholds belong to."""
    h = hashlib.sha256()
    h.update(json.dumps([model.arch, model.n_hist, list(model.hidden)]).encode())
    for key, arr in sorted(model.arrays().items()):
        h.update(key.encode())
        h.update(np.ascontiguousarray(arr, np.float32).tobytes())
    return h.hexdigest()


@dataclass(frozen=True, slots=True)
class ChannelCalibration:
    """One channel's bias, threshold and the fit behind it."""

    name: str
    bias: float
    threshold: float
    gev_shape: float
    gev_scale: float
    gev_location: float
    n_blocks: int
    observed_max: float
    p_block: float


@dataclass(frozen=True, slots=True)
class Calibration:
    """Thresholds of a detector config for one model on one airframe."""

    model_sha256: str
    config: DetectorConfig
    channels: tuple[ChannelCalibration, ...]
    data: Mapping[str, Any] = field(default_factory=dict)

    @property
    def bias(self) -> list[float]:
        return [c.bias for c in self.channels]

    @property
    def thresholds(self) -> list[float]:
        return [c.threshold for c in self.channels]

    def check_model(self, model: Model, where: str = "calibration") -> None:
        """Raises CalibrationError unless these thresholds were made for ``model``."""
        have = model_fingerprint(model)
        if have != self.model_sha256:
            raise CalibrationError(
                f"{where} was made for model {self.model_sha256[:12]}..., not this one "
                f"({have[:12]}...): recalibrate with 'companion train adapt'"
            )

    def to_json(self) -> dict[str, Any]:
        return {
            "format": CALIBRATION_FORMAT,
            "model_sha256": self.model_sha256,
            "config": self.config.to_json(),
            "channels": [
                {k: getattr(c, k) for k in ChannelCalibration.__slots__} for c in self.channels
            ],
            "data": dict(self.data),
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any], where: str = "calibration") -> Calibration:
        if not isinstance(d, Mapping) or d.get("format") != CALIBRATION_FORMAT:
            got = d.get("format") if isinstance(d, Mapping) else type(d).__name__
            raise CalibrationError(f"{where}: not a {CALIBRATION_FORMAT} file (format {got!r})")
        try:
            config = DetectorConfig.from_json(d["config"])
            channels = tuple(ChannelCalibration(**c) for c in d["channels"])
            cal = cls(str(d["model_sha256"]), config, channels, dict(d.get("data", {})))
        except (KeyError, TypeError, CompanionError) as exc:
            raise CalibrationError(f"{where}: malformed: {exc}") from exc
        names = [c.name for c in config.channels]
        if [c.name for c in channels] != names:
            raise CalibrationError(
                f"{where}: thresholds for {[c.name for c in channels]}, config watches {names}"
            )
        for c in channels:
            if not (math.isfinite(c.threshold) and c.threshold > 0 and math.isfinite(c.bias)):
                raise CalibrationError(f"{where}: channel {c.name} has threshold {c.threshold}")
        return cal

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write atomically (a crash leaves the old file or the new one, never half)."""
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=2, allow_nan=False) + "\n")
        os.replace(tmp, p)
        return p


def check_motor_count(calibration: Calibration, n_motors: int, where: str = "calibration") -> None:
    """Raises CalibrationError unless ``calibration`` can watch a vehicle of ``n_motors``.

    A common-mode channel subtracts the median of the other motors' values, which needs at
    least ``1 + MIN_OTHERS`` (3) motors; below that the detector runs it without the step
    (``Channel.common_mode``). Its threshold is only right for the statistic it was fitted
    on: a calibration fitted on vehicles (config ``n_motors`` >= 3: with the common mode
    removed) used for fewer motors would judge the raw statistic by the common-mode
    threshold, and one fitted on a stand (``n_motors`` < 3: without the step) used for a
    vehicle would judge the common-mode statistic by the stand's. Both are refused. A
    calibration without common-mode channels fits any count.
    """
    need = 1 + MIN_OTHERS
    common = [c.name for c in calibration.config.channels if c.common_mode]
    fitted = calibration.config.n_motors
    if not common or (fitted >= need) == (n_motors >= need):
        return
    names = ", ".join(common)
    if fitted >= need:
        raise CalibrationError(
            f"{where}: channels {names} remove the common mode (the median of the other "
            f"motors) and need at least {need} motors; their thresholds were fitted on "
            f"vehicles of {fitted} motors with that step, and with {n_motors} motor(s) the "
            "detector would run them without it against those thresholds. For a test stand "
            "or a single ESC make a calibration for it: 'companion train adapt RECORDING.csv "
            "-o stand.calibration.json' on a known-healthy recording of the motor(s) fits "
            f"these channels without the common-mode step (n_motors {n_motors}); or use a "
            f"calibration made for {n_motors} motor(s)"
        )
    raise CalibrationError(
        f"{where}: channels {names} were fitted without the common-mode step on a stand of "
        f"{fitted} motor(s); on {n_motors} motors the detector removes the common mode, a "
        "different statistic: use the vehicle's calibration, or 'companion train adapt' on a "
        "known-healthy recording of this vehicle"
    )


def load_calibration(path: str | os.PathLike[str]) -> Calibration:
    """Read a calibration file. Raises CalibrationError naming the file and the problem."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{p}: no such calibration file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"{p}: cannot read: {exc}") from exc
    return Calibration.from_json(d, str(p))


def calibration_path_for(model_path: str | os.PathLike[str]) -> Path:
    """Where a model's own calibration lives: beside it, ``NAME.calibration.json``."""
    p = Path(model_path)
    return p.with_name(p.stem + ".calibration.json")


# -- fitting ------------------------------------------------------------------------------------


def rolling_min(x: F64, n: int) -> F64:
    """Minimum over the last ``n`` samples (NaN where any of them is NaN or fewer exist)."""
    out = np.full(len(x), np.nan)
    if len(x) < n:
        return out
    if n == 1:
        return x.copy()
    view = np.lib.stride_tricks.sliding_window_view(x, n)
    out[n - 1 :] = view.min(axis=1)  # NaN propagates: a window with a gap is not a run
    return out


def block_maxima(t: F64, c: F64, block_s: float) -> F64:
    """Maximum of ``c`` per ``block_s`` block of time, for blocks at least half defined."""
    ok = np.isfinite(c)
    if not ok.any():
        return np.zeros(0)
    block = np.floor((t - t[0]) / block_s).astype(np.int64)
    n_blocks = int(block[-1]) + 1
    defined = np.bincount(block[ok], minlength=n_blocks)
    total = np.bincount(block, minlength=n_blocks)
    maxima = np.full(n_blocks, -np.inf)
    np.maximum.at(maxima, block[ok], c[ok])
    keep = (defined >= 0.5 * total) & (defined > 0)
    return maxima[keep]


def _pwm(maxima: F64) -> tuple[F64, float, float, float]:
    """The sorted sample and its probability-weighted moments b0, b1, b2."""
    x = np.sort(np.asarray(maxima, np.float64))
    n = len(x)
    i = np.arange(n)
    b0 = float(x.mean())
    b1 = float(np.sum(i / (n - 1) * x) / n)
    b2 = float(np.sum(i * (i - 1) / ((n - 1) * (n - 2)) * x) / n)
    return x, b0, b1, b2


def _gev_given_shape(k: float, b0: float, b1: float) -> tuple[float, float, float]:
    """(k, alpha, xi) with the shape ``k`` given: scale and location from the first two
    L-moments, lambda1 = b0 and lambda2 = 2 b1 - b0 (Hosking 1990)."""
    l2 = 2 * b1 - b0
    if k == 0.0:
        alpha = l2 / math.log(2)  # Gumbel
        return 0.0, alpha, b0 - 0.5772156649015329 * alpha
    g = math.gamma(1 + k)
    alpha = l2 * k / (g * (1 - 2.0**-k))
    return k, alpha, b0 + alpha * (g - 1) / k


def fit_gev(maxima: F64) -> tuple[float, float, float]:
    """(shape k, scale alpha, location xi) by probability-weighted moments, Hosking's sign of k
    (k < 0: heavy tail). k > 0 (a bounded tail) is replaced by the Gumbel fit (k = 0)."""
    _, b0, b1, b2 = _pwm(maxima)
    denom = 3 * b2 - b0
    c = (2 * b1 - b0) / denom - math.log(2) / math.log(3) if denom != 0 else 0.0
    k = 7.8590 * c + 2.9554 * c * c
    # k <= -0.5 is beyond the PWM estimator's range: capped at the heaviest tail it supports
    k = min(max(k, -0.5), 0.0) if math.isfinite(k) else 0.0
    return _gev_given_shape(k, b0, b1)


def fit_gev_shape_fixed(maxima: F64, k: float) -> tuple[float, float, float]:
    """(k, alpha, xi) with the shape ``k`` kept (e.g. from a fit on far more data) and only
    scale and location fitted, by probability-weighted moments: the index-flood idea of
    regional frequency analysis (Hosking and Wallis 1997), where the shape, the hardest
    parameter to estimate, comes from the large sample and the level and spread from the
    small one.

    Raises:
        CalibrationError: ``k`` outside (-1, 1) (no finite mean), or fewer than 3 maxima.
    """
    if not (math.isfinite(k) and -1.0 < k < 1.0):
        raise CalibrationError(f"GEV shape {k} outside (-1, 1): no finite mean to fit")
    if len(maxima) < 3:
        raise CalibrationError(f"{len(maxima)} block maxima: too few to fit")
    _, b0, b1, _ = _pwm(maxima)
    return _gev_given_shape(float(k), b0, b1)


def gev_quantile(k: float, alpha: float, xi: float, p_exceed: float) -> float:
    """Value exceeded with probability ``p_exceed`` per block."""
    y = -math.log1p(-p_exceed)  # -ln F
    if k == 0.0:
        return float(xi - alpha * math.log(y))
    return float(xi + alpha * (1 - y**k) / k)


def rolling_max(x: F64, n: int) -> F64:
    """Maximum over the last ``n`` samples (NaN where any is NaN or fewer exist)."""
    return -rolling_min(-x, n)


class Measured(Protocol):
    """A motor's healthy statistics as calibration reads them: per channel and sample the
    smoothed error before any bias (``raw``, (C, N), common mode removed), and the samples
    that entered the windows (``active``)."""

    @property
    def raw(self) -> F64: ...
    @property
    def active(self) -> NDArray[np.bool_]: ...


class CalibrationData:
    """Healthy statistics gathered motor by motor, then fitted (:meth:`fit`).

    Holds per channel the block maxima of the confirmation statistic on each side (small) and
    a thinned sample of the smoothed error (for the bias), never the whole series: calibration
    data can be hundreds of motor-hours.
    """

    THIN = 20
    """Every THIN-th defined smoothed value is kept for the median."""

    def __init__(self, cfg: DetectorConfig) -> None:
        self.cfg = cfg
        C = len(cfg.channels)
        self._hi: list[list[F64]] = [[] for _ in range(C)]  # block max of rollmin(raw)
        self._lo: list[list[F64]] = [[] for _ in range(C)]  # block max of -rollmax(raw)
        self._sample: list[list[F64]] = [[] for _ in range(C)]
        self._strata: list[str] = []  # per add(), aligned with every _hi[c] (and signed _lo[c])
        self.active_s = 0.0
        self.motors = 0

    def add(self, m: MotorArrays, s: Measured, stratum: str = "") -> None:
        """One healthy motor's statistics: a measuring engine's trace
        (:func:`companion.detect.flights.measuring_pipeline`) or the array detector's
        (:func:`companion.detect.batch.motor_stats`).

        Args:
            stratum: the kind of operation it comes from (e.g. ``flight-closed``, ``random``):
                block maxima are fitted per stratum (:meth:`fit`).
        """
        cfg = self.cfg
        self.motors += 1
        self._strata.append(stratum)
        self.active_s += float(np.sum(s.active)) * m.period_s
        for c, ch in enumerate(cfg.channels):
            raw = s.raw[c]
            self._hi[c].append(
                block_maxima(m.t, rolling_min(raw, cfg.confirm_samples), cfg.block_s)
            )
            if ch.signed:
                low = -rolling_max(raw, cfg.confirm_samples)
                self._lo[c].append(block_maxima(m.t, low, cfg.block_s))
            defined = raw[np.isfinite(raw)]
            self._sample[c].append(defined[:: self.THIN])

    def merge(self, other: CalibrationData) -> None:
        """Add another part's statistics (the same config) to these."""
        if other.cfg != self.cfg:
            raise CalibrationError("cannot merge calibration data of different detector configs")
        for c in range(len(self.cfg.channels)):
            self._hi[c] += other._hi[c]
            self._lo[c] += other._lo[c]
            self._sample[c] += other._sample[c]
        self._strata += other._strata
        self.active_s += other.active_s
        self.motors += other.motors

    def fit(
        self,
        model: Model,
        description: Mapping[str, Any] | None = None,
        *,
        shapes: Mapping[str, float] | None = None,
        cap_ratio: float | None = None,
    ) -> Calibration:
        """Bias, block-maximum fit and threshold per channel (see the module docstring).

        Args:
            model: the model the statistics were computed with.
            description: merged into the calibration's data.
            shapes: per channel name, a GEV shape to keep: only scale and location are
                fitted for it (:func:`fit_gev_shape_fixed`; adaptation borrows the shape of
                the base calibration's fit). Channels not named get the full fit.
            cap_ratio: each stratum's threshold at most this many times its largest healthy
                statistic (:data:`OBSERVED_CAP_RATIO`; None: uncapped, as adaptation, which
                bounds its own).

        Raises:
            CalibrationError: fewer than :data:`MIN_BLOCKS` blocks of active healthy data.
        """
        cfg = self.cfg
        sides = sum(2 if ch.signed else 1 for ch in cfg.channels)
        p_block = cfg.target_false_faults_per_hour * (cfg.block_s / 3600.0) / (cfg.n_motors * sides)
        out: list[ChannelCalibration] = []
        groups = self._groups()
        per_stratum: dict[str, dict[str, Any]] = {}
        floors: dict[str, dict[str, float]] = {}
        for c, ch in enumerate(cfg.channels):
            pooled = np.concatenate(self._sample[c]) if self._sample[c] else np.zeros(0)
            bias = float(np.median(pooled)) if ch.signed and pooled.size else 0.0
            # per block, the larger side: |raw - bias| confirmed on either side
            parts = [
                np.maximum(h - bias, lo + bias) if ch.signed else h
                for h, lo in zip(
                    self._hi[c], self._lo[c] if ch.signed else self._hi[c], strict=True
                )
            ]
            maxima = np.concatenate(parts) if parts else np.zeros(0)
            if len(maxima) < MIN_BLOCKS:
                raise CalibrationError(
                    f"channel {ch.name}: {len(maxima)} blocks of {cfg.block_s:g} s of active "
                    f"healthy data ({self.active_s / 60:.1f} motor-minutes in all); need at least "
                    f"{MIN_BLOCKS} ({MIN_BLOCKS * cfg.block_s / 60:.0f} motor-minutes above idle, "
                    f"in the envelope)"
                )
            # a block maximum per side and block: the rate is shared by sides, so each side's
            # block probability is p_block; the larger of two sides exceeds with about 2 p
            p_channel = p_block * (2 if ch.signed else 1)
            # one fit per stratum, the largest threshold: each stratum's exceedance is at most
            # p there, so the mixture's is too (a pooled fit of a mixture is not a GEV fit)
            best: tuple[float, float, float, float] | None = None
            fits: dict[str, Any] = {}
            for name, members in groups.items():
                x = np.concatenate([parts[i] for i in members])
                if shapes is not None and ch.name in shapes:
                    k, alpha, xi = fit_gev_shape_fixed(x, shapes[ch.name])
                else:
                    k, alpha, xi = fit_gev(x)
                fitted = gev_quantile(k, alpha, xi, p_channel)
                cap = math.inf if cap_ratio is None else cap_ratio * float(x.max())
                tau_s = min(fitted, cap)
                fits[name] = {
                    "threshold": tau_s,
                    "fitted": fitted,
                    "capped": fitted > cap,
                    "gev_shape": k,
                    "blocks": len(x),
                    "observed_max": float(x.max()),
                }
                if best is None or tau_s > best[0]:
                    best = (tau_s, k, alpha, xi)
            assert best is not None
            tau, k, alpha, xi = best
            floor = channel_floor(cfg, ch.signal)
            if tau < floor:  # the airframe's KV tolerance (module docstring, 5)
                floors[ch.name] = {"floor": floor, "fitted": tau}
                tau = floor
            if len(groups) > 1 or cap_ratio is not None:
                per_stratum[ch.name] = fits
            out.append(
                ChannelCalibration(
                    ch.name,
                    bias,
                    float(tau),
                    k,
                    alpha,
                    xi,
                    len(maxima),
                    float(maxima.max()),
                    p_channel,
                )
            )
        data = {
            "motor_hours_active": self.active_s / 3600.0,
            "motors": self.motors,
            "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            **(dict(description) if description else {}),
        }
        if per_stratum:
            data["strata"] = per_stratum
        if floors:
            data["floors"] = floors
        return Calibration(model_fingerprint(model), cfg, tuple(out), data)

    def _groups(self) -> dict[str, list[int]]:
        """The strata to fit apart: each with at least :data:`MIN_BLOCKS` blocks of every
        channel alone; smaller ones together as ``other``, and that, if still too small, with
        the largest stratum."""
        by: dict[str, list[int]] = {}
        for i, name in enumerate(self._strata):
            by.setdefault(name, []).append(i)
        if len(by) <= 1:
            return {"": list(range(len(self._strata)))}

        def blocks(members: list[int]) -> int:
            return min(sum(len(self._hi[c][i]) for i in members) for c in range(len(self._hi)))

        big = {k: v for k, v in by.items() if blocks(v) >= MIN_BLOCKS}
        rest = sorted(i for k, v in by.items() if k not in big for i in v)
        if not big:
            return {"": list(range(len(self._strata)))}
        if rest and blocks(rest) >= MIN_BLOCKS:
            big["other"] = rest
        elif rest:
            largest = max(big, key=lambda k: blocks(big[k]))
            big[largest] = sorted(big[largest] + rest)
        return big
