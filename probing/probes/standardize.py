"""Standardisation of the states: per (layer, seed) training statistics, without copies.

Both probes work on features standardised with the training rows' mean and standard deviation of
each seed. :func:`standardize` writes one layer chunk as the first seed's z-scores and returns
every seed's statistics in those coordinates, from which each seed's own z-scores follow exactly
(nothing leaks from test rows; large offsets such as massive activations cost no precision).
:func:`folded_logits` and :func:`standardized_layer` apply fitted probes to raw states.

Example:
    >>> import torch
    >>> X = torch.randn(1, 50, 3) * 10 + 100
    >>> train = torch.ones(1, 50, dtype=torch.bool)
    >>> out = torch.empty(1, 50, 3)
    >>> mean, scale, mu, sd = standardize(X, slice(0, 1), train, out)
    >>> torch.allclose(out[0].mean(0), torch.zeros(3), atol=1e-5)
    True
    >>> torch.allclose(mean[0, 0], X[0].double().mean(0))
    True
"""

from __future__ import annotations

import torch

Tensor = torch.Tensor


def labels_per_seed(y: Tensor, n_seeds: int, n: int) -> Tensor:
    """Labels ``[S, N]``: ``y`` given per seed, or one ``[N]`` row shared by all seeds."""
    y = y.long()
    if y.dim() == 1:
        y = y.expand(n_seeds, n)
    if tuple(y.shape) != (n_seeds, n):
        raise ValueError(f"labels have shape {tuple(y.shape)}; expected [{n}] or [{n_seeds}, {n}]")
    return y


def check_inputs(X: Tensor, train: Tensor, n_classes: int, y: Tensor) -> None:
    """Shapes, training rows and label range of a batched fit, with an error naming each."""
    if X.dim() != 3:
        raise ValueError(f"states have shape {tuple(X.shape)}; expected [layers, rows, features]")
    if train.dim() != 2 or train.shape[1] != X.shape[1]:
        raise ValueError(f"train mask has shape {tuple(train.shape)}; expected [S, {X.shape[1]}]")
    if (train.sum(1) == 0).any():
        raise ValueError("a seed has no training rows")
    if y.min() < 0 or y.max() >= n_classes:
        raise ValueError(f"labels must lie in 0..{n_classes - 1}")


class NonFiniteStates(ValueError):
    """A layer's states hold NaN or infinite values (or values too large to standardise in
    float32); ``layer`` is its position in the states given to the fit."""

    def __init__(self, layer: int):
        super().__init__(f"layer {layer} of the states has NaN, infinite or too large values")
        self.layer = layer


def standardize(
    X: Tensor,
    layers: slice,
    train: Tensor,
    out: Tensor,
    low: Tensor | None = None,
    block: int = 256,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Standardise raw states by the first seed's training statistics, and measure every seed's.

    Each layer ``layers`` of ``X`` ``[L, N, d]`` (``G`` of them) is written as float32 into
    ``out[..., :d]`` (and, as bfloat16, into ``low[..., :d]`` if given) as the first seed's
    z-scores. Returns ``mean, scale`` ``[G, S, d]`` (float64), each seed's training mean and
    std of the raw features (a constant feature gets scale 1, as in ``StandardScaler``), and
    ``mu, sd`` (float32), the same statistics in the coordinates of ``out`` (0 and 1 for the
    first seed, near them for the others): the z-scores are ``(out - mu) / sd``.

    Two passes over ``out`` in blocks of rows: the first writes the states in a rough frame
    (mean and std of 64 of the first seed's training rows, in float64: no overflow on huge
    states) and takes every seed's moments there (float32 products, blocks added in float64);
    the second moves them to the first seed's exact frame (which saves L-BFGS iterations).
    Raises ``NonFiniteStates`` on NaN or infinite states.
    """
    _, N, d = X.shape
    G = layers.stop - layers.start
    S = train.shape[0]
    weights = train.float()
    weights /= weights.sum(1, keepdim=True)  # [S, N]
    first = train[0].nonzero().squeeze(1)
    sample = first[:: max(1, len(first) // 64)]
    mean = torch.empty(G, S, d, dtype=torch.float64, device=X.device)
    scale, mu, sd = torch.empty_like(mean), torch.empty_like(mean), torch.empty_like(mean)
    for layer in range(G):
        x, xp = X[layers.start + layer], out[layer, :, :d]
        ref = x.index_select(0, sample).double()
        shift = ref.mean(0)
        unit = ref.sub_(shift).square_().mean(0).sqrt_()  # in place: no copy of the rows
        shift, unit = shift.float(), torch.where(unit > 0, unit, 1.0).float()
        inverse = 1.0 / unit
        m1 = torch.zeros(S, d, dtype=torch.float64, device=X.device)
        m2 = torch.zeros_like(m1)
        for lo in range(0, N, block):
            rows = xp[lo : lo + block]
            torch.sub(x[lo : lo + block], shift, out=rows).mul_(inverse)
            w = weights[:, lo : lo + block]
            m1 += (w @ rows).double()
            m2 += (w @ rows.square()).double()
        if not bool((m1.isfinite() & m2.isfinite()).all()):
            raise NonFiniteStates(layers.start + layer)
        unit = unit.double()
        mean[layer] = shift.double() + unit * m1
        std = unit * (m2 - m1.square()).clamp_min(0).sqrt()
        scale[layer] = torch.where(std <= 1e-8 * mean[layer].abs().clamp_min(1.0), 1.0, std)
        # The first seed's frame, in the rough frame's coordinates, and every seed in it.
        centre, width = m1[0], scale[layer, 0] / unit
        mu[layer], sd[layer] = (m1 - centre) / width, scale[layer] / unit / width
        centre, inverse = centre.float(), (1.0 / width).float()
        for lo in range(0, N, block):
            rows = xp[lo : lo + block].sub_(centre).mul_(inverse)
            if low is not None:
                low[layer, lo : lo + block, :d] = rows
    return mean, scale, mu.float(), sd.float()


def folded_logits(
    X: Tensor, mean: Tensor, scale: Tensor, coef: Tensor, intercept: Tensor
) -> Tensor:
    """Logits ``[L, S, N, K]`` of ``((x - mean) / scale) coef^T + intercept`` for raw ``X``.

    Computed as ``(x - ref) (coef / scale)^T + const`` with ``ref`` the first seed's mean, one
    product per layer for all seeds; the shift by a nearby float32 value loses nothing.
    """
    L, N, _ = X.shape
    S, K = coef.shape[1], coef.shape[2]
    ref = mean[:, :1].float()
    folded = (coef.double() / scale[:, :, None, :]).float()  # [L, S, K, d]
    offset = intercept.double() - (folded.double() * (mean - ref.double())[:, :, None, :]).sum(-1)
    out = torch.empty(L, S, N, K, device=coef.device)
    for layer in range(L):
        logits = (X[layer] - ref[layer]) @ folded[layer].reshape(S * K, -1).T  # [N, S * K]
        out[layer] = logits.view(N, S, K).transpose(0, 1) + offset[layer].float()[:, None]
    return out


def standardized_layer(X: Tensor, mean: Tensor, scale: Tensor, layer: int) -> Tensor:
    """``[S, N, d]`` float32 z-scores of layer ``layer`` of raw ``X`` under each seed's stats."""
    ref = mean[layer, :1].float()
    shift = (mean[layer] - ref.double()).float()[:, None]  # [S, 1, d], small
    return ((X[layer] - ref)[None] - shift) / scale[layer].float()[:, None]
