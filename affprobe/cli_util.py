"""Helpers for the thin command-line layers of ``probe`` and ``segment``."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from affprobe.errors import debug, one_line


def run_cli(prog: str, description: str, modules: Sequence[str], argv: list[str] | None) -> int:
    """Build a parser from ``modules`` (each has ``register(subparsers)``) and run the command.

    Every module's ``register`` adds one or more sub-commands and sets ``func`` on them, a
    function taking the parsed namespace and returning an exit code. An expected failure
    (:func:`affprobe.errors.one_line`: a missing, corrupt or unwritable file, bad settings, a
    folder in use or owned by another command) prints one line and exits with 2; with
    ``AFFPROBE_DEBUG=1`` it keeps its traceback. Anything else is a bug and raises.
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in modules:
        importlib.import_module(name).register(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except Exception as err:
        message = one_line(err)
        if message is None or debug():
            raise
        print(f"{prog} {args.command}: error: {message}", file=sys.stderr)
        return 2
