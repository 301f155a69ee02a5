"""Helpers for the thin command-line layers of ``probe`` and ``segment``."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence


def run_cli(prog: str, description: str, modules: Sequence[str], argv: list[str] | None) -> int:
    """Build a parser from ``modules`` (each has ``register(subparsers)``) and run the command.

    Every module's ``register`` adds one or more sub-commands and sets ``func`` on them, a
    function taking the parsed namespace and returning an exit code. Errors that a user can
    fix (``ValueError``, ``FileNotFoundError``, ...) print one line instead of a traceback.
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in modules:
        importlib.import_module(name).register(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError, KeyError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"{prog} {args.command}: error: {message}", file=sys.stderr)
        return 2


def parse_int_list(text: str) -> list[int]:
    """``"41,42,43"`` -> ``[41, 42, 43]`` with a clear error."""
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        message = f"expected comma-separated integers, got {text!r}"
        raise argparse.ArgumentTypeError(message) from None
