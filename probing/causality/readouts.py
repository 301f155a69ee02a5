"""What an intervention is read by: next-token shifts, probe accuracies, and their summaries.

* :func:`log_probs`: the next-token log-probabilities over the vocabulary read (all ids, or a
  subset such as Psi0's FAST action tokens, renormalised over it);
* :func:`next_token_shift`: per row, ``KL(reference || edited)``, the total variation distance
  and whether the most likely token changed;
* :func:`cross_covariance_ratio`: how much of the states' cross-covariance with the labels is
  left (``||Cov(x', z)|| / ||Cov(x, z)||``, Frobenius): 0 after LEACE on its fitting rows;
* :func:`interval`: the mean and the 2.5 and 97.5 percentiles of the control draws.

Example:
    >>> import torch
    >>> ref = log_probs(torch.tensor([[2.0, 0.0, 0.0]]))
    >>> same = next_token_shift(ref, ref)
    >>> float(same["kl"][0]), float(same["tv"][0]), bool(same["top1_change"][0])
    (0.0, 0.0, False)
    >>> moved = next_token_shift(ref, log_probs(torch.tensor([[0.0, 2.0, 0.0]])))
    >>> bool(moved["kl"][0] > 0), bool(moved["top1_change"][0])
    (True, True)
    >>> interval([1.0, 2.0, 3.0])
    (2.0, 1.05, 2.95)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

Tensor = torch.Tensor
#: The readouts of the next-token distribution, per row.
SHIFTS: tuple[str, ...] = ("kl", "tv", "top1_change")


def log_probs(logits: Tensor, vocab: Tensor | None = None) -> Tensor:
    """``[B, V']`` float32 log-softmax of ``logits`` ``[B, V]`` over the ids ``vocab`` (all when
    None), computed in float64."""
    if vocab is not None:
        logits = logits.index_select(-1, vocab.to(logits.device))
    return torch.log_softmax(logits.to(torch.float64), dim=-1).float()


def next_token_shift(reference: Tensor, edited: Tensor) -> dict[str, np.ndarray]:
    """Per row of two ``[B, V']`` log-probability tables: ``kl`` = KL(reference || edited)
    (nats), ``tv`` = total variation distance, ``top1_change`` = the argmax differs."""
    ref, new = reference.to(torch.float64), edited.to(torch.float64)
    p, q = ref.exp(), new.exp()
    kl = (p * (ref - new)).sum(-1).clamp_min(0.0)
    tv = 0.5 * (p - q).abs().sum(-1)
    top1 = ref.argmax(-1) != new.argmax(-1)
    return {"kl": kl.cpu().numpy(), "tv": tv.cpu().numpy(),
            "top1_change": top1.cpu().numpy().astype(np.float64)}


def cross_covariance_ratio(before: Any, after: Any, labels: Any, n_classes: int) -> float:
    """``||Cov(after, z)||_F / ||Cov(before, z)||_F`` with ``z`` the one-hot labels, over the
    rows given (float64)."""
    z = np.eye(n_classes)[np.asarray(labels)]
    z = z - z.mean(0)

    def cross(x: Any) -> float:
        x = np.asarray(x, dtype=np.float64)
        return float(np.linalg.norm((x - x.mean(0)).T @ z))

    base = cross(before)
    return cross(after) / base if base > 0 else 0.0


def accuracy(predictions: Any, labels: Any) -> float:
    """The fraction of equal entries."""
    predictions, labels = np.asarray(predictions), np.asarray(labels)
    return float(np.mean(predictions == labels)) if len(labels) else float("nan")


def interval(draws: Sequence[float]) -> tuple[float, float, float]:
    """``(mean, 2.5th percentile, 97.5th percentile)`` of the control draws (linear
    interpolation between order statistics, numpy's default)."""
    values = np.asarray(draws, dtype=np.float64)
    low, high = np.percentile(values, [2.5, 97.5])
    return float(values.mean()), float(low), float(high)
