"""``affprobe``: where to act, from one instruction (``act``, ``act-eval``, ``demo-act``).

Examples::

    affprobe act mug.png "Pour me some coffee." --vla tiny --router runs/router \\
        --segmenter runs/seed42 --depth mug_depth.png --top-k 2 --out runs/act
    affprobe act --queries queries.csv --vla tiny --router runs/router \\
        --segmenter runs/seed42 --out runs/act-batch
    affprobe act-eval --vla tiny --router runs/router --segmenter runs/seed42 \\
        --data runs/synth --out runs/act-eval
    affprobe demo-act          # after `probe demo` and `segment demo`
"""

from __future__ import annotations

import argparse
import sys

from act.config import ActConfig, ActEvalConfig
from affprobe.cli_util import add_overwrite_flag, run_cli
from affprobe.config import add_config_arguments, config_from_arguments


def register(subparsers: argparse._SubParsersAction) -> None:
    a = subparsers.add_parser(
        "act", help="answer an instruction about an image with a grasp packet",
        description="Run the VLA on (IMAGE, INSTRUCTION) up to the router's layer, route to an "
        "affordance, run the decoder once and collapse its maps into the routed class's grasp "
        "packet (and the top-k's). Prints a summary; with --out writes act.json, overlay.png "
        "and run.json. --queries FILE.csv (columns image, instruction[, depth]) answers every "
        "readable row to answers.jsonl (resumable), lists the rows that cannot be answered in "
        "failures.csv and exits 1 when any failed (2: refused before answering).")
    a.add_argument("image", nargs="?", metavar="IMAGE", help="the image file")
    a.add_argument("instruction", nargs="?", metavar="INSTRUCTION", help="the instruction")
    a.add_argument("--depth", metavar="PNG", help="depth of the image (uint16 mm PNG or .npy m)")
    a.add_argument("--queries", metavar="FILE.csv", help="answer every row of a queries file")
    a.add_argument("--out", metavar="DIR", help="output folder (required with --queries)")
    add_overwrite_flag(a)
    a.set_defaults(func=_act, spec=add_config_arguments(a, ActConfig))

    e = subparsers.add_parser(
        "act-eval", help="score router + decoder on held-out instructions, scenes of known parts",
        description="Pair the router's held-out phrasings (the phrase split router.json "
        "records) with frames of their object (a synthetic set, or UMD with depth) and report "
        "routing accuracy, the on-part rate of the packet's point and the normal's angular "
        "error (against exact normals, else normals derived from depth), each also with an "
        "oracle router.")
    e.add_argument("--out", required=True, metavar="DIR", help="report folder")
    add_overwrite_flag(e)
    e.set_defaults(func=_act_eval, spec=add_config_arguments(e, ActEvalConfig))

    d = subparsers.add_parser(
        "demo-act", help="the demo's answered query (after probe demo and segment demo)",
        description="Fit a router on the probing demo's tiny store at its best layer, evaluate "
        "it end to end with the segmentation demo's seed-42 decoder, answer one held-out "
        "query (the first evaluated pair with a packet on its part, else any packet, else a "
        "mug), and write reports/demo/act/. The models are random.")
    d.add_argument("--report", default="reports/demo", metavar="DIR",
                   help="the probing demo's folder (default: reports/demo)")
    d.add_argument("--out", default="reports/demo/act", metavar="DIR",
                   help="output folder, replaced on every run (default: reports/demo/act)")
    d.add_argument("--segmenter", default="", metavar="RUN",
                   help="decoder run (default: the segmentation demo's seed 42)")
    d.add_argument("--no-eval", action="store_true",
                   help="skip the end-to-end evaluation (default: off)")
    d.set_defaults(func=_demo_act)


def _act(args: argparse.Namespace) -> int:
    from act.answer import act  # lazy: `affprobe --help` loads no model code
    from act.queries import act_queries  # lazy: as above

    config = config_from_arguments(args.spec, args)
    if args.queries is not None:
        if args.image is not None or args.depth is not None:
            raise ValueError("--queries replaces IMAGE, INSTRUCTION and --depth; give one or "
                             "the other")
        if args.out is None:
            raise ValueError("--queries needs --out DIR (where answers.jsonl goes)")
        if args.overwrite:
            raise ValueError("--overwrite does not apply to --queries, which resumes the "
                             "answers in --out; choose a new --out to start over")
        outcome = act_queries(config, args.queries, args.out)
        if outcome.no_point:
            print(f"affprobe act: warning: {outcome.no_point} answers have no 3-D point: no "
                  "--intrinsics and their images are not 4:3 (their packets' point_note says "
                  "why)", file=sys.stderr)
        print(outcome.summary())
        return 1 if outcome.failures else 0
    if args.image is None or args.instruction is None:
        raise ValueError("give IMAGE and INSTRUCTION, or --queries FILE.csv")
    if args.overwrite and args.out is None:
        raise ValueError("--overwrite applies with --out DIR only")
    result = act(config, args.image, args.instruction, args.depth, args.out,
                 overwrite=args.overwrite)
    if result.point_note is not None:
        print(f"affprobe act: warning: no 3-D point: {result.point_note}", file=sys.stderr)
    print(result.summary())
    if args.out is not None:
        written = ["act.json", *(["overlay.png"] if config.overlays else [])]
        print("wrote " + ", ".join(f"{args.out}/{name}" for name in written))
    return 0


def _act_eval(args: argparse.Namespace) -> int:
    from act.evaluate import run_act_eval, summary_table  # lazy: as above

    summary = run_act_eval(config_from_arguments(args.spec, args), args.out,
                           overwrite=args.overwrite)
    print(summary_table(summary).markdown(), end="")
    print("wrote " + ", ".join(f"{args.out}/{name}" for name in
                               ("REPORT.md", "summary.json", "items.csv", "act_eval.png")))
    return 0


def _demo_act(args: argparse.Namespace) -> int:
    from act.demo import DemoActConfig, answer_demo_query  # lazy: as above

    path = answer_demo_query(DemoActConfig(report=args.report, out=args.out,
                                           segmenter=args.segmenter, evaluate=not args.no_eval))
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_cli("affprobe", "Where to act, from one instruction: a VLA's state routes to an "
                   "affordance, the decoder's maps give the grasp packet.",
                   ["act.cli"], argv)


if __name__ == "__main__":
    raise SystemExit(main())
