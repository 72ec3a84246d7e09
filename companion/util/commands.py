"""The one subcommand dispatcher of the ``companion`` command line: ``companion X`` and the
commands made of subcommands (``companion train fit``, ``companion evaluate accuracy``,
``companion dataset sim``).

A command is a table entry ``name -> (target, one-line help)``. The target is
``"package.module"`` or ``"package.module:Object"``, either of which has
``add_arguments(parser)`` and ``run(args) -> int``, so a command lives beside the code it
drives. Its module is imported only when the command is chosen on the command line: the help
of ``companion`` lists the table without importing any command, which keeps ``companion
--help`` fast on a Raspberry Pi (several commands bring NumPy even for their options).

The standard library and ``companion.errors`` only: ``cli.py`` and the commands of every floor
use it.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from companion.errors import CompanionError

Table = Mapping[str, tuple[str, str]]
"""name -> (target ``"package.module"`` or ``"package.module:Object"``, one-line help)."""

if TYPE_CHECKING:
    _SubParsersAction = argparse._SubParsersAction[argparse.ArgumentParser]
else:
    _SubParsersAction = argparse._SubParsersAction


class Command(Protocol):
    """What a table's target is: a module or an object with these two functions."""

    def add_arguments(self, parser: argparse.ArgumentParser) -> None: ...

    def run(self, args: argparse.Namespace) -> int: ...


def load(target: str) -> Command:
    """The module (``"package.module"``) or its object (``"package.module:Object"``)."""
    module_name, _, attribute = target.partition(":")
    module: Any = importlib.import_module(module_name)
    return getattr(module, attribute) if attribute else module  # type: ignore[no-any-return]


class _LazySubParsers(_SubParsersAction):
    """Subparsers whose options are added only when one of them is chosen.

    argparse hands the chosen name to this action before it parses the rest with that
    subparser, which is the moment to import the command and let it add its options; the
    others are never imported. Their names and one-line helps are in the table already."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.pending: dict[str, Callable[[argparse.ArgumentParser], None]] = {}

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        if isinstance(values, Sequence) and values:
            fill = self.pending.pop(str(values[0]), None)
            if fill is not None:
                fill(self._name_parser_map[str(values[0])])
        super().__call__(parser, namespace, values, option_string)


def add_subcommands(
    parser: argparse.ArgumentParser,
    table: Table,
    *,
    dest: str,
    metavar: str = "SUBCOMMAND",
    title: str | None = None,
    name_prefix: str | None = None,
) -> None:
    """One subparser of ``parser`` per entry of ``table``, the chosen one in ``args.<dest>``.

    Each subparser starts with the entry's help as its description; the command's
    ``add_arguments`` may replace it. With ``name_prefix`` (``"train"``) each subcommand sets
    ``args.command_name`` (``"train fit"``), the name :func:`main` gives in an error."""
    options: dict[str, Any] = {"dest": dest, "metavar": metavar, "action": _LazySubParsers}
    if title is not None:
        options["title"] = title
    sub = parser.add_subparsers(**options)
    assert isinstance(sub, _LazySubParsers)
    for name, (target, help_text) in table.items():
        sub.add_parser(name, help=help_text, description=help_text)
        sub.pending[name] = _filler(
            target, None if name_prefix is None else f"{name_prefix} {name}"
        )


def _filler(target: str, command_name: str | None) -> Callable[[argparse.ArgumentParser], None]:
    def fill(parser: argparse.ArgumentParser) -> None:
        load(target).add_arguments(parser)
        if command_name is not None:
            parser.set_defaults(command_name=command_name)

    return fill


def print_help(parser: argparse.ArgumentParser) -> int:
    """A command made of subcommands run without one: its help on stdout, and 2 (a usage
    error)."""
    parser.print_help()
    return 2


@dataclass(frozen=True)
class Subcommands:
    """A command made of subcommands, ``companion <group> <name>``: its ``add_arguments`` and
    ``run`` are those of a command, so a table entry of the level above can point at it.

    The chosen name is in ``args.<group>_command`` and the group's parser in
    ``args.<group>_parser`` (a subcommand may replace it with its own, see ``train fit``).

    Args:
        group: the command's name (``"train"``).
        table: its subcommands.
        title: the heading of the subcommands in the help (None: argparse's default).
        name_subcommands: errors name the subcommand (``companion train fit: error: ...``)
            rather than the group (``companion dataset: error: ...``).
        missing: what to do without a subcommand, given the group's parser (default
            :func:`print_help`); returns the exit code.
    """

    group: str
    table: Table
    title: str | None = None
    name_subcommands: bool = False
    missing: Callable[[argparse.ArgumentParser], int] = print_help

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        """The subcommands of ``parser``, one per entry of the table."""
        parser.set_defaults(**{f"{self.group}_parser": parser})
        add_subcommands(
            parser,
            self.table,
            dest=f"{self.group}_command",
            title=self.title,
            name_prefix=self.group if self.name_subcommands else None,
        )

    def run(self, args: argparse.Namespace) -> int:
        """Run the chosen subcommand; without one, :attr:`missing`."""
        name = getattr(args, f"{self.group}_command", None)
        if name is None:
            return self.missing(getattr(args, f"{self.group}_parser"))
        return int(load(self.table[name][0]).run(args))


def main(
    parser: argparse.ArgumentParser, table: Table, argv: Sequence[str], *, dest: str = "command"
) -> int:
    """Parse ``argv`` with ``parser`` (whose :func:`add_subcommands` of ``table`` put the
    command in ``args.<dest>``) and run the command.

    Returns:
        The command's exit code; 2 with the help when no command is given; 1 with
        ``companion NAME: error: MESSAGE`` on stderr for a :class:`CompanionError` (``companion``
        being the parser's prog); 130 on ^C. NAME is ``args.command_name`` when the command
        sets it (``train fit``), else the command's.
    """
    args = parser.parse_args(list(argv))
    command = getattr(args, dest, None)
    if command is None:
        return print_help(parser)
    name = getattr(args, "command_name", command)
    try:
        return int(load(table[command][0]).run(args))
    except CompanionError as exc:
        print(f"{parser.prog} {name}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{parser.prog} {name}: interrupted", file=sys.stderr)
        return 130
