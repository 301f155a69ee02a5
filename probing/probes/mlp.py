"""The MLP probe: one ReLU layer per (layer, seed), all trained together by Adam.

Each problem follows ``MLPClassifier(hidden_layer_sizes=(512,), random_state=seed)``: its loss,
Glorot-uniform initialisation, Adam with its bias correction, batches of 200 and its stopping
rule, and (for more than 2 classes) its random draws: the initial weights and the batch order
come from ``RandomState(seed)`` as ``MLPClassifier`` draws them, so a probe is that estimator's
fit up to rounding. All (layer, seed) problems of a chunk of layers form one batched computation;
a stopped problem is frozen, and a layer whose seeds have all stopped leaves the batch
(:class:`probing.probes.batching.ActiveGroups`).

Example:
    >>> import torch
    >>> X = torch.randn(1, 100, 4)
    >>> y = (X[0, :, 0] > 0).long()
    >>> train = torch.ones(2, 100, dtype=torch.bool)
    >>> from probing.probes.settings import MLPSettings
    >>> stack = fit_mlp_stack(X, y, train, 2, MLPSettings(hidden=8, max_epochs=5), seeds=[0, 1],
    ...                       layer_ids=[7])
    >>> stack.w1.shape, stack.n_iter.tolist()          # [L, S, d, H]; epochs run
    (torch.Size([1, 2, 4, 8]), [[5, 5]])
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from probing.probes.batching import ActiveGroups
from probing.probes.settings import MLPSettings
from probing.probes.standardize import (
    check_inputs,
    labels_per_seed,
    standardize,
    standardized_layer,
)

Tensor = torch.Tensor


@dataclass
class MLPStack:
    """Fitted one-hidden-layer ReLU probes for ``L`` layers x ``S`` seeds."""

    mean: Tensor  # [L, S, d] float64
    scale: Tensor  # [L, S, d] float64
    w1: Tensor  # [L, S, d, H]
    b1: Tensor  # [L, S, H]
    w2: Tensor  # [L, S, H, K]
    b2: Tensor  # [L, S, K]
    n_iter: Tensor  # [L, S] epochs run

    def decision_function(self, X: Tensor) -> Tensor:
        """Logits ``[L, S, N, K]`` for raw states ``X`` ``[L, N, d]``."""
        X = X.to(self.w1.device)
        out = []
        for layer in range(X.shape[0]):
            z = standardized_layer(X, self.mean, self.scale, layer)
            h = torch.relu(torch.baddbmm(self.b1[layer][:, None], z, self.w1[layer]))
            out.append(torch.baddbmm(self.b2[layer][:, None], h, self.w2[layer]))
        return torch.stack(out)

    def predict(self, X: Tensor) -> Tensor:
        """Labels ``[L, S, N]`` (``0..K-1``)."""
        return self.decision_function(X).argmax(-1)


def _glorot(rng: np.random.RandomState, fan_in: int,
            fan_out: int) -> tuple[np.ndarray, np.ndarray]:
    bound = np.sqrt(6.0 / (fan_in + fan_out))  # MLPClassifier's init for ReLU nets
    weight = rng.uniform(-bound, bound, (fan_in, fan_out)).astype(np.float32)
    return weight, rng.uniform(-bound, bound, fan_out).astype(np.float32)


class _Shuffler:
    """One seed's batch order, as ``MLPClassifier`` shuffles: each epoch its ``RandomState``
    (past the initial weights' draws) permutes the previous epoch's order of the training rows
    (``sklearn.utils.shuffle`` of the sample indices)."""

    def __init__(self, random_state: np.random.RandomState, rows: np.ndarray):
        self.random_state, self.rows = random_state, rows
        self.order = np.arange(len(rows))

    def epoch(self) -> np.ndarray:
        """The training rows in the next epoch's order."""
        permutation = np.arange(len(self.rows))
        self.random_state.shuffle(permutation)
        self.order = self.order[permutation]
        return self.rows[self.order]


def _epoch_batches(
    shufflers: Sequence[_Shuffler], batch_size: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """One epoch's batches: row indices ``[S, B]`` and row validity ``[S, B]`` per batch.

    Like ``MLPClassifier``: each seed shuffles its own training rows (:class:`_Shuffler`) and
    cuts them into consecutive batches of ``batch_size`` (the last one shorter). A seed with fewer
    rows has invalid (padding) rows, or no valid row at all, in the last batches.
    """
    order = [shuffler.epoch() for shuffler in shufflers]
    longest = max(len(o) for o in order)
    batches = []
    for start in range(0, longest, batch_size):
        parts = [o[start : start + batch_size] for o in order]
        width = max(len(p) for p in parts)
        idx = np.zeros((len(order), width), dtype=np.int64)
        valid = np.zeros((len(order), width), dtype=bool)
        for s, part in enumerate(parts):
            idx[s, : len(part)], valid[s, : len(part)] = part, True
        batches.append((idx, valid))
    return batches


#: On CPU the MLPs are trained in chunks of layers whose weights, gradients and Adam moments
#: take about this many bytes (cache locality).
CPU_MLP_CHUNK_BYTES = 128 << 20


def fit_mlp_stack(
    X: Tensor,
    y: Tensor,
    train: Tensor,
    n_classes: int,
    settings: MLPSettings | None = None,
    *,
    seeds: Sequence[int],
    layer_ids: Sequence[int],
    layers_per_chunk: int | None = None,
    progress: bool = False,
    on_epoch: Callable[[int], None] | None = None,
) -> MLPStack:
    """Fit one ReLU MLP (``settings.hidden`` units) per (layer, seed), all trained together by
    Adam.

    Each problem follows ``MLPClassifier``: batch-mean cross-entropy plus
    ``alpha / (2 * batch) * ||weights||^2``, Glorot-uniform initialisation, Adam (its bias
    correction) with learning rate ``lr`` on batches of ``batch_size``, and it stops once its
    epoch training loss has not improved by ``tol`` for more than ``n_iter_no_change`` epochs, or
    after ``max_epochs`` (all of them ``settings``'s, default ``MLPSettings()``). Stopped
    problems are frozen; a layer whose seeds have all stopped leaves the batch. The initial
    weights and the batch order are ``MLPClassifier(random_state=seed)``'s (the same for every
    layer), so a layer's probe does not depend on which other layers are trained with it (or on
    ``layers_per_chunk``), and with more than 2 classes it is that estimator's fit on the
    training rows in index order, up to rounding.

    Args:
        X, y, train, n_classes: as in ``fit_linear_stack``.
        seeds: one seed per row of ``train``.
        layer_ids: one id per layer of ``X`` (the hidden-state index), shown by the progress bar.
        layers_per_chunk: layers trained together; None = all on a GPU, on CPU as many as fit
            ``CPU_MLP_CHUNK_BYTES``.
        progress: show an epoch progress bar.
        on_epoch: called with the number of finished epochs (e.g. to update an outer bar).
    """
    settings = settings or MLPSettings()
    L, N, d = X.shape
    device = X.device
    train = train.to(device).bool()
    S, K = train.shape[0], n_classes
    if len(seeds) != S or len(layer_ids) != L:
        raise ValueError(f"need {S} seeds and {L} layer ids, got {len(seeds)} and {len(layer_ids)}")
    y = labels_per_seed(y.to(device), S, N)
    check_inputs(X, train, K, y)
    if layers_per_chunk is not None and layers_per_chunk < 1:
        raise ValueError(f"layers_per_chunk must be >= 1, got {layers_per_chunk}")
    if layers_per_chunk is None and device.type == "cpu":
        hidden = settings.hidden
        per_layer = S * (d * hidden + hidden * n_classes) * 4 * 4  # weights, grads, 2 moments
        layers_per_chunk = max(1, CPU_MLP_CHUNK_BYTES // per_layer)
    step = min(L, layers_per_chunk or L)
    trainer = _MLPTrainer(y, train, K, seeds, settings)
    parts, means, scales = [], [], []
    buffer = torch.empty(step, N, d, device=device)
    for lo in range(0, L, step):
        part = slice(lo, min(L, lo + step))
        Xp = buffer[: part.stop - lo]
        mean, scale, mu, sd = standardize(X, part, train, Xp)
        parts.append(trainer.fit(Xp, mu, sd, layer_ids[part], progress, on_epoch))
        means.append(mean)
        scales.append(scale)
    w1, b1, w2, b2, epochs = (torch.cat(t) for t in zip(*parts, strict=True))
    mean, scale = torch.cat(means), torch.cat(scales)
    return MLPStack(mean=mean, scale=scale, w1=w1, b1=b1, w2=w2, b2=b2, n_iter=epochs)


@dataclass
class _MLPTrainer:
    """Batched Adam training of ``MLPClassifier``-style probes for a chunk of layers."""

    y: Tensor  # [S, N]
    train: Tensor  # [S, N] bool
    n_classes: int
    seeds: Sequence[int]
    settings: MLPSettings

    def fit(self, Xp, mu, sd, layer_ids, progress, on_epoch) -> tuple[Tensor, ...]:
        """Train on preconditioned states ``Xp`` ``[L, N, d]``; returns w1, b1, w2, b2, epochs."""
        from tqdm.auto import tqdm

        L, _, d = Xp.shape
        settings = self.settings
        S, K, H = len(self.seeds), self.n_classes, settings.hidden
        device = Xp.device
        y, alpha, lr, tol = self.y, settings.alpha, settings.lr, settings.tol
        # MLPClassifier's draws: RandomState(seed) gives the first layer's weights and biases,
        # the second's, then each epoch's shuffle; the same for every layer.
        random_states = [np.random.RandomState(seed) for seed in self.seeds]
        drawn = [_glorot(rs, d, H) + _glorot(rs, H, K) for rs in random_states]

        def per_problem(i: int) -> Tensor:
            t = torch.from_numpy(np.stack([draws[i] for draws in drawn])).to(device)
            return t[None].expand(L, *t.shape).contiguous()

        params = [per_problem(i) for i in range(4)]  # w1, b1, w2, b2, each [L, S, ...]
        final = [p.clone() for p in params]
        epochs_run = torch.zeros(L, S, dtype=torch.long, device=device)
        moments = [torch.zeros_like(p) for p in params for _ in range(2)]
        steps = torch.zeros(L, S, device=device)
        best = torch.full((L, S), float("inf"), dtype=torch.float64, device=device)
        stall = torch.zeros(L, S, dtype=torch.long, device=device)
        active = torch.ones(L, S, dtype=torch.bool, device=device)
        batch = ActiveGroups(L, device)
        rows = [np.flatnonzero(m) for m in self.train.cpu().numpy()]
        shufflers = [_Shuffler(rs, r) for rs, r in zip(random_states, rows, strict=True)]
        n_train = self.train.sum(1).to(torch.float64)
        seed_axis = torch.arange(S, device=device)[:, None]
        beta1, beta2, eps = 0.9, 0.999, 1e-8

        desc = f"mlp layers {layer_ids[0]}-{layer_ids[-1]}"
        bar = tqdm(
            range(settings.max_epochs), desc=desc, unit="epoch", leave=False, disable=not progress
        )
        for epoch in bar:
            alive = active.any(1)
            if not bool(alive.any()):
                break
            state = [*params, *moments, steps, best, stall, active, Xp, mu, sd]
            state = batch.drop(alive, list(zip(final, params, strict=True)), state)
            params, moments = state[:4], state[4:12]
            steps, best, stall, active, Xp, mu, sd = state[12:]
            G = len(batch)
            epochs_run[batch.ids] += active.long()
            epoch_loss = torch.zeros(G, S, dtype=torch.float64, device=device)
            for idx_np, valid_np in _epoch_batches(shufflers, settings.batch_size):
                idx = torch.from_numpy(idx_np).to(device)
                valid = torch.from_numpy(valid_np).to(device).float()
                n_valid = valid.sum(1).clamp_min(1.0)  # [S]
                stepping = active & (valid.sum(1) > 0)  # a seed without rows here skips the step
                w1, b1, w2, b2 = (p.requires_grad_() for p in params)
                xb = Xp[:, idx.reshape(-1)].view(G, S, -1, d)
                xb = (xb - mu[:, :, None]) / sd[:, :, None]
                h = torch.relu(xb @ w1 + b1[:, :, None])
                logits = h @ w2 + b2[:, :, None]  # [G, S, B, K]
                ce = torch.nn.functional.cross_entropy(
                    logits.reshape(-1, K),
                    y[seed_axis, idx].expand(G, -1, -1).reshape(-1),
                    reduction="none",
                ).view(G, S, -1)
                data = (ce * valid).sum(-1) / n_valid  # [G, S]
                grads = torch.autograd.grad(data.sum(), params)
                params = [p.detach() for p in params]
                # The L2 penalty alpha / (2 n) ||W||^2 and its gradient, by hand (fewer passes).
                decay = (alpha / n_valid)[None, :, None, None]
                sq = sum(torch.linalg.vector_norm(w.flatten(2), dim=-1) ** 2 for w in params[::2])
                for w, g in zip(params[::2], grads[::2], strict=True):
                    g.addcmul_(w, decay)
                loss = data.detach() + 0.5 * alpha * sq / n_valid
                epoch_loss += loss.double() * n_valid.double()
                steps += stepping.float()
                _adam_steps(params, grads, moments, steps, stepping, lr, beta1, beta2, eps)
            epoch_loss /= n_train
            worse = epoch_loss > best - tol
            stall = torch.where(active, torch.where(worse, stall + 1, 0), stall)
            best = torch.where(active, torch.minimum(best, epoch_loss), best)
            active &= stall <= settings.n_iter_no_change
            if on_epoch is not None:
                on_epoch(epoch + 1)
        bar.close()
        batch.finish(list(zip(final, params, strict=True)))
        return (*final, epochs_run)


def _adam_steps(params, grads, moments, steps, stepping, lr, beta1, beta2, eps) -> None:
    """One Adam step of every stepping problem (``stepping`` ``[G, S]``; frozen problems keep
    their parameters and moments), as ``MLPClassifier``'s: ``p -= lr sqrt(1 - beta2^t) /
    (1 - beta1^t) m / (sqrt(v) + eps)``, with ``t`` the problem's own step count ``steps``.

    Uses PyTorch's fused Adam kernel (one pass over each tensor instead of one per elementwise
    operation; the step is memory-bound), whose ``eps`` is added after the bias correction
    of ``v``: passing ``eps / sqrt(1 - beta2^t)`` gives the formula above. Problems are grouped
    by step count, which the kernel takes per call.
    """
    for t in torch.unique(steps[stepping]).tolist():
        where = (stepping & (steps == t)).nonzero().tolist()
        step = torch.tensor(float(t))
        ps, gs, ms = ([[x[g, s] for g, s in where] for x in xs] for xs in (params, grads, moments))
        for i in range(len(params)):
            torch._fused_adam_(
                ps[i],
                gs[i],
                ms[2 * i],
                ms[2 * i + 1],
                [],
                [step] * len(where),
                amsgrad=False,
                lr=lr,
                beta1=beta1,
                beta2=beta2,
                weight_decay=0.0,
                eps=eps / (1 - beta2**t) ** 0.5,
                maximize=False,
                grad_scale=None,
                found_inf=None,
            )
