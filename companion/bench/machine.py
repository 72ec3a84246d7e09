"""What the benchmark ran on: CPU, cores, the kernel's build, package versions.

Versions come from the installed distributions' metadata, so reading them imports nothing
(torch takes seconds to import and a benchmark header should not).
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from companion import _rnn
from companion.hostinfo import cpu_model
from companion.model.predictor import ISAS, isa_available

PACKAGES = ("numpy", "torch", "onnxruntime", "onnx")
# env variables that change how numpy's BLAS or the kernel dispatch behave; recorded as found
ENV_VARS = ("COMPANION_ISA", "OPENBLAS_CORETYPE", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")


def package_version(name: str) -> str | None:
    """The installed version of distribution ``name``, or None when it is not installed."""
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def kernel_module() -> dict[str, str]:
    """Which compiled ``companion._rnn`` ran: its file and a short SHA-256 of it.

    The kernels are rebuilt as they are worked on; the hash tells two runs' builds apart.
    """
    path = Path(str(_rnn.__file__))
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    except OSError:
        digest = "unreadable"
    return {"path": str(path), "sha256": digest}


def source_revision() -> str | None:
    """The git commit of the source tree (with "+dirty" if it has changes), or None."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None  # not a checkout, or no git (an installed package on the Pi)
    return head + ("+dirty" if dirty else "") if head else None


def machine_info(isa_used: str) -> dict[str, Any]:
    """The header of the report, as JSON-ready values."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 0
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    build = dict(_rnn.build_info())
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count() or 0,
        "cores_usable": usable,
        "load_average": load,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "isa_used": isa_used,
        "isa_available": [name for name in ISAS if name != "auto" and isa_available(name)],
        "build": {k: build[k] for k in sorted(build)},
        "kernel_module": kernel_module(),
        "source_revision": source_revision(),
        "versions": {name: package_version(name) for name in PACKAGES},
        "env": {name: os.environ[name] for name in ENV_VARS if name in os.environ},
    }
