"""``probe causal``: is the decodable affordance used? (a thin layer over ``probing.causal``).

Its flags are generated from :class:`probing.causality.config.CausalConfig`.
"""

from __future__ import annotations

import argparse

from affprobe.cli_util import add_progress_flag
from affprobe.config import add_config_arguments, config_from_arguments
from probing.causality.config import CausalConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "causal",
        help="erase the affordance (LEACE) or patch states inside the forward pass at each "
        "layer; read what changes against random-subspace controls",
        description="Decodable versus used. For each layer and seed (the sweep's phrase "
        "splits), fit the LEACE eraser of the affordance on the store's training rows at that "
        "layer, apply it inside the model's forward pass (at the last prompt token, or every "
        "prompt token with --positions prompt), and read on the test phrasings the next-token "
        "distribution (KL, total variation, top-1 change), the probes at every later layer "
        "(amnesic probing), and a router's routing; against erasing random subspaces of the "
        "same rank (--controls draws). --method patch puts the state of another test "
        "instruction on the same image (another affordance) into the run instead "
        "(interchange intervention). Writes causal.csv, causal.png (decodable vs used), "
        "REPORT.md and run.json; a killed run resumes (--no-resume starts over).",
    )
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="the output folder: new, empty, or one that probe causal made")
    add_progress_flag(parser)
    spec = add_config_arguments(parser, CausalConfig)
    parser.set_defaults(func=lambda args: _run(args, config_from_arguments(spec, args)))


def _run(args: argparse.Namespace, config: CausalConfig) -> int:
    from probing.causality.run import causal  # lazy: `probe --help` loads no torch

    result = causal(config, args.out, progress=args.progress)
    print(f"wrote {result.folder / 'causal.csv'} ({len(result.table)} rows), "
          f"{result.folder / 'REPORT.md'}")
    return 0
