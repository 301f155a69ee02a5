"""Benchmark ``affprobe act`` per query, by stage, and its early exit against the full forward.

Not a test. On the tiny models (the registry's random ``tiny`` Qwen3-VL, a linear router set by
hand at ``--layer``, an untrained narrow decoder over the tiny DINOv2, on synthetic 120x160
scenes), CPU, one thread by default::

    .venv/bin/python tests/benchmarks/bench_act.py
    .venv/bin/python tests/benchmarks/bench_act.py --layer 1 --queries 32 --threads 2

Stages: the VLA to the router's layer (the early exit), the router, the decoder, the packet.
The early exit is then timed against the full forward through the same call
(``query_states`` at the router's layer, and at the last ``hidden_states`` index), alternating
query by query, for ``tiny`` and for the bench-size random Qwen3-VL of ``bench_extract.py``
(8 layers, hidden 256; router at its middle layer). Records Markdown tables in
``docs/benchmarks.md`` (section ``act``).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layer", type=int, default=2, help="the router's hidden_states index")
    parser.add_argument("--queries", type=int, default=24, help="queries timed")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes (best is kept)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--no-record", action="store_true", help="print only")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    import torch

    torch.set_num_threads(args.threads)
    from act import Actor, Query
    from affprobe.runfolder import mark_folder
    from affprobe.synth import render_dataset
    from affprobe.taxonomy import AFFORDANCE_IDS, AFFORDANCES
    from affprobe.umd import UMDDataset
    from probing.models import load_model
    from probing.router import Router
    from prompts import load_instructions
    from segmentation.checkpoint import load_run, save_weights
    from segmentation.config import TrainConfig
    from segmentation.model import build_model

    work = Path(tempfile.mkdtemp(prefix="bench-act-"))
    scenes = render_dataset(work / "umd", 2, 2, height=120, width=160, progress=False,
                            categories=["knife", "mug", "bowl"])
    config = TrainConfig(data=str(scenes), out=str(work / "run"), backbone="tiny", crop=112,
                         size=56, normals_source="file", normals_cache="none")
    torch.manual_seed(0)
    mark_folder(work / "run", "segment train", config)
    save_weights(build_model(config), work / "run" / "best.safetensors", config.arch)
    decoder, config = load_run(work / "run")
    loaded = load_model("tiny", dtype="float32", device="cpu")
    rng = np.random.default_rng(0)
    router = Router(classes=AFFORDANCES, class_ids=tuple(AFFORDANCE_IDS.values()),
                    layer=args.layer, pooling="last", image_transform="native",
                    model=loaded.name, config_hash=loaded.config_hash,
                    weights_fingerprint=loaded.weights_fingerprint, probe="linear",
                    accuracy=0.0, seed=0,
                    weights={"coef": rng.normal(size=(7, loaded.hidden_size)),
                             "intercept": np.zeros(7)})
    actor = Actor(loaded, router, decoder, config, batch_size=1)
    frames = UMDDataset(scenes).frames()
    texts = [i.text for i in load_instructions()]
    queries = [Query(frames[k % len(frames)].rgb_path, texts[(7 * k) % len(texts)],
                     frames[k % len(frames)].depth_path) for k in range(args.queries)]
    list(actor.act_many(queries[:2]))  # warm-up

    best: dict[str, float] = {}
    for _ in range(args.repeats):
        results = list(actor.act_many(queries))
        stages = {k: float(np.mean([r.timings[k] for r in results])) for k in results[0].timings}
        best = {k: min(v, best.get(k, np.inf)) for k, v in stages.items()}
    rows = [("VLA to the router's layer (early exit)", best["vla"]), ("router", best["router"]),
            ("decoder", best["decoder"]), ("packet", best["packet"]),
            ("**act, total**", best["total"])]

    from bench_extract import bench_model

    exits = [early_exit_row("tiny", loaded, args.layer, queries, args.repeats)]
    bench = load_model(str(bench_model()), dtype="float32", device="cpu")
    exits.append(early_exit_row("bench", bench, (bench.num_layers - 1) // 2, queries,
                                args.repeats))
    body = "\n".join([
        f"Tiny random models: `tiny` Qwen3-VL ({loaded.num_layers - 1} decoder layers, hidden "
        f"{loaded.hidden_size}), router at hidden_states[{args.layer}], untrained decoder over "
        f"the tiny DINOv2 (112 px crop at 56); {args.queries} queries of 120x160 synthetic "
        f"images, one at a time, CPU, {args.threads} thread(s); best of {args.repeats} passes.",
        "", "| stage | ms / query |", "|---|---:|",
        *[f"| {name} | {1e3 * t:.1f} |" for name, t in rows], "",
        "Early exit against the full forward, both through `query_states` on the same queries "
        "(one at a time, alternating), best of the passes:", "",
        "| VLA | decoder layers | router layer | to the router's layer | to the last layer | "
        "ratio |", "|---|---:|---:|---:|---:|---:|",
        *[f"| {r['name']} | {r['layers']} | {r['layer']} | {1e3 * r['exit']:.1f} ms | "
          f"{1e3 * r['full']:.1f} ms | **{r['exit'] / r['full']:.2f}x** |" for r in exits],
    ])
    print(body)
    if not args.no_record:
        from record import record

        record("act", "affprobe act: latency per query by stage (early exit vs full forward)",
               body)
    return 0


def early_exit_row(name: str, loaded, layer: int, queries, repeats: int) -> dict:
    """Seconds per query of ``query_states`` at ``layer`` and at the last state, alternating."""
    from probing.router import query_states

    last = loaded.num_layers - 1
    times = {"exit": np.inf, "full": np.inf}
    for _ in range(repeats):
        spent = {"exit": 0.0, "full": 0.0}
        for q in queries:
            for key, at in (("exit", layer), ("full", last)):
                start = time.perf_counter()
                query_states(loaded, [(q.image, q.instruction)], at, image_transform="native")
                spent[key] += time.perf_counter() - start
        times = {k: min(times[k], spent[k] / len(queries)) for k in times}
    return {"name": name, "layers": last, "layer": layer, **times}


if __name__ == "__main__":
    raise SystemExit(main())
