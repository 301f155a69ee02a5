"""Helpers for the thin command-line layers of ``probe`` and ``segment``."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterable, Sequence
from typing import Any, NoReturn

from affprobe.errors import debug, one_line


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line naming the command and its
    ``--help`` (sub-command parsers inherit the class)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


#: Where :func:`record_given` lists the flags given on the command line (their dests).
GIVEN = "flags_given"


def record_given(parser: argparse.ArgumentParser, dests: Iterable[str]) -> None:
    """Make the options of ``parser`` whose dest is in ``dests`` record, when given on the
    command line (whatever the value, the default's too), their dest in the parsed namespace's
    :data:`GIVEN` (a frozenset; :func:`given` reads it). Defaults and help stay as they are."""
    wanted = set(dests)
    for action in parser._actions:
        if action.dest in wanted and not hasattr(action, "_records_given"):
            base = type(action)

            class Recorded(base):  # the same action (isinstance holds), which records its use
                _records_given = True

                def __call__(self, parser: Any, namespace: Any, values: Any,
                             option_string: str | None = None) -> None:
                    super().__call__(parser, namespace, values, option_string)
                    setattr(namespace, GIVEN, given(namespace) | {self.dest})

            Recorded.__name__ = base.__name__
            action.__class__ = Recorded
    parser.set_defaults(**{GIVEN: frozenset()})


def given(args: argparse.Namespace) -> frozenset[str]:
    """The dests :func:`record_given` saw given on the command line."""
    return frozenset(getattr(args, GIVEN, ()))


def add_progress_flag(parser: Any) -> None:
    """``--progress/--no-progress`` (dest ``progress``, default on): ``--no-progress`` hides
    the bars; results and one-line notices print either way. ``parser``: a parser or group."""
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                        help="show the progress bars; results and notices print either way "
                             "(default: --progress)")


def add_overwrite_flag(parser: argparse.ArgumentParser) -> None:
    """``--overwrite``: replace the outputs a finished run of the same command left in --out."""
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the outputs of a finished run of this command in the "
                        "output folder (default: refuse such a folder)")


def build_parser(prog: str, description: str, modules: Sequence[str]) -> Parser:
    """The parser of a command line: every module's sub-commands (``register(subparsers)``)."""
    parser = Parser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


def run_cli(prog: str, description: str, modules: Sequence[str], argv: list[str] | None) -> int:
    """Build a parser from ``modules`` (each has ``register(subparsers)``) and run the command.

    Every module's ``register`` adds one or more sub-commands and sets ``func`` on them, a
    function taking the parsed namespace and returning an exit code. An expected failure
    (:func:`affprobe.errors.one_line`: a missing, corrupt or unwritable file, bad settings, a
    folder in use or owned by another command) prints one line and exits with 2; with
    ``AFFPROBE_DEBUG=1`` it keeps its traceback. Anything else is a bug and raises.
    """
    args = build_parser(prog, description, modules).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except Exception as err:
        message = one_line(err)
        if message is None or debug():
            raise
        print(f"{prog} {args.command}: error: {message}", file=sys.stderr)
        return 2
