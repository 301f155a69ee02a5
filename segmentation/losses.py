"""The training objective of Sec. 4.2 (Eq. 11-14).

``L = L_wBCE + L_Dice + lambda_n L_normal + lambda_s L_smooth`` with
``w_c = min(sqrt(N_c^- / N_c^+), 15)`` from training pixel counts, a per-channel soft Dice,
a cosine loss on the annotated region Omega and an edge-aware smoothness prior.

Example:
    >>> from segmentation.targets import multilabel_target
    >>> loss = AffordanceLoss(class_weights([10, 20, 5, 9, 7, 3, 4], 10_000))
    >>> label = torch.randint(0, 8, (2, 16, 16))
    >>> normals = F.normalize(torch.randn(2, 3, 16, 16), dim=1)
    >>> batch = {"image": torch.rand(2, 3, 16, 16), "normals": normals,
    ...          "target": torch.stack([multilabel_target(x) for x in label])}
    >>> logits = torch.randn(2, 7, 16, 16, requires_grad=True)
    >>> parts = loss({"logits": logits, "normals": normals}, batch)
    >>> sorted(parts), abs(float(parts["normal"])) < 1e-6   # the target normals: no normal loss
    (['dice', 'normal', 'smooth', 'total', 'wbce'], True)
    >>> parts["total"].backward()
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from affprobe.taxonomy import AFFORDANCES
from segmentation.config import DEFAULT_WEIGHT_CAP
from segmentation.targets import annotated_region


def class_weights(
    positive: Sequence[int], total: int | Sequence[int], cap: float = DEFAULT_WEIGHT_CAP
) -> torch.Tensor:
    """``w_c = min(sqrt(N_c^- / N_c^+), cap)`` from per-class positive counts and pixel totals.

    Raises ``ValueError`` naming the class when a class has no training pixels.
    """
    pos = torch.as_tensor(positive, dtype=torch.float64)
    tot = torch.as_tensor(total, dtype=torch.float64).expand_as(pos)
    if pos.numel() != len(AFFORDANCES):
        raise ValueError(f"expected {len(AFFORDANCES)} class counts, got {pos.numel()}")
    empty = [AFFORDANCES[i] for i in range(pos.numel()) if pos[i] <= 0]
    if empty:
        raise ValueError(
            f"class(es) {', '.join(empty)} have no training pixels; w_c = sqrt(N-/N+) is "
            "undefined. Train on a split that contains every affordance"
        )
    return torch.clamp(torch.sqrt((tot - pos) / pos), max=cap).float()


def weighted_bce(logits: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Eq. (12): mean over B, C, H, W of -[w_c Y log M + (1 - Y) log(1 - M)], in logit space."""
    pos_weight = weights.to(logits.device, logits.dtype).view(-1, 1, 1)
    return F.binary_cross_entropy_with_logits(logits, target, pos_weight=pos_weight)


def soft_dice(probs: torch.Tensor, target: torch.Tensor, smooth: float = 1.0) -> torch.Tensor:
    """Eq. (13): 1 - (2<M_c, Y_c> + 1) / (|M_c|_1 + |Y_c|_1 + 1) per image and channel, averaged."""
    inter = (probs * target).sum(dim=(-2, -1))
    denom = probs.sum(dim=(-2, -1)) + target.sum(dim=(-2, -1))
    return (1.0 - (2.0 * inter + smooth) / (denom + smooth)).mean()


def normal_cosine(
    pred: torch.Tensor, target_normals: torch.Tensor, region: torch.Tensor
) -> torch.Tensor:
    """Eq. (14), left: mean of 1 - <N_hat, N*> over ``region`` pixels (0 when the region is empty).

    ``region`` [B, H, W] is Omega intersected with the pixels that have a target normal.
    """
    cos = (pred * target_normals).sum(dim=1)
    count = region.sum()
    if count == 0:
        return pred.sum() * 0.0
    return ((1.0 - cos) * region).sum() / count


def edge_aware_smoothness(
    pred: torch.Tensor, image: torch.Tensor, gamma: float = 10.0
) -> torch.Tensor:
    """Eq. (14), right: sum over u, v of mean(|d N_hat| exp(-gamma |d I|)).

    ``|d N_hat|`` and ``|d I|`` are the absolute finite differences averaged over channels (the
    image in [0, 1]).
    """
    total = pred.new_zeros(())
    for dim in (-1, -2):
        dn = pred.diff(dim=dim).abs().mean(dim=1)
        di = image.diff(dim=dim).abs().mean(dim=1)
        total = total + (dn * torch.exp(-gamma * di)).mean()
    return total


class AffordanceLoss(nn.Module):
    """Eq. (11). ``forward(outputs, batch)`` returns ``total``, ``wbce``, ``dice``, ``normal``,
    ``smooth`` (the last two 0 when ``outputs["normals"]`` is None or the lambdas are 0)."""

    def __init__(
        self,
        weights: torch.Tensor,
        lambda_n: float = 5.0,
        lambda_s: float = 0.5,
        gamma: float = 10.0,
    ) -> None:
        super().__init__()
        self.register_buffer("weights", torch.as_tensor(weights, dtype=torch.float32))
        self.lambda_n, self.lambda_s, self.gamma = lambda_n, lambda_s, gamma

    def forward(
        self, outputs: dict[str, torch.Tensor | None], batch: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        logits = outputs["logits"].float()
        target = batch["target"].float()
        parts = {
            "wbce": weighted_bce(logits, target, self.weights),
            "dice": soft_dice(torch.sigmoid(logits), target),
        }
        normals = outputs.get("normals")
        zero = logits.new_zeros(())
        if normals is None or (self.lambda_n == 0 and self.lambda_s == 0):
            parts["normal"], parts["smooth"] = zero, zero
        else:
            normals = normals.float()
            target_normals = batch["normals"].float()
            region = annotated_region(target) & (target_normals.norm(dim=1) > 0.5)
            parts["normal"] = normal_cosine(normals, target_normals, region)
            parts["smooth"] = edge_aware_smoothness(normals, batch["image"].float(), self.gamma)
        parts["total"] = (
            parts["wbce"]
            + parts["dice"]
            + self.lambda_n * parts["normal"]
            + self.lambda_s * parts["smooth"]
        )
        return parts
