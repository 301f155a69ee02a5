"""``probe extract``: write an activation store (a thin layer over ``probing.extract``).

Its flags are generated from :class:`probing.config.ExtractConfig`.
"""

from __future__ import annotations

import argparse

from affprobe.cli_util import add_progress_flag
from affprobe.config import add_config_arguments, config_from_arguments
from affprobe.distributed import is_main_process
from probing.config import ExtractConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "extract",
        help="store the last-token state of every layer for every sample and condition",
        description=(
            "Run a model over 340 instructions x 4 images per category under each condition "
            "and store, per sample, the state of every layer (hidden_states convention: 0 = "
            "embeddings ... L = after the final norm). The model is a registry name (Psi0 and "
            "its ablations, Qwen3-VL-2B, the embedded tiny models, minilm), a checkpoint "
            "folder or a hub id: Qwen3-VL runs on the prefix-cache fast path, the other "
            "vision-language and text-only families on the generic path (docs/probing.md). "
            "Offline unless --allow-download. The first use of a tiny model builds it into the "
            "cache, and the first use of the synthetic images renders them (each once, said in "
            "one line)."
        ),
    )
    add_progress_flag(parser)
    spec = add_config_arguments(parser, ExtractConfig)
    parser.set_defaults(func=lambda args: _run(args, config_from_arguments(spec, args)))


def _run(args: argparse.Namespace, config: ExtractConfig) -> int:
    from probing.extract import extract_store  # lazy: keeps `probe --help` fast

    store = extract_store(config, progress=args.progress)
    if is_main_process():  # under torchrun, rank 0 reports
        print(store.describe())
    return 0
