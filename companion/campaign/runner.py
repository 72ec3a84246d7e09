"""Run the campaign: for each phase and seed, one healthy flight to the onset, forked into
every scenario (failure mode x real fault or none) at that instant, so a scenario costs only
the seconds after the onset and every scenario of a seed shares the same past. The forks run
``jobs`` at a time; each sends its :class:`~companion.campaign.world.Outcome` back through a
pipe. Deterministic: the same seed gives the same outcome, whatever ``jobs`` is.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import select
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from companion.campaign.modes import FAULT_MOTOR, MODES
from companion.campaign.phases import PHASES
from companion.campaign.world import AT, Outcome, World
from companion.detect.stream import Pipeline


@dataclass(frozen=True)
class Scenario:
    """One cell of the campaign: a phase, a failure mode, a real fault (None: healthy)."""

    phase: str
    mode: str
    fault: str | None

    @property
    def label(self) -> str:
        return f"{self.phase} / {self.mode} / {self.fault or 'healthy'}"


@dataclass(frozen=True)
class Run:
    scenario: Scenario
    seed: int
    outcome: Outcome
    seconds: float
    """Wall time of the run's own process."""


def run_to_json(run: Run) -> str:
    """One line of the runs file (``--runs``): the scenario, the seed, what it did."""
    return json.dumps(
        {
            "scenario": dataclasses.asdict(run.scenario),
            "seed": run.seed,
            "seconds": run.seconds,
            # asdict would count a Counter's (key, value) pairs as its elements
            "outcome": {**dataclasses.asdict(run.outcome), "kinds": dict(run.outcome.kinds)},
        }
    )


def run_from_json(line: str) -> Run:
    """A line of the runs file back (:func:`run_to_json`)."""
    d = json.loads(line)
    o = d["outcome"]
    out = Outcome(
        **{
            **o,
            "actions": [(k, tr, tuple(m), t) for k, tr, m, t in o["actions"]],
            "faults": [(m, t) for m, t in o["faults"]],
            "blocked": [(tuple(m), why) for m, why in o["blocked"]],
            "kinds": Counter(o["kinds"]),
        }
    )
    return Run(Scenario(**d["scenario"]), int(d["seed"]), out, float(d["seconds"]))


def scenarios(
    phases: Sequence[str], modes: Sequence[str], faults: Sequence[str | None]
) -> list[Scenario]:
    return [Scenario(p, m, f) for p in phases for m in modes for f in faults]


def _child(world: World, sc: Scenario, write_fd: int) -> None:
    """In the forked process: the scenario from the onset on, its outcome into the pipe."""
    start = time.process_time()
    try:
        mode = MODES[sc.mode]
        world.forked(f"{sc.mode}-{sc.fault or 'healthy'}".replace(" ", "_").replace("/", "_"))
        mode.apply(world)
        out = world.run(AT + mode.after_s, sc.fault, FAULT_MOTOR)
    except BaseException as exc:  # a crash is reported, never lost
        out = Outcome(error=f"{type(exc).__name__}: {exc}")
    data = pickle.dumps((out, time.process_time() - start))
    with os.fdopen(write_fd, "wb") as f:
        f.write(data)


def run_campaign(
    cells: Sequence[Scenario],
    seeds: Sequence[int],
    *,
    jobs: int = 2,
    directory: Path | None = None,
    progress: Callable[[Run, int, int], None] | None = None,
) -> Iterator[Run]:
    """Every scenario of ``cells`` at every seed, as each run ends (``progress`` told too:
    the run, how many are done, how many in all)."""
    by_phase: dict[str, list[Scenario]] = {}
    for sc in cells:
        by_phase.setdefault(sc.phase, []).append(sc)
    total, done = len(cells) * len(seeds), 0
    with tempfile.TemporaryDirectory(prefix="companion-campaign-", dir=directory) as tmp:
        # seed by seed, every phase within a seed: a campaign stopped early (its --runs file)
        # has whole seeds of every scenario
        for seed in seeds:
            for phase_name, group in by_phase.items():
                world = World(
                    PHASES[phase_name],
                    seed,
                    Pipeline.from_files(),
                    Path(tmp) / f"{phase_name}-{seed}",
                )
                world.sim.run(AT - 1e-6)  # the shared past, to just before the onset
                for run in _fork_all(world, group, seed, jobs):
                    done += 1
                    if progress is not None:
                        progress(run, done, total)
                    yield run
                world.sim.close()


def _fork_all(world: World, group: list[Scenario], seed: int, jobs: int) -> Iterator[Run]:
    pending = list(group)
    running: dict[int, tuple[int, Scenario, list[bytes]]] = {}  # read fd -> (pid, sc, data)
    while pending or running:
        while pending and len(running) < max(1, jobs):
            sc = pending.pop(0)
            r, w = os.pipe()
            pid = os.fork()
            if pid == 0:  # the child: never returns into the parent's code
                os.close(r)
                code = 0
                try:
                    _child(world, sc, w)
                except BaseException:
                    code = 1
                os._exit(code)
            os.close(w)
            running[r] = (pid, sc, [])
        ready, _, _ = select.select(list(running), [], [])
        for fd in ready:
            chunk = os.read(fd, 1 << 16)
            pid, sc, data = running[fd]
            if chunk:
                data.append(chunk)
                continue
            os.close(fd)
            del running[fd]
            _, status = os.waitpid(pid, 0)
            try:
                out, seconds = pickle.loads(b"".join(data))
            except Exception:
                out, seconds = Outcome(error=f"the run's process ended with status {status}"), 0.0
            yield Run(sc, seed, out, seconds)
