"""The thesis' architecture search (3.4), automated for the NN, the RNN and the LSTM.

1. Start from a guaranteed overestimate (6 layers of 128) and train.
2. Take away hidden layers (the thesis' Table 2 goes 6, 4, 2, 1: ``layer_step`` 2) while the
   result is similar or better, down to one layer.
3. Take away cells from every layer (16 at a time, or an explicit ladder of widths) while the
   result is similar or better.
4. If a shrink was kept, add a layer of the same width while the result is similar or better.

"Similar or better" is a validation loss at most ``(1 + tolerance)`` times the best loss kept
so far (2 % by default). Comparing with the best, not with the last kept candidate, means a
chain of slightly worse steps cannot drift far from the best. The search prefers the smaller
network within the tolerance; the winner of an architecture is the lowest loss trained
(thesis 4.2), which the table marks.

The procedure takes the trainer as a function, so its decisions are tested without training,
and every result is kept in a JSON state file, so an interrupted search continues where it
stopped: the procedure is replayed and a configuration already trained is looked up.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from companion.model.format import MAX_LAYERS, Arch
from companion.train.config import TrainError, hidden_label

STATE_FORMAT: Final = "companion-search/1"
COLUMNS: Final[tuple[Arch, ...]] = ("nn", "rnn", "lstm")
Evaluate = Callable[[Arch, tuple[int, ...]], float]


@dataclass(frozen=True)
class SearchPlan:
    """The shape of the search.

    Attributes:
        start_layers, start_width: the overestimate (6, 128).
        layer_step: layers taken away per step.
        widths: the widths to try below ``start_width``, largest first.
        tolerance: "similar" means at most this much worse, relatively, than the best kept.
        max_layers: the most layers step 4 may reach.
    """

    start_layers: int = 6
    start_width: int = 128
    layer_step: int = 2
    widths: tuple[int, ...] = (112, 96, 80, 64, 48, 32, 16)
    tolerance: float = 0.02
    max_layers: int = 6

    def __post_init__(self) -> None:
        if not 1 <= self.start_layers <= MAX_LAYERS or self.start_width < 1:
            raise TrainError(f"--start: 1..{MAX_LAYERS} layers of at least 1 cell")
        if self.layer_step < 1:
            raise TrainError(f"--layer-step must be >= 1, got {self.layer_step}")
        if list(self.widths) != sorted(set(self.widths), reverse=True) or any(
            not 1 <= w < self.start_width for w in self.widths
        ):
            raise TrainError(
                f"--widths must be distinct, decreasing and below the start width "
                f"{self.start_width}, got {list(self.widths)}"
            )
        if not 0 <= self.tolerance < 1:
            raise TrainError(f"--tolerance must be in [0, 1), got {self.tolerance}")
        if not self.start_layers <= self.max_layers <= MAX_LAYERS:
            raise TrainError(f"max layers must be in {self.start_layers}..{MAX_LAYERS}")

    def as_dict(self) -> dict[str, Any]:
        return {
            "start": [self.start_layers, self.start_width],
            "layer_step": self.layer_step,
            "widths": list(self.widths),
            "tolerance": self.tolerance,
            "max_layers": self.max_layers,
        }


def width_ladder(start_width: int, cell_step: int) -> tuple[int, ...]:
    """``start_width - cell_step``, ``- 2 cell_step``, ... while positive."""
    if cell_step < 1:
        raise TrainError(f"--cell-step must be >= 1, got {cell_step}")
    return tuple(range(start_width - cell_step, 0, -cell_step))


@dataclass(frozen=True)
class Step:
    """One trained candidate: its phase, shape, loss and whether the search kept it."""

    phase: str
    hidden: tuple[int, ...]
    loss: float
    kept: bool


def search_architecture(arch: Arch, evaluate: Evaluate, plan: SearchPlan) -> list[Step]:
    """Run the procedure for one architecture; ``evaluate`` trains a shape, returns its loss."""
    layers, width = plan.start_layers, plan.start_width
    best = evaluate(arch, (width,) * layers)
    steps = [Step("start", (width,) * layers, best, kept=True)]

    def attempt(phase: str, n_layers: int, n_cells: int) -> bool:
        nonlocal best
        hidden = (n_cells,) * n_layers
        loss = evaluate(arch, hidden)
        kept = loss <= best * (1.0 + plan.tolerance)
        best = min(best, loss) if kept else best
        steps.append(Step(phase, hidden, loss, kept))
        return kept

    while layers > 1:
        fewer = max(1, layers - plan.layer_step)
        if not attempt("remove layers", fewer, width):
            break
        layers = fewer
    shrunk = False
    for narrower in plan.widths:
        if not attempt("shrink cells", layers, narrower):
            break
        width, shrunk = narrower, True
    if shrunk:
        while layers < plan.max_layers and attempt("add a layer", layers + 1, width):
            layers += 1
    return steps


def best_step(steps: Sequence[Step]) -> Step:
    """The lowest validation loss trained (thesis 4.2: the architecture's result)."""
    return min(steps, key=lambda s: s.loss)


# -- the state file -------------------------------------------------------------------------


def candidate_key(arch: str, hidden: tuple[int, ...]) -> str:
    """``rnn/1x72``: a candidate's key in the state file and the stem of its files."""
    return f"{arch}/{hidden_label(hidden)}"


class SearchState:
    """Every trained candidate of a search and the budget they were trained with, in JSON.

    Args:
        path: the state file; read if it exists (and ``resume``), written after each result.
        budget: what every candidate is trained with (a state made with another is refused).
        resume: continue the search recorded in ``path``.

    Raises:
        TrainError: the file exists without ``resume``, is unreadable, or has another budget.
    """

    def __init__(self, path: Path, budget: Mapping[str, Any], *, resume: bool) -> None:
        self.path = path
        self.budget = dict(budget)
        self.results: dict[str, dict[str, Any]] = {}
        if not path.exists():
            return
        if not resume:
            raise TrainError(
                f"{path} exists (an earlier search): pass --resume to continue it, "
                "or choose another output folder"
            )
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise TrainError(f"{path}: not a readable search state ({exc})") from exc
        if not isinstance(data, dict) or data.get("format") != STATE_FORMAT:
            raise TrainError(f"{path}: not a {STATE_FORMAT} state file")
        if data.get("budget") != json.loads(json.dumps(self.budget)):
            theirs = data.get("budget") or {}
            diff = [k for k in self.budget if theirs.get(k) != self.budget[k]]
            raise TrainError(
                f"{path}: made with another budget (differs in {', '.join(diff)}); "
                "resume with the same options or choose another output folder"
            )
        self.results = dict(data.get("results") or {})

    def get(self, arch: str, hidden: tuple[int, ...]) -> dict[str, Any] | None:
        return self.results.get(candidate_key(arch, hidden))

    def put(self, arch: str, hidden: tuple[int, ...], result: Mapping[str, Any]) -> None:
        self.results[candidate_key(arch, hidden)] = {
            "arch": arch,
            "hidden": list(hidden),
            **result,
        }
        self.save()

    def save(self) -> None:
        """Write the state atomically (a crash while writing keeps the previous one)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(
            {"format": STATE_FORMAT, "budget": self.budget, "results": self.results},
            indent=1,
            sort_keys=True,
        )
        fd, name = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent
        )
        with os.fdopen(fd, "w") as f:
            f.write(text + "\n")
        os.replace(name, self.path)


def cached(
    state: SearchState, train: Callable[[Arch, tuple[int, ...]], Mapping[str, Any]]
) -> Evaluate:
    """An ``evaluate`` that trains a candidate only if ``state`` has no result for it.

    ``train`` returns at least ``val_loss``; everything it returns is kept in the state.
    """

    def evaluate(arch: Arch, hidden: tuple[int, ...]) -> float:
        known = state.get(arch, hidden)
        if known is None:
            known = dict(train(arch, hidden))
            state.put(arch, hidden, known)
        return float(known["val_loss"])

    return evaluate


# -- the table ------------------------------------------------------------------------------


def table_markdown(
    paths: Mapping[Arch, Sequence[Step]], caption: str, start_width: int = 128
) -> str:
    """Table 2's layout: rows n_l/n_n, columns NN, RNN, LSTM, "-" where not trained; each
    architecture's lowest loss in bold; ``caption`` below it.

    Rows run as in the thesis: widest first; at the start width most layers first (the
    removal phase), at the others fewest layers first (the adding phase).
    """
    loss: dict[tuple[int, int], dict[str, float]] = {}
    for arch, steps in paths.items():
        for s in steps:
            loss.setdefault((len(s.hidden), s.hidden[0]), {})[arch] = s.loss
    best = {arch: best_step(steps).loss for arch, steps in paths.items() if steps}
    rows = sorted(loss, key=lambda r: (-r[1], -r[0] if r[1] == start_width else r[0]))
    lines = ["| n_l/n_n | NN | RNN | LSTM |", "| --- | --- | --- | --- |"]
    for layers, width in rows:
        cells = []
        for arch in COLUMNS:
            value = loss[(layers, width)].get(arch)
            if value is None:
                cells.append("-")
            elif value == best.get(arch):
                cells.append(f"**{value:.4f}**")
            else:
                cells.append(f"{value:.4f}")
        lines.append(f"| {layers}/{width} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n" + caption + "\n"


def path_lines(arch: str, steps: Sequence[Step], tolerance: float) -> list[str]:
    """The search's decisions for one architecture, one line per candidate."""
    out = [f"{arch.upper()}:"]
    for s in steps:
        verdict = "kept" if s.kept else f"rejected (more than {tolerance:.0%} worse)"
        out.append(f"  {s.phase:<14} {len(s.hidden)}/{s.hidden[0]:<4} {s.loss:.4f}  {verdict}")
    winner = best_step(steps)
    out.append(f"  best: {len(winner.hidden)}/{winner.hidden[0]} ({winner.loss:.4f})")
    return out
