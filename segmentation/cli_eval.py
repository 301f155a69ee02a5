"""``segment eval``, ``segment predict`` and ``segment report`` (thin layers over the API).

Examples::

    segment eval --pred preds/ --gt gt/ --out eval/
    segment eval --checkpoint runs/seed42 --data /data/umd --split test
    segment eval --checkpoint runs/seed42 --data /data/umd --isolation gdino-name
    segment predict --checkpoint runs/seed42 mug.jpg --depth mug_depth.png --task grasp,cut \\
        --out out/
    segment predict --checkpoint runs/seed42 photos/ --isolation gdino-generic --out out/
    segment report --run ours=runs/s41/eval-test,runs/s42/eval-test --run dlv3=runs/dl/eval-test \\
        --out reports/seg
    segment report --run ours=runs/s42/eval-test --backbone-ablation vit-b=runs/s42/eval-test \\
        --backbone-ablation vit-s=runs/vits42/eval-test --normals-audit audit.json --out rep/
"""

from __future__ import annotations

import argparse
import sys

from affprobe.cli_util import add_overwrite_flag
from affprobe.config import add_config_arguments, config_from_arguments
from affprobe.io import read_json
from segmentation.config import EvalConfig, PredictConfig, ReportConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the three sub-commands."""
    ev = subparsers.add_parser(
        "eval",
        help="score predictions with the aff-seg-eval protocol (PNG folders or a checkpoint)",
        description="Score label-map PNG folders (--pred/--gt), or run a checkpoint over a split "
        "(--checkpoint/--data) and score it, optionally with the object isolated first "
        "(--isolation, Tab. 5). Writes per_image.csv, per_class.csv/.md, summary.json (and "
        "pred/, gt/, examples/, isolation.csv for checkpoints).",
    )
    src = ev.add_argument_group("PNG folders")
    src.add_argument("--pred", metavar="DIR", help="folder of predicted label PNGs (ids 0..7)")
    src.add_argument("--gt", metavar="DIR",
                     help="folder of ground-truth label PNGs with the same names")
    ck = ev.add_argument_group("checkpoint")
    ck.add_argument("--checkpoint", metavar="DIR", help="training run folder (segment train --out)")
    ck.add_argument("--data", metavar="DIR", help="UMD-layout folder (real or synthetic)")
    ev.add_argument("--out", metavar="DIR",
                    help="output folder (default for checkpoints: RUN/eval-SPLIT)")
    add_overwrite_flag(ev)
    ev.set_defaults(func=run_eval, spec=add_config_arguments(ev, EvalConfig))

    pr = subparsers.add_parser(
        "predict",
        help="predict on images of any size: grasp packets (JSON), overlays, contact sheets",
        description="Predict the affordance maps, normals and grasp packets (Eq. 2) of each "
        "image (colour or greyscale, 8 or 16 bits, turned upright by EXIF; transparency on "
        "gray) and print a line per image and a summary. With --out, write per image an "
        "overlay PNG (each packet's mask in its class colour, the contact point, the normal as "
        "an arrow), the label map and the packets as JSON, contact-sheet pages, and "
        "failures.csv. Every image is read before the model loads; the unreadable ones are "
        "listed (exit 1) and the others predicted. Without --depth a packet has the 2-D "
        "contact point and the normal; without --intrinsics an image that is not 4:3 gets no "
        "3-D point.",
    )
    pr.add_argument("image", nargs="+", metavar="IMAGE|DIR",
                    help="image files, or folders of images (not recursive)")
    pr.add_argument("--checkpoint", required=True, metavar="DIR",
                    help="training run folder (segment train --out)")
    pr.add_argument("--depth", metavar="FILE", help="depth of a single image: uint16 PNG in "
                                                    "millimetres, or .npy in metres")
    pr.add_argument("--out", metavar="DIR",
                    help="folder for the overlays, label maps, packets JSON, contact sheets and "
                         "failures.csv (default: write nothing, print only)")
    add_overwrite_flag(pr)
    pr.set_defaults(func=run_predict, spec=add_config_arguments(pr, PredictConfig))

    rp = subparsers.add_parser(
        "report",
        help="Tab. 1-5, the backbone ablation and the normals audit (Markdown/CSV/LaTeX), "
        "Fig. 2-4",
        description="Build tables and figures from evaluation folders. Several folders under one "
        "label (seeds) are reported as mean +- sample std (ddof 1).",
    )
    rp.add_argument(
        "--run",
        action="append",
        required=True,
        metavar="LABEL=DIR[,DIR...]",
        help="a labelled model and its evaluation folder(s); repeatable",
    )
    rp.add_argument("--out", required=True, metavar="DIR", help="output folder")
    add_overwrite_flag(rp)
    rp.add_argument("--examples-from", metavar="DIR",
                    help="evaluation folder whose examples/ feed Fig. 4 (default: the first "
                         "evaluation that has examples)")
    rp.add_argument("--isolation", action="append", metavar="REGIME=DIR",
                    help="Tab. 5: the evaluation of an isolation regime; repeatable")
    rp.add_argument("--backbone-ablation", action="append", metavar="ROLE=DIR",
                    help="the backbone ablation (Sec. 6.3): vit-b=the seed-42 evaluation, "
                         "vit-s=the ViT-S run's; repeatable")
    rp.add_argument("--normals-audit", metavar="FILE",
                    help="the normals audit (Sec. 4.3): a JSON file of `segment normals-audit "
                         "--out` (or a `segment run` folder's normals-audit.json)")
    rp.set_defaults(func=run_report, spec=add_config_arguments(rp, ReportConfig))


def run_eval(args: argparse.Namespace) -> int:
    from segmentation.evaluate import (  # lazy: torch; keeps `segment --help` fast
        evaluate_checkpoint,
        evaluate_folders,
        per_class_markdown,
    )

    folders = args.pred is not None or args.gt is not None
    checkpoint = args.checkpoint is not None or args.data is not None
    if folders == checkpoint:
        raise ValueError("give either --pred DIR --gt DIR, or --checkpoint RUN --data DIR")
    if folders and (args.pred is None or args.gt is None):
        raise ValueError("--pred and --gt go together")
    if checkpoint and (args.checkpoint is None or args.data is None):
        raise ValueError("--checkpoint and --data go together")
    config = config_from_arguments(args.spec, args)
    if folders:
        result = evaluate_folders(args.pred, args.gt, args.out, config,
                                  overwrite=args.overwrite)
    else:
        result = evaluate_checkpoint(args.checkpoint, args.data, args.out, config,
                                     overwrite=args.overwrite)
    print(per_class_markdown(result.per_class, result.summary), end="")
    normals = result.summary.get("normals")
    if normals:
        m, b = normals["model"], normals["constant_baseline"]
        print(
            f"normals: mean {m['mean']:.2f} deg, within 11.25/22.5/30: {m['within_11.25']:.1f}/"
            f"{m['within_22.5']:.1f}/{m['within_30']:.1f}% over {m['pixels']} pixels; best "
            f"constant normal per image: {b['mean']:.2f} deg"
        )
    frames = result.summary.get("isolation_frames")
    if frames:
        print(f"isolation: {frames['scored']} of {frames['frames']} frames scored; fell back: "
              f"{frames['no_box']} with no box, {frames['empty_mask']} with an empty mask "
              f"(--isolation-fallback {frames['fallback']})")
    if result.out_dir is not None:
        print(f"wrote {result.out_dir}")
    return 0


def run_predict(args: argparse.Namespace) -> int:
    from segmentation.contact_sheet import packet_text  # lazy: as above
    from segmentation.predict import FAILURES, iter_predictions  # lazy: torch, as above

    run = iter_predictions(args.checkpoint, args.image, depth=args.depth, out_dir=args.out,
                           config=config_from_arguments(args.spec, args),
                           overwrite=args.overwrite)
    if run.failures:
        where = "the summary lists" if run.out is None else f"{run.out / FAILURES} lists"
        first = run.failures[0]
        print(f"segment predict: warning: {len(run.failures)} of {run.total} images cannot be "
              f"predicted ({first.line()}); the others are, and {where} every one",
              file=sys.stderr)
    for warning in run.warnings:
        print(f"segment predict: warning: {warning}", file=sys.stderr)
    for result in run:
        found = [p.task for p in result.packets if p.found]
        if result.skipped:
            text = result.skipped
        elif "packets" in result.files:  # the details are in the file: name it, briefly
            text = f"packets: {', '.join(found)}" if found else "no class above tau"
        else:
            text = "; ".join(packet_text(p, result.note(p)) for p in result.packets) or \
                "no class above tau"
        where = f" -> {result.files['packets']}" if "packets" in result.files else ""
        print(f"{result.image}: {text}{where}", flush=True)
    if run.sheets:
        print("contact sheets: " + ", ".join(map(str, run.sheets)))
    print(run.summary())
    return 1 if run.failures else 0


def parse_run(text: str) -> tuple[str, list[str]]:
    """``"ours=a,b"`` -> ``("ours", ["a", "b"])`` with a clear error."""
    label, sep, dirs = text.partition("=")
    folders = [d for d in dirs.split(",") if d]
    if not sep or not label or not folders:
        raise ValueError(f"--run expects LABEL=DIR[,DIR...], got {text!r}")
    return label, folders


def _one_folder(text: str, flag: str) -> tuple[str, str]:
    """``"vit-s=DIR"`` -> ``("vit-s", "DIR")`` with a clear error."""
    key, sep, folder = text.partition("=")
    if not (key and sep and folder) or "," in folder:
        raise ValueError(f"{flag} expects NAME=DIR (one folder), got {text!r}")
    return key, folder


def run_report(args: argparse.Namespace) -> int:
    from segmentation.report import write_report  # lazy: numpy and matplotlib, as above

    runs: dict[str, list[str]] = {}
    for text in args.run:
        label, folders = parse_run(text)
        runs.setdefault(label, []).extend(folders)
    isolation = dict(_one_folder(text, "--isolation") for text in args.isolation or ())
    backbones = dict(_one_folder(text, "--backbone-ablation")
                     for text in args.backbone_ablation or ())
    audit = None
    if args.normals_audit:
        audit = read_json(args.normals_audit, fix="write it again with `segment normals-audit "
                                                  "--out FILE`")
        audit = audit.get("result", audit) if isinstance(audit, dict) else None
        if not isinstance(audit, dict) or "consistency_raw_deg" not in audit:
            raise ValueError(f"--normals-audit {args.normals_audit}: not the figures of a normals "
                             "audit (no consistency_raw_deg); pass a file of `segment "
                             "normals-audit --out FILE`")
    written = write_report(runs, args.out, isolation=isolation or None,
                           backbones=backbones or None, normals_audit=audit,
                           examples_from=args.examples_from,
                           config=config_from_arguments(args.spec, args),
                           overwrite=args.overwrite)
    for name in sorted(written):
        print(written[name])
    return 0
