"""Benchmark: the generic extraction path against the naive per-sample loop, for each family.

For every family of :mod:`probing.tiny_families` a bench-size random checkpoint
(:func:`~probing.tiny_families.bench_family_spec`: 6 layers, hidden 256; built once into
``cache_dir()/models/bench-<family>``) runs the same samples both ways, in this process, on the
same CPU threads, each side loading its own model (a warm-up of both sides on two samples pays
the imports and builds the image set before either is timed):

* naive: per sample and condition, the processor's own inputs (the chat template with
  ``tokenize=True``; PaliGemma's processor call; a text-only model's tokenizer) and one unbatched
  forward with ``output_hidden_states=True``, keeping the last token of every layer;
* generic: :func:`probing.extract.extract_store` (the generic engine; each unique input once,
  batches of ``--batch-size``; where the model's prefix is causal, each image's vision tower and
  prompt prefix once with its suffixes batched on the cache, else left-padded whole prompts),
  store written to disk.

Samples: ``--instructions`` instructions spread evenly over the prompt set x ``--per-category``
synthetic images per category; conditions full, instruction_only and image_only for a
vision-language model, instruction_only for a text-only one. Printed, and recorded in
``docs/benchmarks.md`` (section ``extract-generic``): whether the family runs on a shared
prefix (and why not), both wall times per family, their ratio and that of the process's CPU
times, the largest relative difference ``max |generic - naive| / max |naive|`` over (sample,
layer), and the machine's load average before the run (it may be shared).

Usage:
    python tests/benchmarks/bench_generic.py [--per-category 1] [--instructions 340]
        [--batch-size 8] [--threads 1] [--families qwen2_vl,llava,...] [--work DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from functools import partial
from pathlib import Path

VISION_CONDITIONS = ("full", "instruction_only", "image_only")


def bench_family_model(family: str) -> Path:
    """The bench-size checkpoint of ``family``, built on first use."""
    from affprobe.io import cache_dir
    from probing.tiny_families import RECIPE_FILE, bench_family_spec, build_family_model

    path = cache_dir() / "models" / f"bench-{family}"
    if not (path / RECIPE_FILE).exists():
        build_family_model(family, path, bench_family_spec())
    return path


def _vision_inputs(processor, model_type: str, condition: str, text: str, image_path: str):
    """The processor's own inputs of one sample (batch 1, unpadded)."""
    from PIL import Image

    image = Image.open(image_path).convert("RGB")
    if model_type == "paligemma":  # no chat template: the processor prepends the image tokens
        words = "" if condition == "image_only" else text.lower()
        inputs = processor(text=[words], images=[image], return_tensors="pt")
        inputs.pop("labels", None)
        if condition == "instruction_only":  # the processor refuses a call without an image
            keep = inputs["input_ids"][0] != processor.image_token_id
            return {k: inputs[k][:, keep] for k in ("input_ids", "attention_mask",
                                                    "token_type_ids")}
        return inputs
    content = [] if condition == "instruction_only" else [{"type": "image", "image": image}]
    if condition != "image_only":
        content.append({"type": "text", "text": text.lower()})
    return processor.apply_chat_template(
        [{"role": "user", "content": content}], add_generation_prompt=True, tokenize=True,
        return_dict=True, return_tensors="pt",
    )


def naive(model_dir: Path, samples: list, conditions: tuple[str, ...]) -> dict:
    """``{condition: [N, L+1, d]}``: one unbatched forward per sample and condition."""
    import json

    import numpy as np
    import torch
    import transformers

    from probing.families import AUTO_CLASSES, VISION_KINDS, model_kind

    config = json.loads((model_dir / "config.json").read_text())
    kind = model_kind(config)
    vision = kind in VISION_KINDS
    reader = transformers.AutoProcessor if vision else transformers.AutoTokenizer
    processor = reader.from_pretrained(model_dir)
    auto = getattr(transformers, AUTO_CLASSES[kind])
    model = auto.from_pretrained(model_dir, dtype=torch.float32).eval()
    states = {}
    for condition in conditions:
        rows = []
        for text, path in samples:
            if vision:
                inputs = _vision_inputs(processor, config["model_type"], condition, text, path)
            else:
                inputs = processor(text.lower(), return_tensors="pt")
            with torch.inference_mode():
                hidden = model(**inputs, output_hidden_states=True).hidden_states
            pool = (lambda h: h[0, -1]) if kind != "encoder" else (lambda h: h[0].mean(0))
            rows.append(torch.stack([pool(h) for h in hidden]).float().numpy())
        states[condition] = np.stack(rows)
    return states


def timed(run):
    """``(run(), wall seconds, CPU seconds of this process)``."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = run()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def sharing(model_dir: Path) -> str:
    """Whether the generic engine runs ``model_dir``'s inputs on a shared prefix, or why not."""
    from probing.extract.generic import GenericEngine
    from probing.extract.prefix import BIDIRECTIONAL_PREFIX
    from probing.models import load_model
    from probing.transforms import PRESETS

    loaded = load_model(str(model_dir), dtype="float32", device="cpu")
    engine = GenericEngine(loaded, "last", {}, PRESETS["native"])
    if engine.sharing is not None:
        return "yes" if engine.head(None) else "no: no template around the instruction"
    if loaded.kind == "encoder":
        return "no: an encoder attends both ways"
    if loaded.model.config.model_type in BIDIRECTIONAL_PREFIX:
        return "no: its prefix-LM attends both ways"
    return "no"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--per-category", type=int, default=1)
    parser.add_argument("--instructions", type=int, default=340)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--families", help="comma-separated (default: every family)")
    parser.add_argument("--work", help="folder for the stores (default: a temporary one)")
    args = parser.parse_args()

    import os

    import numpy as np
    import torch
    from record import record
    from transformers.utils import logging as hf_logging

    from probing.config import ExtractConfig
    from probing.extract import extract_store
    from probing.tiny_families import FAMILIES, TEXT_FAMILIES, bench_family_spec
    from prompts import load_instructions

    hf_logging.set_verbosity_error()  # PaliGemma's processor warns on every text without <image>
    families = args.families.split(",") if args.families else list(FAMILIES)
    torch.set_num_threads(args.threads)
    work = Path(args.work or tempfile.mkdtemp(prefix="bench-generic-"))
    everything = load_instructions()
    picked = np.linspace(0, len(everything) - 1, min(args.instructions, len(everything)))
    instructions = [everything[int(round(k))] for k in picked]
    spec = bench_family_spec()
    load = os.getloadavg()[0]
    print(f"load average (1 min) before the run: {load:.2f}", flush=True)
    print(f"{len(instructions)} instructions x {args.per_category} image(s) per category; "
          f"batch size {args.batch_size}; {args.threads} CPU thread(s)", flush=True)
    rows = []
    for family in families:
        model = bench_family_model(family)
        conditions = ("instruction_only",) if family in TEXT_FAMILIES else VISION_CONDITIONS
        config = ExtractConfig(model=str(model), out=str(work / family), conditions=conditions,
                               per_category=args.per_category, batch_size=args.batch_size,
                               threads=args.threads, resume=False)
        warm = extract_store(dataclasses.replace(config, out=str(work / f"{family}-warm")),
                             instructions=instructions[:2], progress=False)
        naive(model, [(warm.index["instruction"][0], warm.index["image_path"][0])], conditions)
        store, wall_generic, cpu_generic = timed(
            partial(extract_store, config, instructions=instructions, progress=False))
        samples = list(zip(store.index["instruction"], store.index["image_path"], strict=True))
        reference, wall_naive, cpu_naive = timed(partial(naive, model, samples, conditions))
        worst = 0.0
        for condition in conditions:
            ours, theirs = store.states(condition), reference[condition]
            scale = np.abs(theirs).max(-1)
            worst = max(worst, float((np.abs(ours - theirs).max(-1) / scale).max()))
        ratio = wall_naive / wall_generic
        shared = sharing(model)
        rows.append((family, store.manifest["prompt_format"], shared, len(store.index),
                     wall_generic, wall_naive, ratio, cpu_naive / cpu_generic, worst))
        print(f"{family:>10}: generic {wall_generic:7.1f} s, naive {wall_naive:7.1f} s, "
              f"{ratio:.2f}x (CPU time {cpu_generic:.1f} s vs {cpu_naive:.1f} s, "
              f"{cpu_naive / cpu_generic:.2f}x), max relative difference {worst:.2e}; shared "
              f"prefix: {shared}", flush=True)
        del store, reference
    body = "\n".join([
        f"Random checkpoints of each family ({spec.num_layers} layers, hidden "
        f"{spec.hidden_size}, vision tower {spec.vision_layers} layers, hidden "
        f"{spec.vision_hidden_size}; built by `probing.tiny_families`); {len(instructions)} "
        f"instructions x {args.per_category} image(s) per category; conditions "
        f"{', '.join(VISION_CONDITIONS)} (text-only models: instruction_only); batch size "
        f"{args.batch_size}; {args.threads} CPU thread(s) on both sides, in one process (model "
        f"loading included, imports excluded); 1-minute load average before the run {load:.2f} "
        f"on {os.cpu_count()} cores (the machine is shared).",
        "",
        "| family | prompt format | shared prefix | samples per condition | generic | naive | "
        "ratio | CPU-time ratio | max rel. difference |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
        *(f"| {f} | `{fmt}` | {sh} | {n} | {g:.1f} s | {nv:.1f} s | **{r:.2f}x** | {c:.2f}x | "
          f"{w:.1e} |" for f, fmt, sh, n, g, nv, r, c, w in rows),
        "",
        "Generic, naive: wall times; ratio: naive / generic; CPU-time ratio: the same of the "
        "process's CPU time (less moved by other work on a shared machine). Shared prefix: "
        "whether the generic engine runs each image's vision tower and prompt prefix once, the "
        "instructions batched on its cache (docs/probing.md). Max relative difference: "
        "max |generic - naive| / max |naive| per sample and layer, over every condition.",
    ])
    record("extract-generic", "Generic extraction path vs the naive per-sample loop", body)


if __name__ == "__main__":
    main()
