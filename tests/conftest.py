"""Shared test helpers. Tests may read ../shared (CI has it beside the clone) and skip,
saying why, where it is absent."""

from __future__ import annotations

import os
from pathlib import Path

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


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} is absent (CI lays shared/ beside the clone)")
    return SHARED
