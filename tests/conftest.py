"""Shared test helpers. Tests may read ../shared (CI has it beside the clone) and skip,
saying why, where it is absent."""

from __future__ import annotations

import importlib
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
IN_CI = os.environ.get("CI", "").lower() == "true"


def require_tool(available: bool, what: str, install: str) -> None:
    """Skip when a tool is missing on a developer's machine; in CI a missing tool fails."""
    if available:
        return
    message = f"{what} is not installed ({install})"
    if IN_CI:
        pytest.fail(f"CI must run this test: {message}")
    pytest.skip(message)


def require(module: str, reason: str) -> ModuleType:
    """Import an optional dependency (an extra) for a test, and return it.

    On a developer's machine a missing module skips with ``reason``; under CI=true it fails,
    as a missing tool does: CI installs every extra, so a skip there would hide a broken
    install or a test that never runs.
    """
    if IN_CI:
        try:
            return importlib.import_module(module)
        except ImportError as exc:
            pytest.fail(f"CI must run this test: {module} does not import ({exc}); {reason}")
    found: ModuleType = pytest.importorskip(module, reason=reason)
    return found


VCAN = Path("/sys/class/net/vcan0")
"""``needs_vcan`` tests skip without it, under CI=true too: the one exemption, by name, from the
no-skip rule of :func:`require` (CI machines have no vcan kernel module; deploy/check-vcan.sh
runs them on the Pi)."""


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("needs_vcan") is not None and not VCAN.exists():
        pytest.skip(
            "needs a vcan0 interface (modprobe vcan; ip link add vcan0 type vcan; ip link set "
            "vcan0 up; or run deploy/check-vcan.sh): exempt from CI's no-skip rule"
        )


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} is absent (CI lays shared/ beside the clone)")
    return SHARED


@pytest.fixture(autouse=True)
def _restore_root_logging() -> Iterator[None]:
    """A command run in-process (``companion demo``, ``companion run``) configures the root
    logger for a real terminal: its level and a handler on the stream of that moment. Left in
    place, a later test's log records are filtered out or written to a closed stream (seen: a
    recorder test missed its warnings after the demo's tests set the root level to error)."""
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)
