"""Build the versioned prompt-set file from the curated material.

``python -m prompts.generate`` rewrites ``prompts/instructions.v1.jsonl`` byte-identically from
:data:`prompts.material.MATERIAL`; ``--check`` only compares and exits 1 on a difference.
The set is validated first, so an invalid set is never written.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from affprobe.io import write_text
from affprobe.taxonomy import PAIRS
from prompts.instructions import DEFAULT_PATH, Instruction, instruction_id, render_jsonl
from prompts.material import MATERIAL
from prompts.validate import validate


def build_instructions(
    material: Mapping[tuple[str, str], Sequence[str]] = MATERIAL,
) -> list[Instruction]:
    """Instructions in taxonomy pair order, phrasing = position in the pair's tuple.

    Pairs of ``material`` outside the taxonomy follow in their own order, so the validator,
    not this function, reports them.
    """
    order = list(PAIRS) + [pair for pair in material if pair not in PAIRS]
    return [
        Instruction(instruction_id(obj, aff, k), obj, aff, k, " ".join(text.split()))
        for obj, aff in order
        for k, text in enumerate(material.get((obj, aff), ()))
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m prompts.generate", description=__doc__)
    parser.add_argument("--out", type=Path, default=DEFAULT_PATH, help="file to write")
    parser.add_argument("--check", action="store_true",
                        help="compare with --out instead of writing; exit 1 if they differ")
    args = parser.parse_args(argv)
    instructions = build_instructions()
    stats = validate(instructions)
    text = render_jsonl(instructions)
    if args.check:
        same = args.out.is_file() and args.out.read_text(encoding="utf-8") == text
        print(f"{args.out}: {'up to date' if same else 'DIFFERS from the curated material'}")
        return 0 if same else 1
    write_text(args.out, text)
    print(f"wrote {stats.n_instructions} instructions to {args.out} (hash {stats.hash})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
