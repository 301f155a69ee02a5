"""Checkpoint files of a training run: weights, the training state, the config, ``load_run``.

Weights files (``best.safetensors``, ``last.safetensors``) hold the trained parameters and
buffers only: the frozen backbone is rebuilt from ``config.backbone``; the safetensors metadata
names the format and the architecture. The training state (``state.pt``: optimizer state,
epochs done, best so far, torch RNG state) is read with ``torch.load(weights_only=True)``.
``run.json`` holds the :class:`TrainConfig`. How these files are committed together after
every epoch is :mod:`segmentation.epochs`' job. A file that cannot be read is one error naming
it.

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
import io
import os
import pickle
import re
import typing
from pathlib import Path
from typing import Any

import torch
from torch import nn

from affprobe.device import resolve_device
from affprobe.errors import CorruptFileError
from affprobe.io import atomic_path
from affprobe.runfolder import read_run_record
from segmentation.config import WEIGHTS, AugmentConfig, TrainConfig
from segmentation.model import build_model
from segmentation.outputs import TRAIN

WEIGHTS_FORMAT = "affprobe-segmentation-1"


#: Settings an older ``run.json`` lacks, and the values such a run was trained with: raw taps,
#: and the validation carve-out drawn with the run's own seed.
_LEGACY = {"tap_norm": lambda data: False, "split_seed": lambda data: data.get("seed", 42)}


def config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """Rebuild a TrainConfig from its JSON form (lists back to tuples; unknown keys ignored;
    a run recorded without a later setting gets the value it was trained with)."""
    hints = typing.get_type_hints(TrainConfig)
    data = {**{k: legacy(data) for k, legacy in _LEGACY.items() if k not in data}, **data}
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
    """The config of a training run folder and the whole ``run.json`` it came from."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder {run_dir} does not exist")
    info = read_run_record(run_dir)
    if info is None:
        raise FileNotFoundError(f"{run_dir} is not a training run: missing {run_dir / 'run.json'}")
    if info.get("kind") != TRAIN:
        made_by = f"was made by `{info['kind']}`" if info.get("kind") else "names no command"
        raise ValueError(f"{run_dir} is not a training run: its run.json {made_by}, not "
                         f"`{TRAIN}`; pass a folder made by `{TRAIN}`")
    config = info.get("config")
    try:
        return config_from_dict(config), info
    except (TypeError, AttributeError) as err:
        raise CorruptFileError(f"{run_dir / 'run.json'}: its config is not a training config "
                               f"({err}); restore the file") from None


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


def weights_bytes(model: nn.Module, arch: str) -> bytes:
    """The trained weights as safetensors bytes, with ``arch`` in the metadata."""
    from safetensors.torch import save

    return save(trained_state_dict(model), metadata={"format": WEIGHTS_FORMAT, "arch": arch})


def save_weights(model: nn.Module, path: str | os.PathLike[str], arch: str) -> Path:
    """Write the trained weights as safetensors (atomically)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(weights_bytes(model, arch))
    return Path(path)


def _reason(err: BaseException) -> str:
    """The informative part of a library's error message, on one line."""
    text = str(err).strip()
    found = re.search(r"Unsupported (?:global: GLOBAL \S+|operand \S+)", text)
    if found:
        return found.group(0)
    return text.splitlines()[0].split(". ")[0] if text else type(err).__name__


def _damaged(path: Path, err: BaseException) -> CorruptFileError:
    reason = _reason(err)
    return CorruptFileError(f"{path}: not a complete safetensors file ({reason}); restore it "
                            "from a copy, or train the run again")


def check_weights(path: str | os.PathLike[str], arch: str) -> Path:
    """``path`` if it is a weights file of this toolkit for ``arch`` (only its header is read)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing weights file {path}")
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
    except Exception as err:  # safetensors raises its own SafetensorError on bad bytes
        raise _damaged(path, err) from None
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
    from safetensors.torch import load_file

    path = check_weights(path, arch)
    target = unwrap(model)
    try:
        state = load_file(str(path))
    except Exception as err:
        raise _damaged(path, err) from None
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


def state_bytes(optimizer: torch.optim.Optimizer, epoch: int, best: dict[str, float]) -> bytes:
    """The training state after ``epoch`` epochs as ``torch.save`` bytes: the optimizer state,
    the epochs done, the best so far and the torch RNG state (restored on resume, so a resumed
    run draws what the uninterrupted run would have drawn)."""
    state: dict[str, Any] = {"optimizer": optimizer.state_dict(), "epoch": epoch,
                             "best": dict(best), "rng": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda_rng"] = torch.cuda.get_rng_state()
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def load_training_state(path: str | os.PathLike[str],
                        optimizer: torch.optim.Optimizer) -> tuple[int, dict[str, float]]:
    """Restore the optimizer and the RNG state from a state file; return the epochs done and the
    best so far. Only tensors and plain containers are unpickled (``weights_only``)."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise CorruptFileError(f"{path}: refused to unpickle it ({_reason(err)}); a training "
                               "state holds only tensors and numbers: restore the file") from None
    except (RuntimeError, EOFError, ValueError) as err:
        raise CorruptFileError(f"{path}: not a readable training state ({_reason(err)}); "
                               "restore the file") from None
    try:
        optimizer.load_state_dict(state["optimizer"])
        epoch, best = int(state["epoch"]), dict(state["best"])
        torch.set_rng_state(state["rng"])
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise CorruptFileError(f"{path}: not a training state of this run ({err}); restore the "
                               "file") from None
    if "cuda_rng" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda_rng"])
    return epoch, best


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
