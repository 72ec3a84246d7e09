"""Every vocabulary written once (companion/kinds.py): no module keeps its own copy of the
states, reasons, events, actions, results, policies or verdicts, no MAVLink id is a bare
number, and the words agree with pymavlink and with the MQTT schemas that ground stations read.

The scans are functions over parsed source, so the tests below also prove that they can fail
(a planted copy is reported)."""

from __future__ import annotations

import ast
import json
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args

import pytest
from conftest import REPO

from companion import kinds
from companion.core.payloads import SEVERITY
from companion.monitor.render import STATE_STYLE

PACKAGE = REPO / "companion"
SCHEMAS = PACKAGE / "monitor" / "schemas"

VOCABULARIES: Mapping[str, frozenset[str]] = {
    name: frozenset(getattr(kinds, name))
    for name in (
        "STATES",
        "REASONS",
        "EVENT_KINDS",
        "DIAGNOSES",
        "ACTION_KINDS",
        "POLICIES",
        "FALLBACKS",
        "RESULTS",
        "REPORTED_RESULTS",
        "VERDICTS",
    )
}
"""The vocabularies a copy is looked for in, by their names in :mod:`companion.kinds`."""

MAVLINK_ID_NAME = re.compile(r"MAV_CMD|_CMD_|MAV_RESULT|PARACHUTE_ACTION")
"""Names that hold a MAVLink id: bound to a number only in kinds.py."""


@dataclass(frozen=True)
class Finding:
    where: str
    what: str

    def __str__(self) -> str:
        return f"{self.where}: {self.what}"


# -- the scans ------------------------------------------------------------------------------


def vocabulary_of(values: Iterable[str]) -> str | None:
    """The kinds name of the smallest vocabulary that holds every one of ``values`` (two or
    more), or None when none does."""
    wanted = set(values)
    if len(wanted) < 2:
        return None
    holding = [(len(v), name) for name, v in VOCABULARIES.items() if wanted <= v]
    return min(holding)[1] if holding else None


def _strings(node: ast.expr) -> list[str] | None:
    """The values of a tuple, list or set display (or a ``frozenset``/``tuple``/``set``/``list``
    call on one) made of string literals only; None for anything else."""
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and len(node.args) == 1:
        if node.func.id in ("frozenset", "tuple", "set", "list") and not node.keywords:
            return _strings(node.args[0])
        return None
    if not isinstance(node, ast.Tuple | ast.List | ast.Set):
        return None
    out = [e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
    return out if len(out) == len(node.elts) else None


def _literal_strings(node: ast.Subscript) -> list[str] | None:
    """The string values of ``Literal[...]`` (nested ones flattened); None if not a Literal."""
    head = node.value
    name = head.id if isinstance(head, ast.Name) else getattr(head, "attr", None)
    if name != "Literal":
        return None
    out: list[str] = []
    items = node.slice.elts if isinstance(node.slice, ast.Tuple) else [node.slice]
    for item in items:
        if isinstance(item, ast.Constant) and isinstance(item.value, str):
            out.append(item.value)
        elif isinstance(item, ast.Subscript):
            out.extend(_literal_strings(item) or [])
    return out


def _bindings(body: list[ast.stmt], scope: str) -> Iterator[tuple[str, ast.stmt, ast.expr]]:
    """(scope.name, statement, value) of every module- and class-level assignment."""
    for stmt in body:
        if isinstance(stmt, ast.ClassDef):
            yield from _bindings(stmt.body, f"{scope}{stmt.name}.")
        elif isinstance(stmt, ast.Assign):
            for target in stmt.targets:
                yield f"{scope}{ast.unparse(target)}", stmt, stmt.value
        elif isinstance(stmt, ast.AnnAssign) and stmt.value is not None:
            yield f"{scope}{ast.unparse(stmt.target)}", stmt, stmt.value


def vocabulary_copies(source: str, where: str) -> list[Finding]:
    """Module- and class-level tuples, lists, sets and frozensets of two or more string literals
    that all belong to one of kinds' vocabularies; every ``Literal[...]`` (anywhere, annotations
    too) of such strings; and, inside functions, a display that spells out a whole vocabulary
    of three or more words."""
    tree = ast.parse(source)
    found: list[Finding] = []
    seen: set[int] = set()
    for name, stmt, value in _bindings(tree.body, ""):
        values = _strings(value)
        vocab = vocabulary_of(values) if values is not None else None
        if values is not None and vocab is not None:
            seen.add(id(value))
            how = "copies" if set(values) == VOCABULARIES[vocab] else "lists words of"
            found.append(
                Finding(f"{where}:{stmt.lineno}", f"{name} {how} {vocab}: import it from kinds")
            )
    for node in ast.walk(tree):
        if isinstance(node, ast.Subscript):
            values = _literal_strings(node)
            vocab = vocabulary_of(values) if values else None
            if vocab is not None:
                found.append(
                    Finding(
                        f"{where}:{node.lineno}",
                        f"Literal of {vocab} words: use the Literal type in kinds",
                    )
                )
        elif isinstance(node, ast.Tuple | ast.List | ast.Set) and id(node) not in seen:
            values = _strings(node)
            if values is None or len(set(values)) < 3:
                continue
            whole = [n for n, v in VOCABULARIES.items() if set(values) == v]
            if whole:
                found.append(Finding(f"{where}:{node.lineno}", f"spells out {whole[0]}: import it"))
    return sorted(found, key=lambda f: int(f.where.rsplit(":", 1)[1]))


def mavlink_numbers(source: str, where: str) -> list[Finding]:
    """Assignments of an int literal to a MAV_CMD/MAV_RESULT-like name, and dicts from action
    kinds to int literals (MAV_CMD ids by action): kinds.py holds both."""
    found: list[Finding] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Assign | ast.AnnAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            value = node.value
            is_int = isinstance(value, ast.Constant) and type(value.value) is int
            for target in targets:
                name = target.id if isinstance(target, ast.Name) else getattr(target, "attr", "")
                if is_int and MAVLINK_ID_NAME.search(name):
                    found.append(Finding(f"{where}:{node.lineno}", f"{name} is a bare MAVLink id"))
        elif isinstance(node, ast.Dict) and node.keys:
            keys = [k.value for k in node.keys if isinstance(k, ast.Constant)]
            ints = [v for v in node.values if isinstance(v, ast.Constant) and type(v.value) is int]
            if len(keys) == len(node.keys) and set(keys) <= VOCABULARIES["ACTION_KINDS"] and ints:
                found.append(
                    Finding(f"{where}:{node.lineno}", "MAV_CMD ids by action: ACTION_COMMANDS")
                )
    return found


def modules(*roots: Path) -> Iterator[tuple[str, str]]:
    """(path relative to the repository, source) of every Python file under ``roots`` but
    companion/kinds.py."""
    for root in roots:
        for path in sorted(root.rglob("*.py")):
            if path != PACKAGE / "kinds.py":
                yield str(path.relative_to(REPO)), path.read_text(encoding="utf-8")


# -- the tree -------------------------------------------------------------------------------


def test_no_module_keeps_a_copy_of_a_vocabulary() -> None:
    found = [f for rel, src in modules(PACKAGE) for f in vocabulary_copies(src, rel)]
    assert not found, "\n".join(map(str, found))


def test_no_mavlink_id_is_a_bare_number() -> None:
    roots = (PACKAGE, REPO / "tests", REPO / "scripts")
    found = [f for rel, src in modules(*roots) for f in mavlink_numbers(src, rel)]
    assert not found, "\n".join(map(str, found))


# -- the scans can fail -------------------------------------------------------------------

PLANTED = """
from typing import Final, Literal

RESULTS: Final = ("accepted", "denied", "timeout", "failed", "not_connected")
QUIET = frozenset({"ok", "starting"})
Kind = Literal["land", "terminate"]
ROUNDS = ("rpm", "power")


class Stage:
    FALL: tuple[str, ...] = ("common_cause", "telemetry_lost")

    def f(self, p: dict[str, str], policy: Literal["advisory", "graded"]) -> bool:
        return p["verdict"] in ["healthy", "fault", "no_telemetry", "rate_too_low", "not_judged"]

    def g(self, state: str) -> bool:
        return state in ("warning", "fault")
"""


def test_the_vocabulary_scan_reports_a_planted_copy() -> None:
    found = [str(f) for f in vocabulary_copies(PLANTED, "planted.py")]
    assert found == [
        "planted.py:4: RESULTS copies RESULTS: import it from kinds",
        "planted.py:5: QUIET lists words of STATES: import it from kinds",
        "planted.py:6: Literal of ACTION_KINDS words: use the Literal type in kinds",
        "planted.py:11: Stage.FALL lists words of EVENT_KINDS: import it from kinds",
        "planted.py:13: Literal of POLICIES words: use the Literal type in kinds",
        "planted.py:14: spells out VERDICTS: import it",
    ]


def test_the_mavlink_scan_reports_a_planted_number() -> None:
    source = (
        "MAV_CMD_DO_PARACHUTE = 208\n"
        "class A:\n    LAND_CMD_ID: int = 21\n"
        "IDS = {'terminate': 185, 'land': 21}\n"
        "OK = {'land': MAV_CMD_NAV_LAND}\nNOT_AN_ID = 21\n"
    )
    found = [str(f) for f in mavlink_numbers(source, "planted.py")]
    assert found == [
        "planted.py:1: MAV_CMD_DO_PARACHUTE is a bare MAVLink id",
        "planted.py:3: LAND_CMD_ID is a bare MAVLink id",
        "planted.py:4: MAV_CMD ids by action: ACTION_COMMANDS",
    ]


# -- kinds agrees with itself, pymavlink and the MQTT schemas -----------------------------


def test_each_tuple_is_its_literal_type() -> None:
    pairs: list[tuple[tuple[str, ...], Any]] = [
        (kinds.STATES, kinds.MotorState),
        (kinds.QUIET_STATES, kinds.QuietState),
        (kinds.ALARM_STATES, kinds.AlarmState),
        (kinds.REASONS, kinds.Reason),
        (kinds.EVENT_KINDS, kinds.EventKind),
        (kinds.HEALTH_EVENTS, kinds.HealthEvent),
        (kinds.VEHICLE_EVENTS, kinds.VehicleEvent),
        (kinds.DIAGNOSES, kinds.DiagnosisKind),
        (kinds.ACTION_KINDS, kinds.ActionKind),
        (kinds.POLICIES, kinds.Policy),
        (kinds.FALLBACKS, kinds.Fallback),
        (kinds.RESULTS, kinds.CommandResult),
        (kinds.REPORTED_RESULTS, kinds.ReportedResult),
        (kinds.VERDICTS, kinds.Verdict),
    ]
    for values, literal in pairs:
        assert values == get_args(literal)
        assert len(set(values)) == len(values)


def test_the_named_subsets_are_subsets() -> None:
    assert set(kinds.QUIET_STATES) | set(kinds.ALARM_STATES) == set(kinds.STATES)
    assert not set(kinds.QUIET_STATES) & set(kinds.ALARM_STATES)
    assert set(kinds.DECIDING_STATES) <= set(kinds.STATES)
    events = set(kinds.EVENT_KINDS)
    for subset in (kinds.TRIGGERS, kinds.FALL_TRIGGERS, kinds.NOT_A_FAULT, kinds.STATUSTEXT_EVENTS,
                   kinds.KEPT_EVENTS):  # fmt: skip
        assert set(subset) <= events
    assert kinds.STATUSTEXT_UNLIMITED <= kinds.STATUSTEXT_EVENTS
    assert set(kinds.TRIGGERS) <= kinds.KEPT_EVENTS
    assert set(kinds.FALL_TRIGGERS) <= set(kinds.TRIGGERS)
    assert not set(kinds.NOT_A_FAULT) & set(kinds.TRIGGERS)
    assert set(kinds.STILL_FLIES) <= set(kinds.DIAGNOSES)
    assert set(kinds.ACTION_KINDS) <= set(kinds.POLICIES)
    assert set(kinds.FALLBACKS) - {"none"} <= set(kinds.ACTION_KINDS)
    assert kinds.REPORTED_RESULTS[1:] == kinds.RESULTS
    assert kinds.REPORTED_RESULTS[0] == "decided"
    assert kinds.STATES[:2] == ("starting", "ok")  # the batch detector's codes 0 and 1
    assert kinds.REASONS[0] == ""  # reason code 0: no reason


def test_the_mavlink_ids_are_pymavlinks() -> None:
    common = pytest.importorskip("pymavlink.dialects.v20.common")
    names = [n for n in dir(kinds) if n.startswith(("MAV_CMD_", "MAV_RESULT_"))]
    assert len(names) >= 5
    for name in names:
        assert getattr(kinds, name) == getattr(common, name), name
    assert kinds.PARACHUTE_ACTION_RELEASE == common.PARACHUTE_RELEASE
    assert tuple(kinds.ACTION_COMMANDS) == kinds.ACTION_KINDS
    assert kinds.ACTION_COMMANDS == {
        "land": common.MAV_CMD_NAV_LAND,
        "terminate": common.MAV_CMD_DO_FLIGHTTERMINATION,
        "parachute": common.MAV_CMD_DO_PARACHUTE,
    }


def _schema(name: str) -> dict[str, Any]:
    schema: dict[str, Any] = json.loads((SCHEMAS / f"{name}.schema.json").read_text())
    return schema


def _enum(node: Mapping[str, Any]) -> tuple[str, ...]:
    """A schema enum's words, without the null that marks an optional field."""
    return tuple(v for v in node["enum"] if v is not None)


def test_the_mqtt_schemas_list_the_same_words() -> None:
    reasons = tuple(r for r in kinds.REASONS if r)  # "" goes out as null
    motor = _schema("motor")["properties"]
    assert _enum(motor["state"]) == kinds.STATES
    assert _enum(motor["reason"]) == reasons
    status_motor = _schema("status")["properties"]["motors"]["items"]["properties"]
    assert _enum(status_motor["state"]) == kinds.STATES
    assert _enum(status_motor["reason"]) == reasons
    action = _schema("action")["properties"]
    assert _enum(action["kind"]) == kinds.ACTION_KINDS
    assert _enum(action["result"]) == kinds.REPORTED_RESULTS
    assert _enum(_schema("event")["properties"]["diagnosis"]) == kinds.DIAGNOSES
    recorder = _schema("status")["properties"]["health"]["properties"]["recorder"]
    assert _enum(recorder["properties"]["state"]) == kinds.RECORDER_STATES


def test_mappings_keyed_by_a_vocabulary_cover_it() -> None:
    """The tables that give each word a look or a loudness name every word and only those."""
    assert set(SEVERITY) == set(kinds.EVENT_KINDS)
    assert set(STATE_STYLE) == set(kinds.STATES)
