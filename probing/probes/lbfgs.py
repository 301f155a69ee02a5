"""A batched L-BFGS: many independent smooth convex problems solved in lockstep.

Every problem keeps its own curvature pairs, line search and stopping test, so the result is
that of one L-BFGS run per problem, not one run on their sum; groups of problems (layers) whose
problems have all stopped leave the batch (:class:`probing.probes.batching.ActiveGroups`). The
objective (:class:`Objective`) maps parameters to logits linearly, so a line search needs no
product over the states: the direction's logits are computed once, and every trial step reuses
them.

Example:
    >>> import torch
    >>> from probing.probes.linear import LinearObjective
    >>> X = torch.randn(1, 40, 4); X[..., 3] = 1.0              # 1 layer, 40 rows, bias column
    >>> y = (X[0, :, 0] > 0).long()[None]                        # 1 seed
    >>> onehot = torch.nn.functional.one_hot(y, 2).float().transpose(1, 2)
    >>> weight = torch.full((1, 1, 40), 1 / 40)
    >>> penalty = torch.full((1, 1, 1, 4), 1 / 40); penalty[..., 3] = 0
    >>> objective = LinearObjective(X, onehot, weight, penalty)
    >>> theta, logits, n_iter, converged = batched_lbfgs(
    ...     objective, torch.zeros(1, 1, 8), max_iter=100, gtol=1e-6)
    >>> bool(converged.all()), logits.shape
    (True, torch.Size([1, 1, 2, 40]))
"""

from __future__ import annotations

from typing import Protocol

import torch

from probing.probes.batching import ActiveGroups

Tensor = torch.Tensor


class Objective(Protocol):
    """What :func:`batched_lbfgs` needs of an objective over groups ``[G, S, ...]`` of problems."""

    def logits(self, theta: Tensor, groups: Tensor) -> Tensor: ...

    def cross_entropy(self, z: Tensor) -> Tensor: ...

    def gradient(self, z: Tensor, groups: Tensor) -> tuple[Tensor, Tensor]: ...

    def curvature(self, prob: Tensor, zp: Tensor) -> Tensor: ...

    def scaled(self, v: Tensor, groups: Tensor) -> Tensor: ...

    def precondition(self, v: Tensor, groups: Tensor) -> Tensor: ...


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return torch.linalg.vecdot(a, b)


def _max_abs(a: Tensor) -> Tensor:
    return a.abs().amax(-1)


def batched_lbfgs(
    obj: Objective,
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
    batch = ActiveGroups(G, device)
    groups = batch.ids
    x = theta.clone()
    # In float64 the exact phase's line search compares trial points without float32 rounding
    # noise, which can stop it above the optimum.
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

    def results() -> list[tuple[Tensor, Tensor]]:
        return [(result, x), (result_z, z), (converged, ~active)]

    for _ in range(max_iter):
        alive = active.any(1)
        if not bool(alive.any()):
            break
        state = [x, z, prob, px, penalty, f, g, active, gamma, *(t for pair in pairs for t in pair)]
        state = batch.drop(alive, results(), state)
        x, z, prob, px, penalty, f, g, active, gamma = state[:9]
        pairs = [(state[i], state[i + 1], state[i + 2]) for i in range(9, len(state), 3)]
        groups = batch.ids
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
        # First trial: the Newton step along p (from the softmax's curvature, cheap in logits).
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
    batch.finish(results())
    return result, result_z, n_iter, converged
