"""Benchmark: ``probe extract`` against the naive per-sample protocol on a bench-size Qwen3-VL.

The model is random (8 layers, hidden 256, 192 image tokens per 640x480 image; built once into
``cache_dir()/models/bench``); the images are the synthetic default set. Both sides run the same
samples (340 instructions x ``--per-category`` images per category, conditions full,
instruction_only, image_only) in child processes with the same number of CPU threads:

* naive: per sample, the processor and one forward with ``output_hidden_states=True``, keeping
  the last token of every layer;
* extract: ``probe extract --model <bench> --per-category N --threads T``.

Printed, and recorded in ``docs/benchmarks.md`` (section ``extract``): wall time and peak RSS of
each child, the speedup, and the largest relative difference ``max |extract - naive| / max
|naive|`` over (sample, layer).

Usage:
    python tests/benchmarks/bench_extract.py [--per-category 4] [--threads 1] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONDITIONS = ("full", "instruction_only", "image_only")


def bench_model() -> Path:
    """The bench-size model folder, built on first use."""
    from affprobe.io import cache_dir
    from probing.tiny_model import RECIPE_FILE, bench_spec, build_tiny_model, tokenizer_corpus

    path = cache_dir() / "models" / "bench"
    if not (path / RECIPE_FILE).exists():
        build_tiny_model(path, bench_spec(), tokenizer_corpus())
    return path


def naive(model_dir: str, out: str, per_category: int, threads: int) -> None:
    """The baseline, run in a child: one unbatched, uncached forward per sample and condition."""
    import numpy as np
    import torch
    from PIL import Image
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from affprobe.synth import default_image_root
    from affprobe.umd import pick_images
    from prompts import load_instructions

    torch.set_num_threads(threads)
    processor = AutoProcessor.from_pretrained(model_dir)
    model = AutoModelForImageTextToText.from_pretrained(model_dir, dtype=torch.float32).eval()
    images = pick_images(default_image_root(), per_category=per_category, seed=0)
    samples = [(i, p) for i in load_instructions() for p in images[i.object]]
    Path(out).mkdir(parents=True, exist_ok=True)
    for condition in CONDITIONS:
        rows = []
        for instruction, path in samples:
            content = [] if condition == "instruction_only" else [{"type": "image"}]
            if condition != "image_only":
                content.append({"type": "text", "text": instruction.text.lower()})
            messages = [{"role": "user", "content": content}]
            prompt = processor.apply_chat_template(
                messages, tokenize=False, add_generation_prompt=True
            )
            kwargs = {}
            if condition != "instruction_only":
                kwargs["images"] = [Image.open(path).convert("RGB")]
            inputs = processor(text=[prompt], return_tensors="pt", **kwargs)
            with torch.inference_mode():
                hidden = model(**inputs, output_hidden_states=True).hidden_states
            rows.append(torch.stack([h[0, -1] for h in hidden]).numpy())
        np.save(Path(out) / f"{condition}.npy", np.stack(rows))
    (Path(out) / "samples.json").write_text(json.dumps([str(p) for _, p in samples]))


def image_tokens(model_dir: Path, image: str) -> int:
    from PIL import Image
    from transformers import AutoProcessor

    processor = AutoProcessor.from_pretrained(model_dir)
    grid = processor.image_processor(images=[Image.open(image).convert("RGB")])["image_grid_thw"]
    return int(grid[0].prod()) // processor.image_processor.merge_size**2


def run_child(command: list[str]) -> tuple[float, float]:
    """Run ``command``; return (wall seconds, peak RSS in GiB) of that child alone."""
    start = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(process.pid, 0)
    wall = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{command[:4]} failed")
    return wall, usage.ru_maxrss / 2**20  # ru_maxrss is in KiB on Linux


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--per-category", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--work", help="folder for the outputs (default: a temporary one)")
    parser.add_argument("--naive-child", nargs=2, metavar=("MODEL", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.naive_child:
        naive(*args.naive_child, args.per_category, args.threads)
        return

    import numpy as np
    from record import record

    from probing.store import open_store

    model = bench_model()
    work = Path(args.work or tempfile.mkdtemp(prefix="bench-extract-"))
    config = json.loads((model / "config.json").read_text())["text_config"]
    print(
        f"bench model {model}: {config['num_hidden_layers']} layers, hidden "
        f"{config['hidden_size']}; 340 instructions x {args.per_category} images per category, "
        f"conditions {', '.join(CONDITIONS)}; {args.threads} CPU thread(s)",
        flush=True,
    )
    common = ["--per-category", str(args.per_category), "--threads", str(args.threads)]
    probe = [sys.executable, "-m", "probing.cli", "extract", "--model", str(model)]
    extract_out = work / "extract"
    probe += ["--out", str(extract_out), "--no-resume", "--batch-size", "8", *common]
    wall_extract, rss_extract = run_child(probe)
    print(f"extract: {wall_extract:8.1f} s wall, peak RSS {rss_extract:.2f} GiB", flush=True)
    naive_out = work / "naive"
    command = [sys.executable, __file__, "--naive-child", str(model), str(naive_out), *common]
    wall_naive, rss_naive = run_child(command)
    print(f"naive:   {wall_naive:8.1f} s wall, peak RSS {rss_naive:.2f} GiB", flush=True)

    store = open_store(extract_out)
    order = json.loads((naive_out / "samples.json").read_text())
    assert store.index["image_path"].tolist() == order, "sample order differs"
    worst = 0.0
    for condition in CONDITIONS:
        ours, reference = store.states(condition), np.load(naive_out / f"{condition}.npy")
        scale = np.abs(reference).max(-1)
        worst = max(worst, float((np.abs(ours - reference).max(-1) / scale).max()))
    tokens = image_tokens(model, order[0])
    speedup = wall_naive / wall_extract
    print(f"samples per condition: {len(store.index)}; image tokens per image: {tokens}; "
          f"store: {extract_out}")
    print(f"speedup {speedup:.1f}x, max relative difference {worst:.2e}")
    body = "\n".join([
        f"Random Qwen3-VL ({config['num_hidden_layers']} layers, hidden {config['hidden_size']}, "
        f"{tokens} image tokens per image); 340 instructions x {args.per_category} image(s) per "
        f"category = {len(store.index)} samples per condition, conditions "
        f"{', '.join(CONDITIONS)}; {args.threads} CPU thread(s) on both sides, each in its own "
        "process (imports and model loading included).",
        "",
        "| run | wall time | peak RSS |",
        "|---|---:|---:|",
        f"| `probe extract` | {wall_extract:.1f} s | {rss_extract:.2f} GiB |",
        f"| naive per-sample forward | {wall_naive:.1f} s | {rss_naive:.2f} GiB |",
        "",
        f"Speedup **{speedup:.1f}x**; max relative difference of the states "
        f"(max |extract - naive| / max |naive| per sample and layer) {worst:.2e}.",
    ])
    record("extract", "Extraction vs the naive per-sample forward", body)


if __name__ == "__main__":
    main()
