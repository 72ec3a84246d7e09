"""Golden-vector files for the C test program cext/tests/golden_main.c.

The C kernels are built for the Raspberry Pi (aarch64) in CI and run under qemu, where neither
Python nor NumPy exist; these files carry the model and the NumPy reference's answers across.
They are generated at test time (never committed) with ``write_golden`` or::

    python tests/golden/make_golden.py OUT_DIR

Format ``CMPGOLD`` version 1. Little-endian throughout, no padding between fields;
u32 = uint32, f32/f64 = IEEE 754 binary32/binary64. G = 4 for LSTM, else 1.

    magic              8 bytes   b"CMPGOLD\\0"
    version            u32       1
    arch               u32       0 rnn, 1 lstm, 2 nn (cmp_arch)
    n_hist, n_layers   u32, u32
    hidden             u32[n_layers]
    activation         u32       0 linear, 1 selu (cmp_act)
    output_activation  u32
    input_filter       u32       the model's moving-average length (0 = none)
    per layer i        W_in f32[G n_i * n_in_i], W_rec f32[G n_i * n_i] (absent for nn),
                       b f32[G n_i]; file layout ([out][in], row-major) as in cmp_spec
    out_W, out_b       f32[4 n_last], f32[4]
    x_mean, x_std      f32[6], f32[6]
    y_mean, y_std      f32[4], f32[4]
    n_windows          u32
    windows            f32[n_windows * n_hist * 6]   physical units
    windows_std        f32[n_windows * n_hist * 6]   standardized (float64, then rounded)
    expect_std         f64[n_windows * 4]  reference.forward_standardized(windows_std)
    expect_phys        f64[n_windows * 4]  reference.predict(windows)
    n_streams          u32
    per stream         input_filter u32, n_motors u32, max_gap_s f64, n_samples u32,
                       n_samples records of (motor u32, t f64, throttle rpm voltage current
                       temperature f32 x 5), then expect f64[n_samples * 4]: the physical
                       prediction of each push, NaN where the push predicts nothing
    end magic          8 bytes   b"CMPGEND\\0"

A window holding NaN or inf expects NaN outputs (the C API's contract), whatever NumPy would
make of it.
"""

from __future__ import annotations

import argparse
import struct
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from companion.model import reference
from companion.model.format import Activation, Arch, Model
from companion.model.randomize import random_model, random_windows

MAGIC = b"CMPGOLD\0"
END_MAGIC = b"CMPGEND\0"
VERSION = 1
ARCH_CODE: dict[str, int] = {"rnn": 0, "lstm": 1, "nn": 2}  # cmp_arch
ACT_CODE: dict[str, int] = {"linear": 0, "selu": 1}  # cmp_act
MAX_GAP_S = 0.03
SAMPLE_DTYPE = np.dtype(
    [
        ("motor", "<u4"),
        ("t", "<f8"),
        ("throttle", "<f4"),
        ("rpm", "<f4"),
        ("voltage", "<f4"),
        ("current", "<f4"),
        ("temperature", "<f4"),
    ]
)  # packed (no alignment): exactly the 32-byte record of the file

F64 = NDArray[np.float64]
Samples = NDArray[np.void]


@dataclass(frozen=True)
class Case:
    """One golden file: a model shape and the knobs that vary across the set."""

    arch: Arch
    hidden: tuple[int, ...]
    n_hist: int
    activation: Activation
    output_activation: Activation
    input_filter: int

    @property
    def name(self) -> str:
        return f"{self.arch}_{len(self.hidden)}x{self.hidden[0]}"


def _u32(*values: int) -> bytes:
    return struct.pack(f"<{len(values)}I", *values)


def _f32(a: NDArray[np.floating]) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


def _f64(a: NDArray[np.floating]) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _finite_rows(windows: NDArray[np.floating]) -> NDArray[np.bool_]:
    finite: NDArray[np.bool_] = np.all(np.isfinite(windows.reshape(len(windows), -1)), axis=1)
    return finite


def expected_outputs(
    model: Model, windows: NDArray[np.float32]
) -> tuple[NDArray[np.float32], F64, F64]:
    """Standardized windows (float32, as the C side gets them) and both expected outputs."""
    finite = _finite_rows(windows)
    win_std: F64 = np.full(windows.shape, np.nan)
    win_std[finite] = reference.standardize(model, windows[finite])
    win_std32: NDArray[np.float32] = win_std.astype(np.float32)
    exp_std: F64 = np.full((len(windows), 4), np.nan)
    exp_phys: F64 = np.full((len(windows), 4), np.nan)
    # only finite rows go to NumPy: inf - inf would warn, and the API says NaN for them anyway
    exp_std[finite] = reference.forward_standardized(model, win_std32[finite])
    exp_phys[finite] = reference.predict(model, windows[finite])
    return win_std32, exp_std, exp_phys


def expected_stream(model: Model, samples: Samples, input_filter: int, max_gap_s: float) -> F64:
    """The physical prediction of every push (NaN where none), motor by motor."""
    out = np.full((len(samples), 4), np.nan)
    for motor in np.unique(samples["motor"]):
        pos = np.flatnonzero(samples["motor"] == motor)
        s = samples[pos]
        measured = np.column_stack([s["rpm"], s["voltage"], s["current"], s["temperature"]])
        windows, _, idx = reference.build_windows(
            s["t"], s["throttle"], measured, model.n_hist, input_filter, max_gap_s
        )
        if len(windows):
            out[pos[idx]] = reference.predict(model, windows)
    return out


def model_bytes(model: Model) -> bytes:
    """The model section of the format, from ``arch`` to ``y_std`` (also the engine files')."""
    parts: list[bytes] = [_u32(ARCH_CODE[model.arch], model.n_hist)]
    parts.append(_u32(len(model.hidden), *model.hidden))
    parts.append(
        _u32(ACT_CODE[model.activation], ACT_CODE[model.output_activation], model.input_filter)
    )
    for layer in model.layers:
        parts.append(_f32(layer.W_in))
        if model.arch != "nn":
            assert layer.W_rec is not None
            parts.append(_f32(layer.W_rec))
        parts.append(_f32(layer.b))
    for arr in (model.out_W, model.out_b, model.x_mean, model.x_std, model.y_mean, model.y_std):
        parts.append(_f32(arr))
    return b"".join(parts)


def write_golden(
    path: str | Path,
    model: Model,
    windows: NDArray[np.float32],
    stream_samples: Samples,
    *,
    input_filters: Sequence[int] | None = None,
    max_gap_s: float = MAX_GAP_S,
) -> Path:
    """Write one golden file; streams run once per filter (default: the model's own)."""
    windows = np.ascontiguousarray(windows, dtype=np.float32)
    if windows.ndim != 3 or windows.shape[1:] != (model.n_hist, 6):
        raise ValueError(f"windows must be (B, {model.n_hist}, 6), got {windows.shape}")
    samples = np.asarray(stream_samples).astype(SAMPLE_DTYPE)
    filters = tuple(input_filters) if input_filters is not None else (model.input_filter,)
    n_motors = int(samples["motor"].max()) + 1 if len(samples) else 1

    parts: list[bytes] = [MAGIC, _u32(VERSION), model_bytes(model)]
    win_std, exp_std, exp_phys = expected_outputs(model, windows)
    parts += [_u32(len(windows)), _f32(windows), _f32(win_std), _f64(exp_std), _f64(exp_phys)]

    parts.append(_u32(len(filters)))
    for flt in filters:
        parts.append(_u32(flt, n_motors) + struct.pack("<d", max_gap_s) + _u32(len(samples)))
        parts.append(samples.tobytes())
        parts.append(_f64(expected_stream(model, samples, flt, max_gap_s)))
    parts.append(END_MAGIC)

    p = Path(path)
    p.write_bytes(b"".join(parts))
    return p


def make_samples(seed: int) -> Samples:
    """Readings of three motors, interleaved, ~100 Hz with jitter, around an X500 hover.

    Motor 0 has a NaN rpm reading, motor 1 a 0.1 s gap and a repeated time stamp, motor 2 an
    inf temperature: each restarts that motor's history and no other's.
    """
    rng = np.random.default_rng(seed)
    lengths = (40, 36, 22)
    per_motor: list[Samples] = []
    for motor, n in enumerate(lengths):
        s = np.zeros(n, SAMPLE_DTYPE)
        dt = rng.uniform(0.009, 0.011, n)
        if motor == 1:
            dt[14] = 0.1  # longer than MAX_GAP_S
            dt[26] = 0.0  # a repeated time stamp: non-increasing
        s["motor"] = motor
        s["t"] = 100.0 + 0.003 * motor + np.cumsum(dt)
        throttle = np.clip(0.5 + np.cumsum(rng.normal(0.0, 0.02, n)), 0.2, 0.8)
        s["throttle"] = throttle
        s["rpm"] = 1500.0 + 8000.0 * throttle + rng.normal(0.0, 40.0, n)
        s["voltage"] = 15.4 - 1.2 * (throttle - 0.5) + rng.normal(0.0, 0.02, n)
        s["current"] = 6.0 + 20.0 * (throttle - 0.5) + rng.normal(0.0, 0.2, n)
        s["temperature"] = 35.0 + np.linspace(0.0, 0.5, n) + rng.normal(0.0, 0.05, n)
        if motor == 0:
            s["rpm"][12] = np.nan
        if motor == 2:
            s["temperature"][9] = np.inf
        per_motor.append(s)
    # interleave at random, each motor's readings in order
    order = rng.permutation(np.repeat(np.arange(len(lengths)), lengths))
    out = np.zeros(sum(lengths), SAMPLE_DTYPE)
    taken = [0] * len(lengths)
    for i, motor in enumerate(order):
        out[i] = per_motor[motor][taken[motor]]
        taken[motor] += 1
    return out


def default_cases() -> list[Case]:
    """Every architecture at 1x48, 1x72, 2x72 and 6x128, both output activations per arch.

    n_hist varies (5, 10, 2, 4) so that the NN sees both odd and even input counts
    (1 + 5 n_hist), which take different tails of the kernel's two-row loop.
    """
    sizes: list[tuple[tuple[int, ...], int]] = [
        ((48,), 5),
        ((72,), 10),
        ((72, 72), 2),
        ((128,) * 6, 4),
    ]
    cases: list[Case] = []
    for arch in ("rnn", "lstm", "nn"):
        for i, (hidden, n_hist) in enumerate(sizes):
            cases.append(
                Case(
                    arch=arch,
                    hidden=hidden,
                    n_hist=n_hist,
                    # the 2x72 RNN and NN run linear hidden layers (the LSTM has none)
                    activation="linear" if len(hidden) == 2 else "selu",
                    output_activation="selu" if i % 2 else "linear",
                    input_filter=10 if i in (1, 2) else 0,
                )
            )
    return cases


def write_case(out_dir: Path, case: Case, seed: int, n_windows: int = 24) -> Path:
    model = random_model(
        case.arch,
        case.hidden,
        n_hist=case.n_hist,
        seed=seed,
        activation=case.activation,
        output_activation=case.output_activation,
        input_filter=case.input_filter,
    )
    windows = random_windows(model, n_windows, seed=seed + 1000, scale=1.5)
    windows[3, 1, 2] = np.nan  # one bad reading spoils its window only
    windows[7, -1, 0] = np.inf
    # streams with and without the moving average, except for the big models (time under qemu)
    filters = (0, 10) if len(case.hidden) < 6 else (case.input_filter,)
    return write_golden(
        out_dir / f"{case.name}.gold",
        model,
        windows,
        make_samples(seed + 2000),
        input_filters=filters,
    )


def write_all(out_dir: str | Path, seed: int = 7) -> list[Path]:
    """The default set of golden files in out_dir (created if missing)."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    return [write_case(d, case, seed + 10 * i) for i, case in enumerate(default_cases())]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("out_dir", type=Path, help="directory to write the .gold files into")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args(argv)
    for p in write_all(args.out_dir, args.seed):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
