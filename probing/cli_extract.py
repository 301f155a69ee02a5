"""``probe extract``: write an activation store (a thin layer over ``probing.extract``).

Its flags are generated from :class:`probing.config.ExtractConfig`.
"""

from __future__ import annotations

import argparse

from affprobe.config import add_config_arguments, config_from_arguments
from affprobe.distributed import is_main_process
from probing.config import ExtractConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "extract",
        help="store the last-token state of every layer for every sample and condition",
        description=(
            "Run a Qwen3-VL-family model (Psi0, Qwen3-VL-2B, the embedded tiny model) over "
            "340 instructions x 4 images per category under each condition and store, per "
            "sample, the state of every layer (hidden_states convention: 0 = embeddings ... "
            "L = after the final norm). Offline unless --allow-download."
        ),
    )
    spec = add_config_arguments(parser, ExtractConfig)
    parser.set_defaults(func=lambda args: _run(config_from_arguments(spec, args)))


def _run(config: ExtractConfig) -> int:
    from probing.extract import extract_store  # lazy: keeps `probe --help` fast

    store = extract_store(config, progress=True)
    if is_main_process():  # under torchrun, rank 0 reports
        print(store.describe())
    return 0
