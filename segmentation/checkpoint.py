"""Checkpoint I/O of a training run: weights, the optimizer state, the config, ``load_run``.

A run folder holds ``best.safetensors`` and ``last.safetensors`` (the trained parameters and
buffers only: the frozen backbone is rebuilt from ``config.backbone``; the safetensors metadata
names the format and the architecture), ``last_state.pt`` (optimizer state, epoch, best so far;
read with ``torch.load(weights_only=True)``) and ``run.json`` (the :class:`TrainConfig`).
Every file is written to a temporary name and renamed.

Example:
    >>> model, config = load_run(seg_run)
    >>> config.backbone, model.training
    ('tiny', False)
    >>> from safetensors.torch import load_file
    >>> sorted(trained_state_dict(model)) == sorted(load_file(seg_run / "best.safetensors"))
    True
"""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from torch import nn

from affprobe.device import resolve_device
from affprobe.io import atomic_path
from segmentation.config import WEIGHTS, AugmentConfig, TrainConfig
from segmentation.model import build_model

WEIGHTS_FORMAT = "affprobe-segmentation-1"
STATE_FILE = "last_state.pt"


def config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """Rebuild a TrainConfig from its JSON form (lists back to tuples; unknown keys ignored)."""
    hints = typing.get_type_hints(TrainConfig)
    values: dict[str, Any] = {}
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


def read_run_config(run_dir: str | os.PathLike[str]) -> tuple[TrainConfig, dict[str, Any]]:
    """The config of a run folder and the whole ``run.json`` it came from."""
    info_path = Path(run_dir) / "run.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a training run: missing {info_path}")
    info = json.loads(info_path.read_text(encoding="utf-8"))
    return config_from_dict(info["config"]), info


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel wrapper (or ``model`` itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def trained_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """State dict without the frozen parts (``model.frozen_prefixes``)."""
    model = unwrap(model)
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


def check_weights(path: str | os.PathLike[str], arch: str) -> Path:
    """``path`` if it is a weights file of this toolkit for ``arch`` (only its header is read)."""
    from safetensors import safe_open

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
    return path


def load_weights(model: nn.Module, path: str | os.PathLike[str], arch: str) -> None:
    """Load trained weights saved by :func:`save_weights`, checking the architecture and keys."""
    path = check_weights(path, arch)
    target = unwrap(model)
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


def save_training_state(run_dir: Path, optimizer: torch.optim.Optimizer, epoch: int,
                        best: dict[str, float]) -> Path:
    """Write ``last_state.pt``: the optimizer state, the epochs done and the best so far."""
    with atomic_path(run_dir / STATE_FILE) as tmp:
        torch.save({"optimizer": optimizer.state_dict(), "epoch": epoch, "best": best}, tmp)
    return run_dir / STATE_FILE


def load_training_state(run_dir: Path, optimizer: torch.optim.Optimizer,
                        device: torch.device) -> tuple[int, dict[str, float]]:
    """Restore the optimizer from ``last_state.pt``; return the epochs done and the best."""
    state = torch.load(run_dir / STATE_FILE, map_location=device, weights_only=True)
    optimizer.load_state_dict(state["optimizer"])
    return int(state["epoch"]), dict(state["best"])


def load_run(
    run_dir: str | os.PathLike[str], device: str | torch.device = "cpu", which: str = "best"
) -> tuple[nn.Module, TrainConfig]:
    """The model of a run folder (``best`` or ``last`` weights) in eval mode, and its config."""
    run_dir = Path(run_dir)
    if which not in WEIGHTS:
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    config, _ = read_run_config(run_dir)
    if isinstance(device, str):
        device = resolve_device(device)
    weights = check_weights(run_dir / f"{which}.safetensors", config.arch)
    model = build_model(config)
    load_weights(model, weights, config.arch)
    return model.to(device).eval(), config
