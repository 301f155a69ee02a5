"""``segment train``, ``segment normals``, ``segment normals-audit``, ``segment curves``.

Thin wrappers over :func:`segmentation.train.train`,
:func:`segmentation.normals.normals_from_depth`,
:func:`segmentation.normals.audit_dataset` and :func:`segmentation.plots.plot_curves`.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

# argparse dest -> TrainConfig field, for the flags that map one to one.
_TRAIN_FLAGS = {
    "data": str,
    "out": str,
    "backbone": str,
    "arch": str,
    "epochs": int,
    "batch_size": int,
    "size": int,
    "crop": int,
    "lr": float,
    "weight_decay": float,
    "seed": int,
    "num_workers": int,
    "device": str,
    "max_frames": int,
    "normals_cache": str,
    "normals_source": str,
    "deeplab_weights": str,
    "val_fraction": float,
    "lambda_n": float,
    "lambda_s": float,
}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train the decoder over frozen DINOv2 (Tab. 1 defaults)",
        description="Train on a UMD-layout folder; torchrun --nproc_per_node N runs it with DDP.",
    )
    p.add_argument("--data", help="UMD-layout folder (real UMD or affprobe synthetic scenes)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument(
        "--backbone", help="dinov2-base (default), dinov2-small, tiny, a folder or hub id"
    )
    p.add_argument("--arch", choices=("dinov2-decoder", "deeplabv3"))
    p.add_argument("--deeplab-weights", help="deeplabv3: local DeepLabV3/ResNet-50 weights")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int, help="global batch size (split over processes)")
    p.add_argument("--size", type=int, help="network input size (default 448)")
    p.add_argument("--crop", type=int, help="centre crop of the frame before resizing (448)")
    p.add_argument("--lr", type=float)
    p.add_argument("--weight-decay", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--val-fraction", type=float)
    p.add_argument("--lambda-n", type=float)
    p.add_argument("--lambda-s", type=float)
    p.add_argument("--num-workers", type=int)
    p.add_argument("--device", help="auto (default), cpu, cuda, cuda:1")
    p.add_argument("--max-frames", type=int, help="use N evenly spaced frames of each split")
    p.add_argument("--normals-cache", help="auto (default: the affprobe cache), none, or a folder")
    p.add_argument(
        "--normals-source",
        choices=("depth", "file"),
        help="depth (default, Sec. 4.3) or the synthetic exact-normal files",
    )
    p.add_argument(
        "--no-normals",
        action="store_true",
        default=None,
        help="segmentation only: no normal head, lambda_n = lambda_s = 0",
    )
    p.add_argument("--no-augment", action="store_true", help="switch off training augmentation")
    p.add_argument("--no-amp", action="store_true", help="no bf16 autocast on CUDA")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--stop-after", type=int, help="stop after this epoch (resume later)")
    p.add_argument("--allow-download", action="store_true", help="fetch the backbone if absent")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_train)

    n = subparsers.add_parser(
        "normals",
        help="surface normals from a depth PNG (colour PNG + .npy)",
        description="Normals from depth (Sec. 4.3): 5-px median that keeps holes, cross product "
        "of finite differences, oriented towards the camera.",
    )
    n.add_argument("depth", help="uint16 millimetre depth PNG (UMD layout)")
    n.add_argument("--intrinsics", help="fx,fy,cx,cy (default Kinect v1 525,525,320,240)")
    n.add_argument("--median", type=int, default=5, help="median filter size (0: none)")
    n.add_argument("--out", required=True, help="output folder")
    n.set_defaults(func=_normals)

    a = subparsers.add_parser(
        "normals-audit", help="audit depth-derived normals (raw vs filtered; vs exact if synthetic)"
    )
    a.add_argument("--data", required=True, help="UMD-layout folder")
    a.add_argument("--split", default="train", choices=("train", "test", "all"))
    a.add_argument("--limit", type=int, default=50, help="seeded sample of N frames (0: all)")
    a.add_argument("--median", type=int, default=5)
    a.add_argument("--all-pixels", action="store_true", help="all valid pixels, not only Omega")
    a.add_argument("--intrinsics", help="fx,fy,cx,cy (default: the folder's or Kinect v1)")
    a.add_argument("--out", help="write the figures as JSON here")
    a.set_defaults(func=_audit)

    c = subparsers.add_parser("curves", help="Fig. 2 validation curves of one or more runs")
    c.add_argument("runs", nargs="+", help="run folders (each with metrics.csv)")
    c.add_argument("--out", required=True, help="PNG file")
    c.set_defaults(func=_curves)


def _train(args: argparse.Namespace) -> int:
    from segmentation.train import TrainConfig, config_from_dict, train

    given = {k: getattr(args, k) for k in _TRAIN_FLAGS if getattr(args, k) is not None}
    for flag, field, value in (
        ("no_normals", "no_normals", True),
        ("no_augment", "augment", False),
        ("no_amp", "amp", False),
        ("allow_download", "allow_download", True),
    ):
        if getattr(args, flag):
            given[field] = value
    if args.resume:
        info_path = Path(args.out) / "run.json"
        if not info_path.is_file():
            raise FileNotFoundError(f"nothing to resume: {info_path} is missing")
        stored = json.loads(info_path.read_text(encoding="utf-8"))["config"]
        config = config_from_dict({**stored, **given, "resume": True})
    else:
        if "data" not in given:
            raise ValueError("--data is required (a UMD-layout folder)")
        config = TrainConfig(**given)
    run_dir = train(config, progress=not args.no_progress, stop_after=args.stop_after)
    if os.environ.get("RANK", "0") == "0":
        print(f"run folder: {run_dir}")
    return 0


def _normals(args: argparse.Namespace) -> int:
    import numpy as np
    from PIL import Image

    from affprobe.io import atomic_path, write_run_info
    from affprobe.umd import KINECT_V1, read_depth
    from segmentation.normals import (
        neighbour_consistency_deg,
        normals_from_depth,
        normals_to_rgb,
        parse_intrinsics,
    )

    intrinsics = parse_intrinsics(args.intrinsics) if args.intrinsics else KINECT_V1
    depth_path = Path(args.depth)
    depth = read_depth(depth_path)
    normals, valid = normals_from_depth(depth, intrinsics, median=args.median)
    out = Path(args.out)
    stem = depth_path.name.removesuffix(".png").removesuffix("_depth")
    with atomic_path(out / f"{stem}_normals.png") as tmp:
        Image.fromarray(normals_to_rgb(normals)).save(tmp, format="PNG")
    with atomic_path(out / f"{stem}_normals.npy") as tmp, open(tmp, "wb") as fh:
        np.save(fh, normals)
    write_run_info(out, {"depth": str(depth_path), "intrinsics": intrinsics, "median": args.median})
    print(
        f"{out / (stem + '_normals.png')}: {valid.mean():.1%} of pixels have a normal; "
        f"neighbour consistency {neighbour_consistency_deg(normals, valid):.2f} deg"
    )
    return 0


def _audit(args: argparse.Namespace) -> int:
    from affprobe.io import write_json
    from segmentation.normals import audit_dataset, parse_intrinsics

    result = audit_dataset(
        args.data,
        split=None if args.split == "all" else args.split,
        limit=args.limit or None,
        median=args.median,
        annotated_only=not args.all_pixels,
        intrinsics=parse_intrinsics(args.intrinsics) if args.intrinsics else None,
    )
    for key, value in result.items():
        print(f"{key}: {value:.2f}" if isinstance(value, float) else f"{key}: {value}")
    if args.out:
        write_json(args.out, result)
    return 0


def _curves(args: argparse.Namespace) -> int:
    from segmentation.plots import plot_curves

    out = plot_curves(
        [Path(r) / "metrics.csv" for r in args.runs],
        args.out,
        labels=[Path(r).name for r in args.runs],
    )
    print(f"wrote {out}")
    return 0
