"""The linear probe (Eq. 4): one multinomial logistic regression per (layer, seed), batched.

Each problem minimises scikit-learn's ``LogisticRegression(C=C)`` objective on standardised
features, ``mean CE + ||W||^2 / (2 C n)`` (bias not penalised), with the batched L-BFGS of
:mod:`probing.probes.lbfgs`. The solver works on the first seed's z-scores plus a bias column, so
the logits of every seed of a layer come from one product; its initial inverse Hessian flattens
each layer's leading principal directions (LLM states are strongly anisotropic), which changes
the path, not the optimum. On CPUs with native bfloat16 it first solves with bfloat16 products,
then polishes in float32 to the same tolerance. On CPU, layers are solved in cache-sized chunks;
on a GPU all layers of a condition go in one pass.

Example:
    >>> import torch
    >>> X = torch.randn(2, 120, 6)                      # 2 layers, 120 rows, 6 features
    >>> y = (X[1, :, 0] > 0).long()                     # decodable at layer 1 only
    >>> train = torch.rand(3, 120) < 0.7                # 3 seeds, their training rows
    >>> stack = fit_linear_stack(X, y, train, n_classes=2)
    >>> stack.coef.shape, stack.predict(X).shape         # [L, S, K, d], [L, S, N]
    (torch.Size([2, 3, 2, 6]), torch.Size([2, 3, 120]))
    >>> bool((stack.predict(X)[1] == y).float().mean() > 0.9)
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from probing.probes.lbfgs import batched_lbfgs
from probing.probes.settings import LinearSettings
from probing.probes.standardize import check_inputs, folded_logits, labels_per_seed, standardize

Tensor = torch.Tensor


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
        return folded_logits(X, self.mean, self.scale, self.coef, self.intercept)

    def predict(self, X: Tensor) -> Tensor:
        """Labels ``[L, S, N]`` (``0..K-1``)."""
        return self.decision_function(X).argmax(-1)


class LinearObjective:
    """Loss and gradient of the linear probes of some layers, all seeds in one pass.

    ``X`` ``[G, N, D]`` holds the preconditioned states, a column of ones (the bias, column
    ``d``) and zero padding up to an aligned width ``D``. Problem (layer, seed) has parameters
    ``V`` ``[K, D]`` (flattened to ``K * D``) and logits ``X V^T``. With the seed's training
    statistics ``mu, sd`` in those coordinates, ``W = V[:, :d] * sd`` and
    ``b = V[:, d] + V[:, :d] mu`` are the coefficients on z-scores, and the penalty
    ``lam/2 ||W||^2`` is ``lam/2 ||sd * V[:, :d]||^2`` (``penalty``: ``lam * sd^2``, 0 on the
    bias and padding).

    With ``centres`` (those ``mu``, ``[G, S, d]``) each seed's initial inverse Hessian is taken
    on its own centred features: ``T P T^T``, with ``T`` the map from the coefficients on
    ``x - mu`` to ``V`` (the bias absorbs ``-V[:, :d] mu``). In the first seed's coordinates
    another seed's features are off-centre, which couples its bias with its coefficients and
    leaves L-BFGS far from the optimum when it stops; the first seed (``mu = 0``) is unchanged.
    (Rescaling by ``sd`` as well would turn ``P``'s principal directions.)

    Logits are linear in ``V``, so a line search along ``p`` needs one product (``logits(p)``)
    and the gradient one more, however many steps it tries. Logits are kept class-major,
    ``[G, S, K, N]``, where the softmax's reductions over classes vectorise. The products run
    in the dtype of ``X``: a bfloat16 copy is accurate enough to warm-start the float32
    problem, and its products are fast on CPUs with native bfloat16 (AVX512-BF16, AMX).
    """

    def __init__(
        self,
        X: Tensor,
        onehot: Tensor,
        weight: Tensor,
        penalty: Tensor,
        basis: tuple[Tensor, Tensor] | None = None,
        centres: Tensor | None = None,
    ):
        self.X, self.dtype = X, X.dtype
        self.weight = weight  # [S, 1, N]: 1/n_train on training rows, else 0
        self.target = onehot * weight  # [S, K, N]
        self.penalty = penalty  # [G, S, 1, D]
        self.basis, self.shrink = basis if basis is not None else (None, None)
        self._groups: Tensor | None = None
        self.centres = None if centres is None else _centres(centres, X.shape[2])
        self._bias = None if centres is None else centres.shape[-1]  # the bias column, d
        # On CPU the parameters go into the products padded with zero rows to a multiple of 8:
        # MKL's products with few columns run faster at such widths (and round alike).
        S, K = onehot.shape[:2]
        width = _aligned(S * K, 8)
        self._padded = None
        if X.device.type == "cpu" and width != S * K:
            self._padded = torch.zeros(X.shape[0], width, X.shape[2], dtype=X.dtype)

    def _select(self, groups: Tensor) -> tuple[Tensor, Tensor]:
        if self._groups is None or not torch.equal(self._groups, groups):
            self._groups = groups
            full = len(groups) == len(self.X)
            pick = (lambda t: t) if full else (lambda t: t.index_select(0, groups))  # noqa: E731
            self._X = pick(self.X)
            self._pen = pick(self.penalty)
            if self.basis is not None:
                self._basis, self._shrink = pick(self.basis), pick(self.shrink)
            if self.centres is not None:
                self._centres = pick(self.centres)
        return self._X, self._pen

    def precondition(self, v: Tensor, groups: Tensor) -> Tensor:
        """``T P T^T v`` with ``P = I + B diag(shrink) B^T`` on every class's coefficients
        (``B``: the layer's leading principal directions; ``P = I`` without a basis) and ``T``
        each seed's centring (identity without ``centres``)."""
        if self.basis is None and self.centres is None:
            return v
        self._select(groups)
        G, S = v.shape[:2]
        V = v.view(G, S, -1, self.X.shape[2])
        if self.centres is not None:  # T^T v: the bias component moves onto the coefficients
            mu, bias = self._centres, self._bias
            V = V - mu * V[..., bias : bias + 1]
        if self.basis is not None:
            B, shrink = self._basis, self._shrink
            V = V.view(G, -1, B.shape[1])
            V = torch.bmm(torch.bmm(V, B).mul_(shrink[:, None]), B.mT).add_(V).view_as(v)
        if self.centres is not None:  # T u: the coefficients shift the bias (V is a new tensor)
            V = V.view(G, S, -1, self.X.shape[2])
            V[..., bias] -= (V * mu).sum(-1)
        return V.reshape_as(v)

    def logits(self, theta: Tensor, groups: Tensor) -> Tensor:
        """``theta`` ``[G, S, K * D]`` -> logits ``[G, S, K, N]`` (float32)."""
        X, _ = self._select(groups)
        G, N, D = X.shape
        S, K = self.target.shape[:2]
        V = theta.view(G, S * K, D)
        if self._padded is not None:
            V = self._padded[:G]
            V[:, : S * K].copy_(theta.view(G, S * K, D))
        z = torch.bmm(X, V.to(self.dtype).mT)[..., : S * K]  # [G, N, S * K]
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


def _centres(mu: Tensor, width: int) -> Tensor:
    """``mu`` ``[G, S, d]`` as ``[G, S, 1, width]``, 0 on the bias and padding columns."""
    G, S, d = mu.shape
    out = torch.zeros(G, S, 1, width, device=mu.device)
    out[..., 0, :d] = mu
    return out


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bfloat16 products beat float32 here: CPUs with native BF16 support."""
    return device.type == "cpu" and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())



#: The preconditioner's rank (leading principal directions per layer) and the softmax curvature
#: it assumes along them; neither changes the optimum, only how fast L-BFGS reaches it.
PRECONDITION_RANK = 32
PRECONDITION_CURVATURE = 0.1


def _orthonormal(A: Tensor) -> Tensor:
    """An orthonormal basis of the columns of every ``A`` ``[L, n, k]``: Cholesky QR, twice, in
    float64 (two thin matrix products instead of a sequential factorisation), or Householder
    QR where the columns are (nearly) linearly dependent, e.g. states with few distinct rows."""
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


#: On CPU, layers are solved in chunks whose bfloat16 states fit in about this many bytes, so a
#: chunk stays in cache across the solver's iterations.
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
    settings: LinearSettings | None = None,
    *,
    layers_per_chunk: int | None = None,
) -> LinearStack:
    """Fit one multinomial logistic regression per (layer, seed) with a batched L-BFGS.

    Args:
        X: states ``[L, N, d]`` (any float dtype and strides; not modified).
        y: labels ``[N]`` or ``[S, N]`` in ``0..n_classes-1``.
        train: ``[S, N]`` bool, the training rows of each seed.
        n_classes: ``K``.
        settings: the hyper-parameters (default ``LinearSettings()``): ``C``, the inverse L2
            strength as in scikit-learn; ``tol``, a problem stops when its max |gradient|
            (mean-loss scale) is below it; ``max_iter``, L-BFGS iterations at most (per phase);
            ``bf16_warmup``, first solve with bfloat16 products, then polish in float32 from
            there (same optimum, fewer float32 passes), None = where bfloat16 is fast
            (``bf16_is_fast``).
        layers_per_chunk: layers solved together (all seeds of a layer always are); None = all
            on a GPU, a cache-sized chunk on CPU (``CPU_CHUNK_BYTES``). Every problem runs its
            own L-BFGS, so the chunking (like the thread count) changes results only through
            the rounding of the batched products, as two solutions within ``tol`` may differ.

    The returned stack also holds the logits of all ``N`` rows (``logits``), from the final
    float32 evaluation, so predicting the rows it was fitted on costs no further product.
    """
    settings = settings or LinearSettings()
    tol, max_iter, bf16_warmup = settings.tol, settings.max_iter, settings.bf16_warmup
    L, N, d = X.shape
    device = X.device
    train = train.to(device).bool()
    S, K = train.shape[0], n_classes
    y = labels_per_seed(y.to(device), S, N)
    check_inputs(X, train, K, y)
    n_train = train.sum(1).float()
    lam = 1.0 / (settings.C * n_train)  # [S]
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
        mean[part], scale[part], mu, sd = standardize(X, part, train, Xp, Xb)
        penalty = torch.zeros(G, S, 1, D, device=device)
        penalty[..., :d] = (lam[:, None] * sd.square())[:, :, None]
        theta = torch.zeros(G, S, K * D, device=device)
        if Xb is not None:
            basis = _principal_basis(Xb, float(lam.min()))
            rough = LinearObjective(Xb, onehot, weight, penalty, basis, mu)
            theta, _, n_iter[part], _ = batched_lbfgs(
                rough, theta, max_iter=max_iter, gtol=tol, exact=False
            )
        else:
            basis = _principal_basis(Xp, float(lam.min()))
        objective = LinearObjective(Xp, onehot, weight, penalty, basis, mu)
        theta, z, polish, converged[part] = batched_lbfgs(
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
