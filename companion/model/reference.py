"""The model's maths in plain NumPy (float64): the reference the C kernels are held to.

Slow and obvious on purpose. ``build_windows`` is the streaming predictor's logic over a whole
recording (restarts, the first sample without dt, the input moving average), so a batch of
windows built here and the same samples pushed one by one give the same predictions.
``free_run`` is the streaming predictor's closed-loop mode, one sample at a time.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from companion.model.format import Model

F64 = NDArray[np.float64]
SELU_ALPHA = 1.6732632423543772848170429916717
SELU_LAMBDA = 1.0507009873554804934193349852946


def selu(x: F64) -> F64:
    """Thesis eq. 1."""
    return SELU_LAMBDA * np.where(x > 0, x, SELU_ALPHA * np.expm1(np.minimum(x, 0.0)))


def sigmoid(x: F64) -> F64:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def _act(x: F64, name: str) -> F64:
    return selu(x) if name == "selu" else x


def nn_inputs(x: F64) -> F64:
    """(B, n_hist, 6) windows to the NN's (B, 1 + 5 n_hist): (u[t], X[t-1], ..., X[t-n_hist])."""
    u_t = x[:, -1, :1]
    past = x[:, ::-1, 1:].reshape(x.shape[0], -1)
    return np.concatenate([u_t, past], axis=1)


def forward_standardized(model: Model, x_std: NDArray[np.floating]) -> F64:
    """Standardized windows (B, n_hist, 6) to standardized outputs (B, 4)."""
    x = np.asarray(x_std, dtype=np.float64)
    if model.arch == "nn":
        h = nn_inputs(x)
        for layer in model.layers:
            h = _act(h @ layer.W_in.astype(np.float64).T + layer.b, model.activation)
    else:
        seq = x
        for layer in model.layers:
            W_in = layer.W_in.astype(np.float64)
            assert layer.W_rec is not None
            W_rec = layer.W_rec.astype(np.float64)
            b = layer.b.astype(np.float64)
            n = W_rec.shape[1]
            h = np.zeros((x.shape[0], n))
            c = np.zeros((x.shape[0], n))
            outs = []
            for s in range(seq.shape[1]):
                z = seq[:, s, :] @ W_in.T + h @ W_rec.T + b
                if model.arch == "rnn":
                    h = _act(z, model.activation)
                else:
                    i, f, g, o = (z[:, k * n : (k + 1) * n] for k in range(4))
                    c = sigmoid(f) * c + sigmoid(i) * np.tanh(g)
                    h = sigmoid(o) * np.tanh(c)
                outs.append(h)
            seq = np.stack(outs, axis=1)
        h = seq[:, -1, :]
    y = h @ model.out_W.astype(np.float64).T + model.out_b
    return _act(y, model.output_activation)


def standardize(model: Model, windows: NDArray[np.floating]) -> F64:
    return (np.asarray(windows, np.float64) - model.x_mean) / model.x_std


def destandardize(model: Model, y_std: NDArray[np.floating]) -> F64:
    return np.asarray(y_std, np.float64) * model.y_std + model.y_mean


def predict(model: Model, windows: NDArray[np.floating]) -> F64:
    """Physical windows (B, n_hist, 6) to physical predictions (B, 4)."""
    return destandardize(model, forward_standardized(model, standardize(model, windows)))


def _trailing_mean(values: F64, n: int) -> F64:
    """Mean of the newest min(i + 1, n) rows at every row i (thesis eq. 19, mean of n)."""
    if n <= 1:
        return values
    c = np.cumsum(values, axis=0)
    out = c.copy()
    out[n:] = c[n:] - c[:-n]
    counts = np.minimum(np.arange(1, len(values) + 1), n).astype(np.float64)
    return out / counts.reshape(-1, *([1] * (values.ndim - 1)))


def build_windows(
    t: NDArray[np.floating],
    throttle: NDArray[np.floating],
    measured: NDArray[np.floating],
    n_hist: int,
    input_filter: int = 0,
    max_gap_s: float = 0.03,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.int64]]:
    """Windows of one motor's recording, exactly as the streaming predictor forms them.

    Args:
        t: sample times in seconds (N,).
        throttle: set-point paired with each reading, in [0, 1] (N,).
        measured: (N, 4) rpm, voltage, current, temperature.
        n_hist: history length of the model.
        input_filter: moving-average length applied to every input (0 = none).
        max_gap_s: a longer gap (or a non-increasing time) restarts the history.

    Returns:
        windows (W, n_hist, 6) float32, targets (W, 4) float32 (the measured Y[t]) and the
        index of each window's target sample. A NaN/inf sample restarts the history and is
        dropped; a recording of N clean samples gives N - n_hist - 1 windows.
    """
    t64 = np.asarray(t, np.float64)
    u = np.asarray(throttle, np.float64)
    meas = np.asarray(measured, np.float64)
    if t64.ndim != 1 or u.shape != t64.shape or meas.shape != (len(t64), 4):
        raise ValueError(
            f"build_windows: t (N,), throttle (N,) and measured (N, 4) must agree, got "
            f"{t64.shape}, {u.shape}, {meas.shape}"
        )
    valid = np.isfinite(t64) & np.isfinite(u) & np.all(np.isfinite(meas), axis=1)
    # segments: runs of valid samples with 0 < dt <= max_gap_s between neighbours
    starts: list[int] = []
    ends: list[int] = []
    prev: int | None = None
    for i in (int(j) for j in np.flatnonzero(valid)):
        contiguous = prev is not None and prev == i - 1
        dt = t64[i] - t64[prev] if prev is not None else 0.0
        if not contiguous or not (0.0 < dt <= max_gap_s):
            if starts:
                ends.append(prev + 1 if prev is not None else i)
            starts.append(i)
        prev = i
    if starts:
        ends.append((prev if prev is not None else 0) + 1)
    wins: list[NDArray[np.float32]] = []
    tars: list[NDArray[np.float32]] = []
    idxs: list[NDArray[np.int64]] = []
    for a, b in zip(starts, ends, strict=True):
        L = b - a
        if n_hist + 2 > L:
            continue
        uf = _trailing_mean(u[a:b], input_filter).astype(np.float32)
        X = np.column_stack([np.diff(t64[a:b]), meas[a + 1 : b]])  # X of samples a+1..b-1
        Xf = _trailing_mean(X, input_filter).astype(np.float32)
        targets = np.arange(n_hist + 1, L)  # segment-local target indices
        k = np.arange(n_hist)
        u_rows = uf[targets[:, None] - n_hist + 1 + k]
        x_rows = Xf[targets[:, None] - n_hist + k - 1]  # Xf[j - 1] is X of local sample j
        wins.append(np.concatenate([u_rows[..., None], x_rows], axis=2))
        tars.append(meas[a + targets].astype(np.float32))
        idxs.append((a + targets).astype(np.int64))
    if not wins:
        return (
            np.zeros((0, n_hist, 6), np.float32),
            np.zeros((0, 4), np.float32),
            np.zeros(0, np.int64),
        )
    return (
        np.ascontiguousarray(np.concatenate(wins)),
        np.concatenate(tars),
        np.concatenate(idxs),
    )


OUTPUT_NAMES = ("rpm", "voltage", "current", "temperature")


def free_run(
    model: Model,
    t: NDArray[np.floating],
    throttle: NDArray[np.floating],
    measured: NDArray[np.floating],
    *,
    closed_loop: Iterable[str],
    anchor_throttle: float = 0.1,
    max_gap_s: float | None = None,
    input_filter: int | None = None,
) -> F64:
    """One motor's recording through the streaming predictor, one sample at a time (float64).

    The semantics of ``Predictor.stream(..., closed_loop=..., anchor_throttle=...)``: at each
    sample the window of the history predicts Y[t]; then X[t] = (dt, rpm, voltage, current,
    temperature) enters the history, with the prediction in place of the measurement for
    each output named in ``closed_loop`` when there was a prediction (finite) and the
    filtered throttle at t is >= ``anchor_throttle``. dt is always measured. With an input
    filter the substituted value enters the moving average like a measurement. A NaN/inf
    sample, a non-increasing time or a gap longer than ``max_gap_s`` restarts the history.
    An empty ``closed_loop`` is the one-step predictor.

    Args:
        model: the model.
        t: sample times in seconds (N,).
        throttle: set-points (N,).
        measured: (N, 4) rpm, voltage, current, temperature.
        closed_loop: names from ("rpm", "voltage", "current", "temperature").
        anchor_throttle: below it the measurement always enters.
        max_gap_s: default 3 sample periods of the model.
        input_filter: moving-average length; default the model's.

    Returns:
        (N, 4) predictions in physical units, NaN where there is none.
    """
    names = [closed_loop] if isinstance(closed_loop, str) else list(closed_loop)
    unknown = [n for n in names if n not in OUTPUT_NAMES]
    if unknown:
        raise ValueError(f"free_run: unknown outputs {unknown}; known: {OUTPUT_NAMES}")
    fed_back = [OUTPUT_NAMES.index(n) for n in names]
    gap = 3.0 * model.sample_period_s if max_gap_s is None else float(max_gap_s)
    F = max(1, model.input_filter if input_filter is None else int(input_filter))
    T = model.n_hist
    t64 = np.asarray(t, np.float64)
    u = np.asarray(throttle, np.float64)
    meas = np.asarray(measured, np.float64)
    if t64.ndim != 1 or u.shape != t64.shape or meas.shape != (len(t64), 4):
        raise ValueError(
            f"free_run: t (N,), throttle (N,) and measured (N, 4) must agree, got "
            f"{t64.shape}, {u.shape}, {meas.shape}"
        )
    out = np.full((len(t64), 4), np.nan)
    # the state since the last restart: raw inputs (for the filter) and filtered histories
    raw_u: list[float] = []
    raw_x: list[F64] = []
    u_hist: list[float] = []
    x_hist: list[F64] = []
    t_prev: float | None = None
    for i in range(len(t64)):
        if not (np.isfinite(t64[i]) and np.isfinite(u[i]) and np.all(np.isfinite(meas[i]))):
            raw_u, raw_x, u_hist, x_hist, t_prev = [], [], [], [], None
            continue
        dt = 0.0
        if t_prev is not None:
            dt = t64[i] - t_prev
            if not (0.0 < dt <= gap):
                raw_u, raw_x, u_hist, x_hist, t_prev = [], [], [], [], None
        raw_u.append(float(u[i]))
        uf = float(np.mean(raw_u[-F:]))
        predicted = t_prev is not None and len(x_hist) >= T
        if predicted:
            us = (u_hist[-(T - 1) :] if T > 1 else []) + [uf]
            window = np.column_stack([np.array(us), np.array(x_hist[-T:])])
            out[i] = predict(model, window[None])[0]
        if t_prev is not None:
            x = np.concatenate([[dt], meas[i]])
            if predicted and uf >= anchor_throttle:
                for c in fed_back:
                    if np.isfinite(out[i, c]):
                        x[c + 1] = out[i, c]
            raw_x.append(x)
            x_hist.append(np.mean(np.array(raw_x[-F:]), axis=0))
        u_hist.append(uf)
        t_prev = float(t64[i])
    return out
