"""Benchmark: ``probe causal`` against the extraction of the same samples.

Both sides run in this process, one after the other, on the same model, the same samples, the
same batch size and the same CPU threads (a warm-up extraction of a few samples pays the imports
and builds the image set before either is timed; each side loads the model itself, and that is
timed):

* extract: :func:`probing.extract.extract_store` of the samples, condition ``full`` (the
  condition ``probe causal`` reads and runs), store written to disk;
* causal: :func:`probing.causal` on that store (``--layers``, ``--seeds``, ``--controls``, LEACE
  and patching, refitted probes unless ``--no-refit``), folder written to disk.

Samples: every instruction of the prompt set x ``--per-category`` synthetic images per category
(the default image set). Printed, and recorded in ``docs/benchmarks.md`` (section ``causal``):
both wall times, the ratio causal / extract, and the model inputs each side runs (extract: one
per sample; causal: the unedited run over every input, then per layer and seed ``1 + controls``
erased runs over the inputs they cover, and one patched run per interchange pair), which the
ratio mostly follows.

Usage:
    python tests/benchmarks/bench_causal.py [--model tiny] [--per-category 1] [--layers 1,3]
        [--seeds 41] [--controls 5] [--batch-size 8] [--threads 1] [--no-refit] [--work DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def causal_inputs(plan) -> int:
    """Model inputs a ``probe causal`` run of ``plan`` (:func:`probing.causality.plan_run`) runs."""
    import numpy as np

    config = plan.config
    total = len(plan.keys)  # the unedited run
    for si, _ in enumerate(config.seeds):
        covered = (np.arange(len(plan.y)) if config.refit or config.save_states
                   else np.flatnonzero(plan.test[si]))
        per_layer = 0
        if "leace" in config.methods:
            per_layer += (1 + config.controls) * len(np.unique(plan.row_key[covered]))
        if "patch" in config.methods:
            per_layer += len(plan.pairs[si][0])
        total += per_layer * len(plan.layers)
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="tiny")
    parser.add_argument("--per-category", type=int, default=1)
    parser.add_argument("--layers", default="1,3")
    parser.add_argument("--seeds", default="41")
    parser.add_argument("--controls", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--no-refit", action="store_true")
    parser.add_argument("--work", help="folder for the outputs (default: a temporary one)")
    args = parser.parse_args()

    import dataclasses

    import concept_erasure  # noqa: F401  (imported before timing, as the rest)
    import torch
    from record import record

    from probing.causality import CausalConfig, causal, plan_run
    from probing.config import ExtractConfig
    from probing.extract import extract_store
    from prompts import load_instructions

    torch.set_num_threads(args.threads)
    work = Path(args.work or tempfile.mkdtemp(prefix="bench-causal-"))
    instructions = load_instructions()
    extract = ExtractConfig(model=args.model, out=str(work / "store"), conditions=("full",),
                            per_category=args.per_category, batch_size=args.batch_size,
                            threads=args.threads, dtype="float32", device="cpu", resume=False)
    extract_store(dataclasses.replace(extract, out=str(work / "warm")),
                  instructions=instructions[:4], progress=False)

    start = time.perf_counter()
    store = extract_store(extract, instructions=instructions, progress=False)
    wall_extract = time.perf_counter() - start
    config = CausalConfig(store=str(store.path), layers=args.layers,
                          seeds=tuple(int(s) for s in args.seeds.split(",")),
                          controls=args.controls, refit=not args.no_refit,
                          batch_size=args.batch_size, threads=args.threads, dtype="float32",
                          device="cpu", resume=False)
    plan = plan_run(config)
    samples, inputs = len(store.index), causal_inputs(plan)
    print(f"{args.model}: {samples} samples (full), batch size {args.batch_size}, "
          f"{args.threads} CPU thread(s); extract {wall_extract:.1f} s", flush=True)
    start = time.perf_counter()
    result = causal(config, work / "causal", progress=False)
    wall_causal = time.perf_counter() - start
    ratio = wall_causal / wall_extract
    print(f"causal {wall_causal:.1f} s ({inputs} model inputs): {ratio:.1f}x the extraction; "
          f"{len(result.table)} rows in {result.folder}", flush=True)

    layers = ", ".join(map(str, plan.layers))
    body = "\n".join([
        f"Model `{args.model}` ({int(store.manifest['num_layers']) - 1} decoder layers, hidden "
        f"{store.manifest['hidden_size']}); every instruction x "
        f"{args.per_category} synthetic image(s) per category = {samples} samples, condition "
        f"full; `probe causal` at layers {layers}, seeds {args.seeds}, {args.controls} "
        f"random-subspace controls, LEACE and patching, refitted probes "
        f"{'off' if args.no_refit else 'on'}; batch size {args.batch_size}, {args.threads} CPU "
        "thread(s) on both sides, in one process (model loading included, imports excluded).",
        "",
        "| run | model inputs | wall time | per input |",
        "|---|---:|---:|---:|",
        f"| `probe extract` (full) | {samples} | {wall_extract:.1f} s | "
        f"{1000 * wall_extract / samples:.1f} ms |",
        f"| `probe causal` | {inputs} | {wall_causal:.1f} s | "
        f"{1000 * wall_causal / inputs:.1f} ms |",
        "",
        f"`probe causal` costs **{ratio:.1f}x** the extraction of the same samples. Its model "
        "inputs: the unedited run over every input, then per layer and seed 1 + controls erased "
        "runs (over every input with refitted probes, over the test rows without) and one "
        "patched run per interchange pair.",
    ])
    record("causal", "probe causal vs the extraction of the same samples", body)


if __name__ == "__main__":
    main()
