"""``probe extract``: write an activation store (a thin layer over ``probing.extract``)."""

from __future__ import annotations

import argparse
import os

from probing.store import CONDITIONS, OPTIONAL_CONDITIONS, check_condition


def _conditions(text: str) -> tuple[str, ...]:
    names = tuple(c.strip() for c in text.split(",") if c.strip())
    try:
        for name in names:
            check_condition(name)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    if not names:
        raise argparse.ArgumentTypeError("expected at least one condition")
    return names


def register(subparsers: argparse._SubParsersAction) -> None:
    from probing.models import DTYPES, REGISTRY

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
    parser.add_argument(
        "--model",
        required=True,
        metavar="NAME|PATH|HUB_ID",
        help=f"registry name ({', '.join(REGISTRY)}), a checkpoint folder, or owner/name",
    )
    parser.add_argument("--checkpoint", metavar="PATH", help="read the model from this folder")
    parser.add_argument("--out", required=True, metavar="DIR", help="the store folder")
    parser.add_argument(
        "--conditions",
        type=_conditions,
        default=CONDITIONS,
        metavar="LIST",
        help=f"comma-separated, of {', '.join(CONDITIONS + OPTIONAL_CONDITIONS)} "
        f"(default: {','.join(CONDITIONS)})",
    )
    parser.add_argument(
        "--images", metavar="DIR", help="a UMD-layout folder (default: the synthetic set)"
    )
    parser.add_argument(
        "--per-category",
        type=int,
        default=4,
        metavar="N",
        help="images picked per category (default 4, as in the paper)",
    )
    parser.add_argument("--dtype", choices=DTYPES, default="auto")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    parser.add_argument("--batch-size", type=int, default=8, metavar="N")
    parser.add_argument(
        "--pool",
        choices=("last", "mean"),
        default="last",
        help="last prompt token (default), or the mean over the prompt's tokens",
    )
    parser.add_argument(
        "--resume",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="continue a compatible partial run in --out (default); --no-resume starts over",
    )
    parser.add_argument("--allow-download", action="store_true", help="fetch missing checkpoints")
    parser.add_argument(
        "--allow-pickle", action="store_true", help="accept pickled (.bin) weights; trusted only"
    )
    parser.add_argument(
        "--threads",
        type=int,
        metavar="N",
        help="torch CPU threads (default: 1 for small models on CPU, else torch's default)",
    )
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from probing.extract import extract_store

    store = extract_store(
        args.model,
        args.out,
        conditions=args.conditions,
        images=args.images,
        per_category=args.per_category,
        checkpoint=args.checkpoint,
        dtype=args.dtype,
        device=args.device,
        batch_size=args.batch_size,
        pool=args.pool,
        resume=args.resume,
        allow_download=args.allow_download,
        allow_pickle=args.allow_pickle,
        threads=args.threads,
        progress=True,
    )
    if int(os.environ.get("RANK", "0")) != 0:  # under torchrun, rank 0 reports
        return 0
    manifest = store.manifest
    shape = f"{len(store.index)} x {manifest['num_layers']} x {manifest['hidden_size']}"
    print(
        f"{store.path}: {', '.join(store.conditions)} ({shape}, {manifest['dtype']}, "
        f"{manifest['pooling']} token) from {manifest['model']}"
    )
    return 0
