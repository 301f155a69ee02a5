"""``probe router``: fit the probe as a router at one layer (a thin layer over
``probing.router``).

Its flags are generated from :class:`probing.config.RouterConfig`.
"""

from __future__ import annotations

import argparse

from affprobe.cli_util import add_overwrite_flag
from affprobe.config import add_config_arguments
from probing.cli_common import read_config, track_given
from probing.config import RouterConfig

SWEEP_GONE = ("--sweep is no longer read: --layer best chooses the layer on validation "
              "phrasings carved from the store's training phrasings (a sweep's numbers are "
              "test-phrasing accuracies); drop --sweep")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "router",
        help="fit a probe on one layer's full states as a router; save it as a folder",
        description="Fit the linear (or MLP) probe on the full condition of one layer of an "
        "activation store, on the seed's phrase-split training rows, score it on the held-out "
        "phrasings, and write a self-describing router folder (router.json, "
        "weights.safetensors, run.json). --layer best chooses the layer on validation "
        "phrasings carved from the training phrasings (the probe fitted on the other training "
        "rows at every layer), so the test phrasings it is scored on play no part in the "
        "choice. The flags of the probe not fitted (--linear-* with --probe mlp, --mlp-* "
        "with linear) and --validation-* with a given layer are refused.",
    )
    parser.add_argument("--store", required=True, metavar="DIR",
                        help="an activation store (probe extract --out; the demo's: "
                        "reports/demo/stores/tiny, made by probe demo)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="the router folder: new or empty (a finished router's only with "
                        "--overwrite)")
    add_overwrite_flag(parser)
    parser.add_argument("--sweep", help=argparse.SUPPRESS)  # gone: refused with why, in _run
    spec = track_given(parser, add_config_arguments(parser, RouterConfig))
    parser.set_defaults(func=lambda args: _run(args, read_config(spec, args)))


def _run(args: argparse.Namespace, config: RouterConfig) -> int:
    from probing.router import fit_router  # lazy: keeps `probe --help` fast (torch)

    if args.sweep is not None:
        raise ValueError(SWEEP_GONE)

    print(fit_router(args.store, args.out, config, overwrite=args.overwrite).describe())
    return 0
