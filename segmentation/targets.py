"""The multi-label target Y in {0, 1}^{7 x H x W} (Sec. 3.1) from a UMD label map.

UMD's ``gt_label`` is a single-label map: each pixel carries at most one affordance id (the
annotators' top choice). The target therefore has channel ``c - 1`` set exactly where the label is
``c``, so from a single-label map the channels never overlap on one pixel. The multi-label structure
lives across the parts of one object (a mug's rim, cavity and handle carry grasp, contain and
wrap-grasp in the same target), and the model's independent sigmoids are free to fire several
channels on one pixel; a source that does mark several affordances per pixel can pass a
[7, H, W] mask directly to :func:`multilabel_target`.

Example:
    >>> multilabel_target(torch.tensor([[0, 4], [7, 4]])).sum(dim=(1, 2)).tolist()
    [0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 1.0]
"""

from __future__ import annotations

import torch

from affprobe.taxonomy import NUM_AFFORDANCES


def check_label(label: torch.Tensor, where: str = "label map") -> None:
    """Raise ``ValueError`` naming ``where`` unless ``label`` is [H, W] with ids 0..7."""
    if label.ndim != 2:
        raise ValueError(f"{where}: expected an [H, W] label map, got shape {list(label.shape)}")
    if label.numel() and (int(label.min()) < 0 or int(label.max()) > NUM_AFFORDANCES):
        bad = sorted({int(i) for i in label.unique() if not 0 <= int(i) <= NUM_AFFORDANCES})
        raise ValueError(f"{where}: label ids {bad} outside 0 (background) .. {NUM_AFFORDANCES}")


def multilabel_target(label: torch.Tensor, where: str = "label map") -> torch.Tensor:
    """[7, H, W] float target: from an [H, W] id map (one-hot, background all-zero), or a
    [7, H, W] 0/1 mask passed through after checking."""
    if label.ndim == 3:
        if label.shape[0] != NUM_AFFORDANCES or not torch.isin(label, torch.tensor([0, 1])).all():
            raise ValueError(
                f"{where}: a multi-label mask must be 0/1 of shape [{NUM_AFFORDANCES}, H, W], "
                f"got {list(label.shape)}"
            )
        return label.float()
    check_label(label, where)
    ids = torch.arange(1, NUM_AFFORDANCES + 1, device=label.device).view(-1, 1, 1)
    return (label.long()[None] == ids).float()


def annotated_region(target: torch.Tensor) -> torch.Tensor:
    """Omega = {x : sum_c Y_c(x) > 0} of a [..., 7, H, W] target, as a bool [..., H, W]."""
    return target.sum(dim=-3) > 0
