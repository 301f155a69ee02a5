"""Train the decoder (Sec. 4-5, Tab. 1): the loop, its schedule, resume and DDP.

The run folder (``config.out``) is owned by ``segment train`` (its ``run.json`` kind) and
locked for the life of the run. After every epoch, the weights, the best weights so far, the
optimizer and RNG state and the metrics rows are committed together (see
:mod:`segmentation.epochs` for the layout and the protocol), so a run killed at any point, or
stopped by a full disk, resumes from its last finished epoch with ``resume=True`` and ends
with the same weights, bit for bit on CPU, as a run never interrupted.

Under ``torchrun --nproc_per_node N`` the loop runs DistributedDataParallel (NCCL on GPU, gloo on
CPU). ``batch_size`` is the global batch (Tab. 1's 8), split over the processes, and every global
batch holds the same frames whatever N; only rank 0 locks the folder and writes.

Example (a seed fully determines a run on CPU: training ``seg_run``'s config again gives its
weights):

    >>> from segmentation.checkpoint import read_run_config
    >>> config = dataclasses.replace(read_run_config(seg_run)[0], out=str(seg_out / "again"))
    >>> run_dir = train(config, progress=False)
    trained parameters: 11,406 (0.01M); frozen: 124,480; train 11 / val 4 frames; ...
    >>> sorted(p.name for p in run_dir.iterdir())
    ['.affprobe.lock', 'best.safetensors', 'current.json', 'curves.png', 'epochs',
     'last.safetensors', 'metrics.csv', 'run.json']
    >>> from safetensors.torch import load_file
    >>> a, b = load_file(run_dir / "last.safetensors"), load_file(seg_run / "last.safetensors")
    >>> all(torch.equal(a[k], b[k]) for k in a)
    True
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import math
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import nn

from affprobe.device import resolve_device
from affprobe.distributed import DistContext, init_distributed
from affprobe.errors import AffprobeError, one_line
from affprobe.io import run_info, write_json
from affprobe.runfolder import RUN_FILE
from segmentation.checkpoint import (
    load_training_state,
    load_weights,
    read_run_config,
    state_bytes,
    unwrap,
    weights_bytes,
)
from segmentation.config import TrainConfig
from segmentation.data import UMDSegmentationDataset
from segmentation.epochs import (
    LAST,
    METRICS,
    STATE,
    Committed,
    commit_epoch,
    current,
    publish,
    tidy,
    verify,
)
from segmentation.losses import AffordanceLoss, class_weights
from segmentation.metrics import EpochMeter, read_rows, rows_text
from segmentation.model import build_model, trained_parameter_count
from segmentation.outputs import TRAIN, open_output

#: Fields that may differ when resuming (they do not change what is trained; ``out`` moves
#: with the folder).
RESUMABLE_CHANGES = ("out", "epochs", "num_workers", "device", "resume", "allow_download",
                     "normals_cache", "curves")


def global_batches(n: int, batch_size: int, seed: int, epoch: int, world: int) -> list[list[int]]:
    """Seeded shuffled global batches of an epoch; a last batch smaller than ``world`` is dropped
    (so that every process gets at least one sample of every batch)."""
    order = np.random.default_rng([seed, epoch]).permutation(n).tolist()
    batches = [order[i : i + batch_size] for i in range(0, n, batch_size)]
    return [b for b in batches if len(b) >= world]


def lr_factor(step: int, warmup_steps: int, total_steps: int) -> float:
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

    loader = DataLoader(
        dataset,
        batch_sampler=batches,
        num_workers=config.num_workers,
        pin_memory=device.type == "cuda",
    )
    try:
        yield from loader
    except Exception as err:
        raise _from_worker(err) from None


def _from_worker(err: Exception) -> Exception:
    """A data-loading worker's expected failure (a corrupt image...) with its own one-line
    message instead of the worker's traceback; anything else unchanged."""
    text = str(err)
    if not (text.startswith("Caught ") and "Original Traceback" in text):
        return err
    message = text.rstrip().splitlines()[-1].partition(": ")[2]
    try:
        plain = type(err)(message)
    except Exception:
        return err
    return plain if one_line(plain) is not None else err


def changed_settings(stored: TrainConfig, config: TrainConfig) -> str:
    """The settings that differ and change what is trained (not ``RESUMABLE_CHANGES``), as
    ``"lr 0.001 -> 0.0001, ..."``; empty when a run of ``stored`` can continue as ``config``."""
    return ", ".join(
        f"{f.name} {getattr(stored, f.name)!r} -> {getattr(config, f.name)!r}"
        for f in dataclasses.fields(TrainConfig)
        if f.name not in RESUMABLE_CHANGES and getattr(stored, f.name) != getattr(config, f.name)
    )


def _check_resume(config: TrainConfig, run_dir: Path) -> dict:
    stored, info = read_run_config(run_dir)
    differ = changed_settings(stored, config)
    if differ:
        raise ValueError(f"cannot resume {run_dir}: settings differ from the stored run: {differ}")
    return info


def _open_run(config: TrainConfig, run_dir: Path) -> tuple[Committed | None, dict]:
    """Check what the (locked) run folder holds against ``config.resume``; clear what a killed
    run left and refresh the run's own files. Returns the committed epoch and the stored
    ``run.json``."""
    committed = tidy(run_dir)
    weights = committed is not None or (run_dir / LAST).exists()
    if weights and not config.resume:
        done = f"its epoch {committed.epoch} is saved" if committed else "trained weights"
        raise FileExistsError(f"{run_dir} already holds a run ({done}); pass --resume to "
                              "continue it or choose another --out")
    previous = {}
    if config.resume and (run_dir / RUN_FILE).exists():
        previous = _check_resume(config, run_dir)
    if config.resume and committed is None:
        if weights:
            raise ValueError(f"{run_dir} holds weights but no record of a finished epoch "
                             "(current.json): it cannot be resumed; train into another --out")
        print(f"{run_dir} holds no finished epoch: starting from the first", flush=True)
    if committed is not None:
        verify(run_dir, committed)
        publish(run_dir, committed, config.curves)
    return committed, previous


def _save_failed(err: OSError, run_dir: Path, epoch: int) -> AffprobeError:
    """The one line for a failed save: the file, why, what the folder still holds, what to do."""
    committed = current(run_dir)
    head = f"{err.filename}: {err.strerror}" if err.filename else str(err)
    if committed is not None and committed.epoch >= epoch:
        held = f"epoch {epoch} is saved"
    else:
        held = f"epoch {epoch} was not saved; {run_dir} holds " + (
            f"epoch {committed.epoch}" if committed else "no finished epoch")
    if err.errno in (errno.ENOSPC, errno.EDQUOT):
        fix = "free some space"
    elif err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        fix = "make the run folder writable"
    else:
        fix = "fix that"
    return AffprobeError(f"{head}; {held}: {fix}, then continue with `segment train --resume "
                         f"--out {run_dir}`")


def _on_main(ctx: DistContext, action, what: str):
    """Run ``action`` on rank 0 only; if it fails, every rank stops (rank 0 with its error)."""
    failure, result = None, None
    if ctx.is_main:
        try:
            result = action()
        except Exception as err:
            failure = err
    if not ctx.all_ok(failure is None):
        raise failure or AffprobeError(f"rank 0 could not {what}; see its error")
    return result


def train(config: TrainConfig, progress: bool = True, stop_after: int | None = None) -> Path:
    """Train (or, with ``config.resume``, continue) a run; return the run folder.

    The config is validated first, then the run folder is opened (ownership, lock,
    writability) before any model loads. ``stop_after`` ends this call after that epoch
    (1-based) without changing the schedule, for time-sliced jobs that continue later with
    ``resume=True``.
    """
    config.validate()
    run_dir = Path(config.out).expanduser()
    if config.resume and not run_dir.is_dir():
        raise FileNotFoundError(f"nothing to resume: {run_dir} does not exist")
    use_cuda = resolve_device(config.device).type == "cuda"
    ctx = init_distributed(use_cuda)
    try:
        with contextlib.ExitStack() as folder:

            def open_run() -> tuple[Committed | None, dict]:
                folder.enter_context(open_output(run_dir, TRAIN))
                return _open_run(config, run_dir)

            opened = _on_main(ctx, open_run, f"open {run_dir}")
            committed, previous = opened if ctx.is_main else (current(run_dir), {})
            return _train(config, run_dir, ctx, progress and ctx.is_main, stop_after,
                          committed, previous)
    finally:
        ctx.close()


def _train(config: TrainConfig, run_dir: Path, ctx: DistContext, progress: bool,
           stop_after: int | None, committed: Committed | None, previous: dict) -> Path:
    from tqdm.auto import tqdm

    if config.batch_size % ctx.world_size:
        raise ValueError(
            f"batch_size {config.batch_size} (global) is not divisible by the {ctx.world_size} "
            "processes"
        )
    device = resolve_device(config.device, ctx.local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)

    torch.manual_seed(config.seed)
    model = build_model(config)
    backbone = getattr(model, "backbone", None)
    if backbone is not None and hasattr(backbone, "check_size"):
        backbone.check_size(config.size, config.size)
    train_set = UMDSegmentationDataset(config.data, "train", config)
    val_set = UMDSegmentationDataset(config.data, "val", config)
    if ctx.is_main:
        positive, total = train_set.pixel_counts(progress=progress)
    ctx.barrier()
    positive, total = train_set.pixel_counts()
    weights = class_weights(positive, total, config.weight_cap)

    n_trained = trained_parameter_count(model)
    n_frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    if ctx.is_main:
        print(
            f"trained parameters: {n_trained:,} ({n_trained / 1e6:.2f}M); frozen: "
            f"{n_frozen:,}; train {len(train_set)} / val {len(val_set)} frames; "
            f"world size {ctx.world_size}; device {device}",
            flush=True,
        )
    model = model.to(device)
    if ctx.is_distributed and device.type == "cuda":
        model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
    if ctx.is_distributed:
        model = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    lambda_n, lambda_s = (0.0, 0.0) if config.no_normals else (config.lambda_n, config.lambda_s)
    loss_fn = AffordanceLoss(weights, lambda_n, lambda_s, config.gamma).to(device)

    start_epoch, best, rows = 0, {"val_loss": math.inf, "epoch": 0}, []
    if committed is not None:
        load_weights(model, committed.folder / LAST, config.arch)
        start_epoch, best = load_training_state(committed.folder / STATE, optimizer)
        rows = read_rows(committed.folder / METRICS) if ctx.is_main else []

    steps_per_epoch = len(global_batches(len(train_set), config.batch_size, 0, 0, ctx.world_size))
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
        "world_size": ctx.world_size,
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
    }
    stored_threads = previous.get("torch_threads", info["torch_threads"])
    if ctx.is_main and device.type == "cpu" and stored_threads != info["torch_threads"]:
        print(f"note: {run_dir} was trained on {stored_threads} torch threads and continues on "
              f"{info['torch_threads']}: the result matches an uninterrupted run to rounding, "
              "not bit for bit", flush=True)
    _on_main(ctx, partial(_record, run_dir, config, previous, info),
             f"write {run_dir / RUN_FILE}")

    last_epoch = config.epochs if stop_after is None else min(stop_after, config.epochs)
    for epoch in range(start_epoch, last_epoch):
        started = time.time()
        model.train()
        train_set.set_epoch(epoch)
        batches = [
            np.array_split(b, ctx.world_size)[ctx.rank].tolist()
            for b in global_batches(
                len(train_set), config.batch_size, config.seed, epoch, ctx.world_size
            )
        ]
        meter = EpochMeter(device)
        bar = tqdm(
            _loader(train_set, batches, config, device),
            total=len(batches),
            desc=f"epoch {epoch + 1}/{config.epochs}",
            disable=not progress,
            leave=False,
        )
        for i, batch in enumerate(bar):
            step = epoch * steps_per_epoch + i
            lr = config.lr * lr_factor(step, warmup_steps, total_steps)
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
        meter.reduce(ctx)
        row = {"epoch": epoch + 1, "lr": lr, **meter.row("train", False)}
        row.update(_validate(model, val_set, config, device, ctx, loss_fn, autocast))
        row["seconds"] = round(time.time() - started, 2)
        improved = row["val_loss"] < best["val_loss"]
        if improved:
            best = {"val_loss": row["val_loss"], "epoch": epoch + 1}
        if ctx.is_main:
            rows.append(row)
        _on_main(ctx, partial(_save_epoch, model, optimizer, run_dir, config, rows, epoch + 1,
                              best, improved), f"save epoch {epoch + 1}")
        if progress:
            tqdm.write(
                f"epoch {epoch + 1}: train {row['train_loss']:.4f}  val {row['val_loss']:.4f}"
                f"  mIoU {row['val_miou']:.3f}  normal {row['val_normal_deg']:.1f} deg"
            )
    info.update(
        best_epoch=best["epoch"],
        best_val_loss=best["val_loss"],
        epochs_done=max(last_epoch, start_epoch),
        max_param_divergence=_max_divergence(model, ctx),
    )
    _on_main(ctx, partial(_record, run_dir, config, previous, info, final=True),
             f"write {run_dir / RUN_FILE}")
    return run_dir


def _validate(model, dataset, config, device, ctx: DistContext, loss_fn,
              autocast) -> dict[str, float]:
    model.eval()
    mine = list(range(ctx.rank, len(dataset), ctx.world_size))
    per_rank = max(config.batch_size // ctx.world_size, 1)
    batches = [mine[i : i + per_rank] for i in range(0, len(mine), per_rank)]
    meter = EpochMeter(device)
    with torch.no_grad():
        for batch in _loader(dataset, batches, config, device):
            batch = _to(batch, device)
            with torch.autocast(**autocast):
                outputs = unwrap(model)(batch["image"])
            meter.add_loss(loss_fn(outputs, batch), len(batch["image"]))
            meter.add_predictions(outputs, batch)
    meter.reduce(ctx)
    return meter.row("val", True)


def _save_epoch(model, optimizer, run_dir: Path, config: TrainConfig, rows: list[dict],
                epoch: int, best: dict, improved: bool) -> None:
    """Commit the epoch (rank 0), remove the older one, refresh the run folder's files."""
    try:
        committed = commit_epoch(run_dir, epoch, weights=weights_bytes(model, config.arch),
                                 state=state_bytes(optimizer, epoch, best),
                                 metrics=rows_text(rows), improved=improved)
        tidy(run_dir)
        publish(run_dir, committed, config.curves)
    except OSError as err:
        raise _save_failed(err, run_dir, epoch) from err


def _record(run_dir: Path, config: TrainConfig, previous: dict, info: dict,
            final: bool = False) -> None:
    """Write ``run.json`` (rank 0): at the start of a call, and with the results at its end."""
    try:
        write_json(run_dir / RUN_FILE, {**previous, **run_info(config, kind=TRAIN, **info)})
    except OSError as err:
        if not final:
            raise
        committed = current(run_dir)
        raise _save_failed(err, run_dir, committed.epoch if committed else 0) from err


def _max_divergence(model: nn.Module, ctx: DistContext) -> float:
    """Largest difference of any trained parameter from rank 0's (0 when DDP keeps them in sync)."""
    if not ctx.is_distributed:
        return 0.0
    import torch.distributed as dist

    worst = torch.zeros(1, dtype=torch.float64, device=next(model.parameters()).device)
    for p in model.parameters():
        if p.requires_grad:
            reference = p.detach().clone()
            dist.broadcast(reference, src=0)
            worst = torch.maximum(worst, (p.detach() - reference).abs().max().double())
    return float(ctx.all_reduce(worst, "max"))
