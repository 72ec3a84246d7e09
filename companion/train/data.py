"""The data of a training run: the windows file, the input filter, the split, the subsample,
the standardization and the envelope. NumPy only.

Everything is fitted on the training split alone, so validation measures what the model does
on recordings it has never seen, standardization included. The split is by recording
(:func:`companion.train.windows.split_by_recording`): windows of one recording overlap by
all but one sample, and a split by window would validate on the training data.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.io.logs.recording import RecordingError
from companion.train.config import TrainConfig, TrainError
from companion.train.windows import (
    DatasetError,
    WindowSet,
    load_windows,
    split_by_recording,
    windows_from_recordings,
)

F32 = NDArray[np.float32]
STD_FLOOR_REL: Final = 1e-2
"""A std is at least this share of its column's |mean|: a constant input (a bench supply's
voltage) would otherwise divide by zero, and a relative floor is the same in any unit."""
STD_FLOOR_ABS: Final = 1e-6
ENVELOPE: Final = {"throttle": 0, "rpm": 2, "voltage": 3, "temperature": 5}
"""Envelope quantities and their input columns (shared/DESIGN.md, "Model file")."""


@dataclass(frozen=True, eq=False)
class Standardization:
    """Means and floored stds of the inputs (6) and the outputs (4), float32 as in the file."""

    x_mean: F32
    x_std: F32
    y_mean: F32
    y_std: F32


@dataclass(frozen=True, eq=False)
class TrainingData:
    """Standardized float32 arrays ready for torch, and where they came from.

    Attributes:
        x_train, y_train, x_val, y_val: standardized windows (N, n_hist, 6) and targets (N, 4).
        stats: the standardization (fitted on the training split).
        envelope: min/max of throttle, rpm, voltage and temperature in the training split.
        n_hist: rows per window.
        input_filter: the moving average the windows were built with.
        dataset_sha256: identifies the windows (the file's ``source_sha256``, else its hash).
        train_recordings, val_recordings: the recordings' names in each split.
        windows_total: windows in the file before the subsample.
    """

    x_train: F32
    y_train: F32
    x_val: F32
    y_val: F32
    stats: Standardization
    envelope: dict[str, tuple[float, float]]
    n_hist: int
    input_filter: int
    dataset_sha256: str
    train_recordings: tuple[str, ...]
    val_recordings: tuple[str, ...]
    windows_total: int

    def summary(self) -> dict[str, Any]:
        """The split and data set for the model's provenance."""
        return {
            "dataset_sha256": self.dataset_sha256,
            "windows_total": self.windows_total,
            "windows_train": len(self.x_train),
            "windows_val": len(self.x_val),
            "train_recordings": list(self.train_recordings),
            "val_recordings": list(self.val_recordings),
        }


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The sha256 of a file's bytes, read in blocks (windows files are hundreds of MB)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_training_windows(
    path: str | os.PathLike[str], input_filter: int | None = None
) -> tuple[WindowSet, str]:
    """The windows file's windows with ``input_filter``, and their dataset hash.

    Args:
        path: a ``companion dataset windows`` file.
        input_filter: the wanted moving average; None takes the file's. Another value than
            the file's rebuilds the windows from the recordings its meta names.

    Raises:
        TrainError: the file is missing or malformed, holds no windows, or must be rebuilt
            and a recording is missing or changed.
    """
    p = Path(path)
    if not p.exists():
        raise TrainError(
            f"{p}: no such windows file (make one with 'companion dataset windows' "
            "or 'companion dataset sim --windows')"
        )
    try:
        ws = load_windows(p)
    except DatasetError as exc:
        raise TrainError(str(exc)) from exc
    if len(ws) == 0:
        raise TrainError(f"{p}: holds no windows")
    have = int(ws.meta.get("input_filter", 0))
    if input_filter is not None and input_filter != have:
        ws = rebuild_windows(ws, p, input_filter)
    sha = ws.meta.get("source_sha256")
    return ws, sha if isinstance(sha, str) and sha else file_sha256(p)


def rebuild_windows(ws: WindowSet, source: Path, input_filter: int) -> WindowSet:
    """The same recordings windowed again with another input moving average (thesis eq. 19).

    The windows file keeps the recordings' paths and sha256; a recording is looked for at its
    path as written, then beside the windows file under its name, and must be unchanged.

    Raises:
        TrainError: a recording is missing or differs from the one the file was made from.
    """
    sources = ws.meta.get("recordings")
    hint = (
        f"make a windows file with the filter instead: 'companion dataset windows REC.csv ... "
        f"--input-filter {input_filter} -o OUT.npz'"
    )
    if not isinstance(sources, list) or len(sources) != len(ws.recordings):
        raise TrainError(
            f"{source}: --input-filter {input_filter} needs the windows rebuilt, "
            f"but the file does not name its recordings; {hint}"
        )
    paths: list[Path] = []
    for entry in sources:
        candidates = [Path(str(entry.get("path", ""))), source.parent / str(entry.get("name"))]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise TrainError(
                f"{source}: --input-filter {input_filter} (the file has "
                f"{ws.meta.get('input_filter', 0)}) needs the windows rebuilt from the "
                f"recordings, and {entry.get('name')} is at neither "
                f"{', '.join(map(str, candidates))}; {hint}"
            )
        if file_sha256(found) != entry.get("sha256"):
            raise TrainError(f"{found}: changed since {source} was made from it (sha256); {hint}")
        paths.append(found)
    try:
        rebuilt = windows_from_recordings(
            paths, ws.n_hist, input_filter, float(ws.meta.get("max_gap_s", 0.03))
        )
    except (DatasetError, RecordingError) as exc:
        raise TrainError(f"rebuilding the windows of {source}: {exc}") from exc
    # keep the file's names, so --val-recordings means the same with and without the filter
    return replace(rebuilt, recordings=ws.recordings)


def split(ws: WindowSet, config: TrainConfig) -> tuple[WindowSet, WindowSet]:
    """Training and validation windows, by recording.

    Raises:
        TrainError: an unknown validation recording, or a split with no windows on one side.
    """
    try:
        if config.val_recordings:
            train, val = split_by_recording(ws, validation=config.val_recordings)
        else:
            fractions = (1.0 - config.val_fraction, config.val_fraction)
            train, val = split_by_recording(ws, fractions, seed=config.seed)
    except DatasetError as exc:
        raise TrainError(str(exc)) from exc
    for name, part in (("training", train), ("validation", val)):
        if len(part) == 0:
            raise TrainError(
                f"the {name} split is empty: {len(ws.recordings)} recording(s) cannot be split "
                f"{'by --val-recordings' if config.val_recordings else 'by --val-fraction'}; "
                "validation is by whole recordings, so give more recordings or name them with "
                "--val-recordings"
            )
    return train, val


def subsample(ws: WindowSet, share: float, seed: int) -> WindowSet:
    """About ``share`` of the windows of every recording, drawn by ``seed``, in file order."""
    if share >= 1.0:
        return ws
    rng = np.random.default_rng([seed, 1])  # its own stream: the split's draw is unaffected
    keep = np.flatnonzero(rng.random(len(ws)) < share)
    return WindowSet(
        ws.windows[keep],
        ws.targets[keep],
        ws.recording[keep],
        ws.label[keep],
        ws.t[keep],
        ws.recordings,
        ws.meta,
    )


def fit_standardization(
    windows: NDArray[np.floating], targets: NDArray[np.floating]
) -> Standardization:
    """Mean and std of every input column (over all rows of all windows) and every output."""

    def stats(a: NDArray[np.floating]) -> tuple[F32, F32]:
        a64 = np.asarray(a, np.float64)
        mean = a64.mean(axis=0)
        std = a64.std(axis=0)
        floor = np.maximum(STD_FLOOR_REL * np.abs(mean), STD_FLOOR_ABS)
        return mean.astype(np.float32), np.maximum(std, floor).astype(np.float32)

    x_mean, x_std = stats(np.asarray(windows).reshape(-1, windows.shape[-1]))
    y_mean, y_std = stats(targets)
    return Standardization(x_mean, x_std, y_mean, y_std)


def standardize(
    windows: NDArray[np.floating], targets: NDArray[np.floating], s: Standardization
) -> tuple[F32, F32]:
    """Standardized float32 C-contiguous copies (the C predictor's standardized input)."""
    x = (np.asarray(windows, np.float32) - s.x_mean) / s.x_std
    y = (np.asarray(targets, np.float32) - s.y_mean) / s.y_std
    return np.ascontiguousarray(x, np.float32), np.ascontiguousarray(y, np.float32)


def envelope(ws: WindowSet) -> dict[str, tuple[float, float]]:
    """The range of throttle, rpm, voltage and temperature over the windows and targets."""
    out: dict[str, tuple[float, float]] = {}
    for name, col in ENVELOPE.items():
        values = ws.windows[:, :, col].ravel()
        if name != "throttle":
            values = np.concatenate([values, ws.targets[:, col - 2]])
        out[name] = (float(values.min()), float(values.max()))
    return out


def prepare(ws: WindowSet, dataset_sha256: str, config: TrainConfig) -> TrainingData:
    """Split, subsample, fit the standardization and the envelope, standardize.

    Raises:
        TrainError: the windows do not fit a model (n_hist, non-finite values) or the split
            fails (see :func:`split`).
    """
    if ws.windows.ndim != 3 or ws.windows.shape[2] != 6 or ws.targets.shape != (len(ws), 4):
        raise TrainError(
            f"windows must be (N, n_hist, 6) with targets (N, 4), got {ws.windows.shape} and "
            f"{ws.targets.shape}"
        )
    bad = ~(np.isfinite(ws.windows).all(axis=(1, 2)) & np.isfinite(ws.targets).all(axis=1))
    if bad.any():
        raise TrainError(
            f"{int(bad.sum())} window(s) hold NaN or inf; the windowing drops such "
            "samples, so the windows file is damaged"
        )
    train, val = split(ws, config)
    if config.max_windows is not None and config.max_windows < len(ws):
        share = config.max_windows / len(ws)
        train, val = subsample(train, share, config.seed), subsample(val, share, config.seed)
        if len(train) == 0 or len(val) == 0:
            raise TrainError(f"--max-windows {config.max_windows} leaves a split empty")
    stats = fit_standardization(train.windows, train.targets)
    x_train, y_train = standardize(train.windows, train.targets, stats)
    x_val, y_val = standardize(val.windows, val.targets, stats)
    return TrainingData(
        x_train=x_train,
        y_train=y_train,
        x_val=x_val,
        y_val=y_val,
        stats=stats,
        envelope=envelope(train),
        n_hist=ws.n_hist,
        input_filter=int(ws.meta.get("input_filter", 0)),
        dataset_sha256=dataset_sha256,
        train_recordings=train.recordings,
        val_recordings=val.recordings,
        windows_total=len(ws),
    )
