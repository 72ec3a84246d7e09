"""The one subcommand dispatcher (companion.util.commands): errors and ^C become exit codes,
a command is imported only once it is chosen, and commands made of subcommands dispatch to
the chosen one and name it in errors when asked to."""

from __future__ import annotations

import argparse
import ast
import subprocess
import sys
import types

import pytest

from companion import cli
from companion.errors import CompanionError
from companion.util import commands
from companion.util.commands import Subcommands

FAKE = "companion_test_fake_command"


class _Leaf:
    """A command whose run does what ``--do`` says."""

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--do", default="ok", choices=("ok", "fail", "interrupt", "seven"))

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        if args.do == "fail":
            raise CompanionError("it broke")
        if args.do == "interrupt":
            raise KeyboardInterrupt
        return 7 if args.do == "seven" else 0


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> types.ModuleType:
    """A module ``FAKE`` with a leaf command and two groups of it, in sys.modules."""
    module = types.ModuleType(FAKE)
    module.Leaf = _Leaf  # type: ignore[attr-defined]
    table = {"leaf": (f"{FAKE}:Leaf", "a leaf")}
    module.NAMED = Subcommands("named", table, name_subcommands=True)  # type: ignore[attr-defined]
    module.PLAIN = Subcommands("plain", table)  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, FAKE, module)
    return module


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="companion")
    table = {
        "leaf": (f"{FAKE}:Leaf", "a leaf"),
        "named": (f"{FAKE}:NAMED", "a group naming its subcommands"),
        "plain": (f"{FAKE}:PLAIN", "a group"),
    }
    commands.add_subcommands(parser, table, dest="command", metavar="COMMAND")
    return commands.main(parser, table, argv)


@pytest.mark.usefixtures("fake")
@pytest.mark.parametrize(
    ("argv", "code", "err"),
    [
        (["leaf"], 0, ""),
        (["leaf", "--do", "seven"], 7, ""),
        (["leaf", "--do", "fail"], 1, "companion leaf: error: it broke\n"),
        (["leaf", "--do", "interrupt"], 130, "companion leaf: interrupted\n"),
        (["named", "leaf", "--do", "fail"], 1, "companion named leaf: error: it broke\n"),
        (["plain", "leaf", "--do", "fail"], 1, "companion plain: error: it broke\n"),
        (["plain", "leaf", "--do", "interrupt"], 130, "companion plain: interrupted\n"),
        (["named", "leaf", "--do", "seven"], 7, ""),
    ],
)
def test_exit_codes_and_error_lines(
    argv: list[str], code: int, err: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _main(argv) == code
    assert capsys.readouterr().err == err


@pytest.mark.usefixtures("fake")
def test_no_command_or_subcommand_prints_the_help_and_returns_2(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert _main([]) == 2
    assert capsys.readouterr().out.startswith("usage: companion [-h] COMMAND ...")
    assert _main(["plain"]) == 2
    out = capsys.readouterr().out
    assert out.startswith("usage: companion plain [-h] SUBCOMMAND ...")
    assert "a leaf" in out


def test_a_group_may_say_what_to_do_without_a_subcommand(
    fake: types.ModuleType, capsys: pytest.CaptureFixture[str]
) -> None:
    seen: list[str] = []

    def missing(parser: argparse.ArgumentParser) -> int:
        seen.append(parser.prog)
        return 5

    fake.PLAIN = Subcommands("plain", fake.PLAIN.table, missing=missing)  # type: ignore[attr-defined]
    assert _main(["plain"]) == 5
    assert seen == ["companion plain"]
    assert capsys.readouterr().out == ""


def test_only_the_chosen_command_is_imported(
    fake: types.ModuleType, monkeypatch: pytest.MonkeyPatch
) -> None:
    loaded: list[str] = []
    real_load = commands.load

    def load(target: str) -> commands.Command:
        loaded.append(target)
        return real_load(target)

    monkeypatch.setattr(commands, "load", load)
    assert _main(["named", "leaf"]) == 0
    # named's options when it is chosen, then leaf's; then running them: never plain's
    assert loaded == [f"{FAKE}:NAMED", f"{FAKE}:Leaf", f"{FAKE}:NAMED", f"{FAKE}:Leaf"]


def test_companion_help_imports_no_command() -> None:
    """``companion --help`` and ``companion train --help`` import the commands they show only:
    the Raspberry Pi starts ``companion`` in a twentieth of a second, not half a second."""
    targets = sorted({target.partition(":")[0] for target, _ in cli.COMMANDS.values()})
    code = (
        "import sys, contextlib, io\n"
        "from companion import cli\n"
        "for argv in (['--help'], ['train', '--help']):\n"
        "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
        "        cli.main(argv)\n"
        "    print(sorted(m for m in sys.modules if m.startswith('companion.') "
        "and m not in ('companion.cli', 'companion.errors', 'companion.util', "
        "'companion.util.commands')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    top, train = map(ast.literal_eval, out.stdout.splitlines())
    assert top == []
    assert "companion.train.command" in train
    # train's subcommands are listed from its table, not imported
    assert "companion.train.adapt_command" not in train
    assert "companion.analysis.calibrate_command" not in train
    assert set(targets) & set(train) == {"companion.train.command"}


def test_the_commands_made_of_subcommands_use_the_one_dispatcher() -> None:
    from companion.analysis import command as evaluate  # noqa: PLC0415
    from companion.dataset import command as dataset  # noqa: PLC0415
    from companion.train import command as train  # noqa: PLC0415

    assert isinstance(evaluate.EVALUATE, Subcommands)
    assert isinstance(dataset.DATASET, Subcommands)
    assert isinstance(train.TRAIN, Subcommands)
    # only train's errors name the subcommand (companion train fit: error: ...), as before
    assert train.TRAIN.name_subcommands
    assert not evaluate.EVALUATE.name_subcommands
    assert not dataset.DATASET.name_subcommands
