"""The 17 UMD tool categories as labelled assemblies of simple solids.

Object frame: metres, ``z`` up, the table at ``z = 0``, the tool's length along ``x`` with the
functional end towards ``+x``. Each builder draws its sizes and materials from an instance's
random generator and labels every part with the affordance that
:data:`affprobe.taxonomy.CATEGORY_AFFORDANCES` gives its category.

Example:
    >>> model = build_object("mug", np.random.default_rng(0))
    >>> sorted({p.label for p in model.parts} | {p.inner_label for p in model.parts} - {None})
    [1, 4, 7]
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from affprobe.synth_geometry import (
    INF,
    Convex,
    Difference,
    Part,
    Pose,
    Quadric,
    Slab,
    box,
    half_space,
    rotation,
)
from affprobe.taxonomy import AFFORDANCE_IDS, check_category

GRASP, CUT, SCOOP, CONTAIN, POUND, SUPPORT, WRAP = (
    AFFORDANCE_IDS[a]
    for a in ("grasp", "cut", "scoop", "contain", "pound", "support", "wrap-grasp")
)
X, Y, Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Material:
    """Lambert + Blinn-Phong surface: ``albedo`` RGB in [0, 1], highlight strength and size."""

    albedo: tuple[float, float, float]
    specular: float
    shininess: float


@dataclass(frozen=True)
class ObjectModel:
    """Parts in the object frame, their materials, and camera azimuths (object frame, radians)
    from which every labelled part is visible (``None``: any)."""

    parts: tuple[Part, ...]
    materials: tuple[Material, ...]
    azimuth_range: tuple[float, float] | None = None


# Solids.


def rod(p0: Sequence[float], p1: Sequence[float], r1: float, r2: float | None = None) -> Convex:
    """Elliptic cylinder from ``p0`` to ``p1``; ``r1`` across (horizontal), ``r2`` up."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    z = axis / length
    side = np.cross(Z, z)
    x = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-9 else np.array(X)
    y = np.cross(z, x)
    r2 = r1 if r2 is None else r2
    return Convex((Quadric((r1, r2, INF)), Slab(Z, 0.0, length)),
                  Pose.at(p0, np.stack([x, y, z], axis=1)))


def block(centre: Sequence[float], half: Sequence[float], yaw: float = 0.0,
          cuts: Sequence[Slab] = ()) -> Convex:
    """Box with half-sizes ``half``, turned by ``yaw`` about z, trimmed by local half-spaces."""
    return Convex((*box(half), *cuts), Pose.at(centre, rotation(Z, yaw)))


def cup_shell(radius: float, height: float, wall: float, base: float,
              centre: Sequence[float] = (0.0, 0.0, 0.0)) -> Difference:
    """Upright open cylinder: outer surface, rim, and the cavity above a floor ``base`` thick."""
    inner = radius - wall
    return Difference(
        Convex((Quadric((radius, radius, INF)), Slab(Z, 0.0, height)), Pose.at(centre)),
        Convex((Quadric((inner, inner, INF)), Slab(Z, base, INF)), Pose.at(centre)),
    )


def bowl_shell(rx: float, ry: float, depth: float, wall: float,
               centre: Sequence[float] = (0.0, 0.0, 0.0), cuts: Sequence[Slab] = ()) -> Difference:
    """Half-ellipsoid shell, bottom at the local origin, opening up at ``z = depth``."""
    mid = (0.0, 0.0, depth)
    return Difference(
        Convex((Quadric((rx, ry, depth), mid), Slab(Z, -INF, depth), *cuts), Pose.at(centre)),
        Convex((Quadric((rx - wall, ry - wall, depth - wall), mid),), Pose.at(centre)),
    )


def ring(centre: Sequence[float], a: float, b: float, width: float, half_thickness: float,
         R: np.ndarray | None = None) -> Difference:
    """Flat elliptic ring (semi-axes ``a``, ``b`` in its local x-y plane) with a through-hole."""
    pose = Pose.at(centre, R)
    return Difference(
        Convex((Quadric((a, b, INF)), Slab(Z, -half_thickness, half_thickness)), pose),
        Convex((Quadric((a - width, b - width, INF)),), pose),
    )


def trough(length: float, radius: float, wall: float) -> Difference:
    """Half-cylinder scoop along x, closed at x = 0, open at the top and at x = length."""
    mid = (0.0, 0.0, radius)
    inner = radius - wall
    return Difference(
        Convex((Quadric((INF, radius, radius), mid), Slab(X, 0.0, length), Slab(Z, -INF, radius))),
        Convex((Quadric((INF, inner, inner), mid), Slab(X, wall, INF))),
    )


def point_cuts(tip_x: float, half_width: float, sharpness: float) -> tuple[Slab, Slab]:
    """Two half-spaces that taper a flat part to a point at ``(tip_x, 0)``."""
    cuts = []
    for side in (1.0, -1.0):
        n = np.array([half_width, side * sharpness, 0.0])
        n /= np.linalg.norm(n)
        cuts.append(half_space(n, float(n[0] * tip_x)))
    return cuts[0], cuts[1]


# Materials.

_HANDLE_COLOURS = (
    (0.08, 0.08, 0.09), (0.55, 0.34, 0.17), (0.72, 0.12, 0.10), (0.12, 0.28, 0.62),
    (0.16, 0.48, 0.22), (0.88, 0.72, 0.12), (0.90, 0.45, 0.12), (0.45, 0.45, 0.47),
    (0.86, 0.86, 0.84),
)
_CERAMIC_COLOURS = (
    (0.92, 0.92, 0.90), (0.80, 0.20, 0.18), (0.20, 0.40, 0.70), (0.30, 0.60, 0.40),
    (0.95, 0.80, 0.30), (0.60, 0.35, 0.60), (0.25, 0.25, 0.28), (0.95, 0.60, 0.50),
)


def _jitter(rng: np.random.Generator, colour: Sequence[float], amount: float = 0.06):
    c = np.clip(np.asarray(colour) + rng.uniform(-amount, amount, 3), 0.02, 0.98)
    return (float(c[0]), float(c[1]), float(c[2]))


def plastic(rng: np.random.Generator) -> Material:
    colour = _HANDLE_COLOURS[rng.integers(len(_HANDLE_COLOURS))]
    return Material(_jitter(rng, colour), float(rng.uniform(0.1, 0.35)),
                    float(rng.uniform(10, 40)))


def metal(rng: np.random.Generator) -> Material:
    grey = float(rng.uniform(0.45, 0.8))
    return Material(_jitter(rng, (grey, grey, grey * 1.02), 0.03), float(rng.uniform(0.5, 0.9)),
                    float(rng.uniform(30, 90)))


def ceramic(rng: np.random.Generator) -> Material:
    colour = _CERAMIC_COLOURS[rng.integers(len(_CERAMIC_COLOURS))]
    return Material(_jitter(rng, colour), float(rng.uniform(0.3, 0.6)),
                    float(rng.uniform(20, 60)))


def wood(rng: np.random.Generator) -> Material:
    return Material(_jitter(rng, (0.55, 0.36, 0.2), 0.08), float(rng.uniform(0.05, 0.2)), 12.0)


def handle_material(rng: np.random.Generator) -> Material:
    return wood(rng) if rng.random() < 0.3 else plastic(rng)


# Builders: each returns (parts, materials, azimuth range). Material 0 is the handle's.

_FRONT = (-np.deg2rad(110), np.deg2rad(110))  # cameras that see a handle sticking out along +x


def _knife(rng: np.random.Generator) -> ObjectModel:
    s = rng.uniform(0.85, 1.15)
    hl, hw, hh = 0.11 * s, rng.uniform(0.009, 0.013), rng.uniform(0.007, 0.01)
    bl, bw = rng.uniform(0.11, 0.2) * s, rng.uniform(0.018, 0.035)
    blade = block((bl / 2, 0.0, 0.0015), (bl / 2, bw / 2, 0.0012),
                  cuts=point_cuts(bl / 2, bw / 2, rng.uniform(0.02, 0.06)))
    return ObjectModel(
        (Part(rod((-hl, 0, hh), (0.005, 0, hh), hw, hh), GRASP, material=0),
         Part(blade, CUT, material=1)),
        (handle_material(rng), metal(rng)),
    )


def _saw(rng: np.random.Generator) -> ObjectModel:
    s = rng.uniform(0.85, 1.15)
    hl, hw, ht = 0.12 * s, 0.045 * s, rng.uniform(0.01, 0.014)
    handle = Difference(
        block((-hl / 2, 0.0, ht), (hl / 2, hw, ht)),
        Convex((Quadric((hl * 0.3, hw * 0.45, INF), (-hl * 0.45, hw * 0.05, 0.0)),)),
    )
    bl, bh = rng.uniform(0.22, 0.34) * s, rng.uniform(0.035, 0.055)
    taper = half_space((rng.uniform(0.05, 0.15), 1.0, 0.0), 0.0)
    blade = block((bl / 2, 0.0, 0.001), (bl / 2, bh, 0.0008),
                  cuts=(Slab(Y, -INF, bh * 0.6 + 0.0), taper))
    return ObjectModel(
        (Part(handle, GRASP, material=0),
         Part(blade.moved(Pose.at((0.0, bh * 0.2, 0.0))), CUT, material=1)),
        (handle_material(rng), metal(rng)),
    )


def _scissor_like(rng: np.random.Generator, shears: bool) -> ObjectModel:
    s = rng.uniform(0.85, 1.15)
    opening = np.deg2rad(rng.uniform(4, 14))
    bl = (rng.uniform(0.07, 0.1) if shears else rng.uniform(0.06, 0.09)) * s
    bw = 0.012 if shears else 0.008
    parts = []
    for k, side in enumerate((1.0, -1.0)):
        z = 0.004 + 0.003 * k
        blade = block((bl / 2, 0.0, 0.0), (bl / 2, bw / 2, 0.0012),
                      cuts=point_cuts(bl / 2, bw / 2, 0.03))
        parts.append(Part(blade.moved(Pose.at((0.0, 0.0, z), rotation(Z, side * opening / 2))),
                          CUT, material=1))
        end = np.array([-0.05 * s, side * 0.025 * s, 0.005])
        if shears:
            tip = np.array([-0.17 * s, side * 0.05 * s, 0.011])
            parts.append(Part(rod((0.0, 0.0, 0.011), tip, 0.013, 0.011), GRASP, material=0))
        else:
            a, b = rng.uniform(0.018, 0.026) * s, rng.uniform(0.013, 0.018) * s
            centre = end + np.array([-a * 0.6, side * b * 0.3, 0.0])
            parts.append(Part(ring(centre, a, b, 0.006, 0.004), GRASP, material=0))
            parts.append(Part(rod((0.0, 0.0, 0.005), centre + [a * 0.6, 0, 0], 0.005, 0.004),
                              GRASP, material=0))
    return ObjectModel(tuple(parts), (plastic(rng), metal(rng)))


def _hammer_like(rng: np.random.Generator, kind: str) -> ObjectModel:
    s = rng.uniform(0.85, 1.15)
    hl = rng.uniform(0.2, 0.3) * s if kind != "tenderizer" else rng.uniform(0.13, 0.18) * s
    if kind == "mallet":
        radius, width = rng.uniform(0.028, 0.042), rng.uniform(0.08, 0.12)
        head = rod((0.02, -width / 2, radius), (0.02, width / 2, radius), radius)
        h = radius
    elif kind == "hammer":
        h = rng.uniform(0.012, 0.017)
        head = block((0.012, 0.0, h), (0.015, rng.uniform(0.045, 0.06), h))
    else:
        h = rng.uniform(0.015, 0.022)
        head = block((0.025, 0.0, h), (0.028, rng.uniform(0.028, 0.04), h))
    handle = rod((-hl, 0.0, h), (0.0, 0.0, h), rng.uniform(0.011, 0.016), rng.uniform(0.009, 0.013))
    head_material = metal(rng) if kind != "mallet" else plastic(rng)
    return ObjectModel((Part(handle, GRASP, material=0), Part(head, POUND, material=1)),
                       (handle_material(rng), head_material))


def _spoon_like(rng: np.random.Generator, kind: str) -> ObjectModel:
    s = rng.uniform(0.85, 1.15)
    if kind == "spoon":
        rx, ry, depth = 0.035 * s, 0.022 * s, rng.uniform(0.008, 0.013)
        head = bowl_shell(rx, ry, depth, 0.0015, (rx, 0.0, 0.0))
        handle = rod((-0.13 * s, 0.0, 0.003), (0.004, 0.0, depth - 0.002), 0.008, 0.003)
        label = SCOOP
    elif kind == "trowel":
        rx, ry, depth = 0.075 * s, 0.045 * s, rng.uniform(0.012, 0.02)
        head = bowl_shell(rx, ry, depth, 0.002, (rx, 0.0, 0.0),
                          cuts=point_cuts(rx, ry * 0.8, rng.uniform(0.04, 0.08)))
        handle = rod((-0.12 * s, 0.0, 0.014), (0.0, 0.0, depth), 0.015, 0.013)
        label = SCOOP
    elif kind == "ladle":
        r, depth = rng.uniform(0.045, 0.06) * s, rng.uniform(0.035, 0.05) * s
        head = bowl_shell(r, r, depth, 0.002, (r, 0.0, 0.0))
        rise = np.deg2rad(rng.uniform(8, 20))
        length = rng.uniform(0.15, 0.2) * s
        tip = (-length * np.cos(rise), 0.0, depth + length * np.sin(rise))
        handle = rod((0.004, 0.0, depth - 0.003), tip, 0.008, 0.004)
        label = CONTAIN
    elif rng.random() < 0.5:  # ice-cream style scoop
        r = rng.uniform(0.024, 0.032) * s
        head = bowl_shell(r, r, r, 0.002, (r, 0.0, 0.0))
        handle = rod((-0.12 * s, 0.0, 0.012), (0.003, 0.0, r - 0.004), 0.012, 0.011)
        label = SCOOP
    else:  # flour scoop
        r = rng.uniform(0.03, 0.045) * s
        head = trough(rng.uniform(0.08, 0.12) * s, r, 0.002)
        handle = rod((-0.1 * s, 0.0, r), (0.001, 0.0, r), 0.011)
        label = SCOOP
    head_material = metal(rng) if rng.random() < 0.6 else plastic(rng)
    return ObjectModel((Part(handle, GRASP, material=0), Part(head, label, material=1)),
                       (handle_material(rng), head_material))


def _support(rng: np.random.Generator, kind: str) -> ObjectModel:
    s = rng.uniform(0.85, 1.15)
    if kind == "shovel":
        bl, bw = rng.uniform(0.11, 0.15) * s, rng.uniform(0.08, 0.11) * s
        cuts = point_cuts(bl, bw / 2, rng.uniform(0.03, 0.08))
        neck = 0.06 * s
    else:
        bl, bw = rng.uniform(0.07, 0.1) * s, rng.uniform(0.05, 0.08) * s
        cuts = ()
        neck = 0.07 * s
    blade = block((neck + bl / 2, 0.0, 0.0012), (bl / 2, bw / 2, 0.001), cuts=cuts)
    rise = 0.018
    parts = (
        Part(rod((-0.12 * s, 0.0, rise), (0.0, 0.0, rise), 0.014, 0.012), GRASP, material=0),
        Part(rod((-0.002, 0.0, rise), (neck + 0.01, 0.0, 0.0025), 0.005, 0.003), GRASP,
             material=1),
        Part(blade, SUPPORT, material=1),
    )
    return ObjectModel(parts, (handle_material(rng), metal(rng)))


def _container(rng: np.random.Generator, kind: str) -> ObjectModel:
    if kind == "bowl":
        r, depth = rng.uniform(0.06, 0.09), rng.uniform(0.035, 0.055)
        foot = 0.006
        parts = (
            Part(bowl_shell(r, r, depth, 0.004, (0.0, 0.0, foot)), CONTAIN, material=0),
            Part(cup_shell(r * 0.35, foot + 0.004, 0.004, foot), CONTAIN, material=0),
        )
        return ObjectModel(parts, (ceramic(rng),))
    if kind == "pot":
        r, h = rng.uniform(0.075, 0.11), rng.uniform(0.06, 0.1)
        body = Part(cup_shell(r, h, 0.003, 0.004), CONTAIN, material=1)
        if rng.random() < 0.5:  # saucepan: one long handle
            handle = rod((r - 0.002, 0.0, h - 0.012), (r + rng.uniform(0.13, 0.18), 0.0, h + 0.02),
                         0.013, 0.008)
            return ObjectModel((body, Part(handle, WRAP, material=0)),
                               (handle_material(rng), metal(rng)), _FRONT)
        a, b = 0.022, 0.032
        handles = tuple(
            Part(ring((side * (r + a - 0.004), 0.0, h - 0.012), a, b, 0.008, 0.004), WRAP,
                 material=0)
            for side in (1.0, -1.0)
        )
        return ObjectModel((body, *handles), (handle_material(rng), metal(rng)))
    r, h = rng.uniform(0.033, 0.045), rng.uniform(0.075, 0.11)
    wall = rng.uniform(0.003, 0.005)
    outer = WRAP if kind == "cup" else GRASP
    parts = [Part(cup_shell(r, h, wall, 0.006), outer, inner_label=CONTAIN, material=0)]
    if kind == "cup":
        return ObjectModel(tuple(parts), (ceramic(rng),))
    a, b = rng.uniform(0.02, 0.028), min(rng.uniform(0.028, 0.036), h / 2 - 0.006)
    upright = rotation(X, np.pi / 2)  # ring in the x-z plane
    parts.append(Part(ring((r - wall / 2 + a, 0.0, h * 0.55), a, b, 0.008, 0.006, upright),
                      WRAP, material=1))
    material = ceramic(rng)
    return ObjectModel(tuple(parts), (material, material), _FRONT)


_BUILDERS: dict[str, Callable[[np.random.Generator], ObjectModel]] = {
    "bowl": lambda rng: _container(rng, "bowl"),
    "cup": lambda rng: _container(rng, "cup"),
    "hammer": lambda rng: _hammer_like(rng, "hammer"),
    "knife": _knife,
    "ladle": lambda rng: _spoon_like(rng, "ladle"),
    "mallet": lambda rng: _hammer_like(rng, "mallet"),
    "mug": lambda rng: _container(rng, "mug"),
    "pot": lambda rng: _container(rng, "pot"),
    "saw": _saw,
    "scissors": lambda rng: _scissor_like(rng, shears=False),
    "scoop": lambda rng: _spoon_like(rng, "scoop"),
    "shears": lambda rng: _scissor_like(rng, shears=True),
    "shovel": lambda rng: _support(rng, "shovel"),
    "spoon": lambda rng: _spoon_like(rng, "spoon"),
    "tenderizer": lambda rng: _hammer_like(rng, "tenderizer"),
    "trowel": lambda rng: _spoon_like(rng, "trowel"),
    "turner": lambda rng: _support(rng, "turner"),
}


def build_object(category: str, rng: np.random.Generator) -> ObjectModel:
    """The labelled parts of one instance of ``category``, its sizes and colours from ``rng``."""
    return _BUILDERS[check_category(category)](rng)
