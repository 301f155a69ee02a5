"""Benchmark the segmentation model: parameters, train / inference images/s, step memory.

Not a test. Each configuration runs in a fresh subprocess so that its peak memory is its own.
Random weights, nothing downloaded::

    .venv/bin/python tests/benchmarks/bench_segmentation.py               # tiny + ViT-B, 448, CPU
    .venv/bin/python tests/benchmarks/bench_segmentation.py --backbones tiny --size 224
    .venv/bin/python tests/benchmarks/bench_segmentation.py --device cuda     # bf16 autocast

Prints a Markdown table and records it in ``docs/benchmarks.md`` (section ``segmentation``);
``--json FILE`` also writes the figures. "Peak step memory" on CPU is the growth of the
process's peak RSS over the first training step (activations, gradients, AdamW state); on CUDA
it is ``torch.cuda.max_memory_allocated``. "Backbone share" is the frozen backbone's forward
time over a whole training step.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def _rss_mib() -> float:
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def measure(backbone: str, size: int, steps: int, device: str, threads: int) -> dict:
    import torch

    from segmentation.backbone import random_backbone
    from segmentation.config import ModelConfig
    from segmentation.model import AffordanceDecoderModel, trained_parameter_count

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = AffordanceDecoderModel(random_backbone(backbone), ModelConfig()).to(device)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    images = torch.rand(1, 3, size, size, device=device)
    target = (torch.rand(1, 7, size, size, device=device) > 0.99).float()
    autocast = dict(device_type="cuda", dtype=torch.bfloat16, enabled=device.startswith("cuda"))

    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    def train_step() -> None:
        with torch.autocast(**autocast):
            out = model(images)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(out["logits"], target)
        loss = loss + (1 - out["normals"][:, 2].abs()).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    model.train()
    rss_before = _rss_mib()
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    train_step()  # warm-up (allocates optimizer state)
    sync()
    peak = (
        torch.cuda.max_memory_allocated() / 2**20
        if device.startswith("cuda")
        else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss_before
    )
    start = time.perf_counter()
    for _ in range(steps):
        train_step()
    sync()
    train_s = (time.perf_counter() - start) / steps

    x = (images - model.mean) / model.std
    with torch.autocast(**autocast):
        model.backbone(x)
        sync()
        start = time.perf_counter()
        for _ in range(steps):
            model.backbone(x)
        sync()
    backbone_s = (time.perf_counter() - start) / steps

    model.eval()
    with torch.no_grad(), torch.autocast(**autocast):
        model(images)
        sync()
        start = time.perf_counter()
        for _ in range(steps):
            model(images)
        sync()
    infer_s = (time.perf_counter() - start) / steps
    return {
        "backbone": backbone,
        "size": size,
        "device": device,
        "threads": torch.get_num_threads(),
        "trained_parameters": trained_parameter_count(model),
        "backbone_parameters": sum(p.numel() for p in model.backbone.parameters()),
        "train_images_per_s": 1.0 / train_s,
        "inference_images_per_s": 1.0 / infer_s,
        "train_step_s": train_s,
        "backbone_share_of_step": backbone_s / train_s,
        "peak_step_memory_mib": peak,
        "memory_kind": "CUDA max allocated" if device.startswith("cuda") else "RSS growth",
    }


def table(results: list[dict], steps: int) -> str:
    """The Markdown of the recorded section: one row per backbone."""
    lines = [
        f"Random weights, batch 1, {steps} timed steps after a warm-up step; AdamW on the "
        "trained parameters.",
        "",
        "| backbone | input | device (threads) | trained params | train img/s | infer img/s "
        "| backbone share of step | peak step memory |",
        "|---|---|---|---:|---:|---:|---:|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['backbone']} | {r['size']} | {r['device']} ({r['threads']}) | "
            f"{r['trained_parameters']:,} | {r['train_images_per_s']:.3f} | "
            f"{r['inference_images_per_s']:.3f} | {r['backbone_share_of_step']:.0%} | "
            f"{r['peak_step_memory_mib']:.0f} MiB ({r['memory_kind']}) |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backbones", default="tiny,dinov2-base")
    parser.add_argument("--size", type=int, default=448)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one config, print JSON
    args = parser.parse_args(argv)
    if args.one:
        print(json.dumps(measure(args.one, args.size, args.steps, args.device, args.threads)))
        return 0
    from record import record

    results = []
    for backbone in args.backbones.split(","):
        out = subprocess.run(
            [
                sys.executable,
                __file__,
                "--one",
                backbone,
                "--size",
                str(args.size),
                "--steps",
                str(args.steps),
                "--device",
                args.device,
                "--threads",
                str(args.threads),
            ],
            check=True,
            capture_output=True,
            text=True,
        )
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    body = table(results, args.steps)
    print(body)
    record("segmentation", "Segmentation model: speed and memory of a training step", body)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
