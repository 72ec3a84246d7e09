"""The shared test helpers of conftest.py: optional dependencies skip locally, fail in CI."""

from __future__ import annotations

import conftest
import pytest

MISSING = "companion_no_such_module"


def test_require_returns_the_module_locally_and_in_ci(monkeypatch: pytest.MonkeyPatch) -> None:
    for in_ci in (False, True):
        monkeypatch.setattr(conftest, "IN_CI", in_ci)
        assert conftest.require("json", "stdlib").__name__ == "json"


def test_require_skips_a_missing_module_on_a_developer_machine(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(conftest, "IN_CI", False)
    with pytest.raises(pytest.skip.Exception, match="the test extra"):
        conftest.require(MISSING, "the test extra")


def test_require_fails_a_missing_module_in_ci(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(conftest, "IN_CI", True)
    with pytest.raises(pytest.fail.Exception, match=f"CI must run this test: {MISSING}"):
        conftest.require(MISSING, "the test extra")
