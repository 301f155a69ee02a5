"""``probe sweep | report | run | demo``: thin layers over ``probing.sweep``, ``probing.report``
and ``probing.pipeline``."""

from __future__ import annotations

import argparse
import time

from affprobe.cli_util import parse_int_list


def _probe_list(text: str) -> tuple[str, ...]:
    from probing.sweep import PROBES

    names = tuple(p.strip() for p in text.split(",") if p.strip())
    bad = [p for p in names if p not in PROBES]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated subset of {', '.join(PROBES)}"
        )
    return names


def _add_sweep_args(parser: argparse.ArgumentParser, probes: str) -> None:
    parser.add_argument(
        "--layers",
        default="all",
        metavar="SPEC",
        help="all (default), last, a list 0,15,28 or an inclusive range 10:20",
    )
    parser.add_argument(
        "--probes",
        type=_probe_list,
        default=_probe_list(probes),
        metavar="LIST",
        help=f"linear and/or mlp (default {probes})",
    )
    parser.add_argument(
        "--mlp-layers",
        default=None,
        metavar="SPEC",
        help="layers for the MLP only, e.g. last (default: --layers)",
    )
    parser.add_argument(
        "--seeds",
        type=parse_int_list,
        default=[41, 42, 43],
        metavar="LIST",
        help="one split and MLP initialisation per seed (default 41,42,43)",
    )
    parser.add_argument(
        "--split",
        choices=("phrase", "instance"),
        default="phrase",
        help="phrase: held-out phrasings (the paper's); instance: held-out images (leaks)",
    )
    parser.add_argument(
        "--permutations",
        type=int,
        default=1000,
        metavar="N",
        help="paired permutations for Delta's p-value (default 1000; 0 skips)",
    )
    parser.add_argument(
        "--bootstrap",
        type=int,
        default=1000,
        metavar="N",
        help="paired bootstrap resamples for Delta's 95%% interval (default 1000; 0 skips)",
    )
    parser.add_argument(
        "--control-task",
        action="store_true",
        help="also fit the control task (random label per instruction) and report selectivity",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="torch CPU threads (default: 1 on CPU for hidden size < 512 or <= 2 cores)",
    )


def _sweep_config(args: argparse.Namespace, device: str):
    from probing.sweep import SweepConfig

    return SweepConfig(
        layers=args.layers,
        probes=tuple(args.probes),
        seeds=tuple(args.seeds),
        split=args.split,
        mlp_layers=args.mlp_layers,
        permutations=args.permutations,
        bootstrap=args.bootstrap,
        control_task=args.control_task,
        device=device,
        threads=args.threads,
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="train linear/MLP probes on every layer, condition and seed; compute Delta",
        description="Probe every layer of one or more activation stores (one per model, same "
        "prompts and images) on a phrase-disjoint split per seed. Writes results.csv, "
        "summary.csv, delta.csv and run.json into --out.",
    )
    p.add_argument(
        "--store",
        action="append",
        required=True,
        metavar="DIR",
        help="an activation store (repeat for more models)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    _add_sweep_args(p, "linear")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    p.set_defaults(func=_sweep)

    p = subparsers.add_parser(
        "report",
        help="plots (Fig. 5), Tab. 6, best layers, linear vs MLP and REPORT.md from sweeps",
        description="Turn one or more sweep folders into PNG plots, Markdown/CSV/LaTeX tables "
        "and a REPORT.md that embeds them.",
    )
    p.add_argument(
        "--results",
        action="append",
        required=True,
        metavar="DIR",
        help="a sweep output folder (repeat to combine models)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="report folder")
    p.add_argument(
        "--probe",
        choices=("linear", "mlp"),
        default="linear",
        help="the probe of Fig. 5 and Tab. 6 (default linear)",
    )
    p.set_defaults(func=_report)

    p = subparsers.add_parser(
        "run",
        help="the paper's protocol: extract model and control, sweep, report",
        description="Extract activation stores for --model and --control (all conditions), "
        "sweep them together and write the report into --out. For a machine with the "
        "checkpoints (and ideally a GPU).",
    )
    p.add_argument("--model", required=True, metavar="NAME|PATH|HUB_ID", help="e.g. psi0")
    p.add_argument("--control", metavar="NAME|PATH|HUB_ID", help="e.g. qwen3-vl-2b")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--checkpoint", metavar="PATH", help="read --model from this folder")
    p.add_argument("--control-checkpoint", metavar="PATH", help="read --control from this folder")
    p.add_argument("--images", metavar="DIR", help="UMD-layout folder (default: synthetic set)")
    p.add_argument(
        "--per-category", type=int, default=4, metavar="N", help="images per category (default 4)"
    )
    p.add_argument("--dtype", default="auto", help="extraction dtype (default auto)")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="auto")
    p.add_argument("--batch-size", type=int, default=8, metavar="N")
    p.add_argument("--allow-download", action="store_true", help="fetch missing checkpoints")
    _add_sweep_args(p, "linear,mlp")
    p.set_defaults(func=_run)

    p = subparsers.add_parser(
        "demo",
        help="the whole pipeline offline on two tiny random models (a few CPU minutes)",
        description="Extract the embedded tiny model and a second tiny model (its control) on "
        "the synthetic images in all conditions, sweep linear and MLP probes over all layers "
        "with 3 seeds, and write the report. Its numbers mean nothing about Psi0.",
    )
    p.add_argument(
        "--out", default="reports/demo", metavar="DIR", help="output folder (default reports/demo)"
    )
    p.set_defaults(func=_demo)


def _sweep(args: argparse.Namespace) -> int:
    from probing.sweep import sweep

    result = sweep(args.store, args.out, _sweep_config(args, args.device))
    print(f"wrote {len(result.results)} results to {result.out}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from probing.report import report

    print(f"wrote {report(args.results, args.out, probe=args.probe)}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from probing.pipeline import RunConfig, run

    config = RunConfig(
        model=args.model,
        control=args.control,
        out=args.out,
        checkpoint=args.checkpoint,
        control_checkpoint=args.control_checkpoint,
        images=args.images,
        per_category=args.per_category,
        dtype=args.dtype,
        device=args.device,
        batch_size=args.batch_size,
        allow_download=args.allow_download,
        sweep=_sweep_config(args, args.device),
    )
    print(f"wrote {run(config)}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from probing.pipeline import demo

    start = time.perf_counter()
    path = demo(args.out)
    print(f"wrote {path} in {time.perf_counter() - start:.0f} s")
    return 0
