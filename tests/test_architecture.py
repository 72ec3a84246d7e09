"""The house's ground plan (docs/architecture.md, ../shared/DESIGN.md "Layout and dependency
direction"), held by a test: which room may import which, what the low rooms never import, and
how long a file or a function may grow.

Each check is a function over parsed source, so the tests below also prove that it can fail
(a planted violation is reported)."""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
from conftest import REPO

PACKAGE = REPO / "companion"

# Floors from the ground up: a room imports only from lower floors, or from a room listed
# before it on its own floor (docs/architecture.md gives the reasons for each order).
FLOORS: tuple[tuple[str, ...], ...] = (
    ("__init__", "_rnn", "errors", "telemetry", "kinds", "util"),
    ("model", "config"),
    ("io", "detect", "train"),
    ("respond", "core"),
    (
        "sim",
        "sitl",
        "dataset",
        "analysis",
        "replay",
        "service",
        "monitor",
        "demo",
        "campaign",
        "bench",
    ),
    ("cli", "__main__"),
)
RANK = {room: (f, i) for f, rooms in enumerate(FLOORS) for i, room in enumerate(rooms)}

PURE = ("companion.io", "companion.sim", "companion.sitl", "mavsdk", "can", "pymavlink", "aiomqtt")
"""The decision path is pure: no transport, no simulator, no stand-in for hardware."""
NEVER: dict[str, tuple[str, ...]] = {
    "detect": PURE,
    "respond": PURE,
    "core": PURE,
    # inference never imports torch (the Pi has none)
    "model": ("torch",),
    "config": ("torch",),
}
FORBIDDEN_EVERYWHERE = ("tests", "conftest")

MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 120
# What may be longer, and why (docs/architecture.md lists the same).
LONG_FILES: dict[str, str] = {
    "sim/flight.py": "the simulator: one flight's physics, kept in one reading order",
}
LONG_FUNCTIONS: dict[str, str] = {
    "sim/flight.py:simulate_flight": "the simulator: the flight loop reads top to bottom",
    "detect/oracle.py:OraclePipeline._assess": (
        "the oracle: one reading's rules top to bottom, in the order of the engine's assess()"
    ),
}
BATCH_BODY = "detect/batch.py"  # the other detector body: its functions are exempt as well


@dataclass(frozen=True)
class Finding:
    where: str
    what: str

    def __str__(self) -> str:
        return f"{self.where}: {self.what}"


def room_of(relative: str) -> str:
    """``detect/stream.py`` -> ``detect``; ``cli.py`` -> ``cli``; ``_rnn.pyi`` -> ``_rnn``."""
    return relative.split("/", maxsplit=1)[0].split(".", maxsplit=1)[0]


def imports(tree: ast.AST) -> Iterator[tuple[int, str]]:
    """Every absolute import in a module, function-level ones included (a lazy import is still a
    dependency), as (line, dotted name)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module
            if node.module == "companion":  # from companion import x
                for a in node.names:
                    yield node.lineno, f"companion.{a.name}"
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name


def import_findings(relative: str, source: str) -> list[Finding]:
    """What the module at ``relative`` (inside companion/) imports against the ground plan."""
    room = room_of(relative)
    out: list[Finding] = []
    if room not in RANK:
        return [Finding(relative, f"room {room!r} is on no floor: add it to FLOORS and the docs")]
    for line, name in imports(ast.parse(source)):
        where = f"{relative}:{line}"
        top = name.split(".")[0]
        if top in FORBIDDEN_EVERYWHERE:
            out.append(Finding(where, f"imports {name}: the package never imports the tests"))
        for banned in NEVER.get(room, ()):
            if name == banned or name.startswith(banned + "."):
                out.append(Finding(where, f"{room} must never import {banned} ({name})"))
        if top != "companion" or name == "companion":
            continue
        target = name.split(".")[1]
        if target == room or target in ("_models", "_params"):
            continue
        if target not in RANK:
            continue  # an attribute (from companion import __version__), not a room
        if RANK[target] >= RANK[room]:
            out.append(
                Finding(
                    where,
                    f"{room} (floor {RANK[room][0] + 1}) imports {name} "
                    f"({target}, floor {RANK[target][0] + 1}): imports run downward only",
                )
            )
    return out


def _functions(tree: ast.AST, prefix: str = "") -> Iterator[tuple[str, ast.AST]]:
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield prefix + node.name, node
            yield from _functions(node, prefix + node.name + ".")
        elif isinstance(node, ast.ClassDef):
            yield from _functions(node, prefix + node.name + ".")


def size_findings(relative: str, source: str) -> list[Finding]:
    """Files over :data:`MAX_FILE_LINES` and functions over :data:`MAX_FUNCTION_LINES`."""
    out: list[Finding] = []
    lines = source.count("\n") + (not source.endswith("\n"))
    if lines > MAX_FILE_LINES and relative not in LONG_FILES:
        out.append(Finding(relative, f"{lines} lines (at most {MAX_FILE_LINES}): split it"))
    if relative == BATCH_BODY:
        return out
    for name, node in _functions(ast.parse(source)):
        n = node.end_lineno - node.lineno + 1  # type: ignore[attr-defined]
        if n > MAX_FUNCTION_LINES and f"{relative}:{name}" not in LONG_FUNCTIONS:
            out.append(Finding(f"{relative}:{name}", f"{n} lines (at most {MAX_FUNCTION_LINES})"))
    return out


def _modules() -> list[tuple[str, str]]:
    return [
        (p.relative_to(PACKAGE).as_posix(), p.read_text())
        for p in sorted(PACKAGE.rglob("*.py"))
        if "_models" not in p.parts and "_params" not in p.parts
    ]


def test_every_import_runs_downward() -> None:
    found = [f for rel, src in _modules() for f in import_findings(rel, src)]
    assert not found, "\n".join(map(str, found))


def test_no_production_path_decides_in_python() -> None:
    # the Python rules are the engine's oracle (issue "one compiled engine"): only the tests,
    # the parity command and the speed scripts that time the old path beside the new read them
    allowed = {
        "detect/oracle.py",
        "bench/speed/detect_speed.py",
        "bench/speed/replay_speed.py",
        "analysis/parity.py",
    }
    found = [
        rel
        for rel, src in _modules()
        if rel not in allowed
        and re.search(r"^\s*(from|import) companion\.detect\.oracle", src, re.M)
    ]
    assert not found, f"these import the oracle: {found}"


def test_no_file_or_function_too_long() -> None:
    found = [f for rel, src in _modules() for f in size_findings(rel, src)]
    assert not found, "\n".join(map(str, found))


def test_the_exemptions_are_still_needed() -> None:
    # an exemption whose file shrank, or whose function went away, is a stale excuse
    sources = dict(_modules())
    for rel in LONG_FILES:
        assert sources[rel].count("\n") > MAX_FILE_LINES, f"{rel} fits now: drop its exemption"
    for key in LONG_FUNCTIONS:
        rel, name = key.split(":")
        found = dict(_functions(ast.parse(sources[rel])))
        assert name in found, f"{key} does not exist"
        node = found[name]
        n = node.end_lineno - node.lineno + 1  # type: ignore[attr-defined]
        assert n > MAX_FUNCTION_LINES, f"{key} fits now: drop its exemption"


def test_every_room_is_documented() -> None:
    text = (REPO / "docs" / "architecture.md").read_text()
    rooms = {room_of(rel) for rel, _ in _modules()} - {"__init__", "_rnn", "__main__"}
    missing = sorted(r for r in rooms if f"`{r}" not in text)
    assert not missing, f"docs/architecture.md does not name {missing}"


@pytest.mark.parametrize(
    ("relative", "source", "expected"),
    [
        ("detect/x.py", "from companion.respond import stage\n", "imports run downward"),
        ("detect/x.py", "import can\n", "never import can"),
        ("core/x.py", "def f():\n    from companion.sitl import fleet\n", "never import"),
        ("model/x.py", "import torch\n", "never import torch"),
        ("io/x.py", "from companion.train import fit\n", "imports run downward"),
        ("sim/x.py", "from companion.demo import virtual\n", "imports run downward"),
        ("config/x.py", "from companion import respond\n", "imports run downward"),
        ("util/x.py", "import tests.service_sim\n", "never imports the tests"),
        ("newroom/x.py", "x = 1\n", "on no floor"),
    ],
)
def test_the_import_check_can_fail(relative: str, source: str, expected: str) -> None:
    found = import_findings(relative, source)
    assert any(expected in f.what for f in found), found


def test_the_import_check_lets_the_plan_through() -> None:
    ok = "from companion.detect.stream import Pipeline\nfrom companion.telemetry import X\n"
    assert import_findings("core/x.py", ok) == []
    assert import_findings("demo/x.py", "from companion.sitl.mock_px4 import MockPx4\n") == []


def test_the_size_check_can_fail() -> None:
    long_function = "def f():\n" + "    x = 1\n" * 130
    assert any("f" in f.where for f in size_findings("io/x.py", long_function))
    assert size_findings("sim/flight.py", "x = 1\n" * 700) == []
    assert size_findings("io/x.py", "x = 1\n" * 601)
