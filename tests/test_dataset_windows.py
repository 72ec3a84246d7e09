"""Training windows from CSV recordings: the same windows as the streaming predictor's
windowing, labels and times per window, the file's exact layout, splits by recording, and the
``companion dataset windows`` command end to end."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion import cli
from companion.dataset import command
from companion.io.logs.recording import RecordingError, read_recording
from companion.io.logs.recording_writer import RecordingWriter
from companion.model.reference import build_windows
from companion.train.windows import (
    DatasetError,
    WindowSet,
    load_windows,
    recording_names,
    save_windows,
    split_by_recording,
    windows_from_recordings,
)

N_MOTORS = 3


def make_recording(
    path: Path, n: int = 120, seed: int = 0, onset: int | None = 60, torn: bool = False
) -> Path:
    """Three motors at 100 Hz with a NaN, a gap and (optionally) a fault from sample ``onset``."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.01
    t[n // 3 :] += 0.05  # a gap longer than max_gap_s: every motor restarts there
    with RecordingWriter(path, {"source": "test", "seed": seed}, overwrite=True) as w:
        for motor in range(N_MOTORS):
            rpm = rng.uniform(3000, 6000, n)
            rpm[(10 + motor) % n] = np.nan
            label = np.full(n, "T", dtype="U8")
            if onset is not None:
                label[onset:] = "S1"
            w.write_arrays(
                t=t,
                motor=motor,
                throttle=rng.uniform(0.2, 0.8, n),
                rpm=rpm,
                voltage=rng.uniform(15, 16.8, n),
                current=rng.uniform(1, 20, n),
                temperature=rng.uniform(25, 40, n),
                label=label,
            )
    if torn:
        with open(path, "ab") as f:
            f.write(b"9.99,0,0.5,10")
    return path


@pytest.fixture
def recordings(tmp_path: Path) -> list[Path]:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    return [
        make_recording(tmp_path / "a" / "run.csv", seed=1),
        make_recording(tmp_path / "b" / "run.csv", seed=2, onset=None, torn=True),
        make_recording(tmp_path / "b" / "other.csv", n=90, seed=3),
    ]


def test_windows_are_the_streaming_predictors_windows(recordings: list[Path]) -> None:
    ws = windows_from_recordings(recordings, n_hist=5, input_filter=3)
    assert ws.recordings == ("a/run.csv", "b/run.csv", "b/other.csv")
    k = 0
    for index, path in enumerate(recordings):
        rec = read_recording(path)
        for motor in range(N_MOTORS):
            rows = rec.motor(motor)
            want_w, want_y, at = build_windows(
                rows["t"], rows["throttle"], rows.measured, 5, input_filter=3, max_gap_s=0.03
            )
            got = slice(k, k + len(at))
            np.testing.assert_array_equal(ws.windows[got], want_w)
            np.testing.assert_array_equal(ws.targets[got], want_y)
            np.testing.assert_array_equal(ws.recording[got], index)
            np.testing.assert_array_equal(ws.t[got], rows["t"][at])
            np.testing.assert_array_equal(ws.label[got], rows["label"][at])
            k += len(at)
    assert k == len(ws)


def test_window_counts_restarts_labels_and_times(recordings: list[Path]) -> None:
    ws = windows_from_recordings(recordings[:1], n_hist=5)
    # 120 samples, a gap at 40, a NaN at 10 + motor: segments of 10+m, 29-m and 80 samples,
    # each giving length - 6 windows
    per_motor = [(10 + m - 6) + (29 - m - 6) + (80 - 6) for m in range(N_MOTORS)]
    assert len(ws) == sum(per_motor)
    fault = ws.t >= 0.65 - 1e-9  # sample 60, after the 0.05 s gap
    np.testing.assert_array_equal(ws.label == "S1", fault)
    assert ws.label_counts() == {"S1": int(fault.sum()), "T": int((~fault).sum())}
    # each target is the measured sample at its time; the last row's dt is that sample's dt
    rec = read_recording(recordings[0]).motor(0)
    i = int(np.flatnonzero(rec["t"] == ws.t[0])[0])
    np.testing.assert_allclose(ws.targets[0], rec.measured[i], rtol=1e-6)
    np.testing.assert_allclose(ws.windows[0, -1, 0], rec["throttle"][i], rtol=1e-6)
    np.testing.assert_allclose(ws.windows[0, -1, 1], rec["t"][i - 1] - rec["t"][i - 2], rtol=1e-5)


def test_the_file_has_exactly_the_documented_keys_dtypes_and_shapes(
    recordings: list[Path], tmp_path: Path
) -> None:
    ws = windows_from_recordings(recordings, n_hist=4)
    out = tmp_path / "w.npz"
    save_windows(out, ws)
    with np.load(out, allow_pickle=False) as npz:
        arrays = {key: npz[key] for key in npz.files}
    n = len(ws)
    assert sorted(arrays) == sorted(
        ["windows", "targets", "recording", "recordings", "label", "t", "meta"]
    )
    assert arrays["windows"].shape == (n, 4, 6)
    assert arrays["windows"].dtype == np.float32
    assert arrays["targets"].shape == (n, 4)
    assert arrays["targets"].dtype == np.float32
    assert arrays["recording"].shape == (n,)
    assert arrays["recording"].dtype == np.int64
    assert arrays["recordings"].shape == (3,)
    assert arrays["recordings"].dtype.kind == "U"
    assert arrays["label"].shape == (n,)
    assert arrays["label"].dtype.kind == "U"
    assert arrays["t"].shape == (n,)
    assert arrays["t"].dtype == np.float64
    meta = json.loads(str(arrays["meta"]))
    assert meta["format"] == "companion-windows/1"
    assert (meta["n_hist"], meta["input_filter"], meta["max_gap_s"]) == (4, 0, 0.03)
    assert meta["inputs"] == ["throttle", "dt", "rpm", "voltage", "current", "temperature"]
    assert meta["outputs"] == ["rpm", "voltage", "current", "temperature"]
    sources = meta["recordings"]
    assert [s["name"] for s in sources] == list(ws.recordings)
    assert [s["skipped"] for s in sources] == [0, 1, 0]
    assert sources[0]["metadata"]["source"] == "test"
    assert sum(s["windows"] for s in sources) == n
    assert len(meta["source_sha256"]) == 64

    back = load_windows(out)
    for key in ("windows", "targets", "recording", "label", "t"):
        np.testing.assert_array_equal(getattr(back, key), getattr(ws, key))
    assert back.recordings == ws.recordings
    assert back.meta == ws.meta


def test_the_input_hash_follows_the_inputs(recordings: list[Path], tmp_path: Path) -> None:
    one = windows_from_recordings(recordings[:2]).meta["source_sha256"]
    assert windows_from_recordings(recordings[:2]).meta["source_sha256"] == one
    assert windows_from_recordings(recordings[:2], n_hist=4).meta["source_sha256"] != one
    (tmp_path / "elsewhere").mkdir()
    copies = [tmp_path / "elsewhere" / name for name in ("x.csv", "y.csv")]
    for source, copy in zip(recordings[:2], copies, strict=True):
        copy.write_bytes(source.read_bytes())
    # same contents in the same order under other paths: the same inputs
    assert windows_from_recordings(copies).meta["source_sha256"] == one
    make_recording(recordings[0], seed=9)
    assert windows_from_recordings(recordings[:2]).meta["source_sha256"] != one


def test_load_rejects_what_is_not_a_windows_file(recordings: list[Path], tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such file"):
        load_windows(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="not a windows file"):
        load_windows(tmp_path / "junk.npz")
    ws = windows_from_recordings(recordings[:1])
    good: dict[str, Any] = {
        "windows": ws.windows,
        "targets": ws.targets,
        "recording": ws.recording,
        "recordings": np.array(ws.recordings),
        "label": ws.label,
        "t": ws.t,
        "meta": np.array(json.dumps(ws.meta)),
    }
    cases: dict[str, tuple[dict[str, Any], str]] = {
        "keys": ({"extra": np.zeros(1)}, "keys"),
        "dtype": ({"windows": ws.windows.astype(np.float64)}, "windows is <f8"),
        "index": ({"recording": ws.recording + 5}, "recording indices"),
        "meta": ({"meta": np.array("{")}, "meta is not JSON"),
    }
    for name, (change, message) in cases.items():
        path = tmp_path / f"{name}.npz"
        np.savez(path, **(good | change))
        with pytest.raises(DatasetError, match=message):
            load_windows(path)


def test_split_by_recording_never_shares_a_recording(tmp_path: Path) -> None:
    paths = [make_recording(tmp_path / f"r{i}.csv", n=40 + 10 * i, seed=i) for i in range(8)]
    ws = windows_from_recordings(paths)
    for seed in range(5):
        train, val, test = split_by_recording(ws, (0.6, 0.2, 0.2), seed=seed)
        names = [set(s.recordings) for s in (train, val, test)]
        assert not (names[0] & names[1])
        assert not (names[0] & names[2])
        assert not (names[1] & names[2])
        assert set.union(*names) == set(ws.recordings)
        assert len(train) + len(val) + len(test) == len(ws)
        assert 0.3 < len(train) / len(ws) < 0.9
        for part in (train, val, test):
            for i, name in enumerate(part.recordings):
                rows = part.recording == i
                assert [s["name"] for s in part.meta["recordings"]][i] == name
                original = ws.recording == ws.recordings.index(name)
                np.testing.assert_array_equal(part.t[rows], ws.t[original])
    again = split_by_recording(ws, (0.6, 0.2, 0.2), seed=3)
    assert again[0].recordings == split_by_recording(ws, (0.6, 0.2, 0.2), seed=3)[0].recordings


def test_split_by_validation_names(recordings: list[Path]) -> None:
    ws = windows_from_recordings(recordings)
    train, val = split_by_recording(ws, validation=["b/other.csv"])
    assert val.recordings == ("b/other.csv",)
    assert train.recordings == ("a/run.csv", "b/run.csv")
    assert len(val) == int(np.sum(ws.recording == 2))
    np.testing.assert_array_equal(val.recording, 0)
    with pytest.raises(DatasetError, match=r"no recording named 'c\.csv'"):
        split_by_recording(ws, validation=["c.csv"])
    with pytest.raises(DatasetError, match="not both"):
        split_by_recording(ws, (0.5, 0.5), validation=["b/other.csv"])
    with pytest.raises(DatasetError, match="sum to 1"):
        split_by_recording(ws, (0.5, 0.6))


def test_names_parameters_and_bad_recordings(recordings: list[Path], tmp_path: Path) -> None:
    assert recording_names([recordings[0]]) == ["run.csv"]
    with pytest.raises(DatasetError, match="given twice"):
        windows_from_recordings([recordings[0], recordings[0].parent / ".." / "a" / "run.csv"])
    with pytest.raises(DatasetError, match="n_hist"):
        windows_from_recordings(recordings, n_hist=0)
    with pytest.raises(DatasetError, match="max_gap_s"):
        windows_from_recordings(recordings, max_gap_s=float("nan"))
    with pytest.raises(RecordingError, match="no such file"):
        windows_from_recordings([tmp_path / "missing.csv"])
    empty = windows_from_recordings([make_recording(tmp_path / "short.csv", n=5)])
    assert len(empty) == 0
    assert empty.windows.shape == (0, 5, 6)
    assert isinstance(empty, WindowSet)


# -- the command -----------------------------------------------------------------------------


def dataset_main(argv: list[str]) -> int:
    """``companion dataset ...`` through this module alone, as cli.main would run it."""
    parser = argparse.ArgumentParser(prog="companion dataset")
    command.add_arguments(parser)
    return command.run(parser.parse_args(argv))


def test_command_writes_the_file_and_a_summary(
    recordings: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "w.npz"
    argv = ["windows", *map(str, recordings), "-o", str(out), "--n-hist", "4", "--quiet"]
    assert dataset_main(argv) == 0
    ws = load_windows(out)
    assert ws.n_hist == 4
    text = capsys.readouterr().out
    assert f"{len(ws):,} windows of 4 samples from 3 recording(s)" in text
    for label, count in ws.label_counts().items():
        assert f"{label}" in text
        assert f"{count:,}" in text
    assert "skipped 1 torn last line(s): b/run.csv" in text


def test_command_through_companion_main(
    recordings: list[Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # cli.py registers the command with this entry; the test adds it the same way
    entry = ("companion.dataset.command", "make training data from recordings")
    monkeypatch.setitem(cli.COMMANDS, "dataset", entry)
    out = tmp_path / "w.npz"
    assert cli.main(["dataset", "windows", str(recordings[0]), "-o", str(out)]) == 0
    assert len(load_windows(out)) > 0
    capsys.readouterr()

    missing = tmp_path / "nope.csv"
    assert cli.main(["dataset", "windows", str(recordings[0]), str(missing), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"companion dataset: error: {missing}: no such file"]  # before any work

    bad = tmp_path / "bad.csv"
    bad.write_text("t,motor\n")
    assert cli.main(["dataset", "windows", str(bad), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"companion dataset: error: {bad}: line 1: missing column(s) throttle, " + (
        "rpm, voltage, current, temperature, error_count, label"
    )
    assert sum("error" in line for line in err) == 1  # after the progress line, one error line

    short = make_recording(tmp_path / "short.csv", n=5)
    assert cli.main(["dataset", "windows", str(short), "-o", str(tmp_path / "x.npz")]) == 1
    assert "no windows in 1 recording(s)" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()

    assert cli.main(["dataset", "windows", str(short), "-o", str(short)]) == 1
    assert "would overwrite a recording" in capsys.readouterr().err

    assert cli.main(["dataset"]) == 2
    assert "windows" in capsys.readouterr().out


def test_command_help_teaches(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        dataset_main(["windows", "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    for words in ("A window is", "N - N_HIST - 1", "(N, n_hist, 6) float32", "--max-gap"):
        assert words in text
    with pytest.raises(SystemExit):
        dataset_main(["windows", "x.csv", "-o", "y.npz", "--n-hist", "0"])
    assert "expected a positive integer" in capsys.readouterr().err
