"""Train the decoder (Sec. 4-5, Tab. 1): config, loop, DDP, resume, checkpoints, ``load_run``.

Run folder layout::

    run.json             config (TrainConfig), versions, parameter counts, world size, best epoch
    metrics.csv          one row per epoch: train/val losses, val mIoU@0.5, val normal error
    curves.png           Fig. 2: val loss, val mean IoU at 0.5, val normal angular error
    best.safetensors     trained weights of the best-validation-loss epoch
    last.safetensors     trained weights after the last finished epoch
    last_state.pt        optimizer state, epoch, best so far (``torch.load(weights_only=True)``)

Weights hold the trained parameters and buffers only (the frozen backbone is rebuilt from
``config.backbone``); their safetensors metadata names the architecture.

Under ``torchrun --nproc_per_node N`` the loop runs DistributedDataParallel (NCCL on GPU, gloo on
CPU). ``batch_size`` is the global batch (Tab. 1's 8), split over the processes, and every global
batch holds the same frames whatever N; only rank 0 writes.

Example:
    >>> run_dir = train(TrainConfig(data="/data/umd", out="runs/seed42"))  # doctest: +SKIP
    >>> model, config = load_run(run_dir)  # doctest: +SKIP
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import time
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from affprobe.io import atomic_path, run_info, write_json, write_text
from affprobe.taxonomy import NUM_AFFORDANCES
from segmentation.augment import AugmentConfig
from segmentation.data import DataConfig, UMDSegmentationDataset
from segmentation.losses import DEFAULT_WEIGHT_CAP, AffordanceLoss, class_weights
from segmentation.model import ModelConfig, build_model, trained_parameter_count
from segmentation.targets import annotated_region

WEIGHTS_FORMAT = "affprobe-segmentation-1"
METRIC_COLUMNS = (
    "epoch",
    "lr",
    "train_loss",
    "train_wbce",
    "train_dice",
    "train_normal",
    "train_smooth",
    "val_loss",
    "val_wbce",
    "val_dice",
    "val_normal",
    "val_smooth",
    "val_miou",
    "val_normal_deg",
    "train_samples",
    "val_samples",
    "seconds",
)
#: Fields that may differ when resuming (they do not change what is trained).
RESUMABLE_CHANGES = ("epochs", "num_workers", "device", "resume", "allow_download", "normals_cache")


@dataclass
class TrainConfig(DataConfig, ModelConfig):
    """Every setting of a training run; the defaults are Tab. 1's."""

    data: str = ""
    out: str = ""
    epochs: int = 25
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup_epochs: float = 2.0
    lambda_n: float = 5.0
    lambda_s: float = 0.5
    gamma: float = 10.0
    weight_cap: float = DEFAULT_WEIGHT_CAP
    num_workers: int = 2
    device: str = "auto"
    amp: bool = True
    resume: bool = False


def config_from_dict(data: dict[str, typing.Any]) -> TrainConfig:
    """Rebuild a TrainConfig from its JSON form (lists back to tuples; unknown keys ignored)."""
    hints = typing.get_type_hints(TrainConfig)
    values: dict[str, typing.Any] = {}
    for f in dataclasses.fields(TrainConfig):
        if f.name not in data:
            continue
        value = data[f.name]
        if f.name == "augmentation" and isinstance(value, dict):
            value = AugmentConfig(**value)
        elif isinstance(value, list) and "tuple" in str(hints[f.name]):
            value = tuple(value)
        values[f.name] = value
    return TrainConfig(**values)


# Checkpoint IO ---------------------------------------------------------------------------------


def _unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def trained_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """State dict without the frozen parts (``model.frozen_prefixes``)."""
    model = _unwrap(model)
    frozen = tuple(getattr(model, "frozen_prefixes", ()))
    return {
        key: value.detach().cpu().contiguous()
        for key, value in model.state_dict().items()
        if not key.startswith(frozen)
    }


def save_weights(model: nn.Module, path: str | os.PathLike[str], arch: str) -> Path:
    """Write the trained weights as safetensors with ``arch`` in the metadata (atomically)."""
    from safetensors.torch import save_file

    with atomic_path(path) as tmp:
        save_file(
            trained_state_dict(model), str(tmp), metadata={"format": WEIGHTS_FORMAT, "arch": arch}
        )
    return Path(path)


def load_weights(model: nn.Module, path: str | os.PathLike[str], arch: str) -> None:
    """Load trained weights saved by :func:`save_weights`, checking the architecture and keys."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing weights file {path}")
    with safe_open(str(path), framework="pt") as fh:
        meta = fh.metadata() or {}
    if meta.get("format") != WEIGHTS_FORMAT:
        raise ValueError(f"{path} is not an affprobe segmentation checkpoint (metadata {meta})")
    if meta.get("arch") != arch:
        raise ValueError(
            f"{path} holds a {meta.get('arch')!r} model but a {arch!r} model was asked for; "
            "load it with the architecture it was trained with"
        )
    target = _unwrap(model)
    state = load_file(str(path))
    expected = trained_state_dict(target)
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mismatched = sorted(
        k for k in set(state) & set(expected) if state[k].shape != expected[k].shape
    )
    if missing or unexpected or mismatched:
        raise ValueError(
            f"{path} does not fit this {arch} model: missing {missing[:5]}, unexpected "
            f"{unexpected[:5]}, wrong shape {mismatched[:5]} (were the widths or --no-normals "
            "different?)"
        )
    target.load_state_dict(state, strict=False)


def load_run(
    run_dir: str | os.PathLike[str], device: str | torch.device = "cpu", which: str = "best"
) -> tuple[nn.Module, TrainConfig]:
    """The model of a run folder (``best`` or ``last`` weights) in eval mode, and its config."""
    run_dir = Path(run_dir)
    info_path = run_dir / "run.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a training run: missing {info_path}")
    if which not in ("best", "last"):
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    config = config_from_dict(json.loads(info_path.read_text(encoding="utf-8"))["config"])
    model = build_model(config)
    load_weights(model, run_dir / f"{which}.safetensors", config.arch)
    return model.to(device).eval(), config


# Distributed helpers ---------------------------------------------------------------------------


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_kind: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return _Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _all_reduce(values: torch.Tensor, dist_info: _Dist, op: str = "sum") -> torch.Tensor:
    if not dist_info.active:
        return values
    import torch.distributed as dist

    reduce_op = dist.ReduceOp.SUM if op == "sum" else dist.ReduceOp.MAX
    dist.all_reduce(values, op=reduce_op)
    return values


def _barrier(dist_info: _Dist) -> None:
    if dist_info.active:
        import torch.distributed as dist

        dist.barrier()


def global_batches(n: int, batch_size: int, seed: int, epoch: int, world: int) -> list[list[int]]:
    """Seeded shuffled global batches of an epoch; a last batch smaller than ``world`` is dropped
    (so that every process gets at least one sample of every batch)."""
    order = np.random.default_rng([seed, epoch]).permutation(n).tolist()
    batches = [order[i : i + batch_size] for i in range(0, n, batch_size)]
    return [b for b in batches if len(b) >= world]


def _device(config: TrainConfig, dist_info: _Dist) -> torch.device:
    if config.device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", dist_info.local_rank)
        return torch.device("cpu")
    device = torch.device(config.device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", dist_info.local_rank)
    return device


# Metrics ---------------------------------------------------------------------------------------


class _Meter:
    """Sums for one pass: loss parts (sample-weighted), IoU counts and normal errors."""

    def __init__(self, device: torch.device) -> None:
        self.loss = torch.zeros(5, dtype=torch.float64, device=device)
        self.inter = torch.zeros(NUM_AFFORDANCES, dtype=torch.float64, device=device)
        self.union = torch.zeros(NUM_AFFORDANCES, dtype=torch.float64, device=device)
        self.angle = torch.zeros(2, dtype=torch.float64, device=device)
        self.samples = torch.zeros(1, dtype=torch.float64, device=device)

    def add_loss(self, parts: dict[str, torch.Tensor], count: int) -> None:
        keys = ("total", "wbce", "dice", "normal", "smooth")
        self.loss += torch.stack([parts[k].detach().double() for k in keys]) * count
        self.samples += count

    def add_predictions(self, outputs: dict[str, torch.Tensor | None], batch: dict) -> None:
        pred = outputs["logits"].detach() > 0
        target = batch["target"] > 0.5
        self.inter += (pred & target).sum(dim=(0, 2, 3)).double()
        self.union += (pred | target).sum(dim=(0, 2, 3)).double()
        normals = outputs.get("normals")
        if normals is not None:
            gt = batch["normals"]
            region = annotated_region(batch["target"]) & (gt.norm(dim=1) > 0.5)
            cos = (normals.detach().float() * gt).sum(dim=1).clamp(-1.0, 1.0)
            self.angle += torch.stack(
                [torch.rad2deg(torch.arccos(cos))[region].double().sum(), region.sum().double()]
            )

    def reduce(self, dist_info: _Dist) -> None:
        for name in ("loss", "inter", "union", "angle", "samples"):
            setattr(self, name, _all_reduce(getattr(self, name), dist_info))

    def row(self, prefix: str, with_predictions: bool) -> dict[str, float]:
        n = max(float(self.samples), 1.0)
        keys = ("loss", "wbce", "dice", "normal", "smooth")
        row = {f"{prefix}_{k}": float(v) / n for k, v in zip(keys, self.loss, strict=True)}
        row[f"{prefix}_samples"] = int(self.samples)
        if with_predictions:
            present = self.union > 0
            iou = self.inter[present] / self.union[present]
            row["val_miou"] = float(iou.mean()) if present.any() else float("nan")
            row["val_normal_deg"] = (
                float(self.angle[0] / self.angle[1]) if self.angle[1] > 0 else float("nan")
            )
        return row


# The loop --------------------------------------------------------------------------------------


def _lr_factor(step: int, warmup_steps: int, total_steps: int) -> float:
    """Linear warm-up to 1 over ``warmup_steps``, then cosine decay to 0 at ``total_steps``."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(total_steps - warmup_steps, 1)
    return 0.5 * (1.0 + math.cos(math.pi * min(step - warmup_steps, span) / span))


def _to(batch: dict, device: torch.device) -> dict:
    return {
        k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()
    }


def _loader(dataset, batches: list[list[int]], config: TrainConfig, device: torch.device):
    from torch.utils.data import DataLoader

    return DataLoader(
        dataset,
        batch_sampler=batches,
        num_workers=config.num_workers,
        pin_memory=device.type == "cuda",
    )


def _check_resume(config: TrainConfig, run_dir: Path) -> dict:
    info = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
    stored = config_from_dict(info["config"])
    differ = [
        f.name
        for f in dataclasses.fields(TrainConfig)
        if f.name not in RESUMABLE_CHANGES and getattr(stored, f.name) != getattr(config, f.name)
    ]
    if differ:
        raise ValueError(
            f"cannot resume {run_dir}: settings differ from the stored run: "
            + ", ".join(f"{k} {getattr(stored, k)!r} -> {getattr(config, k)!r}" for k in differ)
        )
    return info


def _read_metrics(path: Path, upto_epoch: int) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="", encoding="utf-8") as fh:
        return [row for row in csv.DictReader(fh) if int(row["epoch"]) <= upto_epoch]


def _write_metrics(path: Path, rows: list[dict]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=METRIC_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text(path, buffer.getvalue())


def train(config: TrainConfig, progress: bool = True, stop_after: int | None = None) -> Path:
    """Train (or, with ``config.resume``, continue) a run; return the run folder.

    ``stop_after`` ends this call after that epoch (1-based) without changing the schedule, for
    time-sliced jobs that continue later with ``resume=True``.
    """
    from tqdm.auto import tqdm

    if not config.data or not config.out:
        raise ValueError(
            "config.data (a UMD-layout folder) and config.out (the run folder) are required"
        )
    if config.epochs < 1 or config.batch_size < 1:
        raise ValueError(
            f"epochs and batch_size must be >= 1, got {config.epochs}, {config.batch_size}"
        )
    run_dir = Path(config.out)
    probe_device = (
        "cuda"
        if config.device.startswith("cuda")
        or (config.device == "auto" and torch.cuda.is_available())
        else "cpu"
    )
    dist_info = _init_distributed(probe_device)
    try:
        return _train(config, run_dir, dist_info, progress and dist_info.main, stop_after, tqdm)
    finally:
        if dist_info.active:
            import torch.distributed as dist

            dist.destroy_process_group()


def _train(config, run_dir, dist_info, progress, stop_after, tqdm) -> Path:
    if config.batch_size % dist_info.world:
        raise ValueError(
            f"batch_size {config.batch_size} (global) is not divisible by the {dist_info.world} "
            "processes"
        )
    has_run = (run_dir / "last.safetensors").is_file()
    if config.resume and not has_run:
        raise FileNotFoundError(f"nothing to resume: {run_dir / 'last.safetensors'} is missing")
    if has_run and not config.resume:
        raise FileExistsError(
            f"{run_dir} already holds a run; pass --resume to continue it or choose another --out"
        )
    previous = _check_resume(config, run_dir) if config.resume else {}
    device = _device(config, dist_info)
    if device.type == "cuda":
        torch.cuda.set_device(device)

    train_set = UMDSegmentationDataset(config.data, "train", config)
    val_set = UMDSegmentationDataset(config.data, "val", config)
    if dist_info.main:
        positive, total = train_set.pixel_counts(progress=progress)
    _barrier(dist_info)
    positive, total = train_set.pixel_counts()
    weights = class_weights(positive, total, config.weight_cap)

    torch.manual_seed(config.seed)
    model = build_model(config)
    backbone = getattr(model, "backbone", None)
    if backbone is not None and hasattr(backbone, "check_size"):
        backbone.check_size(config.size, config.size)
    n_trained = trained_parameter_count(model)
    n_frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    if dist_info.main:
        print(
            f"trained parameters: {n_trained:,} ({n_trained / 1e6:.2f}M); frozen: "
            f"{n_frozen:,}; train {len(train_set)} / val {len(val_set)} frames; "
            f"world size {dist_info.world}; device {device}",
            flush=True,
        )
    model = model.to(device)
    if dist_info.active and device.type == "cuda":
        model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
    if dist_info.active:
        model = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    lambda_n, lambda_s = (0.0, 0.0) if config.no_normals else (config.lambda_n, config.lambda_s)
    loss_fn = AffordanceLoss(weights, lambda_n, lambda_s, config.gamma).to(device)

    start_epoch, best = 0, {"val_loss": math.inf, "epoch": 0}
    if config.resume:
        load_weights(model, run_dir / "last.safetensors", config.arch)
        state = torch.load(run_dir / "last_state.pt", map_location=device, weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        start_epoch, best = int(state["epoch"]), dict(state["best"])
    rows = _read_metrics(run_dir / "metrics.csv", start_epoch) if dist_info.main else []

    steps_per_epoch = len(global_batches(len(train_set), config.batch_size, 0, 0, dist_info.world))
    if steps_per_epoch == 0:
        raise ValueError(f"the training split has {len(train_set)} frames, too few for one batch")
    total_steps = steps_per_epoch * config.epochs
    warmup_steps = max(1, round(config.warmup_epochs * steps_per_epoch))
    autocast = dict(
        device_type="cuda", dtype=torch.bfloat16, enabled=device.type == "cuda" and config.amp
    )
    info = {
        "trained_parameters": n_trained,
        "frozen_parameters": n_frozen,
        "class_weights": weights.tolist(),
        "pixel_counts": {"positive": positive, "total": total},
        "frames": {"train": len(train_set), "val": len(val_set)},
        "world_size": dist_info.world,
        "device": str(device),
    }
    if dist_info.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / "run.json", {**previous, **run_info(config, **info)})

    last_epoch = config.epochs if stop_after is None else min(stop_after, config.epochs)
    for epoch in range(start_epoch, last_epoch):
        started = time.time()
        model.train()
        train_set.set_epoch(epoch)
        batches = [
            np.array_split(b, dist_info.world)[dist_info.rank].tolist()
            for b in global_batches(
                len(train_set), config.batch_size, config.seed, epoch, dist_info.world
            )
        ]
        meter = _Meter(device)
        bar = tqdm(
            _loader(train_set, batches, config, device),
            total=len(batches),
            desc=f"epoch {epoch + 1}/{config.epochs}",
            disable=not progress,
            leave=False,
        )
        for i, batch in enumerate(bar):
            step = epoch * steps_per_epoch + i
            lr = config.lr * _lr_factor(step, warmup_steps, total_steps)
            for group in optimizer.param_groups:
                group["lr"] = lr
            batch = _to(batch, device)
            with torch.autocast(**autocast):
                outputs = model(batch["image"])
            parts = loss_fn(outputs, batch)
            optimizer.zero_grad(set_to_none=True)
            parts["total"].backward()
            optimizer.step()
            meter.add_loss(parts, len(batch["image"]))
            bar.set_postfix(loss=f"{float(parts['total'].detach()):.3f}")
        meter.reduce(dist_info)
        row = {"epoch": epoch + 1, "lr": lr, **meter.row("train", False)}
        row.update(_validate(model, val_set, config, device, dist_info, loss_fn, autocast))
        row["seconds"] = round(time.time() - started, 2)
        if dist_info.main:
            rows.append(row)
            improved = row["val_loss"] < best["val_loss"]
            if improved:
                best = {"val_loss": row["val_loss"], "epoch": epoch + 1}
            _save_epoch(model, optimizer, run_dir, config, rows, epoch + 1, best, improved)
            if progress:
                tqdm.write(
                    f"epoch {epoch + 1}: train {row['train_loss']:.4f}  val {row['val_loss']:.4f}"
                    f"  mIoU {row['val_miou']:.3f}  normal {row['val_normal_deg']:.1f} deg"
                )
    divergence = _max_divergence(model, dist_info)
    if dist_info.main:
        info.update(
            best_epoch=best["epoch"],
            best_val_loss=best["val_loss"],
            epochs_done=last_epoch,
            max_param_divergence=divergence,
        )
        write_json(run_dir / "run.json", {**previous, **run_info(config, **info)})
    _barrier(dist_info)
    return run_dir


def _validate(model, dataset, config, device, dist_info, loss_fn, autocast) -> dict[str, float]:
    model.eval()
    mine = list(range(dist_info.rank, len(dataset), dist_info.world))
    per_rank = max(config.batch_size // dist_info.world, 1)
    batches = [mine[i : i + per_rank] for i in range(0, len(mine), per_rank)]
    meter = _Meter(device)
    with torch.no_grad():
        for batch in _loader(dataset, batches, config, device):
            batch = _to(batch, device)
            with torch.autocast(**autocast):
                outputs = _unwrap(model)(batch["image"])
            meter.add_loss(loss_fn(outputs, batch), len(batch["image"]))
            meter.add_predictions(outputs, batch)
    meter.reduce(dist_info)
    return meter.row("val", True)


def _save_epoch(model, optimizer, run_dir, config, rows, epoch, best, improved) -> None:
    from segmentation.plots import plot_curves

    save_weights(model, run_dir / "last.safetensors", config.arch)
    if improved:
        save_weights(model, run_dir / "best.safetensors", config.arch)
    with atomic_path(run_dir / "last_state.pt") as tmp:
        torch.save({"optimizer": optimizer.state_dict(), "epoch": epoch, "best": best}, tmp)
    _write_metrics(run_dir / "metrics.csv", rows)
    plot_curves([run_dir / "metrics.csv"], run_dir / "curves.png")


def _max_divergence(model: nn.Module, dist_info: _Dist) -> float:
    """Largest difference of any trained parameter from rank 0's (0 when DDP keeps them in sync)."""
    if not dist_info.active:
        return 0.0
    import torch.distributed as dist

    worst = torch.zeros(1, dtype=torch.float64, device=next(model.parameters()).device)
    for p in model.parameters():
        if p.requires_grad:
            reference = p.detach().clone()
            dist.broadcast(reference, src=0)
            worst = torch.maximum(worst, (p.detach() - reference).abs().max().double())
    return float(_all_reduce(worst, dist_info, op="max"))
