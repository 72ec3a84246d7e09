"""The detector's shared rules (:mod:`companion.detect.rules`): the scalar and the array forms
give the same answers, the streaming and the batch detector agree where their copies did not,
and no copy of a rule grows back anywhere else in the package (a static scan that is shown to
catch a planted copy)."""

from __future__ import annotations

import ast
import itertools
import math
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

from companion.detect import rules
from companion.detect.arrays import MotorArrays
from companion.detect.batch import command_lost_mask
from companion.detect.config import DetectorConfig
from companion.detect.stream import Pipeline
from companion.telemetry import MotorSample

NAN, INF = math.nan, math.inf
PACKAGE = REPO / "companion"
RULES_FILE = PACKAGE / "detect" / "rules.py"

THROTTLES = (NAN, INF, -INF, 0.0, 0.05, 0.1, 0.5, 1.0)
AGES = (NAN, INF, 0.0, 0.05, 0.1, 0.1000001, 3.0)
RPMS = (NAN, 0.0, 999.0, 1000.0, 5000.0)


# --- scalars and arrays alike --------------------------------------------------------------


def test_command_lost_scalars_and_arrays_agree() -> None:
    grid = list(itertools.product(THROTTLES, AGES))
    u = np.array([g[0] for g in grid])
    age = np.array([g[1] for g in grid])
    got = rules.command_lost(u, age, 0.1)
    assert got.dtype == np.bool_
    assert got.tolist() == [rules.command_lost(a, b, 0.1) for a, b in grid]
    # the cases by name: no set-point, a stale one, an unknown age, a fresh one
    assert rules.command_lost(NAN, 0.0, 0.1)
    assert rules.command_lost(INF, 0.0, 0.1)  # not a throttle any set-point sends
    assert rules.command_lost(0.5, 0.1000001, 0.1)
    assert rules.command_lost(0.5, NAN, 0.1)
    assert not rules.command_lost(0.5, 0.1, 0.1)  # at the timeout: still fresh


def test_command_lost_without_ages_counts_the_throttle_only() -> None:
    u = np.array(THROTTLES)
    assert rules.command_lost(u, None, 0.1).tolist() == [
        rules.command_lost(x, None, 0.1) for x in THROTTLES
    ]
    assert rules.command_lost(u, None, 0.1).tolist() == [not math.isfinite(x) for x in THROTTLES]


def test_spinning_scalars_and_arrays_agree() -> None:
    grid = list(itertools.product(THROTTLES, RPMS, (False, True)))
    u = np.array([g[0] for g in grid])
    rpm = np.array([g[1] for g in grid])
    lost = np.array([g[2] for g in grid])
    got = rules.spinning(u, rpm, lost, 0.1, 1000.0)
    assert got.dtype == np.bool_
    want = [rules.spinning(a, b, c, 0.1, 1000.0) for a, b, c in grid]
    assert got.tolist() == want
    assert all(type(w) is bool for w in want)  # plain bools, no NumPy scalars
    # the throttle tells while there is a set-point, the measured rpm while there is none
    assert rules.spinning(0.1, 0.0, False, 0.1, 1000.0)
    assert not rules.spinning(0.05, 9000.0, False, 0.1, 1000.0)
    assert rules.spinning(NAN, 1000.0, True, 0.1, 1000.0)
    assert not rules.spinning(0.9, 999.0, True, 0.1, 1000.0)
    assert not rules.spinning(0.9, NAN, True, 0.1, 1000.0)


def test_confirmed_scalars_and_arrays_agree() -> None:
    runs = np.arange(0, 12, dtype=np.int64)
    got = rules.confirmed(runs, 5)
    assert got.dtype == np.bool_
    assert got.tolist() == [rules.confirmed(int(k), 5) for k in runs]
    assert got.tolist() == [k >= 5 for k in runs]


@pytest.mark.parametrize(("n", "quorum"), [(1, 2), (2, 2), (3, 3), (4, 3), (6, 4), (8, 5)])
def test_common_cause_quorum(n: int, quorum: int) -> None:
    assert rules.common_cause_quorum(n) == quorum
    assert rules.common_cause_quorum(n) == math.ceil(n / 2) + 1


# --- the two detectors agree where their copies did not ------------------------------------


def test_a_non_finite_throttle_is_command_lost_in_both_detectors() -> None:
    """Behaviour change of issue 26: the batch detector's copy took an infinite throttle for no
    set-point (``command_lost``), the Pipeline's for an invalid reading (``sensor_invalid``).
    Both now ask :func:`companion.detect.rules.command_lost`."""
    cfg = DetectorConfig()
    n = 5
    a = MotorArrays(
        np.array([i * 0.01 for i in range(n)], np.float64),
        np.full(n, INF),
        np.tile([5000.0, 16.0, 4.0, 25.0], (n, 1)),
        setpoint_age=np.zeros(n),
    )
    assert command_lost_mask(a, cfg).all()
    p = Pipeline.from_files()
    states = {p.push(MotorSample(float(t), 0, INF, 5000.0, 16.0, 4.0, 25.0)).state for t in a.t}
    assert states == {"command_lost"}


# --- no copy of a rule outside detect/rules.py ---------------------------------------------

SPIN_RPM = re.compile(r">=\s*[\w.\[\]]*rpm_floor\b|\brpm_floor\s*<=")
SPIN_IDLE = re.compile(r">=\s*[\w.\[\]]*idle\w*\b|\bidle\w*\s*<=")
QUORUM = re.compile(r"//\s*2\s*\)\s*\+\s*1\b|ceil\([^()]*/\s*2\s*\)\s*\+\s*1\b")


def _without_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(body, list)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]  # type: ignore[attr-defined]
    return tree


def rule_copies(source: str, where: str) -> list[str]:
    """Where ``source`` writes the spinning rule (a comparison with ``rpm_floor`` and one with
    an idle throttle in the same function) or the common-cause quorum (``ceil(n/2) + 1``).
    Code only (docstrings and comments dropped, spacing normalised by ``ast.unparse``); each
    function is judged by itself, and the module's own statements as one more unit."""
    tree = _without_docstrings(ast.parse(source))
    defs = (ast.FunctionDef, ast.AsyncFunctionDef)
    units: list[tuple[str, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, defs):
            units.append((f"{where}:{node.lineno} {node.name}", ast.unparse(node)))
    assert isinstance(tree, ast.Module)
    top = [s for s in tree.body if not isinstance(s, (*defs, ast.ClassDef))]
    units.append((f"{where} (module level)", "\n".join(ast.unparse(s) for s in top)))
    found = []
    for name, code in units:
        if SPIN_RPM.search(code) and SPIN_IDLE.search(code):
            found.append(f"{name}: the spinning rule")
        if QUORUM.search(code):
            found.append(f"{name}: the common-cause quorum")
    return found


def _package_sources() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if p != RULES_FILE)


def test_the_scanner_catches_planted_copies() -> None:
    planted = (
        "def watched(x, u, lost, cfg):\n"
        "    return (x[0] >= cfg.rpm_floor) if lost else (u >= cfg.idle_throttle)\n"
        "\n"
        "def split(m, lost, cfg):\n"
        "    by_throttle = m.throttle >= cfg.idle_throttle\n"
        "    by_rpm = m.measured[:, 0] >= cfg.rpm_floor\n"
        "    return np.where(lost, by_rpm, by_throttle)\n"
        "\n"
        "class Stage:\n"
        "    def suspected(self):\n"
        "        quorum = -(-self.n_motors // 2) + 1\n"
        "        return quorum\n"
        "\n"
        "NEED = math.ceil(N / 2) + 1\n"
    )
    found = rule_copies(planted, "planted.py")
    assert found == [
        "planted.py:1 watched: the spinning rule",
        "planted.py:4 split: the spinning rule",
        "planted.py:10 suspected: the common-cause quorum",
        "planted.py (module level): the common-cause quorum",
    ]
    # the rule itself is what the scanner looks for
    rule_file = rule_copies(RULES_FILE.read_text(), "rules.py")
    assert any("spinning: the spinning rule" in f for f in rule_file)
    assert any("common_cause_quorum: the common-cause quorum" in f for f in rule_file)
    # and not what merely resembles it: a call of the rule, an idle test alone, a median
    clean = (
        '"""rpm >= rpm_floor and throttle >= idle (a docstring)"""\n'
        "def ok(u, x, lost, cfg):\n"
        "    # x[0] >= cfg.rpm_floor if lost else u >= idle (a comment)\n"
        "    usable = u >= cfg.idle_throttle\n"
        "    h = len(x) // 2 + 1\n"
        "    return usable and rules.spinning(u, x[0], lost, cfg.idle_throttle, cfg.rpm_floor)\n"
    )
    assert rule_copies(clean, "clean.py") == []


def test_no_copy_of_a_rule_outside_detect_rules() -> None:
    found = [
        f
        for p in _package_sources()
        for f in rule_copies(p.read_text(encoding="utf-8"), str(p.relative_to(REPO)))
    ]
    assert not found, "write these as calls of companion.detect.rules:\n" + "\n".join(found)
