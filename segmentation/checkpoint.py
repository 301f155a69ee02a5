"""Checkpoint files of a training run: weights, the training state, the config, ``load_run``.

Weights files (``best.safetensors``, ``last.safetensors``) hold the trained parameters and
buffers only: the frozen backbone is rebuilt from ``config.backbone``; the safetensors metadata
names the format and the architecture. The training state (``state.pt``: optimizer state,
epochs done, best so far, torch RNG state) is read with ``torch.load(weights_only=True)``.
``run.json`` holds the :class:`TrainConfig` (read by
:func:`segmentation.run_config.read_run_config`). How these files are committed together after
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

import io
import os
import pickle
import re
from pathlib import Path
from typing import Any

import torch
from torch import nn

from affprobe.device import resolve_device
from affprobe.errors import CorruptFileError
from affprobe.io import atomic_path
from affprobe.weights import load_safetensors, safetensors_metadata
from segmentation.config import WEIGHTS, TrainConfig, weights_file
from segmentation.model import build_model
from segmentation.run_config import read_run_config

WEIGHTS_FORMAT = "affprobe-segmentation-1"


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


#: What to do about a damaged weights file of a run.
_RESTORE_WEIGHTS = "restore it from a copy, or train the run again"


def check_weights(path: str | os.PathLike[str], arch: str) -> Path:
    """``path`` if it is a weights file of this toolkit for ``arch`` (only its header is read)."""
    path = Path(path)
    meta = safetensors_metadata(path, fix=_RESTORE_WEIGHTS)
    if meta.get("format") != WEIGHTS_FORMAT:
        raise ValueError(f"{path} is not an affprobe segmentation checkpoint (its metadata "
                         f"{meta}; expected format {WEIGHTS_FORMAT!r}): pass the weights of a "
                         "`segment train` run")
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
    state = load_safetensors(path, fix=_RESTORE_WEIGHTS)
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
        raise ValueError(f"which must be {' or '.join(map(repr, WEIGHTS))}, got {which!r}")
    config, _ = read_run_config(run_dir)
    if isinstance(device, str):
        device = resolve_device(device)
    weights = check_weights(run_dir / weights_file(which), config.arch)
    model = build_model(config)
    load_weights(model, weights, config.arch)
    return model.to(device).eval(), config
