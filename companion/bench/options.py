"""What ``companion bench``'s parser and its body share: the defaults, the error, and the
command line that repeats a run. Light (no NumPy), so the parser can import it; the body,
:mod:`companion.bench.runner`, imports it too, and neither imports the other at load time.
"""

from __future__ import annotations

import argparse
import shlex

from companion.errors import CompanionError

DEFAULT_N = 100_000
QUICK_N = 10_000
DEFAULT_SLOW_N = 20_000
ISA_CHOICES = ("auto", "baseline", "avx2", "avx512")


class BenchError(CompanionError):
    """A benchmark that cannot start: an unusable option value."""


def command_line(args: argparse.Namespace) -> str:
    """The ``companion bench`` command that repeats this run."""
    parts = ["companion", "bench"]
    if args.model:
        parts += ["--model", str(args.model)]
    if args.isa != "auto":
        parts += ["--isa", args.isa]
    if args.quick:
        parts.append("--quick")
    elif args.n is not None:
        parts += ["--n", str(args.n)]
    if args.slow_n != DEFAULT_SLOW_N:
        parts += ["--slow-n", str(args.slow_n)]
    if args.json is not None:
        parts += ["--json"] + ([] if args.json == "-" else [str(args.json)])
    if args.quiet:
        parts.append("--quiet")
    return shlex.join(parts)
