"""Training end to end on a tiny simulated data set: the command, the exported file and its
parity with torch, resuming, determinism, early stopping, the time limit, the input filter,
and clear errors. Kept small (a few hundred windows, 8 cells) so the file runs in seconds."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import require

from companion import cli
from companion.io.logs.recording_writer import RecordingWriter
from companion.model import Predictor, load_model
from companion.train.windows import WindowSet, save_windows, windows_from_recordings

torch = require("torch", "torch is in the train extra")

# after the skip: these import torch
from companion.train.checkpoint import checkpoint_path  # noqa: E402
from companion.train.config import TrainConfig, TrainError  # noqa: E402
from companion.train.data import TrainingData, load_training_windows, prepare  # noqa: E402
from companion.train.fit import FitResult, fit  # noqa: E402
from companion.train.torch_nets import PredictionNet  # noqa: E402

CONDITIONS = ("T", "S1", "S2")
TINY = TrainConfig(hidden=(8,), epochs=3, threads=1, val_recordings=("rec_S2.csv",))


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    # fit() sets torch's threads; put back what the rest of the test session had
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def windows_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three simulated bench recordings (T, S1, S2) of 4 s and their windows file."""
    from companion.sim.profiles import random_profile  # noqa: PLC0415 (only here)
    from companion.sim.scenario import simulate_recordings  # noqa: PLC0415

    folder = tmp_path_factory.mktemp("train")
    recs = simulate_recordings(random_profile(3, 4.0, lo=0.2, hi=0.8), CONDITIONS, seed=3)
    paths = []
    for condition, rec in zip(CONDITIONS, recs, strict=True):
        path = folder / "rec" / f"rec_{condition}.csv"
        path.parent.mkdir(exist_ok=True)
        with RecordingWriter(path, dict(rec.metadata)) as w:
            w.write_arrays(**rec.columns)
        paths.append(path)
    out = folder / "windows.npz"
    save_windows(out, windows_from_recordings(paths))
    return out


@pytest.fixture(scope="module")
def data(windows_file: Path) -> TrainingData:
    ws, sha = load_training_windows(windows_file)
    return prepare(ws, sha, TINY)


def _weights(result: FitResult) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in result.net.state_dict().items()}


def _same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


# -- the command ----------------------------------------------------------------------------


def test_train_command_end_to_end(
    windows_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.npz"
    argv = ["train", "fit", str(windows_file), "-o", str(out), "--hidden", "8", "--epochs", "2",
            "--threads", "1", "--quiet", "--val-recordings", "rec_S2.csv"]  # fmt: skip
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}" in printed
    assert "parity" in printed
    model = load_model(out)
    meta = model.meta()
    assert (model.arch, model.hidden, model.input_filter) == ("rnn", (8,), 0)
    assert model.output_activation == "linear"
    assert model.activation == "selu"
    for key in ("dataset_sha256", "seed", "epochs_run", "best_val_loss", "train_loss",
                "git_revision", "torch_version", "trained_at"):  # fmt: skip
        assert key in meta, key
    assert meta["trained"] is True
    assert meta["epochs_run"] == 2
    assert meta["val_recordings"] == ["rec_S2.csv"]
    assert meta["parity_max_abs_std"] <= 1e-5
    assert set(model.envelope) == {"throttle", "rpm", "voltage", "temperature"}
    lo, hi = model.envelope["throttle"]
    assert 0.2 <= lo < hi <= 0.8
    assert checkpoint_path(out).exists()
    assert not (tmp_path / "m.unverified.npz").exists()
    require("matplotlib", "the loss plot is the plot extra")
    assert (tmp_path / "m.loss.png").stat().st_size > 1000


@pytest.mark.parametrize("arch", ["rnn", "lstm", "nn"])
def test_exported_model_matches_torch(data: TrainingData, tmp_path: Path, arch: str) -> None:
    from companion.train.run import train_and_export  # noqa: PLC0415

    config = replace(TINY, arch=arch, hidden=(8, 8), epochs=1)  # type: ignore[arg-type]
    trained = train_and_export(data, config, tmp_path / "m.npz", dataset_file="w", quiet=True)
    model = load_model(tmp_path / "m.npz")
    with torch.no_grad():
        theirs = PredictionNet(model)(torch.from_numpy(data.x_val)).numpy()
        best = trained.result.net(torch.from_numpy(data.x_val)).numpy()
    ours = Predictor(model).predict(data.x_val, standardized=True)
    assert float(np.max(np.abs(ours - theirs))) <= 1e-5
    assert float(np.max(np.abs(ours - best))) <= 1e-5
    assert trained.exported.parity_max_abs <= 1e-5
    # physical units too: the file's standardization is the one trained with
    phys = Predictor(model).predict(data.x_val * model.x_std + model.x_mean)
    np.testing.assert_allclose((phys - model.y_mean) / model.y_std, ours, atol=1e-3)


def test_resume_continues_where_it_stopped(data: TrainingData, tmp_path: Path) -> None:
    straight = fit(data, replace(TINY, epochs=4), quiet=True)
    ckpt = tmp_path / "m.ckpt"
    first = fit(data, replace(TINY, epochs=2), checkpoint=ckpt, quiet=True)
    assert first.epochs_run == 2
    with pytest.raises(TrainError, match="--resume"):
        fit(data, replace(TINY, epochs=4), checkpoint=ckpt, quiet=True)
    resumed = fit(data, replace(TINY, epochs=4), checkpoint=ckpt, resume=True, quiet=True)
    assert resumed.resumed_at == 2
    assert resumed.epochs_run == 4
    assert _same(_weights(straight), _weights(resumed))
    assert [r.val_loss for r in straight.history] == [r.val_loss for r in resumed.history]
    with pytest.raises(TrainError, match="other options"):
        fit(data, replace(TINY, epochs=4, lr=0.01), checkpoint=ckpt, resume=True, quiet=True)


def test_same_seed_same_model_other_seed_other_model(data: TrainingData) -> None:
    a = fit(data, replace(TINY, epochs=2), quiet=True)
    b = fit(data, replace(TINY, epochs=2), quiet=True)
    c = fit(data, replace(TINY, epochs=2, seed=1), quiet=True)
    assert _same(_weights(a), _weights(b))
    assert not _same(_weights(a), _weights(c))


def test_interrupt_keeps_the_last_finished_epoch(data: TrainingData, tmp_path: Path) -> None:
    calls = 0

    def clock() -> float:  # the fourth epoch's start raises, as ^C would mid-run
        nonlocal calls
        calls += 1
        if calls > 10:
            raise KeyboardInterrupt
        return float(calls)

    ckpt = tmp_path / "m.ckpt"
    with pytest.raises(KeyboardInterrupt):
        fit(data, replace(TINY, epochs=9, checkpoint_every=5), checkpoint=ckpt, quiet=True,
            clock=clock)  # fmt: skip
    state = torch.load(ckpt, weights_only=True)
    done = len(state["history"])
    assert done >= 2
    resumed = fit(data, replace(TINY, epochs=done + 1), checkpoint=ckpt, resume=True, quiet=True)
    assert resumed.resumed_at == done
    assert resumed.epochs_run == done + 1


def test_early_stopping_and_time_limit(data: TrainingData) -> None:
    # every epoch must be 99 % better than the best: the second cannot be, so patience 1 stops
    stopped = fit(data, replace(TINY, epochs=50, patience=1, min_rel_improvement=0.99),
                  quiet=True)  # fmt: skip
    assert (stopped.stopped, stopped.epochs_run) == ("converged", 2)
    assert stopped.best_epoch in (1, 2)
    assert stopped.best_val_loss == min(r.val_loss for r in stopped.history)
    ticks = iter(range(0, 10_000, 40))  # 40 s per clock call: an epoch "takes" 80 s
    limited = fit(data, replace(TINY, epochs=50, time_limit_min=3.0), quiet=True,
                  clock=lambda: float(next(ticks)))  # fmt: skip
    assert limited.stopped == "time_limit"
    assert limited.epochs_run < 50


def test_learning_rate_follows_eq_14(data: TrainingData) -> None:
    result = fit(data, replace(TINY, epochs=3, lr=0.01, lr_decay=0.5), quiet=True)
    assert [r.lr for r in result.history] == pytest.approx([0.01 * math.exp(-0.5 * e)
                                                            for e in range(3)])  # fmt: skip


# -- the data -------------------------------------------------------------------------------


def test_split_by_recording_and_train_only_statistics(windows_file: Path) -> None:
    ws, sha = load_training_windows(windows_file)
    data = prepare(ws, sha, TINY)
    assert data.val_recordings == ("rec_S2.csv",)
    assert set(data.train_recordings) == {"rec_T.csv", "rec_S1.csv"}
    train_rows = np.isin(ws.recording, [ws.recordings.index(n) for n in data.train_recordings])
    x = ws.windows[train_rows].reshape(-1, 6).astype(np.float64)
    np.testing.assert_allclose(data.stats.x_mean, x.mean(axis=0), rtol=1e-5)
    assert len(data.x_train) == int(train_rows.sum())
    assert len(data.x_val) == int((~train_rows).sum())
    # by fraction: the recordings are dealt out whole
    by_fraction = prepare(ws, sha, replace(TINY, val_recordings=(), val_fraction=0.3))
    assert not set(by_fraction.train_recordings) & set(by_fraction.val_recordings)
    assert len(by_fraction.x_train) + len(by_fraction.x_val) == len(ws)
    sub = prepare(ws, sha, replace(TINY, max_windows=len(ws) // 4))
    assert abs(len(sub.x_train) + len(sub.x_val) - len(ws) // 4) < len(ws) // 10


def test_std_is_floored_never_zero(windows_file: Path) -> None:
    ws, sha = load_training_windows(windows_file)
    flat = ws.windows.copy()
    flat[:, :, 3] = 16.0  # a perfectly steady bench supply
    data = prepare(replace(ws, windows=flat), sha, TINY)
    assert data.stats.x_std[3] == pytest.approx(0.16)
    assert np.all(data.stats.x_std > 0)
    assert np.all(np.isfinite(data.x_train))


def test_input_filter_rebuilds_the_windows(windows_file: Path, tmp_path: Path) -> None:
    ws, _ = load_training_windows(windows_file, input_filter=3)
    assert ws.meta["input_filter"] == 3
    assert ws.recordings == ("rec_T.csv", "rec_S1.csv", "rec_S2.csv")
    out = tmp_path / "f.npz"
    argv = ["train", "fit", str(windows_file), "-o", str(out), "--hidden", "8", "--epochs", "1",
            "--threads", "1", "--quiet", "--input-filter", "3"]  # fmt: skip
    assert cli.main(argv) == 0
    assert load_model(out).input_filter == 3
    # recordings gone: refused, saying how to get there
    moved = tmp_path / "alone.npz"
    moved.write_bytes(windows_file.read_bytes())
    plain = load_training_windows(moved)[0]
    gone = [dict(r, path=str(tmp_path / "nowhere.csv")) for r in plain.meta["recordings"]]
    save_windows(moved, replace(plain, meta={**plain.meta, "recordings": gone}))
    with pytest.raises(TrainError, match="--input-filter 3"):
        load_training_windows(moved, input_filter=3)


# -- errors ---------------------------------------------------------------------------------


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert cli.main(argv) == 1
    return capsys.readouterr().err


def test_missing_windows_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _fails(
        ["train", "fit", str(tmp_path / "none.npz"), "-o", str(tmp_path / "m.npz")], capsys
    )
    assert "no such windows file" in err
    assert "companion dataset" in err


def test_wrong_shapes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.npz"
    np.savez(bad, windows=np.zeros((4, 5, 3), np.float32))
    assert "keys" in _fails(["train", "fit", str(bad), "-o", str(tmp_path / "m.npz")], capsys)
    n = 10
    odd = WindowSet(np.zeros((n, 5, 4), np.float32), np.zeros((n, 4), np.float32),
                    np.zeros(n, np.int64), np.full(n, "T"), np.zeros(n), ("a",))  # fmt: skip
    with pytest.raises(TrainError, match=r"\(N, n_hist, 6\)"):
        prepare(odd, "sha", TINY)


def test_one_recording_cannot_be_split(tmp_path: Path, windows_file: Path) -> None:
    ws, sha = load_training_windows(windows_file)
    one = ws.subset([0])
    with pytest.raises(TrainError, match="split is empty"):
        prepare(one, sha, replace(TINY, val_recordings=()))
    with pytest.raises(TrainError, match="no recording named"):
        prepare(ws, sha, replace(TINY, val_recordings=("nope.csv",)))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--hidden", "2y72"], "expected N"),
        (["--hidden", "0"], "1..4096"),
        (["--hidden", "17x8"], "1..16 layers"),
        (["--epochs", "0"], "positive integer"),
        (["--val-fraction", "1.5"], "fraction"),
        (["--tolerance", "0.1"], "unrecognized arguments: --tolerance"),  # search's, not fit's
        (["extra.npz"], "unrecognized arguments: extra.npz"),
    ],
)
def test_bad_options_are_argparse_errors(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "fit", "w.npz", "-o", "m.npz", *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--arch", "lstm", "--hidden", "8,4"], "same width"),
    ],
)
def test_bad_combinations_are_clean_errors(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    windows_file: Path,
) -> None:  # fmt: skip
    err = _fails(["train", "fit", str(windows_file), *argv, "-o", str(tmp_path / "m.npz")], capsys)
    assert message in err


def test_train_without_a_subcommand_says_what_there_is(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["train"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: companion train")
    assert "companion train fit, search, adapt or calibrate" in err


def test_the_old_form_is_an_argparse_error_naming_the_subcommands(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "w.npz", "-o", "m.npz"])
    assert exc.value.code == 2
    assert "choose from 'fit', 'search', 'adapt', 'calibrate'" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["search", "adapt", "calibrate", "fit"])
def test_a_windows_file_named_like_a_subcommand_is_a_windows_file(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    err = _fails(["train", "fit", name, "-o", "m.npz"], capsys)
    assert "no such windows file" in err
    assert name in err
    assert err.startswith("companion train fit: error:")


def test_train_help_lists_every_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for line in ("companion train fit WINDOWS.npz -o MODEL.npz",
                 "companion train search WINDOWS.npz -o DIR",
                 "companion train adapt RECORDING", "companion train calibrate"):  # fmt: skip
        assert line in out


def test_checkpoint_of_other_data_is_refused(data: TrainingData, tmp_path: Path) -> None:
    ckpt = tmp_path / "m.ckpt"
    fit(data, replace(TINY, epochs=1), checkpoint=ckpt, quiet=True)
    other = replace(data, dataset_sha256="0" * 64)
    with pytest.raises(TrainError, match="other training windows"):
        fit(other, replace(TINY, epochs=2), checkpoint=ckpt, resume=True, quiet=True)


def test_parity_failure_is_loud(data: TrainingData, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                ) -> None:  # fmt: skip
    from companion.train import export  # noqa: PLC0415

    result = fit(data, replace(TINY, epochs=1), quiet=True)
    broken: Callable[..., float] = lambda *_: 1e-3  # noqa: E731 (a stand-in)
    monkeypatch.setattr(export, "parity", broken)
    with pytest.raises(TrainError, match="disagree"):
        export.export(tmp_path / "m.npz", result, data, {"trained": True})
    assert not (tmp_path / "m.npz").exists()
    assert (tmp_path / "m.unverified.npz").exists()


def test_without_torch_the_command_says_how_to_get_it(
    windows_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    monkeypatch.setattr("importlib.util.find_spec", lambda name: None)
    err = _fails(["train", "fit", str(windows_file), "-o", str(tmp_path / "m.npz")], capsys)
    assert "companion[train]" in err
