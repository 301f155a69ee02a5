"""``segment synth`` and ``segment check-taxonomy``: thin layers over :mod:`affprobe.synth`
and :mod:`affprobe.umd`."""

from __future__ import annotations

import argparse

from affprobe.cli_util import add_progress_flag
from affprobe.config import add_config_arguments, config_from_arguments
from affprobe.synth import SynthConfig, render_dataset
from affprobe.umd import check_taxonomy


def register(subparsers: argparse._SubParsersAction) -> None:
    synth = subparsers.add_parser(
        "synth",
        help="render a synthetic set in the UMD layout (with exact normals)",
        description="Render labelled tools on a table into --out in the UMD Part-Affordance "
        "layout (_rgb.jpg, _depth.png, _label.mat per frame), plus exact per-pixel normals "
        "(_normals.npz, array 'normals'). Same seed, same bytes.",
    )
    synth.add_argument("--out", required=True, metavar="DIR",
                       help="output folder (must be absent or empty)")
    add_progress_flag(synth)
    synth.set_defaults(func=_synth, spec=add_config_arguments(synth, SynthConfig))

    check = subparsers.add_parser(
        "check-taxonomy",
        help="compare the taxonomy with the label ids in a UMD folder",
        description="Print every difference between affprobe's category -> affordance table "
        "and the label ids found in DIR's label maps; exit 1 if there is any.",
    )
    check.add_argument("--data", required=True, metavar="DIR",
                       help="UMD folder (real or synthetic)")
    check.add_argument("--max-frames-per-instance", type=int, default=10, metavar="N",
                       help="label maps read per instance, evenly spaced (0: all) (default: 10)")
    check.set_defaults(func=_check_taxonomy)


def _synth(args: argparse.Namespace) -> int:
    config = config_from_arguments(args.spec, args)
    root = render_dataset(
        args.out,
        instances_per_category=config.instances_per_category,
        frames_per_instance=config.frames_per_instance,
        seed=config.seed,
        height=config.height,
        width=config.width,
        progress=args.progress,
        categories=config.categories,
    )
    print(f"wrote {root}")
    return 0


def _check_taxonomy(args: argparse.Namespace) -> int:
    limit = args.max_frames_per_instance or None
    differences = check_taxonomy(args.data, max_frames_per_instance=limit)
    for line in differences:
        print(line)
    if not differences:
        print(f"taxonomy agrees with the label maps in {args.data}")
    return 1 if differences else 0
