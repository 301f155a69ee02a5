"""``probe router``: fit the probe as a router at one layer (a thin layer over
``probing.router``).

Its flags are generated from :class:`probing.config.RouterConfig`.
"""

from __future__ import annotations

import argparse

from affprobe.config import add_config_arguments, config_from_arguments
from probing.config import RouterConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "router",
        help="fit a probe on one layer's full states as a router; save it as a folder",
        description="Fit the linear (or MLP) probe on the full condition of one layer of an "
        "activation store, on the seed's phrase-split training rows, score it on the held-out "
        "phrasings, and write a self-describing router folder (router.json, "
        "weights.safetensors, run.json). --layer best takes the layer of highest mean "
        "full-condition accuracy from a sweep of the store (--sweep).",
    )
    parser.add_argument("--store", required=True, metavar="DIR", help="an activation store")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="the router folder: new, empty, or one that probe router made")
    spec = add_config_arguments(parser, RouterConfig)
    parser.set_defaults(func=lambda args: _run(args, config_from_arguments(spec, args)))


def _run(args: argparse.Namespace, config: RouterConfig) -> int:
    from probing.router import fit_router  # lazy: keeps `probe --help` fast (torch)

    print(fit_router(args.store, args.out, config).describe())
    return 0
