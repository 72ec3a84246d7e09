"""Peak memory of an inference-only process: python, numpy and the predictor, no torch.

A fresh interpreter (``sys.executable -c``) imports ``companion.model``, loads the model,
runs a few thousand batch predictions and stream pushes and reports its peak resident set
and which heavy packages ended up imported. ``companion.model`` must never pull in torch: if
it does, that is a bug, and the report says so. A second process that imports numpy alone
gives the floor that companion adds to.

The peak is ``VmHWM`` of ``/proc/self/status`` where there is one, not ``ru_maxrss``: Linux
carries the parent's peak into ``ru_maxrss`` across fork and exec (the forked copy of the
parent's memory counts until exec replaces it), so a child of a benchmark that has loaded
torch reports some 250 MB it never used. ``VmHWM`` starts afresh at exec. ``ru_maxrss`` is
recorded beside it, and is the figure used where ``/proc`` is missing.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

TIMEOUT_S = 120.0
HEAVY = ("torch", "onnxruntime", "onnx")

_INFERENCE = """
import json, resource, sys
from companion.model import Predictor, random_windows
predictor = Predictor.from_file(sys.argv[1], isa=sys.argv[2])
windows = random_windows(predictor.model, 4, seed=1)
one = windows[:1]
for _ in range(int(sys.argv[3])):
    predictor.predict(windows)
    predictor.predict(one)
stream = predictor.stream(4)
dt = predictor.model.sample_period_s
for k in range(int(sys.argv[3])):
    for motor in range(4):
        stream.push(motor, dt * (k + 1), 0.5, 5500.0, 15.4, 6.0, 35.0)
print(json.dumps({
    **peak(),
    "loaded": sorted(m for m in sys.modules if m.split(".")[0] in json.loads(sys.argv[4])),
}))
"""

_NUMPY_ONLY = """
import json
import numpy
print(json.dumps(peak()))
"""

# Defines peak() in the child: both figures, in KiB (VmHWM None without /proc).
_PEAK = """
import json, resource
def peak():
    hwm = None
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    hwm = int(line.split()[1])
    except OSError:
        pass
    return {"vmhwm_kib": hwm, "ru_maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}
"""


@dataclass(frozen=True, slots=True)
class RssResult:
    """Peak RSS of the inference-only process.

    Attributes:
        ok: the process ran and reported.
        maxrss_kib: its peak resident set, KiB (``VmHWM``, else ``ru_maxrss``).
        source: which of the two ``maxrss_kib`` is.
        ru_maxrss_kib: ``ru_maxrss`` as the process saw it (includes the parent's peak).
        numpy_only_kib: the peak of a process that imports numpy only (None if it failed).
        heavy_modules: top-level names of torch/onnx/onnxruntime modules it had imported.
        iterations: batch predictions (and rounds of 4 pushes) it ran.
        error: why it failed, when it did.
    """

    ok: bool
    maxrss_kib: int = 0
    source: str = ""
    ru_maxrss_kib: int = 0
    numpy_only_kib: int | None = None
    heavy_modules: tuple[str, ...] = ()
    iterations: int = 0
    error: str = ""

    @property
    def maxrss_mb(self) -> float:
        """Peak RSS in MB (10^6 bytes)."""
        return self.maxrss_kib * 1024 / 1e6

    @property
    def torch_imported(self) -> bool:
        return any(m.split(".")[0] == "torch" for m in self.heavy_modules)

    def to_json(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "maxrss_kib": self.maxrss_kib,
            "maxrss_mb": round(self.maxrss_mb, 2),
            "source": self.source,
            "ru_maxrss_kib": self.ru_maxrss_kib,
            "numpy_only_kib": self.numpy_only_kib,
            "numpy_only_mb": (
                None if self.numpy_only_kib is None else round(self.numpy_only_kib * 1024 / 1e6, 2)
            ),
            "torch_imported": self.torch_imported,
            "heavy_modules": list(self.heavy_modules),
            "iterations": self.iterations,
            "error": self.error,
        }


def _peak_kib(report: dict[str, Any]) -> tuple[int, str]:
    if report.get("vmhwm_kib") is not None:
        return int(report["vmhwm_kib"]), "VmHWM"
    return int(report["ru_maxrss_kib"]), "ru_maxrss"


def _run(code: str, *args: str) -> dict[str, Any]:
    # -P: no current directory on sys.path. ``python -c`` puts it first, so run from a
    # checkout the child imported the source tree's ``companion`` (without the compiled
    # ``_rnn`` of a non-editable install) instead of the installed package.
    proc = subprocess.run(
        [sys.executable, "-P", "-c", _PEAK + code, *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"exit code {proc.returncode}: {last}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def measure_rss(model_path: Path, isa: str = "auto", iterations: int = 5_000) -> RssResult:
    """Run the inference-only process and read its peak RSS.

    Args:
        model_path: the model file the process loads.
        isa: the instruction set it compiles for (as ``--isa``).
        iterations: batch predictions (and rounds of 4 stream pushes) it runs.

    Returns:
        The result; ``ok`` is False (with ``error``) if the process failed, never raises for
        that.
    """
    try:
        child = _run(_INFERENCE, str(model_path), isa, str(iterations), json.dumps(HEAVY))
    except (RuntimeError, OSError, subprocess.TimeoutExpired, ValueError) as exc:
        return RssResult(ok=False, iterations=iterations, error=str(exc))
    try:
        floor: int | None = _peak_kib(_run(_NUMPY_ONLY))[0]
    except (RuntimeError, OSError, subprocess.TimeoutExpired, ValueError):
        floor = None
    peak, source = _peak_kib(child)
    return RssResult(
        ok=True,
        maxrss_kib=peak,
        source=source,
        ru_maxrss_kib=int(child["ru_maxrss_kib"]),
        numpy_only_kib=floor,
        heavy_modules=tuple(child["loaded"]),
        iterations=iterations,
    )
