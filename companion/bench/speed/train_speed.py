"""Time Adam steps of the training loop, per architecture and thread count.

``python -m companion.bench.speed.train_speed [--steps N] [--threads 1,2] [--shapes rnn:1x72,...]``
prints milliseconds per step (forward, loss, backward, Adam) at batch 128 on random standardized
windows, the same work as one step of ``companion train``. Used for docs/performance.md.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from companion.model.format import Arch
from companion.model.randomize import random_model
from companion.train.config import parse_hidden
from companion.train.fit import _adam
from companion.train.objective import weighted_euclidean
from companion.train.torch_nets import PredictionNet

_ARCHS: dict[str, Arch] = {"rnn": "rnn", "lstm": "lstm", "nn": "nn"}
DEFAULT_SHAPES = "rnn:1x72,lstm:1x72,nn:1x96,rnn:6x128,lstm:6x128,nn:6x128"


def ms_per_step(arch: Arch, hidden: tuple[int, ...], threads: int, steps: int, batch: int) -> float:
    """The median of three timings of ``steps`` Adam steps, in milliseconds per step."""
    torch.set_num_threads(threads)
    net = PredictionNet(random_model(arch, hidden, seed=0))
    opt = _adam(net, 1e-3)
    rng = np.random.default_rng(0)
    n = steps * batch
    x = torch.from_numpy(rng.standard_normal((n, 5, 6)).astype(np.float32))
    y = torch.from_numpy(rng.standard_normal((n, 4)).astype(np.float32))
    order = torch.from_numpy(rng.permutation(n))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        for k in range(steps):
            idx = order[k * batch : (k + 1) * batch]
            loss = weighted_euclidean(net(x[idx]), y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
        times.append((time.perf_counter() - t0) / steps * 1e3)
    return float(np.median(times))


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m companion.bench.speed.train_speed", description=__doc__
    )
    parser.add_argument("--steps", type=int, default=300, help="steps per timing (300)")
    parser.add_argument("--batch", type=int, default=128, help="batch size (128)")
    parser.add_argument("--threads", default="1,2", help="thread counts to try (1,2)")
    parser.add_argument("--shapes", default=DEFAULT_SHAPES, help=f"arch:LxN,... ({DEFAULT_SHAPES})")
    args = parser.parse_args(argv)
    threads = [int(t) for t in args.threads.split(",")]
    print(f"ms per Adam step at batch {args.batch} (median of 3 x {args.steps} steps)")
    print(f"{'shape':<12}" + "".join(f"{f'{t} thread(s)':>14}" for t in threads))
    for spec in args.shapes.split(","):
        name, _, hidden_text = spec.partition(":")
        arch = _ARCHS.get(name)
        if arch is None:
            parser.error(f"--shapes: unknown architecture {name!r} in {spec!r}")
        hidden = parse_hidden(hidden_text)
        row = [ms_per_step(arch, hidden, t, args.steps, args.batch) for t in threads]
        print(f"{spec:<12}" + "".join(f"{v:>14.2f}" for v in row))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
