"""Training windows from CSV recordings (shared/DESIGN.md, "Training windows file").

A window is what the model sees for one prediction: ``n_hist`` rows, oldest first, of
``(throttle, dt, rpm, voltage, current, temperature)``; its target is the measured
``(rpm, voltage, current, temperature)`` that follows. The windows of each motor of each
recording come from :func:`companion.model.reference.build_windows`, the streaming predictor's
own windowing (restarts on NaN and gaps, the input moving average), so a model trained on them
sees in flight exactly what it saw in training.

The file is a NumPy ``.npz`` (no pickles):

- ``windows`` (N, n_hist, 6) float32, ``targets`` (N, 4) float32, physical units;
- ``recording`` (N,) int64, an index into ``recordings`` (R,) str, the recordings' names;
- ``label`` (N,) str, the propeller/fault label at the window's target sample;
- ``t`` (N,) float64, the target sample's time in seconds;
- ``meta``, a JSON string: format, n_hist, input_filter, max_gap_s, inputs, outputs, the source
  recordings (name, path, sha256, metadata with NaN as null, rows, skipped lines, motors,
  windows) and ``source_sha256``, a hash of the parameters and of the recordings' contents in
  order (not their paths), which identifies the inputs of a training run.

Windows of one recording are strongly correlated, so splits for validation are made by
recording, never by window (:func:`split_by_recording`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from companion.errors import CompanionError
from companion.io.logs.recording import Recording, RecordingError, parse_recording, read_bytes
from companion.model.reference import build_windows
from companion.telemetry import MEASURED_FIELDS
from companion.util.progress import progress

FORMAT: Final = "companion-windows/1"
INPUTS: Final = ("throttle", "dt", "rpm", "voltage", "current", "temperature")
KEYS: Final = ("windows", "targets", "recording", "recordings", "label", "t", "meta")


class DatasetError(CompanionError, ValueError):
    """Training data that cannot be made or used: bad windowing parameters, the same recording
    twice, an unreadable or inconsistent windows file, an impossible split."""


@dataclass(frozen=True, eq=False)
class WindowSet:
    """Windows with their targets and provenance (the arrays of the windows file).

    Attributes:
        windows: (N, n_hist, 6) float32, rows oldest first, columns :data:`INPUTS`.
        targets: (N, 4) float32, the measured rpm, volts, amperes, degrees Celsius.
        recording: (N,) int64 index into ``recordings``.
        label: (N,) str, the label at each window's target sample ("" = unknown).
        t: (N,) float64 seconds, each target sample's time in its recording.
        recordings: the recordings' names.
        meta: the windowing parameters and per-recording provenance (see the module docstring).
    """

    windows: NDArray[np.float32]
    targets: NDArray[np.float32]
    recording: NDArray[np.int64]
    label: NDArray[np.str_]
    t: NDArray[np.float64]
    recordings: tuple[str, ...]
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.windows)

    @property
    def n_hist(self) -> int:
        return int(self.windows.shape[1])

    def label_counts(self) -> dict[str, int]:
        """Windows per label, labels sorted."""
        return dict(sorted(Counter(self.label.tolist()).items()))

    def subset(self, recordings: Sequence[int]) -> WindowSet:
        """The windows of some recordings, re-indexed to them in the order given.

        Args:
            recordings: indices into ``self.recordings``.
        """
        order = [int(i) for i in recordings]
        remap = np.full(len(self.recordings), -1, np.int64)
        remap[order] = np.arange(len(order))
        rows = np.flatnonzero(remap[self.recording] >= 0)
        meta = dict(self.meta)
        if "recordings" in meta:
            meta["recordings"] = [meta["recordings"][i] for i in order]
        return WindowSet(
            self.windows[rows],
            self.targets[rows],
            remap[self.recording[rows]],
            self.label[rows],
            self.t[rows],
            tuple(self.recordings[i] for i in order),
            meta,
        )


def windows_from_recordings(
    paths: Sequence[str | os.PathLike[str]],
    n_hist: int = 5,
    input_filter: int = 0,
    max_gap_s: float = 0.03,
    *,
    quiet: bool = True,
) -> WindowSet:
    """The windows of every motor of every recording, in the order given.

    Args:
        paths: CSV recordings (:mod:`companion.io.logs.recording`).
        n_hist: rows per window, the model's history length.
        input_filter: the moving-average length applied to every input (thesis eq. 19;
            0 = none), as the model will be fed.
        max_gap_s: a longer gap between two samples of a motor restarts its history (seconds).
        quiet: no progress bar (the command shows one).

    Returns:
        The windows; recordings are named by their path relative to the folder that holds
        them all (``S1/run_003.csv``).

    Raises:
        DatasetError: bad parameters or the same file twice.
        RecordingError: a file is missing or is not a readable recording.
    """
    _check_parameters(n_hist, input_filter, max_gap_s)
    names = recording_names(paths)
    for path in paths:  # fail before the long work, not after it
        if not Path(path).is_file():
            why = "not a file" if Path(path).exists() else "no such file"
            raise RecordingError(f"{os.fspath(path)}: {why}")
    parts: list[tuple[NDArray[Any], ...]] = []
    sources: list[dict[str, Any]] = []
    for index, path in enumerate(progress(paths, "windows", quiet=quiet)):
        data = read_bytes(path)
        rec = parse_recording(data, os.fspath(path))
        found = _recording_windows(rec, index, n_hist, input_filter, max_gap_s)
        parts.extend(found)
        sources.append(
            {
                "name": names[index],
                "path": os.fspath(path),
                "sha256": hashlib.sha256(data).hexdigest(),
                "metadata": {k: _json_value(v) for k, v in rec.metadata.items()},
                "rows": len(rec),
                "skipped": rec.skipped,
                "motors": list(rec.motors),
                "windows": sum(len(p[0]) for p in found),
            }
        )
    meta: dict[str, Any] = {
        "format": FORMAT,
        "n_hist": n_hist,
        "input_filter": input_filter,
        "max_gap_s": float(max_gap_s),
        "inputs": list(INPUTS),
        "outputs": list(MEASURED_FIELDS),
    }
    # the contents and the parameters, not the paths: the same files elsewhere hash the same
    inputs = meta | {"recordings": [source["sha256"] for source in sources]}
    meta["recordings"] = sources
    meta["source_sha256"] = hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()
    columns = [np.concatenate(c) for c in zip(*parts, strict=True)] if parts else _empty(n_hist)
    windows, targets, recording, label, t = columns
    return WindowSet(windows, targets, recording, label, t, tuple(names), meta)


def _recording_windows(
    rec: Recording, index: int, n_hist: int, input_filter: int, max_gap_s: float
) -> list[tuple[NDArray[Any], ...]]:
    out: list[tuple[NDArray[Any], ...]] = []
    for motor in rec.motors:
        rows = rec.motor(motor)
        windows, targets, at = build_windows(
            rows["t"], rows["throttle"], rows.measured, n_hist, input_filter, max_gap_s
        )
        recording = np.full(len(at), index, np.int64)
        out.append((windows, targets, recording, rows["label"][at], rows["t"][at]))
    return out


def _empty(n_hist: int) -> list[NDArray[Any]]:
    return [
        np.zeros((0, n_hist, len(INPUTS)), np.float32),
        np.zeros((0, len(MEASURED_FIELDS)), np.float32),
        np.zeros(0, np.int64),
        np.zeros(0, np.str_),
        np.zeros(0, np.float64),
    ]


def _check_parameters(n_hist: int, input_filter: int, max_gap_s: float) -> None:
    if isinstance(n_hist, bool) or not isinstance(n_hist, int) or n_hist < 1:
        raise DatasetError(f"n_hist must be a positive integer, got {n_hist!r}")
    if isinstance(input_filter, bool) or not isinstance(input_filter, int) or input_filter < 0:
        raise DatasetError(f"input_filter must be an integer >= 0, got {input_filter!r}")
    if not (isinstance(max_gap_s, int | float) and math.isfinite(max_gap_s) and max_gap_s > 0):
        raise DatasetError(f"max_gap_s must be a positive number of seconds, got {max_gap_s!r}")


def recording_names(paths: Sequence[str | os.PathLike[str]]) -> list[str]:
    """Each path relative to the deepest folder holding them all, with ``/`` separators.

    Raises:
        DatasetError: no paths, or the same file twice.
    """
    if not paths:
        raise DatasetError("no recordings given")
    resolved = [Path(p).resolve() for p in paths]
    seen: dict[Path, str] = {}
    for path, given in zip(resolved, paths, strict=True):
        if path in seen:
            raise DatasetError(f"{os.fspath(given)} is given twice (as {seen[path]})")
        seen[path] = os.fspath(given)
    root = Path(os.path.commonpath([p.parent for p in resolved]))
    return [p.relative_to(root).as_posix() for p in resolved]


def _json_value(value: str | float) -> str | float | None:
    # JSON has no NaN: a NaN in a recording's metadata (an unset fault onset) becomes null
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# -- the file -------------------------------------------------------------------------------


def save_windows(path: str | os.PathLike[str], windows: WindowSet) -> None:
    """Write a windows file, replacing ``path`` only once the new file is complete.

    Args:
        path: the ``.npz`` to write (the name is kept as given; NumPy would add ``.npz``);
            missing folders are made.
        windows: what to write.

    Raises:
        DatasetError: the file cannot be written.
    """
    path = Path(path)
    meta = np.array(json.dumps(windows.meta, allow_nan=False))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot write: {exc.strerror or exc}") from exc
    tmp = Path(name)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(
                f,
                windows=np.ascontiguousarray(windows.windows, np.float32),
                targets=np.ascontiguousarray(windows.targets, np.float32),
                recording=np.asarray(windows.recording, np.int64),
                recordings=np.array(windows.recordings, dtype=np.str_).reshape(-1),
                label=np.asarray(windows.label, np.str_),
                t=np.asarray(windows.t, np.float64),
                meta=meta,
            )
        os.chmod(tmp, 0o644)  # mkstemp makes it owner-only; a data set is meant to be shared
        os.replace(tmp, path)
    except BaseException as exc:  # never leave a half-written temporary behind
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise DatasetError(f"{path}: cannot write: {exc.strerror or exc}") from exc
        raise


def load_windows(path: str | os.PathLike[str]) -> WindowSet:
    """Read a windows file and check it against the format.

    Raises:
        DatasetError: the file is missing, not an ``.npz`` of this format, or its arrays'
            keys, dtypes or shapes disagree (the message names the file and the problem).
    """
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except FileNotFoundError:
        raise DatasetError(f"{os.fspath(path)}: no such file") from None
    except (OSError, ValueError, EOFError) as exc:
        raise DatasetError(f"{os.fspath(path)}: not a windows file ({exc})") from exc
    return _checked(arrays, os.fspath(path))


def _checked(arrays: dict[str, NDArray[Any]], source: str) -> WindowSet:
    if set(arrays) != set(KEYS):
        raise DatasetError(f"{source}: keys {sorted(arrays)}, expected {sorted(KEYS)}")
    try:
        meta = json.loads(str(arrays["meta"]))
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{source}: meta is not JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DatasetError(f"{source}: meta format is not {FORMAT!r}")
    n_hist = meta.get("n_hist")
    windows, targets = arrays["windows"], arrays["targets"]
    n = len(windows)
    expected = {
        "windows": ((n, n_hist, len(INPUTS)), "f4"),
        "targets": ((n, len(MEASURED_FIELDS)), "f4"),
        "recording": ((n,), "i8"),
        "label": ((n,), "U"),
        "t": ((n,), "f8"),
        "recordings": ((len(arrays["recordings"]),), "U"),
    }
    for key, (shape, dtype) in expected.items():
        a = arrays[key]
        if a.shape != shape or not a.dtype.str.lstrip("<>|=").startswith(dtype):
            raise DatasetError(
                f"{source}: {key} is {a.dtype.str} {a.shape}, expected {dtype} {shape}"
            )
    recording = arrays["recording"]
    if n and (recording.min() < 0 or recording.max() >= len(arrays["recordings"])):
        raise DatasetError(f"{source}: recording indices outside the {len(arrays['recordings'])}")
    return WindowSet(
        windows,
        targets,
        recording,
        arrays["label"],
        arrays["t"],
        tuple(str(r) for r in arrays["recordings"]),
        meta,
    )


# -- splits ---------------------------------------------------------------------------------


def split_by_recording(
    windows: WindowSet,
    fractions: Sequence[float] | None = None,
    *,
    validation: Sequence[str] | None = None,
    seed: int = 0,
) -> tuple[WindowSet, ...]:
    """Split windows by recording, so that no recording feeds two splits.

    Give exactly one of:

    Args:
        windows: what to split.
        fractions: the share of windows wanted in each split, e.g. ``(0.8, 0.2)``: recordings
            are shuffled (by ``seed``) and dealt out in order, each to the split its middle
            window falls in, so shares are met as closely as whole recordings allow (a split
            can be empty when there are few recordings).
        validation: names of the recordings to hold out: returns (the rest, these).
        seed: shuffles the recordings for ``fractions``.

    Returns:
        One :class:`WindowSet` per split, each re-indexed to its own recordings.

    Raises:
        DatasetError: both or neither of ``fractions`` and ``validation``; fractions that are
            not positive or do not sum to 1; a validation name that is not a recording.
    """
    if (fractions is None) == (validation is None):
        raise DatasetError("split_by_recording: give fractions or validation names, not both")
    n_rec = len(windows.recordings)
    if validation is not None:
        index = {name: i for i, name in enumerate(windows.recordings)}
        unknown = [name for name in validation if name not in index]
        if unknown:
            raise DatasetError(
                f"no recording named {', '.join(map(repr, unknown))} "
                f"(recordings: {', '.join(windows.recordings[:10])}"
                f"{', ...' if n_rec > 10 else ''})"
            )
        held = {index[name] for name in validation}
        rest = [i for i in range(n_rec) if i not in held]
        return windows.subset(rest), windows.subset(sorted(held))
    assert fractions is not None
    shares = np.asarray(fractions, np.float64)
    if shares.ndim != 1 or len(shares) < 1 or np.any(shares <= 0) or abs(shares.sum() - 1) > 1e-6:
        raise DatasetError(f"fractions must be positive and sum to 1, got {list(fractions)}")
    order = np.random.default_rng(seed).permutation(n_rec)
    sizes = np.bincount(windows.recording, minlength=n_rec)[order].astype(np.float64)
    total = max(sizes.sum(), 1.0)
    middles = (np.cumsum(sizes) - sizes / 2) / total
    which = np.searchsorted(np.cumsum(shares)[:-1], middles, side="right")
    return tuple(windows.subset(sorted(order[which == k].tolist())) for k in range(len(shares)))
