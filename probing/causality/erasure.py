"""LEACE erasers (EleutherAI's ``concept-erasure``) and the random-subspace erasers controlling
them.

:func:`fit_eraser` fits the package's ``LeaceFitter`` on states and affordance labels (one-hot),
in float64, with covariance shrinkage (the training rows are fewer than the hidden size of a
real model). Its ``LeaceEraser`` maps ``x`` to ``x - proj_left @ proj_right @ (x - mean)``: in
the whitened coordinates ``W (x - mean)`` (``W`` the inverse square root of the shrunk
covariance) it removes the span of the class-mean directions, a subspace of rank ``classes - 1``,
which leaves every class with the same mean on the rows it was fitted on, so no linear classifier
beats the constant one there.

:func:`random_erasers` builds the control: the same map with a random subspace of the same rank
in the same whitened coordinates (``proj_left = W^-1 U``, ``proj_right = U^T W``, ``U`` a random
orthonormal basis, the same mean). An effect of the LEACE eraser is read against what erasing
any subspace of that size in that geometry does.

Example:
    >>> import torch
    >>> x = torch.randn(200, 8, dtype=torch.float64)
    >>> y = torch.arange(200) % 3
    >>> x[:, 0] += 3 * y                                     # the label is linear in x[:, 0]
    >>> fitter = fit_eraser(x, y, n_classes=3)
    >>> erased = erase(fitter.eraser, x)
    >>> means = torch.stack([erased[y == k].mean(0) for k in range(3)])
    >>> bool((means - means.mean(0)).abs().max() < 1e-8)   # equal class means after erasure
    True
    >>> eraser_rank(fitter.eraser), len(random_erasers(fitter, 2, draws=4, seed=0))
    (2, 4)
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch

with warnings.catch_warnings():  # concept-erasure's import calls torch.jit.script, deprecated
    warnings.filterwarnings("ignore", "`torch.jit.script` is deprecated", FutureWarning)
    from concept_erasure import LeaceEraser, LeaceFitter

Tensor = torch.Tensor


def fit_eraser(states: Any, labels: Any, n_classes: int, *,
               constrain_trace: bool = False) -> LeaceFitter:
    """``LeaceFitter`` fitted on ``states`` ``[n, d]`` and labels ``[n]`` (``0..n_classes-1``),
    in float64 with shrinkage; its ``.eraser`` is the LEACE eraser, its ``.sigma_xx`` the
    shrunk covariance. ``constrain_trace`` is the package's ``constrain_cov_trace``."""
    x = torch.as_tensor(np.asarray(states), dtype=torch.float64)
    y = torch.as_tensor(np.asarray(labels), dtype=torch.long)
    if x.ndim != 2 or len(x) != len(y):
        raise ValueError(f"states of shape {tuple(x.shape)} and {len(y)} labels; expected "
                         "[n, d] and n labels")
    if len(x) < 2:
        raise ValueError(f"an eraser needs at least 2 training rows, got {len(x)}")
    z = torch.nn.functional.one_hot(y, n_classes).to(torch.float64)
    return LeaceFitter.fit(x, z, shrinkage=True, constrain_cov_trace=constrain_trace)


def eraser_rank(eraser: LeaceEraser) -> int:
    """The number of directions ``eraser`` removes (nonzero columns of ``proj_left``)."""
    return int((eraser.proj_left.abs().sum(0) > 0).sum())


def whitening(sigma: Tensor) -> tuple[Tensor, Tensor]:
    """``(W, W^-1)``: the inverse square root of the covariance ``sigma`` and its square root,
    computed as ``concept-erasure`` computes them (eigenvalues below its pseudo-inverse
    threshold are dropped)."""
    eigenvalues, vectors = torch.linalg.eigh(sigma)
    keep = eigenvalues > eigenvalues[-1] * sigma.shape[-1] * torch.finfo(eigenvalues.dtype).eps
    eigenvalues = eigenvalues.clamp_min(0.0)
    inverse_root = torch.where(keep, eigenvalues.rsqrt(), 0.0)
    root = torch.where(keep, eigenvalues.sqrt(), 0.0)
    return (vectors * inverse_root) @ vectors.mH, (vectors * root) @ vectors.mH


def random_erasers(fitter: LeaceFitter, rank: int, draws: int, seed: int) -> list[LeaceEraser]:
    """``draws`` erasers of a uniformly random ``rank``-dimensional subspace in ``fitter``'s
    whitened coordinates, with its mean: the control of ``fitter.eraser`` (``seed`` fixes the
    subspaces). Rank 0 (states without linear information on the label, where LEACE removes
    nothing) gives erasers that remove nothing either."""
    if rank < 0:
        raise ValueError(f"a random eraser needs rank >= 0, got {rank}")
    W, W_inv = whitening(fitter.sigma_xx)
    d = W.shape[0]
    generator = torch.Generator().manual_seed(int(seed))
    erasers = []
    for _ in range(draws):
        gaussian = torch.randn(d, rank, generator=generator, dtype=torch.float64)
        basis = (torch.linalg.qr(gaussian).Q if rank else gaussian).to(W.device)
        erasers.append(LeaceEraser(W_inv @ basis, basis.mT @ W, bias=fitter.mean_x.clone()))
    return erasers


def control_seed(seed: int, layer: int) -> int:
    """The seed of the control subspaces of one (split seed, layer): fixed, distinct per pair."""
    return int(np.random.SeedSequence([int(seed), int(layer)]).generate_state(1)[0])


def to_device(eraser: LeaceEraser, device: Any) -> LeaceEraser:
    """``eraser`` with its tensors on ``device`` (float64 kept)."""
    bias = None if eraser.bias is None else eraser.bias.to(device)
    return LeaceEraser(eraser.proj_left.to(device), eraser.proj_right.to(device), bias)


def erase(eraser: LeaceEraser, states: Tensor) -> Tensor:
    """``eraser`` applied to ``states`` ``[..., d]`` in float64, returned in their dtype."""
    return eraser(states.to(torch.float64)).to(states.dtype)
