"""Running under ``torchrun``: rank, world size, and the few collectives both halves need.

Outside ``torchrun`` (``WORLD_SIZE`` unset or 1) everything here is a no-op, so the same code
runs in one process. Ranks share the output folder (a shared filesystem across nodes).

Example:
    >>> ctx = init_distributed(use_cuda=False)   # no torchrun: one process
    >>> ctx.is_main, ctx.world_size, ctx.all_ok(True)
    (True, 1, True)
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from affprobe.errors import AffprobeError

T = TypeVar("T")


def env_rank() -> int:
    """This process's ``RANK`` under ``torchrun`` (0 outside it), before any process group."""
    return int(os.environ.get("RANK", "0"))


def env_world_size() -> int:
    """``WORLD_SIZE`` under ``torchrun`` (1 outside it), before any process group."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def is_main_process() -> bool:
    """True on rank 0 (and outside ``torchrun``): the process that reports and owns folders."""
    return env_rank() == 0


@dataclass
class DistContext:
    """Where this process stands in a (possibly one-process) run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    owns_group: bool = False
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1

    def barrier(self) -> None:
        if self.is_distributed:
            import torch.distributed as dist

            dist.barrier()

    def all_reduce(self, values: Any, op: str = "sum") -> Any:
        """Sum (``op="sum"``), maximum or minimum of a tensor over ranks, in place."""
        if not self.is_distributed:
            return values
        import torch.distributed as dist

        ops = {"sum": dist.ReduceOp.SUM, "max": dist.ReduceOp.MAX, "min": dist.ReduceOp.MIN}
        dist.all_reduce(values, op=ops[op])
        return values

    def all_ok(self, ok: bool) -> bool:
        """True when ``ok`` holds on every rank (a collective: every rank must call it)."""
        if not self.is_distributed:
            return ok
        import torch

        device = f"cuda:{self.local_rank}" if self.backend == "nccl" else "cpu"
        flag = torch.tensor([1 if ok else 0], device=device)
        return bool(self.all_reduce(flag, "min").item())

    def on_main(self, step: Callable[[], T], what: str) -> T | None:
        """Run ``step`` on rank 0 alone and return its result there (None on other ranks).

        If it fails, every rank stops: rank 0 with its own error, the others with one naming
        ``what``. A collective: every rank must call it.
        """
        failure, result = None, None
        if self.is_main:
            try:
                result = step()
            except Exception as err:  # shared with the other ranks, then raised unchanged
                failure = err
        if not self.all_ok(failure is None):
            raise failure or AffprobeError(f"{what} failed on rank 0; see its error")
        return result

    def close(self) -> None:
        if self.owns_group:
            import torch.distributed as dist

            dist.destroy_process_group()
            self.owns_group = False


def init_distributed(use_cuda: bool) -> DistContext:
    """Join the ``torchrun`` process group if there is one (gloo on CPU, NCCL on CUDA)."""
    if env_world_size() <= 1:
        return DistContext()
    import torch.distributed as dist

    owns = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
        owns = True
    return DistContext(
        rank=dist.get_rank(),
        world_size=dist.get_world_size(),
        local_rank=int(os.environ.get("LOCAL_RANK", "0")),
        owns_group=owns,
        backend=dist.get_backend(),
    )
