"""Analytic ray casting of simple solids, vectorised over rays (numpy, float64).

A :class:`Convex` solid is the intersection of constraints (:class:`Slab`, :class:`Quadric`) in
its own frame: a box is three slabs, a capped cylinder a quadric and a slab, a hemisphere a
quadric and a half-space. A :class:`Difference` is a convex solid minus another one: shells
(cups, bowls), rings (scissor handles). :func:`cast` returns, for every ray ``o + t d``, the
first hit ``t``, the outward unit normal there and which part (and which surface) was hit.

Example:
    >>> ball = Convex((Quadric((0.1, 0.1, 0.1)),), Pose.at((0, 0, 1)))
    >>> hits = cast([Part(ball, 1)], np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))
    >>> round(float(hits.t[0]), 6), hits.normal[0].tolist()
    (0.9, [0.0, 0.0, -1.0])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

INF = np.inf


def rotation(axis: Sequence[float], angle: float) -> np.ndarray:
    """Rotation matrix about ``axis`` by ``angle`` radians (right-handed)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


@dataclass(frozen=True)
class Pose:
    """Rigid transform from a local frame to its parent: ``p_parent = R p_local + t``."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @staticmethod
    def at(t: Sequence[float], R: np.ndarray | None = None) -> Pose:
        return Pose(np.eye(3) if R is None else np.asarray(R, dtype=np.float64),
                    np.asarray(t, dtype=np.float64))

    def then(self, outer: Pose) -> Pose:
        """This transform followed by ``outer`` (``outer`` maps this pose's parent further)."""
        return Pose(outer.R @ self.R, outer.R @ self.t + outer.t)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return rotate(points, self.R) + self.t

    def to_local(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return rotate(o - self.t, self.R.T), rotate(d, self.R.T)


def rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for row vectors ``v`` [N, 3] (einsum: much faster than BLAS for 3x3)."""
    return np.einsum("ij,kj->ik", v, R)


def rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of [N, 3] arrays; either may be a single row [1, 3]."""
    if a.shape[0] == 1:
        return b @ a[0]
    if b.shape[0] == 1:
        return a @ b[0]
    return np.einsum("ij,ij->i", a, b)


def _empty(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.full(n, INF), np.full(n, -INF)


@dataclass(frozen=True)
class Slab:
    """``lo <= u . p <= hi`` for a unit direction ``u`` (either bound may be infinite)."""

    u: tuple[float, float, float]
    lo: float
    hi: float

    def interval(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(self.u, dtype=np.float64)
        s, v = o @ u, d @ u
        parallel = v == 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (self.lo - s) / v, (self.hi - s) / v
        t_in, t_out = np.minimum(t1, t2), np.maximum(t1, t2)
        inside = np.broadcast_to((s >= self.lo) & (s <= self.hi), v.shape)
        t_in[parallel] = np.where(inside[parallel], -INF, INF)
        t_out[parallel] = np.where(inside[parallel], INF, -INF)
        return t_in, t_out

    def normal(self, p: np.ndarray) -> np.ndarray:
        u = np.asarray(self.u, dtype=np.float64)
        s = p @ u
        sign = np.where(np.abs(s - self.hi) <= np.abs(s - self.lo), 1.0, -1.0)
        return sign[:, None] * u

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(self.u, dtype=np.float64)
        lo, hi = np.full(3, -INF), np.full(3, INF)
        axis = int(np.argmax(np.abs(u)))
        if np.abs(u[axis]) == 1.0 and np.count_nonzero(u) == 1:
            a, b = sorted((self.lo * u[axis], self.hi * u[axis]))
            lo[axis], hi[axis] = a, b
        return lo, hi


def box(half: Sequence[float]) -> tuple[Slab, Slab, Slab]:
    """Constraints of an axis-aligned box centred at the origin with half-sizes ``half``."""
    axes = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    return tuple(Slab(axes[i], -half[i], half[i]) for i in range(3))  # type: ignore[return-value]


def half_space(normal: Sequence[float], offset: float) -> Slab:
    """``n . p <= offset`` for the unit outward normal ``n``."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    return Slab((float(n[0]), float(n[1]), float(n[2])), -INF, offset)


@dataclass(frozen=True)
class Quadric:
    """``sum_i ((p_i - c_i) / r_i)^2 <= 1`` over the finite radii ``r`` (inf: unbounded axis).

    Three finite radii make an ellipsoid, two an elliptic cylinder along the third axis.
    """

    radii: tuple[float, float, float]
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def _inv(self) -> np.ndarray:
        r = np.asarray(self.radii, dtype=np.float64)
        return np.where(np.isinf(r), 0.0, 1.0 / r)

    def interval(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inv = self._inv()
        oo = (o - np.asarray(self.centre)) * inv
        dd = d * inv
        a = rowdot(dd, dd)
        b = rowdot(oo, dd)
        c = np.broadcast_to(rowdot(oo, oo) - 1.0, a.shape)
        disc = b * b - a * c
        t_in, t_out = _empty(len(d))
        hit = (disc >= 0) & (a > 0)
        root = np.sqrt(disc[hit])
        t_in[hit] = (-b[hit] - root) / a[hit]
        t_out[hit] = (-b[hit] + root) / a[hit]
        axial = (a == 0) & (c <= 0)  # parallel to the axis of a cylinder, inside it
        t_in[axial], t_out[axial] = -INF, INF
        return t_in, t_out

    def normal(self, p: np.ndarray) -> np.ndarray:
        inv = self._inv()
        return (p - np.asarray(self.centre)) * inv * inv

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        r, c = np.asarray(self.radii, dtype=np.float64), np.asarray(self.centre)
        return c - r, c + r


Constraint = Slab | Quadric


@dataclass(frozen=True)
class Interval:
    """Where each ray is inside a convex solid, with the outward normals at both ends."""

    t_in: np.ndarray
    n_in: np.ndarray | None
    t_out: np.ndarray
    n_out: np.ndarray | None


@dataclass(frozen=True)
class Convex:
    """Intersection of ``constraints`` given in the frame that ``pose`` maps to the parent."""

    constraints: tuple[Constraint, ...]
    pose: Pose = field(default_factory=Pose)

    def moved(self, outer: Pose) -> Convex:
        return Convex(self.constraints, self.pose.then(outer))

    def interval(self, o: np.ndarray, d: np.ndarray, entry_normals: bool = True,
                 exit_normals: bool = False) -> Interval:
        """Entry and exit of each ray, with the normals asked for (``None`` otherwise)."""
        lo, ld = self.pose.to_local(o, d)
        spans = [c.interval(lo, ld) for c in self.constraints]
        enters = np.stack([s[0] for s in spans])
        exits = np.stack([s[1] for s in spans])
        which_in, which_out = enters.argmax(0), exits.argmin(0)
        t_in = np.take_along_axis(enters, which_in[None], 0)[0]
        t_out = np.take_along_axis(exits, which_out[None], 0)[0]
        finite = t_in <= t_out
        lo = np.broadcast_to(lo, ld.shape)

        def normals_at(t: np.ndarray, which: np.ndarray) -> np.ndarray:
            n = np.zeros_like(ld)
            for k, constraint in enumerate(self.constraints):
                m = finite & (which == k) & np.isfinite(t)
                if m.any():
                    n[m] = constraint.normal(lo[m] + t[m, None] * ld[m])
            return _unit(rotate(n, self.pose.R))

        return Interval(
            np.where(finite, t_in, INF),
            normals_at(t_in, which_in) if entry_normals else None,
            np.where(finite, t_out, -INF),
            normals_at(t_out, which_out) if exit_normals else None,
        )

    def corners(self) -> np.ndarray:
        """The 8 corners (parent frame) of a box bounding the solid."""
        lo, hi = np.full(3, -INF), np.full(3, INF)
        for constraint in self.constraints:
            c_lo, c_hi = constraint.extent()
            lo, hi = np.maximum(lo, c_lo), np.minimum(hi, c_hi)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError("an unbounded solid cannot be a visible part")
        grid = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                         for z in (lo[2], hi[2])])
        return self.pose.apply(grid)


@dataclass(frozen=True)
class Difference:
    """``outer`` minus ``inner`` (both convex); ``inner`` may be unbounded (a hole)."""

    outer: Convex
    inner: Convex

    def moved(self, outer: Pose) -> Difference:
        return Difference(self.outer.moved(outer), self.inner.moved(outer))

    def corners(self) -> np.ndarray:
        return self.outer.corners()


Solid = Convex | Difference


@dataclass(frozen=True)
class Part:
    """A solid with the affordance label of its outer surface and of its inner one.

    ``inner_label`` is the label of the surface carved by a :class:`Difference` (a cup's
    cavity); ``None`` means the same as ``label``. ``material`` indexes the scene's materials.
    """

    solid: Solid
    label: int
    inner_label: int | None = None
    material: int = 0

    def moved(self, pose: Pose) -> Part:
        return Part(self.solid.moved(pose), self.label, self.inner_label, self.material)


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def first_entry(
    solid: Solid, o: np.ndarray, d: np.ndarray, t_min: float, normals: bool = True
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """First ``t > t_min`` on each ray inside ``solid``: t (inf: none), the outward normal
    there (``None`` unless ``normals``), and whether it is on the carved (inner) surface."""
    if isinstance(solid, Convex):
        a = solid.interval(o, d, entry_normals=normals)
        start = np.maximum(a.t_in, t_min)
        t = np.where(start <= a.t_out, start, INF)
        return t, a.n_in, np.zeros(len(d), dtype=bool)
    a = solid.outer.interval(o, d, entry_normals=normals)
    b = solid.inner.interval(o, d, entry_normals=False, exit_normals=normals)
    start = np.maximum(a.t_in, t_min)
    in_a = start <= a.t_out
    in_b = (b.t_in <= start) & (start <= b.t_out)
    through = in_a & in_b & (b.t_out < a.t_out)  # enters the carved space, meets its wall
    t = np.where(in_a & ~in_b, start, np.where(through, b.t_out, INF))
    normal = np.where(through[:, None], -b.n_out, a.n_in) if normals else None
    return t, normal, through


@dataclass(frozen=True)
class Hits:
    """Per ray: ``t`` (inf: miss), unit ``normal``, ``part`` index (-1: miss), ``inner`` surface."""

    t: np.ndarray
    normal: np.ndarray
    part: np.ndarray
    inner: np.ndarray


def bounding_sphere(parts: Sequence[Part]) -> tuple[np.ndarray, float]:
    """Centre and radius of a sphere holding every part."""
    corners = np.concatenate([p.solid.corners() for p in parts])
    centre = (corners.min(0) + corners.max(0)) / 2
    return centre, float(np.linalg.norm(corners - centre, axis=1).max())


def _sphere_rays(o: np.ndarray, d: np.ndarray, centre: np.ndarray, radius: float,
                 t_min: float) -> np.ndarray:
    """Indices of the rays that pass through the sphere beyond ``t_min``."""
    oc = o - centre
    a = rowdot(d, d)
    b = rowdot(oc, d)
    c = rowdot(oc, oc) - radius * radius
    disc = b * b - a * c
    return np.flatnonzero((disc >= 0) & ((-b + np.sqrt(np.maximum(disc, 0))) / a > t_min))


def cast(parts: Sequence[Part], o: np.ndarray, d: np.ndarray, t_min: float = 0.0,
         normals: bool = True) -> Hits:
    """Nearest hit of each ray ``o + t d`` (t > t_min) among ``parts``.

    ``d`` is [N, 3]; ``o`` is [N, 3] or one shared origin [1, 3]. ``normals=False`` skips
    the normals (left 0), e.g. for shadow rays.

    Each part only traces the rays through its bounding sphere, so a small object in a large
    frame costs little.
    """
    n = len(d)
    shared = len(o) == 1  # one origin for all rays (a camera): never expanded
    t = np.full(n, INF)
    normal = np.zeros((n, 3))
    part = np.full(n, -1, dtype=np.int64)
    inner = np.zeros(n, dtype=bool)
    if not parts:
        return Hits(t, normal, part, inner)
    near = np.arange(n) if len(parts) == 1 else _sphere_rays(o, d, *bounding_sphere(parts), t_min)
    so, sd = (o if shared else o[near]), d[near]
    for index, p in enumerate(parts):
        sel = near[_sphere_rays(so, sd, *bounding_sphere([p]), t_min)]
        if sel.size == 0:
            continue
        ti, ni, ii = first_entry(p.solid, o if shared else o[sel], d[sel], t_min, normals)
        closer = ti < t[sel]
        rows = sel[closer]
        t[rows], part[rows], inner[rows] = ti[closer], index, ii[closer]
        if ni is not None:
            normal[rows] = ni[closer]
    return Hits(t, normal, part, inner)
