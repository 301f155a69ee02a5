"""Eq. (3): collapse the 7 sigmoid maps into one label map for the single-label UMD protocol.

A pixel takes the arg-max class where the largest probability exceeds ``tau`` (strictly), and
background (0) elsewhere. Class ids follow UMD: channel ``k`` is label ``k + 1``.

Example:
    >>> import numpy as np
    >>> probs = np.zeros((7, 1, 2), dtype=np.float32)
    >>> probs[1, 0, 0] = 0.9   # cut
    >>> probs[3, 0, 1] = 0.5   # contain, but not above tau
    >>> collapse(probs).tolist()
    [[2, 0]]
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np

from affprobe.taxonomy import NUM_AFFORDANCES
from segmentation.config import DEFAULT_TAU

ArrayLike = TypeVar("ArrayLike")


def collapse(probabilities: ArrayLike, tau: float = DEFAULT_TAU) -> ArrayLike:
    """Label map(s) from per-class probabilities ``[7, H, W]`` or ``[B, 7, H, W]``.

    Works on numpy arrays and torch tensors alike and returns the same kind, as uint8.
    Ties between classes go to the lower id (the first maximum).
    """
    shape = tuple(probabilities.shape)
    if len(shape) not in (3, 4) or shape[-3] != NUM_AFFORDANCES:
        raise ValueError(
            f"expected probabilities of shape [{NUM_AFFORDANCES}, H, W] or "
            f"[B, {NUM_AFFORDANCES}, H, W], got {list(shape)}"
        )
    if isinstance(probabilities, np.ndarray):
        best = probabilities.max(axis=-3)
        labels = probabilities.argmax(axis=-3) + 1
        return np.where(best > tau, labels, 0).astype(np.uint8)
    import torch

    best, index = probabilities.max(dim=-3)
    return torch.where(best > tau, index + 1, torch.zeros_like(index)).to(torch.uint8)
