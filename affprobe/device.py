"""Devices, dtypes and CPU threads: one contract for every stage of both halves.

The vocabulary (:data:`DEVICES`, :data:`DTYPES`) and the CUDA test live here alone; every
config checks against it and every stage resolves its device through :func:`resolve_device`.

Example:
    >>> check_dtype("bfloat16")
    'bfloat16'
    >>> check_dtype("fp8")
    Traceback (most recent call last):
    ...
    ValueError: unknown dtype 'fp8'; expected one of auto, float32, bfloat16, float16
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

#: The device words a setting may hold (besides ``cuda:N``).
DEVICES: tuple[str, ...] = ("auto", "cpu", "cuda")
#: A model's compute dtype; ``auto`` is float32 on CPU, the checkpoint's own dtype on CUDA.
DTYPES: tuple[str, ...] = ("auto", "float32", "bfloat16", "float16")
#: Below this hidden size a CPU forward pass or fit is faster on one thread: OpenMP
#: synchronisation costs more than the small matrix products.
SMALL_HIDDEN_SIZE = 512


def check_device(device: str) -> str:
    """``device`` if it is ``auto``, ``cpu``, ``cuda`` or ``cuda:N``, else a ``ValueError``."""
    if device in DEVICES:
        return device
    if device.startswith("cuda:") and device[5:].isdigit():
        return device
    raise ValueError(f"unknown device {device!r}; expected auto, cpu, cuda or cuda:N")


def check_dtype(dtype: str) -> str:
    """``dtype`` if it is one of :data:`DTYPES`, else a ``ValueError`` naming them."""
    if dtype not in DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}; expected one of {', '.join(DTYPES)}")
    return dtype


def cuda_available() -> bool:
    """True when torch sees a CUDA device (imports torch)."""
    import torch

    return torch.cuda.is_available()


def uses_cuda(device: str) -> bool:
    """True when ``device`` resolves to a GPU: ``cuda``, ``cuda:N``, or ``auto`` where torch
    sees one. Cheaper than :func:`resolve_device`: no device object, no check that CUDA is
    there for an explicit ``cuda``."""
    return device.startswith("cuda") or (device == "auto" and cuda_available())


def resolve_device(device: str = "auto", local_rank: int = 0) -> Any:
    """The ``torch.device`` for ``device``.

    ``auto`` is CUDA when torch sees a GPU, else CPU; ``cuda`` is ``cuda:LOCAL_RANK`` (one GPU
    per process under ``torchrun``). Asking for CUDA without one is an error.

    Example:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    import torch

    check_device(device)
    if device == "auto":
        device = "cuda" if cuda_available() else "cpu"
    if device.startswith("cuda"):
        if not cuda_available():
            raise ValueError(f"device {device!r} requested but torch sees no CUDA device")
        return torch.device(device if ":" in device else f"cuda:{local_rank}")
    return torch.device("cpu")


def default_threads(device: Any, hidden_size: int | None = None, *,
                    few_cores: bool = False) -> int | None:
    """The CPU thread count a stage should use when the user did not say.

    One thread on CPU for small models (``hidden_size < SMALL_HIDDEN_SIZE``), and with
    ``few_cores`` also on machines with 2 cores or fewer; None (torch's default) otherwise.
    """
    if getattr(device, "type", str(device)) != "cpu":
        return None
    small = hidden_size is not None and hidden_size < SMALL_HIDDEN_SIZE
    if small or (few_cores and (os.cpu_count() or 1) <= 2):
        return 1
    return None


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[int]:
    """Run a block with ``threads`` torch intra-op threads (None: unchanged), then restore."""
    import torch

    before = torch.get_num_threads()
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    torch.set_num_threads(threads or before)
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
