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

A call runs as named steps over one :class:`RunState`: ``_build`` (the device, the seeded
model, the datasets, the class weights, the optimizer), ``_restore`` (the committed epoch),
``_start`` (the schedule, ``run.json``), ``_one_epoch`` for each epoch, ``_finish``.
:func:`segmentation.run_config.resume_config` is the config that continues a run.

Example (a seed fully determines a run on CPU: training ``seg_run``'s config again gives its
weights):

    >>> import dataclasses
    >>> from segmentation.run_config import read_run_config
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
import errno
import math
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from affprobe.device import resolve_device
from affprobe.distributed import DistContext, init_distributed
from affprobe.errors import AffprobeError, one_line
from affprobe.io import run_info, write_json
from affprobe.kinds import SEGMENT_TRAIN
from affprobe.runfolder import RUN_FILE, output_folder
from segmentation.checkpoint import (
    load_training_state,
    load_weights,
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
    leftovers,
    publish,
    remove_leftovers,
    tidy,
    verify,
)
from segmentation.losses import AffordanceLoss, class_weights
from segmentation.metrics import EpochMeter, read_rows, rows_text
from segmentation.model import build_model, trained_parameter_count
from segmentation.run_config import changed_settings, read_run_config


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


def _check_resume(config: TrainConfig, run_dir: Path) -> dict:
    stored, info = read_run_config(run_dir)
    differ = changed_settings(stored, config)
    if differ:
        raise ValueError(f"cannot resume {run_dir}: settings differ from the stored run: {differ}")
    return info


def _open_run(config: TrainConfig, run_dir: Path) -> tuple[Committed | None, dict]:
    """Check what the (locked) run folder holds against ``config.resume``; then, after every
    check, clear what a killed run left and refresh the run's own files. Returns the committed
    epoch and the stored ``run.json``."""
    committed = current(run_dir)
    weights = committed is not None or (run_dir / LAST).exists()
    if weights and not config.resume:
        done = f"its epoch {committed.epoch} is saved" if committed else "trained weights"
        raise FileExistsError(f"{run_dir} already holds a run ({done}); pass --resume to "
                              "continue it or choose another --out")
    _, stale = leftovers(run_dir)  # refuses a linked or foreign epochs/, a lost current.json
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
    remove_leftovers(run_dir, stale)
    if committed is not None:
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


def train(config: TrainConfig, progress: bool = True, stop_after: int | None = None, *,
          label: str | None = None) -> Path:
    """Train (or, with ``config.resume``, continue) a run; return the run folder.

    The config is validated first, then the run folder is opened (ownership, lock,
    writability) before any model loads. ``stop_after`` ends this call after that epoch
    (1-based) without changing the schedule, for time-sliced jobs that continue later with
    ``resume=True``. ``progress`` shows the bars; the lines printed (the model's size, one
    per epoch) are printed either way, each after ``label:`` when it is given (``segment run``
    names its trainings so).
    """
    config.validate()
    if stop_after is not None and (isinstance(stop_after, bool) or stop_after < 1):
        raise ValueError(f"--stop-after: expected an epoch >= 1, got {stop_after}")
    run_dir = Path(config.out).expanduser()
    if config.resume and not run_dir.is_dir():
        raise FileNotFoundError(f"nothing to resume: {run_dir} does not exist")
    use_cuda = resolve_device(config.device).type == "cuda"
    ctx = init_distributed(use_cuda)
    try:
        with contextlib.ExitStack() as folder:

            def open_run() -> tuple[Committed | None, dict]:
                folder.enter_context(output_folder(run_dir, SEGMENT_TRAIN))
                return _open_run(config, run_dir)

            opened = ctx.on_main(open_run, f"open {run_dir}")
            # The other ranks read the epoch rank 0 has just checked (on_main waits for it).
            committed, previous = opened if ctx.is_main else (current(run_dir), {})
            return _train(config, run_dir, ctx, progress and ctx.is_main, stop_after,
                          committed, previous, label)
    finally:
        ctx.close()


@dataclass
class RunState:
    """What the steps of one :func:`train` call share: made by :func:`_build`, then restored
    from the committed epoch, advanced epoch by epoch and finished."""

    config: TrainConfig
    run_dir: Path
    ctx: DistContext
    progress: bool  # bars (rank 0 only)
    device: torch.device
    model: nn.Module  # wrapped in DistributedDataParallel under torchrun
    optimizer: torch.optim.Optimizer
    loss_fn: AffordanceLoss
    train_set: UMDSegmentationDataset
    val_set: UMDSegmentationDataset
    autocast: dict[str, Any]  # torch.autocast's arguments: bf16 on CUDA with --amp
    info: dict[str, Any]  # what run.json records of this call
    previous: dict[str, Any]  # the run.json of the run being resumed ({} otherwise)
    steps_per_epoch: int = 0
    warmup_steps: int = 0
    total_steps: int = 0
    start_epoch: int = 0
    best: dict[str, float] = field(default_factory=lambda: {"val_loss": math.inf, "epoch": 0})
    rows: list[dict] = field(default_factory=list)  # metrics.csv rows so far (rank 0 only)
    label: str | None = None  # what the printed lines start with (``segment run``'s trainings)

    def say(self, line: str) -> None:
        """Print a result line on rank 0 (with or without bars, above them)."""
        if self.ctx.is_main:
            tqdm.write(f"{self.label}: {line}" if self.label else line)


def _train(config: TrainConfig, run_dir: Path, ctx: DistContext, progress: bool,
           stop_after: int | None, committed: Committed | None, previous: dict,
           label: str | None = None) -> Path:
    """Build, restore the committed epoch, record the start, train the epochs, finish."""
    state = _build(config, run_dir, ctx, progress, previous, label)
    _restore(state, committed)
    _start(state)
    last_epoch = config.epochs if stop_after is None else min(stop_after, config.epochs)
    for epoch in range(state.start_epoch, last_epoch):
        _one_epoch(state, epoch)
    _finish(state, epochs_done=max(last_epoch, state.start_epoch))
    return run_dir


def _build(config: TrainConfig, run_dir: Path, ctx: DistContext, progress: bool,
           previous: dict, label: str | None = None) -> RunState:
    """The seeded model on this rank's device, the datasets, the class weights, the optimizer."""
    if config.batch_size % ctx.world_size:
        raise ValueError(
            f"batch_size {config.batch_size} (global) is not divisible by the {ctx.world_size} "
            "processes"
        )
    device = resolve_device(config.device, ctx.local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    torch.manual_seed(config.seed)  # decides the initialisation (a resume restores the RNG)
    model = build_model(config)
    backbone = getattr(model, "backbone", None)
    if backbone is not None and hasattr(backbone, "check_size"):
        backbone.check_size(config.size, config.size)
    train_set = UMDSegmentationDataset(config.data, "train", config)
    val_set = UMDSegmentationDataset(config.data, "val", config)
    weights, counts = _class_weights(train_set, config, ctx, progress)
    info = _describe(model, train_set, val_set, weights, counts, ctx, device, label)
    model = _distribute(model, device, ctx)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    lambda_n, lambda_s = (0.0, 0.0) if config.no_normals else (config.lambda_n, config.lambda_s)
    loss_fn = AffordanceLoss(weights, lambda_n, lambda_s, config.gamma).to(device)
    autocast = dict(
        device_type="cuda", dtype=torch.bfloat16, enabled=device.type == "cuda" and config.amp
    )
    return RunState(config, run_dir, ctx, progress, device, model, optimizer, loss_fn,
                    train_set, val_set, autocast, info, previous, label=label)


def _class_weights(train_set: UMDSegmentationDataset, config: TrainConfig, ctx: DistContext,
                   progress: bool) -> tuple[torch.Tensor, dict[str, Any]]:
    """The class weights w_c (Eq. 12) from the training split's pixel counts, on every rank."""
    if ctx.is_main:  # counts the labels (with a bar) and writes them to the cache
        train_set.pixel_counts(progress=progress)
    ctx.barrier()
    # Every rank now reads the counts from the cache rank 0 wrote, instead of counting again.
    positive, total = train_set.pixel_counts()
    weights = class_weights(positive, total, config.weight_cap)
    return weights, {"positive": positive, "total": total}


def _describe(model: nn.Module, train_set: UMDSegmentationDataset,
              val_set: UMDSegmentationDataset, weights: torch.Tensor, counts: dict[str, Any],
              ctx: DistContext, device: torch.device, label: str | None = None
              ) -> dict[str, Any]:
    """What ``run.json`` records of the model, the data and the processes (printed on rank 0,
    after ``label:`` when given)."""
    n_trained = trained_parameter_count(model)
    n_frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    if ctx.is_main:
        print(
            f"{label + ': ' if label else ''}trained parameters: {n_trained:,} "
            f"({n_trained / 1e6:.2f}M); frozen: "
            f"{n_frozen:,}; train {len(train_set)} / val {len(val_set)} frames; "
            f"world size {ctx.world_size}; device {device}",
            flush=True,
        )
    return {
        "trained_parameters": n_trained,
        "frozen_parameters": n_frozen,
        "class_weights": weights.tolist(),
        "pixel_counts": counts,
        "frames": {"train": len(train_set), "val": len(val_set)},
        "world_size": ctx.world_size,
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
    }


def _distribute(model: nn.Module, device: torch.device, ctx: DistContext) -> nn.Module:
    """The model on ``device``; under torchrun wrapped in DDP (BatchNorm synchronised on GPUs)."""
    model = model.to(device)
    if ctx.is_distributed and device.type == "cuda":
        model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
    if ctx.is_distributed:
        model = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    return model


def _restore(state: RunState, committed: Committed | None) -> None:
    """Continue from the committed epoch: its weights, optimizer, RNG state, best and rows."""
    if committed is None:
        return
    load_weights(state.model, committed.folder / LAST, state.config.arch)
    # Also sets the torch RNG state: the epochs to come draw what an uninterrupted run would.
    state.start_epoch, state.best = load_training_state(committed.folder / STATE,
                                                        state.optimizer)
    # Only rank 0 writes metrics.csv, so only it carries the rows.
    state.rows = read_rows(committed.folder / METRICS) if state.ctx.is_main else []


def _start(state: RunState) -> None:
    """Lay out the learning-rate schedule and record this call in ``run.json`` (rank 0)."""
    config, ctx, run_dir = state.config, state.ctx, state.run_dir
    # Every epoch has as many batches (only their order is seeded): count epoch 0's.
    state.steps_per_epoch = len(global_batches(len(state.train_set), config.batch_size, 0, 0,
                                               ctx.world_size))
    if state.steps_per_epoch == 0:
        raise ValueError(f"the training split has {len(state.train_set)} frames, too few for "
                         "one batch")
    state.total_steps = state.steps_per_epoch * config.epochs
    state.warmup_steps = max(1, round(config.warmup_epochs * state.steps_per_epoch))
    threads = state.info["torch_threads"]
    stored_threads = state.previous.get("torch_threads", threads)
    if ctx.is_main and state.device.type == "cpu" and stored_threads != threads:
        print(f"note: {run_dir} was trained on {stored_threads} torch threads and continues on "
              f"{threads}: the result matches an uninterrupted run to rounding, "
              "not bit for bit", flush=True)
    ctx.on_main(partial(_record, run_dir, config, state.previous, state.info),
                f"write {run_dir / RUN_FILE}")


def _one_epoch(state: RunState, epoch: int) -> None:
    """Train and validate the (0-based) ``epoch``, then commit it (rank 0 writes)."""
    started = time.time()
    row = {"epoch": epoch + 1, **_train_pass(state, epoch)}
    row.update(_validate(state))
    row["seconds"] = round(time.time() - started, 2)
    improved = row["val_loss"] < state.best["val_loss"]
    if improved:
        state.best = {"val_loss": row["val_loss"], "epoch": epoch + 1}
    if state.ctx.is_main:
        state.rows.append(row)
    state.ctx.on_main(partial(_save_epoch, state.model, state.optimizer, state.run_dir,
                              state.config, state.rows, epoch + 1, state.best, improved),
                      f"save epoch {epoch + 1}")
    state.say(f"epoch {epoch + 1}: train {row['train_loss']:.4f}  val {row['val_loss']:.4f}"
              f"  mIoU {row['val_miou']:.3f}  normal {row['val_normal_deg']:.1f} deg")


def _train_pass(state: RunState, epoch: int) -> dict[str, float]:
    """One pass over this rank's share of the epoch's global batches: the last learning rate
    and the training losses (summed over the ranks)."""
    config, ctx = state.config, state.ctx
    state.model.train()
    state.train_set.set_epoch(epoch)  # selects the epoch's augmentation draw
    batches = [
        np.array_split(b, ctx.world_size)[ctx.rank].tolist()
        for b in global_batches(
            len(state.train_set), config.batch_size, config.seed, epoch, ctx.world_size
        )
    ]
    meter = EpochMeter(state.device)
    bar = tqdm(
        _loader(state.train_set, batches, config, state.device),
        total=len(batches),
        desc=f"epoch {epoch + 1}/{config.epochs}",
        disable=not state.progress,
        leave=False,
    )
    for i, batch in enumerate(bar):
        lr, loss = _step(state, epoch * state.steps_per_epoch + i, batch, meter)
        bar.set_postfix(loss=f"{loss:.3f}")
    meter.reduce(ctx)
    return {"lr": lr, **meter.row("train", False)}


def _step(state: RunState, step: int, batch: dict, meter: EpochMeter) -> tuple[float, float]:
    """One optimizer step at the scheduled learning rate; returns the rate and the loss."""
    lr = state.config.lr * lr_factor(step, state.warmup_steps, state.total_steps)
    for group in state.optimizer.param_groups:
        group["lr"] = lr
    batch = _to(batch, state.device)
    with torch.autocast(**state.autocast):
        outputs = state.model(batch["image"])
    parts = state.loss_fn(outputs, batch)
    state.optimizer.zero_grad(set_to_none=True)
    parts["total"].backward()
    state.optimizer.step()
    meter.add_loss(parts, len(batch["image"]))
    return lr, float(parts["total"].detach())


def _validate(state: RunState) -> dict[str, float]:
    """Losses, mIoU and normal error over the validation split, each rank scoring its share."""
    config, ctx, device = state.config, state.ctx, state.device
    state.model.eval()
    mine = list(range(ctx.rank, len(state.val_set), ctx.world_size))
    per_rank = max(config.batch_size // ctx.world_size, 1)
    batches = [mine[i : i + per_rank] for i in range(0, len(mine), per_rank)]
    meter = EpochMeter(device)
    with torch.no_grad():
        for batch in _loader(state.val_set, batches, config, device):
            batch = _to(batch, device)
            with torch.autocast(**state.autocast):
                outputs = unwrap(state.model)(batch["image"])
            meter.add_loss(state.loss_fn(outputs, batch), len(batch["image"]))
            meter.add_predictions(outputs, batch)
    meter.reduce(ctx)
    return meter.row("val", True)


def _finish(state: RunState, epochs_done: int) -> None:
    """Add the best epoch, the epochs done and the DDP check to ``run.json`` (rank 0)."""
    state.info.update(
        best_epoch=state.best["epoch"],
        best_val_loss=state.best["val_loss"],
        epochs_done=epochs_done,
        max_param_divergence=_max_divergence(state.model, state.ctx),
    )
    state.ctx.on_main(partial(_record, state.run_dir, state.config, state.previous, state.info,
                              final=True), f"write {state.run_dir / RUN_FILE}")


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
        write_json(run_dir / RUN_FILE, {**previous, **run_info(config, kind=SEGMENT_TRAIN, **info)})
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
