"""Batched fits over groups of problems: groups leave the batch once all their problems stop.

The linear and MLP fits solve one problem per (layer, seed) in lockstep, with state tensors
``[G, S, ...]`` over the groups (layers) still in the batch and full-size results indexed by
group id. :class:`ActiveGroups` is their shared bookkeeping for retiring finished groups.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

Tensor = torch.Tensor
#: ``(full-size result, current state)`` pairs: what a retiring group leaves behind.
Results = Sequence[tuple[Tensor, Tensor]]


class ActiveGroups:
    """The groups of a batched fit that are still in the batch, by id (``ids``, ``[G]``).

    Once at least a tenth of the groups in the batch (and at least one) have all their problems
    stopped, :meth:`drop` writes their final values into the results and removes them from the
    state, so later steps cost nothing for them; :meth:`finish` writes the rest at the end.

    Example:
        >>> result = torch.zeros(4)
        >>> value = torch.tensor([1.0, 2.0, 3.0, 4.0])
        >>> batch = ActiveGroups(4, device="cpu")
        >>> alive = torch.tensor([True, False, True, True])
        >>> (value,) = batch.drop(alive, [(result, value)], [value])
        >>> batch.ids.tolist(), value.tolist(), result.tolist()
        ([0, 2, 3], [1.0, 3.0, 4.0], [0.0, 2.0, 0.0, 0.0])
        >>> batch.finish([(result, value)])
        >>> result.tolist()
        [1.0, 2.0, 3.0, 4.0]
    """

    def __init__(self, n_groups: int, device: Any) -> None:
        self.ids = torch.arange(n_groups, device=device)

    def __len__(self) -> int:
        return len(self.ids)

    def _write(self, done: Tensor, results: Results) -> None:
        for target, value in results:
            target[self.ids[done]] = value[done].detach()

    def drop(self, alive: Tensor, results: Results, state: Sequence[Tensor]) -> list[Tensor]:
        """``state`` without the groups not ``alive`` (``[G]`` bool), their ``results`` written,
        when enough of them have stopped; else ``state`` as it is."""
        if int((~alive).sum()) < max(1, len(self.ids) // 10):
            return list(state)
        self._write(~alive, results)
        keep = alive.nonzero().squeeze(1)
        self.ids = self.ids[keep]
        return [t[keep] for t in state]

    def finish(self, results: Results) -> None:
        """Write the ``results`` of every group still in the batch."""
        self._write(torch.ones(len(self.ids), dtype=torch.bool, device=self.ids.device), results)
