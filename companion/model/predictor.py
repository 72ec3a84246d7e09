"""The compiled predictor: a Model packed into companion._rnn.

``Predictor.predict`` takes physical windows (batch, n_hist, 6) float32 and returns (batch, 4)
float32 physical predictions of (rpm, voltage, current, temperature). ``Predictor.stream``
keeps each motor's history in C: one ``push`` per ESC reading (``push_many`` for bulk
evaluation), one-step or free-run (``closed_loop``). Validation of arrays happens in
C, where it costs nothing; errors are ValueError/TypeError subclasses that name the problem.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion import _rnn
from companion.errors import ConfigError, InputError, ModelError
from companion.model.format import Model, load_model

Isa = Literal["auto", "baseline", "avx2", "avx512"]
ISAS: dict[str, int] = {
    "auto": _rnn.ISA_AUTO,
    "baseline": _rnn.ISA_BASELINE,
    "avx2": _rnn.ISA_AVX2,
    "avx512": _rnn.ISA_AVX512,
}
_ARCH = {"rnn": _rnn.ARCH_RNN, "lstm": _rnn.ARCH_LSTM, "nn": _rnn.ARCH_NN}
_ACT = {"selu": _rnn.ACT_SELU, "linear": _rnn.ACT_LINEAR}
OUTPUTS = ("rpm", "voltage", "current", "temperature")
"""The outputs in the order of the predictions and of the closed-loop bits (bit i = OUTPUTS[i])."""


def closed_loop_mask(closed_loop: Iterable[str]) -> int:
    """The C bitmask of the named outputs (bit 0 rpm, 1 voltage, 2 current, 3 temperature).

    Raises:
        ConfigError: a name that is not one of :data:`OUTPUTS` (or a bare string, which
            would be read letter by letter).
    """
    if isinstance(closed_loop, str):
        raise ConfigError(
            f"closed_loop must be a collection of names, e.g. ({closed_loop!r},), not a string"
        )
    mask = 0
    for name in closed_loop:
        if name not in OUTPUTS:
            raise ConfigError(f"closed_loop: unknown output {name!r}; known: {', '.join(OUTPUTS)}")
        mask |= 1 << OUTPUTS.index(name)
    return mask


def push_many(
    stream: _rnn.Stream,
    motor: NDArray[np.integer],
    t: NDArray[np.floating],
    values: NDArray[np.floating],
) -> NDArray[np.float32]:
    """``stream.push`` for every row, in order: (N, 4) float32 predictions, NaN where none.

    ``values`` is (N, 5): throttle, rpm, voltage, current, temperature. The arrays are
    converted to the raw method's types (int32, float64, float32, C-contiguous) first; call
    ``stream.push_many(motor, t, values, out)`` directly to skip the copies.

    Raises:
        ValueError: shapes that do not agree; IndexError: a motor out of range (nothing is
            pushed); RuntimeError: another thread is using the stream.
    """
    m = np.asarray(motor)
    if m.size and (m.min() < np.iinfo(np.int32).min or m.max() > np.iinfo(np.int32).max):
        raise IndexError(f"motor out of range 0..{stream.n_motors - 1}")
    m32 = np.ascontiguousarray(m, np.int32)
    out = np.empty((len(m32), 4), np.float32)
    stream.push_many(
        m32, np.ascontiguousarray(t, np.float64), np.ascontiguousarray(values, np.float32), out
    )
    return out


def isa_available(isa: str) -> bool:
    """Whether this CPU and build can run the forward pass compiled for ``isa``."""
    return isa in ISAS and _rnn.isa_available(ISAS[isa])


class Predictor:
    """A model compiled for this CPU.

    Args:
        model: the model to run.
        isa: which compiled forward pass to use; "auto" picks the best this CPU has. The
            environment variable COMPANION_ISA overrides "auto" (for benchmarks).

    Raises:
        ModelError: the model cannot be packed (the message says why).
        ConfigError: the instruction set is unknown or not available on this CPU.
    """

    def __init__(self, model: Model, *, isa: Isa = "auto") -> None:
        from_env = isa == "auto" and "COMPANION_ISA" in os.environ
        chosen = os.environ.get("COMPANION_ISA", "auto") if isa == "auto" else isa
        where = "COMPANION_ISA" if from_env else "isa"
        if chosen not in ISAS:
            raise ConfigError(f"{where} must be one of {', '.join(ISAS)}, got {chosen!r}")
        if not isa_available(chosen):
            have = ", ".join(name for name in ISAS if name != "auto" and isa_available(name))
            raise ConfigError(f"{where}={chosen} is not available on this CPU (have: {have})")
        self.model = model
        try:
            self._kernel = _rnn.Kernel(
                arch=_ARCH[model.arch],
                n_hist=model.n_hist,
                hidden=tuple(model.hidden),
                activation=_ACT[model.activation],
                output_activation=_ACT[model.output_activation],
                W_in=[layer.W_in for layer in model.layers],
                W_rec=[
                    layer.W_rec if layer.W_rec is not None else np.zeros(0, np.float32)
                    for layer in model.layers
                ],
                b=[layer.b for layer in model.layers],
                out_W=model.out_W,
                out_b=model.out_b,
                x_mean=model.x_mean,
                x_std=model.x_std,
                y_mean=model.y_mean,
                y_std=model.y_std,
                isa=ISAS[chosen],
            )
        except ValueError as exc:
            raise ModelError(f"cannot compile model: {exc}") from exc

    @classmethod
    def from_file(cls, path: str | os.PathLike[str], *, isa: Isa = "auto") -> Predictor:
        """Load a ``companion-model/1`` file (see :func:`companion.model.load_model`)."""
        return cls(load_model(Path(path)), isa=isa)

    @property
    def isa(self) -> str:
        """The instruction set the forward pass runs on."""
        return str(self._kernel.isa)

    @property
    def n_hist(self) -> int:
        return self.model.n_hist

    @property
    def macs_performed(self) -> int:
        """Multiply-adds of one prediction as computed (zero initial state skipped)."""
        return int(self._kernel.macs_performed)

    @property
    def macs_eq20(self) -> int:
        """The thesis' eq. 20 count for this shape (it counts an output layer at every step)."""
        return int(self._kernel.macs_eq20)

    @property
    def supports_thesis(self) -> bool:
        """Whether the thesis' Algorithm 2 runs this model (a single-layer Elman RNN)."""
        return self.model.arch == "rnn" and len(self.model.hidden) == 1

    def _out(self, windows: NDArray[np.float32]) -> NDArray[np.float32]:
        try:
            n = len(windows)
        except TypeError:
            raise InputError(
                f"windows: expected a float32 array (batch, {self.n_hist}, 6), got "
                f"{type(windows).__name__}"
            ) from None
        return np.empty((n, 4), np.float32)

    def _check_thesis(self) -> None:
        if not self.supports_thesis:
            hidden = "x".join(map(str, self.model.hidden))
            raise ModelError(
                f"the thesis kernel runs a single-layer RNN only; this model is "
                f"{self.model.arch} {len(self.model.hidden)} layer(s) of {hidden}"
            )

    def predict(
        self,
        windows: NDArray[np.float32],
        *,
        standardized: bool = False,
        out: NDArray[np.float32] | None = None,
    ) -> NDArray[np.float32]:
        """Predict (batch, 4) from float32 C-contiguous windows (batch, n_hist, 6).

        Physical units in and out unless ``standardized``. A window holding NaN or inf gives
        NaN for that window only. ``out``, a float32 C-contiguous (batch, 4) array, is
        filled and returned instead of a new array (it saves an allocation per call).

        Raises:
            ValueError: wrong dtype, shape or memory layout (the message says which).
        """
        if out is None:
            out = self._out(windows)
        self._kernel.predict(windows, out, standardized)
        return out

    def predict_thesis(self, windows: NDArray[np.float32]) -> NDArray[np.float32]:
        """The same prediction by the thesis' Algorithm 2 (single-layer RNN only).

        Raises:
            ModelError: the model is not a single-layer RNN.
        """
        self._check_thesis()
        out = self._out(windows)
        self._kernel.predict(windows, out, False, True)
        return out

    def time_kernel(
        self, windows: NDArray[np.float32], n_iter: int, *, thesis: bool = False
    ) -> float:
        """Seconds for ``n_iter`` predictions of the whole batch, timed inside C.

        Raises:
            ModelError: ``thesis`` for a model the thesis kernel does not run.
        """
        if thesis:
            self._check_thesis()
        out = self._out(windows)
        return float(self._kernel.time(windows, out, n_iter, thesis))

    def engine(
        self, params: Mapping[str, object], channels: Sequence[tuple[object, ...]]
    ) -> _rnn.Engine:
        """The compiled detector engine over this model (``cext/cmp_engine.h``): built by
        :func:`companion.detect.engine.engine_config` from a calibration, which is the one
        place its params are made."""
        return _rnn.Engine(self._kernel, dict(params), list(channels))

    def stream(
        self,
        n_motors: int,
        *,
        max_gap_s: float | None = None,
        closed_loop: Iterable[str] = (),
        anchor_throttle: float = 0.1,
        anchor_period: int = 0,
    ) -> _rnn.Stream:
        """Per-motor streaming prediction with the model's input filter applied inside.

        ``push(motor, t, throttle, rpm, voltage, current, temperature)`` returns the
        prediction for that reading, or four NaN while the motor has too little history
        (after start, a gap longer than ``max_gap_s`` (default 3 sample periods), a
        non-increasing time, or a NaN/inf reading, which also restarts it).
        ``push_many(motor, t, values, out)`` (or :func:`push_many`) is the same for many
        readings at once, any interleaving of motors.

        One-step ("series-parallel", the default): after each push the measured reading
        enters the history, so every prediction is one step ahead of measurements.

        Free run ("parallel model", simulation mode): for the outputs named in
        ``closed_loop`` (from :data:`OUTPUTS`; typically ``("rpm", "current")``, with voltage
        and temperature left measured as exogenous inputs) the history receives the model's
        own prediction instead of the measurement, so a steady offset (a damaged propeller
        drawing less power at the same throttle) is not absorbed by feeding the measurement
        back. It is anchored: while the filtered throttle is below ``anchor_throttle``, at
        start and after every restart (no prediction yet) the measurement enters instead, so
        the free run restarts from measured values. dt is always measured.
        ``anchor_period`` > n_hist bounds the free run's horizon: of every ``anchor_period``
        readings since a motor's (re)start, the first n_hist enter as measured, so a free
        run that has wandered off cannot stay off for longer than that (0: never).

        Raises:
            ConfigError: an unknown output name in ``closed_loop``, a non-finite
                ``anchor_throttle`` or an ``anchor_period`` in 1..n_hist.
        """
        gap = 3.0 * self.model.sample_period_s if max_gap_s is None else float(max_gap_s)
        mask = closed_loop_mask(closed_loop)
        anchor = float(anchor_throttle)
        if not np.isfinite(np.float32(anchor)):
            raise ConfigError(f"anchor_throttle must be finite, got {anchor_throttle!r}")
        period = int(anchor_period)
        if period < 0 or 0 < period <= self.model.n_hist:
            raise ConfigError(
                f"anchor_period must be 0 (never) or more than n_hist ({self.model.n_hist}), "
                f"got {anchor_period!r}"
            )
        return self._kernel.stream(
            int(n_motors), int(self.model.input_filter), gap, mask, anchor, period
        )
