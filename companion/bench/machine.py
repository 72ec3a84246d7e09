"""What the benchmark ran on: CPU, cores, the kernel's build, package versions.

Versions come from the installed distributions' metadata, so reading them imports nothing
(torch takes seconds to import and a benchmark header should not).
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from companion import _rnn
from companion.model.predictor import ISAS, isa_available
from companion.util.hostinfo import cpu_model, source_revision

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
