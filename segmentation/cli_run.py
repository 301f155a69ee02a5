"""``segment run`` and ``segment demo``: thin layers over :mod:`segmentation.protocol`.

The flags of ``run`` are generated from :class:`~segmentation.plan.ProtocolConfig` (its own
fields, every training setting of :class:`~segmentation.config.TrainConfig`, every evaluation
setting of :class:`~segmentation.config.EvalConfig` and the report's as ``--report-*``).

Examples::

    segment run --data /data/umd --out runs/paper --device cuda
    segment run --data synth --out runs/quick --epochs 1 --backbone tiny --skip-ablations
    segment demo
"""

from __future__ import annotations

import argparse
import time

from affprobe.cli_util import add_progress_flag
from affprobe.config import add_config_arguments, config_from_arguments
from segmentation.plan import ProtocolConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run",
        help="the paper's segmentation experiment: six trainings, their evaluations, the normals "
        "audit, the report (resumable)",
        description="Train the decoder at --seeds (41,42,43) with normals, and at seed 42 "
        "without normals, on the ViT-S backbone (--no-vit-s leaves it out) and the DeepLabV3 "
        "control; evaluate each on the test split (and, with --isolation, seed 42 on isolated "
        "objects); audit the depth-derived normals of --data (--no-normals-audit leaves it "
        "out); write Tab. 1-5, the backbone ablation, the normals audit, Fig. 2-4 and "
        "REPORT.md. Run the same command again after an interruption: finished trainings, "
        "evaluations and the audit are skipped, a partial training resumes.",
    )
    p.set_defaults(func=_run, spec=add_config_arguments(p, ProtocolConfig))

    d = subparsers.add_parser(
        "demo",
        help="the protocol on synthetic scenes with the tiny random backbone (a few CPU minutes)",
        description="Render the demo's synthetic scenes into the cache on first use, run the "
        "protocol on them with the tiny random backbone on CPU (trained runs under the cache), "
        "and write the report. Its numbers say nothing about DINOv2 or UMD.",
    )
    d.add_argument("--out", default="reports/segmentation-demo", metavar="DIR",
                   help="report folder, written again on every demo (default: "
                        "reports/segmentation-demo)")
    add_progress_flag(d)
    d.set_defaults(func=_demo)


def _run(args: argparse.Namespace) -> int:
    from segmentation.protocol import run_protocol  # lazy: torch; keeps `segment --help` fast

    print(f"wrote {run_protocol(config_from_arguments(args.spec, args))}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from segmentation.protocol import demo, demo_config  # lazy: torch, as above

    start = time.perf_counter()
    path = demo(args.out, progress=args.progress)
    print(f"wrote {path} in {time.perf_counter() - start:.0f} s; trained runs in "
          f"{demo_config(args.out).out}")
    return 0
