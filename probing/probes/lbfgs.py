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

from dataclasses import dataclass, field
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
    # In float64 the exact phase's line search compares trial points without float32 rounding
    # noise, which can stop it above the optimum.
    lift = torch.float64 if exact else torch.float32
    state = _start(obj, theta.clone(), batch.ids, lift, gtol)
    result_z = torch.empty_like(state.z)

    def results() -> list[tuple[Tensor, Tensor]]:
        return [(result, state.x), (result_z, state.z), (converged, ~state.active)]

    for _ in range(max_iter):
        alive = state.active.any(1)
        if not bool(alive.any()):
            break
        state.restore(batch.drop(alive, results(), state.tensors()))
        groups = batch.ids
        line = _line(obj, state, groups, lift)
        taken, new_f, pending = _line_search(obj, state, line)
        moved = state.active & ~pending  # a stopped problem is never pending, so takes no step
        stalled = state.f - new_f <= ftol * state.f.abs().clamp_min(1.0)
        _move(obj, state, line, taken, moved, groups, history)
        n_iter[groups] += moved.long()
        state.f = new_f
        state.active = moved & ~stalled & (_max_abs(state.g) > gtol)
    batch.finish(results())
    return result, result_z, n_iter, converged


@dataclass
class _State:
    """The problems still in the batch: the point ``x``, its logits ``z`` and softmax ``prob``,
    the penalty's gradient ``px`` and value, the loss ``f``, the gradient ``g``, which problems
    still run (``active``), the initial inverse-Hessian scale ``gamma`` and the curvature pairs
    ``(s, y, rho)`` (``rho = 0`` marks a skipped pair)."""

    x: Tensor
    z: Tensor
    prob: Tensor
    px: Tensor
    penalty: Tensor
    f: Tensor
    g: Tensor
    active: Tensor
    gamma: Tensor
    pairs: list[tuple[Tensor, Tensor, Tensor]] = field(default_factory=list)

    def tensors(self) -> list[Tensor]:
        """Every tensor of the state, in the order :meth:`restore` reads them."""
        pairs = (t for pair in self.pairs for t in pair)
        return [self.x, self.z, self.prob, self.px, self.penalty, self.f, self.g, self.active,
                self.gamma, *pairs]

    def restore(self, tensors: list[Tensor]) -> None:
        """The state from :meth:`tensors`' list (after groups left the batch)."""
        (self.x, self.z, self.prob, self.px, self.penalty, self.f, self.g, self.active,
         self.gamma) = tensors[:9]
        self.pairs = [(tensors[i], tensors[i + 1], tensors[i + 2])
                      for i in range(9, len(tensors), 3)]


def _start(obj: Objective, x: Tensor, groups: Tensor, lift: torch.dtype, gtol: float) -> _State:
    """The state at the starting point ``x`` (the solver's own copy: it is updated in place)."""
    z = obj.logits(x, groups).to(lift)
    px = obj.scaled(x, groups)  # penalty gradient; the penalty is px . x / 2
    penalty = 0.5 * _dot(px, x).double()
    f = obj.cross_entropy(z) + penalty
    g, prob = obj.gradient(z, groups)
    g.add_(px)
    active = _max_abs(g) > gtol
    gamma = torch.ones(x.shape[:2], device=x.device)
    return _State(x, z, prob, px, penalty, f, g, active, gamma)


@dataclass
class _Line:
    """The search line ``x + t p`` of one iteration: along it the logits are ``z + t zp``, the
    penalty gradient ``px + t pp`` and the penalty ``penalty + t c1 + t^2 c2`` (no product per
    trial); ``gtp`` is the slope ``g . p`` and ``step`` the first trial."""

    p: Tensor
    gtp: Tensor
    zp: Tensor
    pp: Tensor
    c1: Tensor
    c2: Tensor
    step: Tensor


def _direction(obj: Objective, state: _State, groups: Tensor) -> tuple[Tensor, Tensor]:
    """The L-BFGS direction ``p`` (two-loop recursion; steepest descent where it points uphill)
    and its slope ``g . p``."""
    g, pairs = state.g, state.pairs
    q = g.clone()
    alphas = []
    for s, yv, rho in reversed(pairs):
        a = rho * _dot(s, q)
        q.addcmul_(yv, a[..., None], value=-1.0)
        alphas.append(a)
    r = obj.precondition(q, groups).mul_(state.gamma[..., None])
    for (s, yv, rho), a in zip(pairs, reversed(alphas), strict=True):
        beta = rho * _dot(yv, r)
        r.addcmul_(s, (a - beta)[..., None])
    p = r.neg_()
    gtp = _dot(g, p)
    uphill = gtp >= 0
    if bool(uphill.any()):
        p = torch.where(uphill[..., None], -g, p)
        gtp = _dot(g, p)
    return p, gtp


def _line(obj: Objective, state: _State, groups: Tensor, lift: torch.dtype) -> _Line:
    """The search line of this iteration: two products (its logits and penalty gradient)."""
    p, gtp = _direction(obj, state, groups)
    zp, pp = obj.logits(p, groups).to(lift), obj.scaled(p, groups)
    c1, c2 = _dot(state.px, p).double(), 0.5 * _dot(pp, p).double()
    # First trial: the Newton step along p (from the softmax's curvature, cheap in logits).
    step = (-gtp.double() / (obj.curvature(state.prob, zp) + 2 * c2).clamp_min(1e-30)).float()
    return _Line(p, gtp, zp, pp, c1, c2, step)


def _line_search(obj: Objective, state: _State, line: _Line) -> tuple[Tensor, Tensor, Tensor]:
    """Armijo backtracking from the Newton step, every problem on its own: the step ``taken``
    (0 where none), the loss there, and the problems still ``pending`` (no step found)."""
    f, z, penalty, gtp = state.f, state.z, state.penalty, line.gtp
    step = line.step
    taken = torch.zeros_like(step)
    new_f = f
    pending = state.active.clone()
    for _ in range(30):
        t = step.double()
        ft = (
            obj.cross_entropy(torch.addcmul(z, line.zp, step[..., None, None]))
            + penalty
            + t * (line.c1 + t * line.c2)
        )
        ok = pending & (ft <= f + 1e-4 * t * gtp.double())
        taken = torch.where(ok, step, taken)
        new_f = torch.where(ok, ft, new_f)
        pending &= ~ok
        if not bool(pending.any()):
            break
        step = torch.where(pending, step * 0.5, step)
    return taken, new_f, pending


def _move(obj: Objective, state: _State, line: _Line, taken: Tensor, moved: Tensor,
          groups: Tensor, history: int) -> None:
    """Step to ``x + taken p``: the new logits, penalty and gradient from the line's, and the
    new curvature pair (skipped where the step did not move or ``s . y`` is not positive)."""
    s_vec = line.p.mul_(taken[..., None])
    state.x.add_(s_vec)
    state.z = torch.addcmul(state.z, line.zp, taken[..., None, None])
    state.px = torch.addcmul(state.px, line.pp, taken[..., None])
    t = taken.double()
    state.penalty = state.penalty + t * (line.c1 + t * line.c2)
    new_g, state.prob = obj.gradient(state.z, groups)
    new_g.add_(state.px)
    y_vec = new_g - state.g
    sy = _dot(s_vec, y_vec)
    valid = moved & (sy > 1e-10)
    rho = torch.where(valid, 1.0 / sy.clamp_min(1e-10), torch.zeros_like(sy))
    yy = _dot(y_vec, obj.precondition(y_vec, groups)).clamp_min(1e-30)
    state.gamma = torch.where(valid, sy / yy, state.gamma)
    state.pairs.append((s_vec, y_vec, rho))
    if len(state.pairs) > history:
        state.pairs.pop(0)
    state.g = new_g
