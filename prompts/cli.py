"""``probe prompts``: validate the prompt set, print its statistics, optionally export it."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from prompts.instructions import (
    DEFAULT_PATH,
    PromptSetError,
    check_export_path,
    export,
    load_instructions,
)
from prompts.validate import MAX_PAIR_OVERLAP, validate


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "prompts",
        help="validate the prompt set and print its statistics",
        description="Validate the goal-level prompt set (default: the shipped "
        "prompts/instructions.v1.jsonl), print counts, diversity and hash; "
        "optionally export it as CSV or JSONL.",
    )
    parser.add_argument("--file", type=Path, default=None, metavar="FILE",
                        help="prompt set to check (.jsonl or .csv); default: the shipped set")
    parser.add_argument("--export", type=Path, default=None, metavar="FILE",
                        help="also write the set to FILE (.csv or .jsonl)")
    parser.add_argument("--max-overlap", type=_fraction, default=MAX_PAIR_OVERLAP, metavar="X",
                        help="near-duplicate threshold on within-pair token Jaccard overlap "
                        "(default: %(default)s)")
    parser.set_defaults(func=run)


def _fraction(text: str) -> float:
    """A finite number in [0, 1] (a Jaccard overlap), else argparse's error naming the text."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 1.0:  # NaN fails too
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text}")
    return value


def run(args: argparse.Namespace) -> int:
    path = args.file or DEFAULT_PATH
    if args.export is not None:
        check_export_path(args.export)
    instructions = load_instructions(path)
    try:
        stats = validate(instructions, max_overlap=args.max_overlap)
    except PromptSetError as err:
        print(f"{path}: {len(err.errors)} problem(s):", file=sys.stderr)
        for line in err.errors:
            print(f"  {line}", file=sys.stderr)
        return 1
    print(f"prompt set: {path}")
    print(stats.summary())
    if args.export is not None:
        out = export(instructions, args.export)
        print(f"wrote {len(instructions)} instructions to {out}")
    return 0
