"""Linear (Eq. 4) and MLP probes, trained for many layers and seeds in one batched computation.

Two levels:

* ``fit_linear_stack`` / ``fit_mlp_stack`` train one independent probe per (layer, seed) at once.
  The states ``X`` are ``[L, N, d]`` (layers x samples x features), shared by the seeds; each seed
  has its own training rows (``train``: ``[S, N]`` bool) and, for the control task, its own labels
  (``y``: ``[N]`` or ``[S, N]``, integers ``0..K-1``). They return a stack whose
  ``predict(X)`` gives ``[L, S, N]`` labels.
* ``LinearProbe`` / ``MLPProbe`` are scikit-learn estimators over the same code for one 2-D
  problem, so a probe drops into ``cross_val_score``, ``Pipeline``, ``clone``, ...

Both standardise every feature with the training rows' mean and standard deviation (per layer and
seed). The linear probe minimises the objective of scikit-learn's ``LogisticRegression(C=C)`` on
standardised features, ``mean CE + ||W||^2 / (2 C n)`` (bias not penalised), with a batched
L-BFGS that keeps every problem's own curvature pairs, step and stopping test. It works on the
first seed's z-scores, with an initial inverse Hessian that flattens each layer's leading
principal directions (half the iterations on anisotropic states); its line search costs no
product over the states and starts from the Newton step along the direction; on CPUs with
native bfloat16 it first runs on bfloat16 products, then polishes in float32. The MLP (one ReLU
layer of 512) follows ``MLPClassifier``'s loss, initialisation, Adam and stopping rule. On CPU,
layers are processed in cache-sized chunks; on a GPU all layers and seeds of a condition go in
one pass.

Example:
    >>> import numpy as np
    >>> from probing.probes import LinearProbe
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(200, 16)); y = (X[:, 0] > 0).astype(int)
    >>> LinearProbe().fit(X[:150], y[:150]).score(X[150:], y[150:]) > 0.9
    True
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.utils.validation import check_is_fitted, validate_data

Tensor = torch.Tensor


def resolve_device(device: str) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; anything else is passed to ``torch.device``."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _labels_per_seed(y: Tensor, n_seeds: int, n: int) -> Tensor:
    y = y.long()
    if y.dim() == 1:
        y = y.expand(n_seeds, n)
    if tuple(y.shape) != (n_seeds, n):
        raise ValueError(f"labels have shape {tuple(y.shape)}; expected [{n}] or [{n_seeds}, {n}]")
    return y


def _check_inputs(X: Tensor, train: Tensor, n_classes: int, y: Tensor) -> None:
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


def _preconditioned(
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
        unit = ref.sub_(shift).square_().mean(0).sqrt_()  # 30x faster than Tensor.std here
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


def _folded_logits(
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


def _standardized_layer(X: Tensor, mean: Tensor, scale: Tensor, layer: int) -> Tensor:
    """``[S, N, d]`` float32 z-scores of layer ``layer`` of raw ``X`` under each seed's stats."""
    ref = mean[layer, :1].float()
    shift = (mean[layer] - ref.double()).float()[:, None]  # [S, 1, d], small
    return ((X[layer] - ref)[None] - shift) / scale[layer].float()[:, None]


@dataclass
class LinearStack:
    """Fitted linear probes for ``L`` layers x ``S`` seeds (coefficients in standardised space)."""

    mean: Tensor  # [L, S, d] float64, training mean
    scale: Tensor  # [L, S, d] float64, training std
    coef: Tensor  # [L, S, K, d]
    intercept: Tensor  # [L, S, K]
    n_iter: Tensor  # [L, S] L-BFGS iterations used
    converged: Tensor  # [L, S] False where max_iter ran out
    logits: Tensor | None = None  # [L, S, N, K] logits of the N rows it was fitted on

    def decision_function(self, X: Tensor) -> Tensor:
        """Logits ``[L, S, N, K]`` for raw states ``X`` ``[L, N, d]``."""
        X = X.to(self.coef.device)
        return _folded_logits(X, self.mean, self.scale, self.coef, self.intercept)

    def predict(self, X: Tensor) -> Tensor:
        """Labels ``[L, S, N]`` (``0..K-1``)."""
        return self.decision_function(X).argmax(-1)


class _LinearObjective:
    """Loss and gradient of the linear probes of some layers, all seeds in one pass.

    ``X`` ``[G, N, D]`` holds the preconditioned states, a column of ones (the bias, column
    ``d``) and zero padding up to an aligned width ``D``. Problem (layer, seed) has parameters
    ``V`` ``[K, D]`` (flattened to ``K * D``) and logits ``X V^T``. With the seed's training
    statistics ``mu, sd`` in those coordinates, ``W = V[:, :d] * sd`` and
    ``b = V[:, d] + V[:, :d] mu`` are the coefficients on z-scores, and the penalty
    ``lam/2 ||W||^2`` is ``lam/2 ||sd * V[:, :d]||^2`` (``penalty``: ``lam * sd^2``, 0 on the
    bias and padding).

    Logits are linear in ``V``, so a line search along ``p`` needs one product (``logits(p)``)
    and the gradient one more, however many steps it tries. Logits are kept class-major,
    ``[G, S, K, N]``, where the softmax's reductions over classes vectorise. The products run
    in the dtype of ``X``: on a bfloat16 copy they are several times faster on CPUs with
    AVX512-BF16/AMX and accurate enough to warm-start the float32 problem.
    """

    def __init__(
        self,
        X: Tensor,
        onehot: Tensor,
        weight: Tensor,
        penalty: Tensor,
        basis: tuple[Tensor, Tensor] | None = None,
    ):
        self.X, self.dtype = X, X.dtype
        self.weight = weight  # [S, 1, N]: 1/n_train on training rows, else 0
        self.target = onehot * weight  # [S, K, N]
        self.penalty = penalty  # [G, S, 1, D]
        self.basis, self.shrink = basis if basis is not None else (None, None)
        self._groups: Tensor | None = None

    def _select(self, groups: Tensor) -> tuple[Tensor, Tensor]:
        if self._groups is None or not torch.equal(self._groups, groups):
            self._groups = groups
            full = len(groups) == len(self.X)
            pick = (lambda t: t) if full else (lambda t: t.index_select(0, groups))  # noqa: E731
            self._X = pick(self.X)
            self._pen = pick(self.penalty)
            if self.basis is not None:
                self._basis, self._shrink = pick(self.basis), pick(self.shrink)
        return self._X, self._pen

    def precondition(self, v: Tensor, groups: Tensor) -> Tensor:
        """``P v`` with ``P = I + B diag(shrink) B^T`` on every class's coefficients (``B``: the
        layer's leading principal directions), or ``v`` without a basis."""
        if self.basis is None:
            return v
        self._select(groups)
        B, shrink = self._basis, self._shrink
        V = v.view(v.shape[0], -1, B.shape[1])
        correction = torch.bmm(torch.bmm(V, B).mul_(shrink[:, None]), B.mT)
        return correction.add_(V).view_as(v)

    def logits(self, theta: Tensor, groups: Tensor) -> Tensor:
        """``theta`` ``[G, S, K * D]`` -> logits ``[G, S, K, N]`` (float32)."""
        X, _ = self._select(groups)
        G, N, D = X.shape
        S, K = self.target.shape[:2]
        z = torch.bmm(X, theta.view(G, S * K, D).to(self.dtype).mT)  # [G, N, S * K]
        return torch.empty(G, S * K, N, device=z.device).copy_(z.mT).view(G, S, K, N)

    def cross_entropy(self, z: Tensor) -> Tensor:
        """Mean training cross-entropy ``[G, S]`` (float64) of logits ``z``."""
        s = z - z.amax(2, keepdim=True)  # both terms below are then >= 0: no cancellation
        log_sum = s.exp().sum(2, keepdim=True).log_()
        f64 = torch.float64
        return (log_sum * self.weight).sum((2, 3), dtype=f64) - (s * self.target).sum(
            (2, 3), dtype=f64
        )

    def curvature(self, prob: Tensor, zp: Tensor) -> Tensor:
        """``p^T H p`` ``[G, S]`` of the cross-entropy along a direction whose logits are
        ``zp``, at softmax probabilities ``prob``: the weighted variance of ``zp`` under them."""
        centred = zp - (prob * zp).sum(2, keepdim=True)
        return (
            (prob * centred.square_())
            .sum(2, keepdim=True)
            .mul_(self.weight)
            .sum((2, 3), dtype=torch.float64)
        )

    def scaled(self, v: Tensor, groups: Tensor) -> Tensor:
        """``pen * v`` ``[G, S, M]``: penalty gradient at ``v``; the penalty is ``v . that / 2``."""
        _, pen = self._select(groups)
        G, S, _, D = pen.shape
        return (pen * v.view(G, S, -1, D)).view_as(v)

    def gradient(self, z: Tensor, groups: Tensor) -> tuple[Tensor, Tensor]:
        """Gradient ``[G, S, K * D]`` of the cross-entropy at logits ``z``, and the softmax."""
        X, _ = self._select(groups)
        G, N, D = X.shape
        S, K = self.target.shape[:2]
        e = (z - z.amax(2, keepdim=True)).exp_()
        prob = e.div_(e.sum(2, keepdim=True))
        residual = (prob * self.weight).sub_(self.target)
        grad = torch.bmm(residual.view(G, S * K, N).to(self.dtype), X)
        return grad.float().view(G, S, K * D), prob


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bfloat16 products beat float32 here: CPUs with native BF16 support."""
    return device.type == "cpu" and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return torch.linalg.vecdot(a, b)


def _max_abs(a: Tensor) -> Tensor:
    return a.abs().amax(-1)  # 10x faster than vector_norm(a, inf) here


def _batched_lbfgs(
    obj: _LinearObjective,
    theta: Tensor,
    *,
    max_iter: int,
    gtol: float,
    ftol: float = 1e-9,
    history: int = 5,
    exact: bool = True,
):
    """Minimise independent smooth convex problems ``theta[g, s]`` (``theta``: ``[G, S, M]``).

    ``obj`` gives, for the groups (layers) listed in ``groups``, the linear map to logits, the
    cross-entropy, its gradient and its curvature along a direction at given logits, the
    penalty's gradient (``scaled``) and the initial inverse Hessian (``precondition``). Each
    problem keeps its own curvature pairs, line search (Armijo backtracking from the Newton step
    along the direction) and stopping test (max |gradient| <= ``gtol``, or a relative decrease
    of the loss <= ``ftol``), so the result is that of one L-BFGS run per problem; groups whose
    problems have all stopped are dropped from later evaluations. Trial points of the line
    search, and the next point, reuse the logits of the step direction, so an iteration costs
    two products. With ``exact`` (the final phase, whose stopping test must hold on the
    float32 objective) logits are handled in float64. A failed line search (precision
    exhausted) also stops a problem. Returns ``theta``, its logits, ``n_iter [G, S]`` and
    ``converged [G, S]`` (False only where ``max_iter`` ran out).
    """
    G, S, _ = theta.shape
    device = theta.device
    result = theta.clone()
    n_iter = torch.zeros(G, S, dtype=torch.long, device=device)
    converged = torch.zeros(G, S, dtype=torch.bool, device=device)
    groups = torch.arange(G, device=device)
    x = theta.clone()
    # In float64 the exact phase's line search compares trial points without float32 rounding
    # noise, which stopped it above the optimum (at up to 2.6x gtol in the tests' problems).
    lift = torch.float64 if exact else torch.float32
    z = obj.logits(x, groups).to(lift)
    result_z = torch.empty_like(z)
    px = obj.scaled(x, groups)  # penalty gradient; the penalty is px . x / 2
    penalty = 0.5 * _dot(px, x).double()
    f = obj.cross_entropy(z) + penalty
    g, prob = obj.gradient(z, groups)
    g.add_(px)
    active = _max_abs(g) > gtol
    pairs: list[tuple[Tensor, Tensor, Tensor]] = []  # (s, y, rho); rho = 0 marks a skipped pair
    gamma = torch.ones(G, S, device=device)

    def retire(done: Tensor) -> None:
        result[groups[done]] = x[done]
        result_z[groups[done]] = z[done]
        converged[groups[done]] = ~active[done]

    for _ in range(max_iter):
        alive = active.any(1)
        if not bool(alive.any()):
            break
        if int((~alive).sum()) >= max(1, len(groups) // 10):
            retire(~alive)
            keep = alive.nonzero().squeeze(1)
            state = (x, z, prob, px, penalty, f, g, active, gamma)
            x, z, prob, px, penalty, f, g, active, gamma = (t[keep] for t in state)
            pairs = [(s[keep], yv[keep], rho[keep]) for s, yv, rho in pairs]
            groups = groups[keep]
        q = g.clone()
        alphas = []
        for s, yv, rho in reversed(pairs):
            a = rho * _dot(s, q)
            q.addcmul_(yv, a[..., None], value=-1.0)
            alphas.append(a)
        r = obj.precondition(q, groups).mul_(gamma[..., None])
        for (s, yv, rho), a in zip(pairs, reversed(alphas), strict=True):
            beta = rho * _dot(yv, r)
            r.addcmul_(s, (a - beta)[..., None])
        p = r.neg_()
        gtp = _dot(g, p)
        uphill = gtp >= 0
        if bool(uphill.any()):
            p = torch.where(uphill[..., None], -g, p)
            gtp = _dot(g, p)
        # Along x + t p: logits z + t zp, penalty + t c1 + t^2 c2 (no product per trial).
        zp, pp = obj.logits(p, groups).to(lift), obj.scaled(p, groups)
        c1, c2 = _dot(px, p).double(), 0.5 * _dot(pp, p).double()
        # First trial: the Newton step along p (12-16% fewer iterations than 1 on the benchmark).
        step = (-gtp.double() / (obj.curvature(prob, zp) + 2 * c2).clamp_min(1e-30)).float()
        taken = torch.zeros_like(step)
        new_f = f
        pending = active.clone()
        for _ in range(30):
            t = step.double()
            ft = (
                obj.cross_entropy(torch.addcmul(z, zp, step[..., None, None]))
                + penalty
                + t * (c1 + t * c2)
            )
            ok = pending & (ft <= f + 1e-4 * t * gtp.double())
            taken = torch.where(ok, step, taken)
            new_f = torch.where(ok, ft, new_f)
            pending &= ~ok
            if not bool(pending.any()):
                break
            step = torch.where(pending, step * 0.5, step)
        moved = active & ~pending  # a stopped problem is never pending, so takes no step
        stalled = f - new_f <= ftol * f.abs().clamp_min(1.0)
        s_vec = p.mul_(taken[..., None])
        x.add_(s_vec)
        z = torch.addcmul(z, zp, taken[..., None, None])
        px = torch.addcmul(px, pp, taken[..., None])
        t = taken.double()
        penalty = penalty + t * (c1 + t * c2)
        new_g, prob = obj.gradient(z, groups)
        new_g.add_(px)
        y_vec = new_g - g
        sy = _dot(s_vec, y_vec)
        valid = moved & (sy > 1e-10)
        rho = torch.where(valid, 1.0 / sy.clamp_min(1e-10), torch.zeros_like(sy))
        yy = _dot(y_vec, obj.precondition(y_vec, groups)).clamp_min(1e-30)
        gamma = torch.where(valid, sy / yy, gamma)
        pairs.append((s_vec, y_vec, rho))
        if len(pairs) > history:
            pairs.pop(0)
        n_iter[groups] += moved.long()
        f, g = new_f, new_g
        active = moved & ~stalled & (_max_abs(g) > gtol)
    retire(torch.ones(len(groups), dtype=torch.bool, device=device))
    return result, result_z, n_iter, converged


#: The preconditioner's rank (leading principal directions per layer) and the softmax curvature
#: it assumes along them; neither changes the optimum, only how fast L-BFGS reaches it
#: (measured on the benchmark store: half the iterations at rank 32).
PRECONDITION_RANK = 32
PRECONDITION_CURVATURE = 0.1


def _orthonormal(A: Tensor) -> Tensor:
    """An orthonormal basis of the columns of every ``A`` ``[L, n, k]``: Cholesky QR, twice, in
    float64 (several times faster than ``torch.linalg.qr`` on thin matrices, which is also
    slower on two threads than on one), or Householder QR where the columns are (nearly)
    linearly dependent, e.g. states with few distinct rows."""
    Q = A.double()
    for _ in range(2):
        R, info = torch.linalg.cholesky_ex(Q.mT @ Q, upper=True)
        if bool(info.any()):
            return torch.linalg.qr(A).Q
        Q = torch.linalg.solve_triangular(R, Q, upper=True, left=False)
    return Q.float()


def _principal_basis(X: Tensor, lam: float) -> tuple[Tensor, Tensor] | None:
    """Leading right singular vectors ``B`` ``[L, D, r]`` of every layer of ``X`` and ``shrink``
    ``[L, r]`` such that ``I + B diag(shrink) B^T`` scales the curvature ``c e_i + lam`` along
    direction i down to that of the r-th.

    A randomised range finder (one power iteration, products in ``X``'s dtype, a fixed seed:
    the same basis every run), then Rayleigh-Ritz on the found range.
    """
    r = PRECONDITION_RANK
    L, N, D = X.shape
    if r == 0 or min(N, D) <= 2 * r:
        return None
    generator = torch.Generator(device=X.device).manual_seed(0)

    def times(Q: Tensor) -> Tensor:  # X Q
        return torch.bmm(X, Q.to(X.dtype)).float()

    def times_transposed(Q: Tensor) -> Tensor:  # X^T Q, without a transposed copy of X
        return torch.bmm(Q.mT.to(X.dtype), X).float().mT

    omega = torch.randn(L, N, r + 8, generator=generator, device=X.device)
    Q = _orthonormal(times_transposed(times(times_transposed(omega))))  # [L, D, r + 8]
    XQ = times(Q)
    e, v = torch.linalg.eigh(XQ.mT @ XQ)  # ascending
    basis = torch.bmm(Q, v.flip(-1)[..., :r])
    e = e.flip(-1)[:, :r].clamp_min(0) / N
    c = PRECONDITION_CURVATURE
    return basis, (c * e[:, -1:] + lam) / (c * e + lam) - 1


#: On CPU, layers are solved in chunks whose bfloat16 states fit in about this many bytes
#: (measured on a 2-core Xeon, the benchmark's ``full`` condition, one thread: 1.60 s with
#: 1 layer per chunk, 1.47 s with 2, 1.54 s with 4, 1.93 s with 8).
CPU_CHUNK_BYTES = 12 << 20


def _layers_per_chunk(X: Tensor, requested: int | None) -> int:
    if requested is not None:
        if requested < 1:
            raise ValueError(f"layers_per_chunk must be >= 1, got {requested}")
        return requested
    if X.device.type != "cpu":
        return X.shape[0]
    per_layer = X.shape[1] * X.shape[2] * 2  # bfloat16 states
    return max(1, min(X.shape[0], CPU_CHUNK_BYTES // per_layer))


def _aligned(width: int, multiple: int = 32) -> int:
    return -(-width // multiple) * multiple


def fit_linear_stack(
    X: Tensor,
    y: Tensor,
    train: Tensor,
    n_classes: int,
    *,
    C: float = 1.0,
    tol: float = 1e-4,
    max_iter: int = 1000,
    bf16_warmup: bool | None = None,
    layers_per_chunk: int | None = None,
) -> LinearStack:
    """Fit one multinomial logistic regression per (layer, seed) with a batched L-BFGS.

    Args:
        X: states ``[L, N, d]`` (any float dtype and strides; not modified).
        y: labels ``[N]`` or ``[S, N]`` in ``0..n_classes-1``.
        train: ``[S, N]`` bool, the training rows of each seed.
        n_classes: ``K``.
        C: inverse L2 strength, as in scikit-learn.
        tol: a problem stops when its max |gradient| (mean-loss scale) is below ``tol``.
        max_iter: L-BFGS iterations at most (per phase).
        bf16_warmup: first solve with bfloat16 products, then polish in float32 from there
            (same optimum, fewer float32 passes); None = where bfloat16 is fast (``bf16_is_fast``).
        layers_per_chunk: layers solved together (all seeds of a layer always are); None = all
            on a GPU, a cache-sized chunk on CPU (``CPU_CHUNK_BYTES``). Every problem runs its
            own L-BFGS, so the chunking (like the thread count) changes results only through
            the rounding of the batched products (4 layers of the benchmark store, 1 or 2 per
            chunk: coefficients up to 8% of their scale apart, as two solutions within ``tol``
            may be; 99.6% of predictions equal).

    The returned stack also holds the logits of all ``N`` rows (``logits``), from the final
    float32 evaluation, so predicting the rows it was fitted on costs no further product.
    """
    L, N, d = X.shape
    device = X.device
    train = train.to(device).bool()
    S, K = train.shape[0], n_classes
    y = _labels_per_seed(y.to(device), S, N)
    _check_inputs(X, train, K, y)
    n_train = train.sum(1).float()
    lam = 1.0 / (C * n_train)  # [S]
    onehot = torch.nn.functional.one_hot(y, K).float().transpose(1, 2)  # [S, K, N]
    weight = (train / n_train[:, None]).float()[:, None]  # [S, 1, N]
    warm = bf16_is_fast(device) if bf16_warmup is None else bf16_warmup
    D = _aligned(d + 1)  # features, the bias column, zero padding
    step = _layers_per_chunk(X, layers_per_chunk)
    mean = torch.empty(L, S, d, dtype=torch.float64, device=device)
    scale = torch.empty_like(mean)
    coef = torch.empty(L, S, K, d, device=device)
    intercept = torch.empty(L, S, K, device=device)
    logits = torch.empty(L, S, N, K, device=device)
    n_iter = torch.zeros(L, S, dtype=torch.long, device=device)
    converged = torch.zeros(L, S, dtype=torch.bool, device=device)
    # Buffers reused by every chunk (fresh pages cost as much as a pass over them).
    Xp_all = torch.zeros(min(step, L), N, D, device=device)
    Xp_all[..., d] = 1.0
    Xb_all = Xp_all.to(torch.bfloat16) if warm else None
    for lo in range(0, L, step):
        part = slice(lo, min(L, lo + step))
        G = part.stop - part.start
        Xp = Xp_all[:G]
        Xb = None if Xb_all is None else Xb_all[:G]
        mean[part], scale[part], mu, sd = _preconditioned(X, part, train, Xp, Xb)
        penalty = torch.zeros(G, S, 1, D, device=device)
        penalty[..., :d] = (lam[:, None] * sd.square())[:, :, None]
        theta = torch.zeros(G, S, K * D, device=device)
        if Xb is not None:
            basis = _principal_basis(Xb, float(lam.min()))
            rough = _LinearObjective(Xb, onehot, weight, penalty, basis)
            theta, _, n_iter[part], _ = _batched_lbfgs(
                rough, theta, max_iter=max_iter, gtol=tol, exact=False
            )
        else:
            basis = _principal_basis(Xp, float(lam.min()))
        objective = _LinearObjective(Xp, onehot, weight, penalty, basis)
        theta, z, polish, converged[part] = _batched_lbfgs(
            objective, theta, max_iter=max_iter, gtol=tol
        )
        n_iter[part] += polish
        logits[part] = z.transpose(2, 3)
        V = theta.view(G, S, K, D)
        coef[part] = V[..., :d] * sd[:, :, None, :]
        intercept[part] = V[..., d] + (V[..., :d] * mu[:, :, None, :]).sum(-1)
    return LinearStack(
        mean=mean,
        scale=scale,
        coef=coef,
        intercept=intercept,
        n_iter=n_iter,
        converged=converged,
        logits=logits,
    )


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
            z = _standardized_layer(X, self.mean, self.scale, layer)
            h = torch.relu(torch.baddbmm(self.b1[layer][:, None], z, self.w1[layer]))
            out.append(torch.baddbmm(self.b2[layer][:, None], h, self.w2[layer]))
        return torch.stack(out)

    def predict(self, X: Tensor) -> Tensor:
        """Labels ``[L, S, N]`` (``0..K-1``)."""
        return self.decision_function(X).argmax(-1)


def _glorot(rng: np.random.Generator, fan_in: int, fan_out: int) -> tuple[np.ndarray, np.ndarray]:
    bound = np.sqrt(6.0 / (fan_in + fan_out))  # MLPClassifier's init for ReLU nets
    weight = rng.uniform(-bound, bound, (fan_in, fan_out)).astype(np.float32)
    return weight, rng.uniform(-bound, bound, fan_out).astype(np.float32)


def _epoch_batches(
    rows: Sequence[np.ndarray], rngs: Sequence[np.random.Generator], batch_size: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """One epoch's batches: row indices ``[S, B]`` and row validity ``[S, B]`` per batch.

    Like ``MLPClassifier``: each seed shuffles its own training rows with its own generator and
    cuts them into consecutive batches of ``batch_size`` (the last one shorter). A seed with fewer
    rows has invalid (padding) rows, or no valid row at all, in the last batches.
    """
    order = [rng.permutation(r) for r, rng in zip(rows, rngs, strict=True)]
    longest = max(len(r) for r in rows)
    batches = []
    for start in range(0, longest, batch_size):
        parts = [o[start : start + batch_size] for o in order]
        width = max(len(p) for p in parts)
        idx = np.zeros((len(rows), width), dtype=np.int64)
        valid = np.zeros((len(rows), width), dtype=bool)
        for s, part in enumerate(parts):
            idx[s, : len(part)], valid[s, : len(part)] = part, True
        batches.append((idx, valid))
    return batches


#: On CPU the MLPs are trained in chunks of layers whose weights, gradients and Adam moments
#: take about this many bytes (cache locality; measured 1.5x faster per layer than all at once).
CPU_MLP_CHUNK_BYTES = 128 << 20


def fit_mlp_stack(
    X: Tensor,
    y: Tensor,
    train: Tensor,
    n_classes: int,
    *,
    seeds: Sequence[int],
    layer_ids: Sequence[int],
    hidden: int = 512,
    alpha: float = 1e-4,
    lr: float = 1e-3,
    batch_size: int = 200,
    max_epochs: int = 200,
    tol: float = 1e-4,
    n_iter_no_change: int = 10,
    layers_per_chunk: int | None = None,
    progress: bool = False,
    on_epoch: Callable[[int], None] | None = None,
) -> MLPStack:
    """Fit one ReLU MLP (``hidden`` units) per (layer, seed), all trained together by Adam.

    Each problem follows ``MLPClassifier``: batch-mean cross-entropy plus
    ``alpha / (2 * batch) * ||weights||^2``, Glorot-uniform initialisation, Adam (its bias
    correction), and it stops once its epoch training loss has not improved by ``tol`` for more
    than ``n_iter_no_change`` epochs, or after ``max_epochs``. Stopped problems are frozen; a
    layer whose seeds have all stopped leaves the batch. Initialisation depends on (seed, layer
    id) only and the batch order on the seed only, so a layer's probe does not depend on which
    other layers are trained with it (or on ``layers_per_chunk``).

    Args:
        X, y, train, n_classes: as in ``fit_linear_stack``.
        seeds: one seed per row of ``train``.
        layer_ids: one id per layer of ``X`` (the hidden-state index), used for seeding.
        layers_per_chunk: layers trained together; None = all on a GPU, on CPU as many as fit
            ``CPU_MLP_CHUNK_BYTES``.
        progress: show an epoch progress bar.
        on_epoch: called with the number of finished epochs (e.g. to update an outer bar).
    """
    L, N, d = X.shape
    device = X.device
    train = train.to(device).bool()
    S, K = train.shape[0], n_classes
    if len(seeds) != S or len(layer_ids) != L:
        raise ValueError(f"need {S} seeds and {L} layer ids, got {len(seeds)} and {len(layer_ids)}")
    y = _labels_per_seed(y.to(device), S, N)
    _check_inputs(X, train, K, y)
    if layers_per_chunk is not None and layers_per_chunk < 1:
        raise ValueError(f"layers_per_chunk must be >= 1, got {layers_per_chunk}")
    if layers_per_chunk is None and device.type == "cpu":
        per_layer = S * (d * hidden + hidden * n_classes) * 4 * 4  # weights, grads, 2 moments
        layers_per_chunk = max(1, CPU_MLP_CHUNK_BYTES // per_layer)
    step = min(L, layers_per_chunk or L)
    trainer = _MLPTrainer(
        y, train, K, seeds, hidden, alpha, lr, batch_size, max_epochs, tol, n_iter_no_change
    )
    parts, means, scales = [], [], []
    buffer = torch.empty(step, N, d, device=device)
    for lo in range(0, L, step):
        part = slice(lo, min(L, lo + step))
        Xp = buffer[: part.stop - lo]
        mean, scale, mu, sd = _preconditioned(X, part, train, Xp)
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
    hidden: int
    alpha: float
    lr: float
    batch_size: int
    max_epochs: int
    tol: float
    n_iter_no_change: int

    def fit(self, Xp, mu, sd, layer_ids, progress, on_epoch) -> tuple[Tensor, ...]:
        """Train on preconditioned states ``Xp`` ``[L, N, d]``; returns w1, b1, w2, b2, epochs."""
        from tqdm.auto import tqdm

        L, _, d = Xp.shape
        S, K, H = len(self.seeds), self.n_classes, self.hidden
        device = Xp.device
        y, alpha, lr, tol = self.y, self.alpha, self.lr, self.tol
        # One generator per (seed, layer id) draws that probe's first then second layer.
        init_rngs = [np.random.default_rng([s, 0, lay]) for lay in layer_ids for s in self.seeds]

        def init(fan_in: int, fan_out: int) -> list[Tensor]:
            ws, bs = zip(*(_glorot(rng, fan_in, fan_out) for rng in init_rngs), strict=True)
            return [
                torch.from_numpy(np.stack(ws)).reshape(L, S, fan_in, fan_out).to(device),
                torch.from_numpy(np.stack(bs)).reshape(L, S, fan_out).to(device),
            ]

        params = init(d, H) + init(H, K)  # w1, b1, w2, b2, each [L, S, ...]
        final = [p.clone() for p in params]
        epochs_run = torch.zeros(L, S, dtype=torch.long, device=device)
        moments = [torch.zeros_like(p) for p in params for _ in range(2)]
        steps = torch.zeros(L, S, device=device)
        best = torch.full((L, S), float("inf"), dtype=torch.float64, device=device)
        stall = torch.zeros(L, S, dtype=torch.long, device=device)
        active = torch.ones(L, S, dtype=torch.bool, device=device)
        groups = torch.arange(L, device=device)
        rows = [np.flatnonzero(m) for m in self.train.cpu().numpy()]
        n_train = self.train.sum(1).to(torch.float64)
        shuffle_rngs = [np.random.default_rng([seed, 1]) for seed in self.seeds]
        seed_axis = torch.arange(S, device=device)[:, None]
        beta1, beta2, eps = 0.9, 0.999, 1e-8

        def retire(done: Tensor) -> None:
            for target, p in zip(final, params, strict=True):
                target[groups[done]] = p[done].detach()

        desc = f"mlp layers {layer_ids[0]}-{layer_ids[-1]}"
        bar = tqdm(
            range(self.max_epochs), desc=desc, unit="epoch", leave=False, disable=not progress
        )
        for epoch in bar:
            alive = active.any(1)
            if not bool(alive.any()):
                break
            if int((~alive).sum()) >= max(1, len(groups) // 10):
                retire(~alive)
                keep = alive.nonzero().squeeze(1)
                params = [p[keep] for p in params]
                moments = [m[keep] for m in moments]
                steps, best, stall, active = steps[keep], best[keep], stall[keep], active[keep]
                Xp, mu, sd, groups = Xp[keep], mu[keep], sd[keep], groups[keep]
            G = len(groups)
            epochs_run[groups] += active.long()
            epoch_loss = torch.zeros(G, S, dtype=torch.float64, device=device)
            for idx_np, valid_np in _epoch_batches(rows, shuffle_rngs, self.batch_size):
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
            active &= stall <= self.n_iter_no_change
            if on_epoch is not None:
                on_epoch(epoch + 1)
        bar.close()
        retire(torch.ones(len(groups), dtype=torch.bool, device=device))
        return (*final, epochs_run)


def _adam_steps(params, grads, moments, steps, stepping, lr, beta1, beta2, eps) -> None:
    """One Adam step of every stepping problem (``stepping`` ``[G, S]``; frozen problems keep
    their parameters and moments), as ``MLPClassifier``'s: ``p -= lr sqrt(1 - beta2^t) /
    (1 - beta1^t) m / (sqrt(v) + eps)``, with ``t`` the problem's own step count ``steps``.

    Uses PyTorch's fused Adam kernel (one pass over each tensor; 6x faster than the
    elementwise ops on the MLP's first layer), whose ``eps`` is added after the bias correction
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


def _to_tensor(X: np.ndarray) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(X, dtype=np.float32))


class _ProbeBase(ClassifierMixin, BaseEstimator):
    """Shared scikit-learn plumbing: label encoding, validation, predict/predict_proba."""

    def _encode(self, X, y) -> tuple[np.ndarray, np.ndarray]:
        X, y = validate_data(self, X, y, dtype=(np.float64, np.float32))
        self.classes_, encoded = np.unique(y, return_inverse=True)
        if len(self.classes_) < 2:
            raise ValueError(f"need at least 2 classes to fit a probe, got {self.classes_}")
        return X, encoded

    def _stack_logits(self, X) -> Tensor:  # pragma: no cover - overridden
        raise NotImplementedError

    def decision_function(self, X) -> np.ndarray:
        """Logits ``[n, K]``."""
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=(np.float64, np.float32))
        return self._stack_logits(X)[0, 0].cpu().numpy()

    def predict_proba(self, X) -> np.ndarray:
        logits = torch.from_numpy(self.decision_function(X))
        return torch.softmax(logits.double(), -1).numpy()

    def predict(self, X) -> np.ndarray:
        best = self.decision_function(X).argmax(1)
        return self.classes_[best]


class LinearProbe(_ProbeBase):
    """Multinomial logistic regression ``softmax(W e + b)`` (Eq. 4) on standardised features.

    Same objective as ``make_pipeline(StandardScaler(), LogisticRegression(C=C))``.

    Attributes:
        classes_, mean_, scale_ (training statistics), coef_ ``[K, d]`` and intercept_ ``[K]``
        (standardised space), n_iter_, n_features_in_.
    """

    def __init__(
        self, C: float = 1.0, tol: float = 1e-4, max_iter: int = 1000, device: str = "cpu"
    ):
        self.C = C
        self.tol = tol
        self.max_iter = max_iter
        self.device = device

    def fit(self, X, y) -> LinearProbe:
        X, encoded = self._encode(X, y)
        dev = resolve_device(self.device)
        stack = fit_linear_stack(
            _to_tensor(X)[None].to(dev),
            torch.from_numpy(encoded).to(dev),
            torch.ones(1, len(encoded), dtype=torch.bool, device=dev),
            len(self.classes_),
            C=self.C,
            tol=self.tol,
            max_iter=self.max_iter,
        )
        self.mean_ = stack.mean[0, 0].cpu().numpy()
        self.scale_ = stack.scale[0, 0].cpu().numpy()
        self.coef_ = stack.coef[0, 0].cpu().numpy()
        self.intercept_ = stack.intercept[0, 0].cpu().numpy()
        self.n_iter_ = int(stack.n_iter[0, 0])
        return self

    def _stack_logits(self, X) -> Tensor:
        stack = LinearStack(
            mean=torch.from_numpy(self.mean_)[None, None],
            scale=torch.from_numpy(self.scale_)[None, None],
            coef=torch.from_numpy(self.coef_)[None, None],
            intercept=torch.from_numpy(self.intercept_)[None, None],
            n_iter=torch.tensor([[self.n_iter_]]),
            converged=torch.tensor([[True]]),
        )
        return stack.decision_function(_to_tensor(X)[None])


class MLPProbe(_ProbeBase):
    """One hidden ReLU layer (512 units by default) on standardised features, trained by Adam.

    Loss, initialisation, Adam and the stopping rule follow
    ``MLPClassifier(hidden_layer_sizes=(512,))`` (see ``fit_mlp_stack``).

    Attributes:
        classes_, mean_, scale_, coefs_ (``[d, H]``, ``[H, K]``), intercepts_, n_iter_ (epochs),
        n_features_in_.
    """

    def __init__(
        self,
        hidden: int = 512,
        alpha: float = 1e-4,
        lr: float = 1e-3,
        batch_size: int = 200,
        max_epochs: int = 200,
        tol: float = 1e-4,
        n_iter_no_change: int = 10,
        random_state: int | None = None,
        device: str = "cpu",
    ):
        self.hidden = hidden
        self.alpha = alpha
        self.lr = lr
        self.batch_size = batch_size
        self.max_epochs = max_epochs
        self.tol = tol
        self.n_iter_no_change = n_iter_no_change
        self.random_state = random_state
        self.device = device

    def fit(self, X, y) -> MLPProbe:
        X, encoded = self._encode(X, y)
        dev = resolve_device(self.device)
        stack = fit_mlp_stack(
            _to_tensor(X)[None].to(dev),
            torch.from_numpy(encoded).to(dev),
            torch.ones(1, len(encoded), dtype=torch.bool, device=dev),
            len(self.classes_),
            seeds=[0 if self.random_state is None else int(self.random_state)],
            layer_ids=[0],
            hidden=self.hidden,
            alpha=self.alpha,
            lr=self.lr,
            batch_size=self.batch_size,
            max_epochs=self.max_epochs,
            tol=self.tol,
            n_iter_no_change=self.n_iter_no_change,
        )
        self.mean_ = stack.mean[0, 0].cpu().numpy()
        self.scale_ = stack.scale[0, 0].cpu().numpy()
        self.coefs_ = [stack.w1[0, 0].cpu().numpy(), stack.w2[0, 0].cpu().numpy()]
        self.intercepts_ = [stack.b1[0, 0].cpu().numpy(), stack.b2[0, 0].cpu().numpy()]
        self.n_iter_ = int(stack.n_iter[0, 0])
        return self

    def _stack_logits(self, X) -> Tensor:
        stack = MLPStack(
            mean=torch.from_numpy(self.mean_)[None, None],
            scale=torch.from_numpy(self.scale_)[None, None],
            w1=torch.from_numpy(self.coefs_[0])[None, None],
            b1=torch.from_numpy(self.intercepts_[0])[None, None],
            w2=torch.from_numpy(self.coefs_[1])[None, None],
            b2=torch.from_numpy(self.intercepts_[1])[None, None],
            n_iter=torch.tensor([[self.n_iter_]]),
        )
        return stack.decision_function(_to_tensor(X)[None])
