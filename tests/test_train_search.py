"""The architecture search (thesis 3.4) on a stubbed trainer: its decisions, its state file
(an interrupted search continues without retraining), the table, and one tiny real search."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import require

from companion.model.format import Arch
from companion.train.config import TrainError
from companion.train.search import (
    SearchPlan,
    SearchState,
    Step,
    best_step,
    cached,
    search_architecture,
    table_markdown,
    width_ladder,
)

# thesis Table 2: (layers, cells) -> validation loss
TABLE_2: dict[str, dict[tuple[int, int], float]] = {
    "nn": {(6, 128): 1.6621, (4, 128): 1.6237, (2, 128): 1.5934, (1, 128): 1.3284,
           (1, 102): 1.0123, (1, 96): 0.9672, (2, 96): 1.2527, (1, 72): 1.0032},
    "rnn": {(6, 128): 1.2252, (4, 128): 1.1627, (2, 128): 0.9413, (1, 128): 0.7316,
            (1, 102): 0.6899, (1, 96): 0.6894, (1, 72): 0.6656, (2, 72): 0.6693,
            (3, 72): 0.70, (1, 48): 0.7287},
}  # fmt: skip
THESIS_LADDER = SearchPlan(widths=(102, 96, 72, 48))


class Stub:
    """A trainer that looks losses up in a table and counts its calls."""

    def __init__(self, table: dict[tuple[int, int], float], fail_after: int | None = None):
        self.table = table
        self.calls: list[tuple[int, int]] = []
        self.fail_after = fail_after

    def __call__(self, arch: Arch, hidden: tuple[int, ...]) -> float:
        if self.fail_after is not None and len(self.calls) >= self.fail_after:
            raise KeyboardInterrupt
        assert len(set(hidden)) == 1
        key = (len(hidden), hidden[0])
        self.calls.append(key)
        return self.table.get(key, 9.9)


def _shapes(steps: list[Step]) -> list[tuple[int, int]]:
    return [(len(s.hidden), s.hidden[0]) for s in steps]


def test_nn_path_reproduces_table_2() -> None:
    steps = search_architecture("nn", Stub(TABLE_2["nn"]), THESIS_LADDER)
    # remove layers 6 -> 4 -> 2 -> 1, shrink to 96 (72 is 3.7 % worse), one more layer: worse
    assert _shapes(steps) == [(6, 128), (4, 128), (2, 128), (1, 128), (1, 102), (1, 96),
                              (1, 72), (2, 96)]  # fmt: skip
    assert [s.kept for s in steps] == [True] * 6 + [False, False]
    assert _shapes([best_step(steps)]) == [(1, 96)]


def test_rnn_path_reproduces_table_2_and_keeps_a_similar_layer() -> None:
    steps = search_architecture("rnn", Stub(TABLE_2["rnn"]), THESIS_LADDER)
    # 1/48 is 9 % worse: back to 1/72; 2/72 is within 2 %, so the search tries 3/72 too
    assert _shapes(steps)[-4:] == [(1, 72), (1, 48), (2, 72), (3, 72)]
    assert [s.kept for s in steps[-3:]] == [False, True, False]
    assert _shapes([best_step(steps)]) == [(1, 72)]


def test_similar_is_relative_to_the_best_kept() -> None:
    # each step 1.5 % worse than the last: the second is 3 % worse than the best, rejected
    table = {(1, 64): 1.0, (1, 48): 1.015, (1, 32): 1.030, (1, 16): 1.046}
    plan = SearchPlan(start_layers=1, start_width=64, widths=(48, 32, 16), max_layers=1)
    steps = search_architecture("rnn", Stub(table), plan)
    assert [s.kept for s in steps] == [True, True, False]


def test_no_layer_added_when_no_shrink_was_kept() -> None:
    table = {(1, 32): 1.0, (1, 16): 2.0}
    plan = SearchPlan(start_layers=1, start_width=32, widths=(16,))
    stub = Stub(table)
    search_architecture("nn", stub, plan)
    assert stub.calls == [(1, 32), (1, 16)]


def test_a_failed_removal_shrinks_the_deeper_network() -> None:
    table = {(6, 32): 1.0, (4, 32): 1.5, (6, 16): 0.9, (7, 16): 2.0}
    plan = SearchPlan(start_width=32, widths=(16,), max_layers=8)
    assert _shapes(search_architecture("lstm", Stub(table), plan)) == [
        (6, 32), (4, 32), (6, 16), (7, 16)
    ]  # fmt: skip


def test_plan_checks_and_ladder() -> None:
    assert width_ladder(128, 16) == (112, 96, 80, 64, 48, 32, 16)
    assert width_ladder(40, 16) == (24, 8)
    with pytest.raises(TrainError, match="--widths"):
        SearchPlan(widths=(96, 112))
    with pytest.raises(TrainError, match="--widths"):
        SearchPlan(widths=(128,))
    with pytest.raises(TrainError, match="--tolerance"):
        SearchPlan(tolerance=1.5)


def test_state_file_resumes_without_retraining(tmp_path: Path) -> None:
    path = tmp_path / "search.json"
    budget = {"epochs": 15, "seed": 0}
    first = Stub(TABLE_2["rnn"], fail_after=4)
    state = SearchState(path, budget, resume=False)
    evaluate = cached(state, lambda a, h: {"val_loss": first(a, h), "seconds": 1.0})
    with pytest.raises(KeyboardInterrupt):
        search_architecture("rnn", evaluate, THESIS_LADDER)
    assert len(json.loads(path.read_text())["results"]) == 4
    with pytest.raises(TrainError, match="--resume"):
        SearchState(path, budget, resume=False)
    with pytest.raises(TrainError, match="budget"):
        SearchState(path, {"epochs": 20, "seed": 0}, resume=True)
    second = Stub(TABLE_2["rnn"])
    state = SearchState(path, budget, resume=True)
    steps = search_architecture(
        "rnn", cached(state, lambda a, h: {"val_loss": second(a, h)}), THESIS_LADDER
    )
    everything = search_architecture("rnn", Stub(TABLE_2["rnn"]), THESIS_LADDER)
    assert _shapes(steps) == _shapes(everything)
    assert second.calls == _shapes(everything)[4:]  # only what the first run had not done
    assert state.get("rnn", (128,) * 6) == {"arch": "rnn", "hidden": [128] * 6,
                                            "val_loss": 1.2252, "seconds": 1.0}  # fmt: skip


def test_table_has_table_2_layout() -> None:
    archs: tuple[Arch, ...] = ("nn", "rnn")
    paths = {a: search_architecture(a, Stub(TABLE_2[a]), THESIS_LADDER) for a in archs}
    text = table_markdown(paths, "Budget: 15 epochs.")
    lines = text.splitlines()
    assert lines[0] == "| n_l/n_n | NN | RNN | LSTM |"
    rows = [line.split(" | ")[0].removeprefix("| ") for line in lines[2:] if line.startswith("|")]
    assert rows == ["6/128", "4/128", "2/128", "1/128", "1/102", "1/96", "2/96", "1/72",
                    "2/72", "3/72", "1/48"]  # fmt: skip
    assert "| 1/96 | **0.9672** | 0.6894 | - |" in lines
    assert "| 2/96 | 1.2527 | - | - |" in lines
    assert text.rstrip().endswith("Budget: 15 epochs.")


def test_tiny_real_search(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    torch = require("torch", "torch is in the train extra")
    from companion import cli  # noqa: PLC0415

    threads = torch.get_num_threads()
    windows = _tiny_windows(tmp_path)
    out = tmp_path / "search"
    argv = ["train", "search", str(windows), "-o", str(out), "--archs", "nn,rnn", "--start",
            "2x8", "--widths", "4", "--epochs", "1", "--threads", "1", "--quiet",
            "--layer-step", "1"]  # fmt: skip
    try:
        assert cli.main(argv) == 0
        table = (out / "table2.md").read_text()
        assert "| 2/8 |" in table
        assert "--start 2x8" in table
        assert "at most 1 epoch " in table
        state = json.loads((out / "search.json").read_text())
        assert {r["arch"] for r in state["results"].values()} == {"nn", "rnn"}
        assert all(r["parity_max_abs_std"] <= 1e-5 for r in state["results"].values())
        assert cli.main(argv) == 1  # a second run without --resume is refused
        assert "--resume" in capsys.readouterr().err
        assert cli.main([*argv, "--resume"]) == 0  # everything known: nothing retrained
    finally:
        torch.set_num_threads(threads)


def _tiny_windows(folder: Path) -> Path:
    from companion.io.logs.recording_writer import RecordingWriter  # noqa: PLC0415
    from companion.sim.profiles import random_profile  # noqa: PLC0415
    from companion.sim.scenario import simulate_recordings  # noqa: PLC0415
    from companion.train.windows import save_windows, windows_from_recordings  # noqa: PLC0415

    recs = simulate_recordings(random_profile(5, 3.0, lo=0.2, hi=0.8), ["T", "S1", "S2"])
    paths = []
    for i, rec in enumerate(recs):
        path = folder / f"r{i}.csv"
        with RecordingWriter(path, dict(rec.metadata)) as w:
            w.write_arrays(**rec.columns)
        paths.append(path)
    out = folder / "w.npz"
    save_windows(out, windows_from_recordings(paths))
    return out
