"""What ``companion train fit`` and ``companion train search`` do once their options are parsed
(imported only then: it brings torch)."""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.model.format import Arch
from companion.train.config import TrainConfig, TrainError, hidden_label
from companion.train.data import TrainingData, load_training_windows, prepare
from companion.train.run import train_and_export
from companion.train.search import (
    COLUMNS,
    SearchPlan,
    SearchState,
    Step,
    cached,
    path_lines,
    search_architecture,
    table_markdown,
    width_ladder,
)

STATE_NAME = "search.json"
TABLE_NAME = "table2.md"
# options left out of the printed command (they do not change the result)
_NOT_IN_COMMAND = {
    "windows",
    "output",
    "resume",
    "quiet",
    "threads",
    "train_parser",
    "train_command",
    "command_name",
}


def _load(windows: Path, config: TrainConfig) -> TrainingData:
    ws, sha = load_training_windows(windows, config.input_filter)
    return prepare(ws, sha, config)


def run_train(args: argparse.Namespace, windows: Path, config: TrainConfig) -> int:
    """``companion train fit WINDOWS.npz -o MODEL.npz``."""
    output = Path(args.output)
    if output.suffix != ".npz":
        raise TrainError(f"-o {output}: model files end in .npz")
    data = _load(windows, config)
    print(_data_line(data), file=sys.stderr)
    trained = train_and_export(
        data, config, output, dataset_file=windows.name, resume=args.resume, quiet=args.quiet
    )
    print("\n".join(trained.report()))
    return 0


def _data_line(data: TrainingData) -> str:
    return (
        f"training on {len(data.x_train):,} windows of {len(data.train_recordings)} "
        f"recording(s), validating on {len(data.x_val):,} of {len(data.val_recordings)} "
        f"(input filter {data.input_filter}; {data.windows_total:,} windows in the file)"
    )


def plan_from_args(args: argparse.Namespace) -> SearchPlan:
    """The :class:`SearchPlan` the search options ask for."""
    start = tuple(args.start) if args.start is not None else (128,) * 6
    if len(set(start)) != 1:
        raise TrainError(f"--start must be LxN (equal widths), got {start}")
    layers, width = len(start), start[0]
    widths = args.widths if args.widths is not None else width_ladder(width, args.cell_step or 16)
    return SearchPlan(
        start_layers=layers,
        start_width=width,
        layer_step=args.layer_step or 2,
        widths=tuple(widths),
        tolerance=0.02 if args.tolerance is None else args.tolerance,
        max_layers=max(layers, 6),
    )


def search_command(args: argparse.Namespace, windows: Path) -> str:
    """The ``companion train search`` command that repeats this search (defaults left out)."""
    parser: argparse.ArgumentParser = args.train_parser
    parts = ["companion", "train", "search", str(windows), "-o", str(args.output)]
    for dest, value in sorted(vars(args).items()):
        if dest in _NOT_IN_COMMAND or dest == "command" or value == parser.get_default(dest):
            continue
        flag = "--" + dest.replace("_", "-")
        if value is True:
            parts.append(flag)
        elif isinstance(value, tuple):
            text = ",".join(map(str, value)) if dest == "widths" else hidden_label(value)
            parts += [flag, text]
        else:
            parts += [flag, str(value)]
    return shlex.join(parts)


def run_search(args: argparse.Namespace, windows: Path, config: TrainConfig) -> int:
    """``companion train search WINDOWS.npz -o DIR``."""
    archs = _archs(args.archs)
    plan = plan_from_args(args)
    out = Path(args.output)
    if out.suffix == ".npz":
        raise TrainError(f"-o {out}: a search writes a folder, not a model file")
    data = _load(windows, config)
    print(_data_line(data), file=sys.stderr)
    budget = _budget(config, plan, data)
    state = SearchState(out / STATE_NAME, budget, resume=args.resume)

    def train(arch: Arch, hidden: tuple[int, ...]) -> Mapping[str, Any]:
        candidate = replace(config, arch=arch, hidden=hidden)
        name = f"{arch}-{hidden_label(hidden)}"
        trained = train_and_export(
            data,
            candidate,
            out / f"{name}.npz",
            dataset_file=windows.name,
            resume=True,
            quiet=args.quiet,
            label=f"search {arch} {hidden_label(hidden)}",
        )
        r = trained.result
        print(
            f"  {arch} {len(hidden)}/{hidden[0]}: validation loss {r.best_val_loss:.4f} "
            f"(epoch {r.best_epoch} of {r.epochs_run}, {r.seconds:.0f} s)",
            file=sys.stderr,
        )
        return {
            "val_loss": r.best_val_loss,
            "train_loss": r.train_loss,
            "best_epoch": r.best_epoch,
            "epochs_run": r.epochs_run,
            "stopped": r.stopped,
            "seconds": round(r.seconds, 1),
            "model": trained.exported.path.name,
            "parity_max_abs_std": trained.exported.parity_max_abs,
        }

    evaluate = cached(state, train)
    paths: dict[Arch, list[Step]] = {}
    for arch in archs:
        paths[arch] = search_architecture(arch, evaluate, plan)
    caption = search_caption(config, plan, data, state)
    table = table_markdown(paths, caption, plan.start_width)
    decisions = [line for arch in archs for line in path_lines(arch, paths[arch], plan.tolerance)]
    command = search_command(args, windows)
    text = (
        f"{table}\nProduced by:\n\n```\n{command}\n```\n\nThe search's decisions:\n\n```\n"
        + "\n".join(decisions)
        + "\n```\n"
    )
    (out / TABLE_NAME).write_text(text)
    print(table)
    print("\n".join(decisions))
    print(f"\nwrote {out / TABLE_NAME} and {out / STATE_NAME}")
    return 0


def _archs(text: str | None) -> list[Arch]:
    if text is None:
        return list(COLUMNS)
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in COLUMNS]
    if bad or not names:
        raise TrainError(f"--archs: expected names of {', '.join(COLUMNS)}, got {text!r}")
    return [a for a in COLUMNS if a in names]


def _budget(config: TrainConfig, plan: SearchPlan, data: TrainingData) -> dict[str, Any]:
    key = {k: v for k, v in config.result_key().items() if k not in {"arch", "hidden"}}
    return {
        **key,
        "epochs": config.epochs,
        "patience": config.patience,
        "min_rel_improvement": config.min_rel_improvement,
        "time_limit_min": config.time_limit_min,
        "dataset_sha256": data.dataset_sha256,
        "plan": plan.as_dict(),
    }


def search_caption(
    config: TrainConfig, plan: SearchPlan, data: TrainingData, state: SearchState
) -> str:
    """Table 2's caption: what the losses are and the budget every candidate had."""
    seconds = sum(float(r.get("seconds", 0.0)) for r in state.results.values())
    sub = (
        f"a --max-windows {config.max_windows:,} subsample of {data.windows_total:,}"
        if config.max_windows
        else f"all {data.windows_total:,}"
    )
    limit = f", at most {config.time_limit_min:g} min each" if config.time_limit_min else ""
    return (
        "Best validation loss (thesis eq. 13: weighted Euclidean distance on standardized "
        "outputs, w = (0.3, 0.3, 0.3, 0.1)) of every configuration n_l/n_n (hidden layers / "
        "cells per layer) the search trained; bold: each architecture's lowest; -: not "
        f"trained. Budget of every candidate: at most {_epochs(config.epochs)} (early stopping "
        f"after {config.patience} without a {config.min_rel_improvement:g} relative "
        f"improvement{limit}), {len(data.x_train):,} training and {len(data.x_val):,} "
        f"validation windows ({sub} windows; split by recording), batch {config.batch}, Adam "
        f"with lr {config.lr:g} exp(-{config.lr_decay:g} epoch), seed {config.seed}, input "
        f"filter {data.input_filter}. 'Similar' = within {plan.tolerance:.0%} of the best loss "
        f"kept. Data set sha256 {data.dataset_sha256[:16]}; {len(state.results)} candidates, "
        f"{seconds / 60:.1f} min of training in all."
    )


def _epochs(n: int) -> str:
    return f"{n} epoch" if n == 1 else f"{n} epochs"
