"""The grasp packet of Eq. (2): where to act on a task's part, and the surface normal there.

For a task class ``c`` the dense outputs collapse to ``g_c = (p_c, n_c)``:

* the mask ``{M_c > tau}`` (the class's own sigmoid map, so overlapping classes are kept);
* the part: the connected component of the mask (8-connectivity: pixels touching at an edge or
  a corner) with the largest probability mass, the sum of ``M_c`` over its pixels (ties: the
  larger component, then the first in row-major order). A mask of several blobs (a real part
  and texture false positives, Sec. 7.2) is not averaged into one point between them;
* the centroid ``u_c``: the pixel of the part nearest the mean of the part's pixel coordinates.
  The plain mean can fall off a non-convex part (a mug's handle ring, scissor loops); the
  nearest pixel always lies on the part and equals the mean for a convex, symmetric part;
* ``p_c = Z(u_c) K^-1 (u, v, 1)^T`` in the OpenCV camera frame (metres), with ``u`` the column
  and ``v`` the row of the pixel. Where ``Z(u_c)`` is a hole (0), the median of the valid depth
  of the part's pixels in a square window around ``u_c`` is used, the window growing from 3x3
  up to ``(2 max_radius + 1)^2``;
* ``n_c = N(u_c)``, renormalised; where it is a 0 vector (an invalid target), the normalised
  mean of the valid normals of the part's pixels in the same growing window.

An empty mask gives a packet with ``found=False`` and a message saying why.

Without the camera's intrinsics, :func:`default_camera` gives Kinect v1's scaled to the image
(:func:`default_intrinsics`). They stay isotropic (``fx = fy``) only for a 4:3 image; for any
other aspect (a square 512 x 512 gets fx 420, fy 560) a point from them would be silently
skewed, so the rule of both ``segment predict`` and ``affprobe act`` is: no 3-D point for such an
image, and a note saying why and that ``--intrinsics`` gives one.

Example:
    >>> import numpy as np
    >>> from segmentation.grasp import grasp_packet
    >>> probs = np.zeros((7, 5, 5)); probs[1, 1:4, 1:4] = 0.9           # a cut part
    >>> depth = np.full((5, 5), 0.75, np.float32)
    >>> normals = np.zeros((3, 5, 5)); normals[2] = -1.0
    >>> packet = grasp_packet(probs, "cut", depth=depth, intrinsics=(525, 525, 2, 2),
    ...                       normals=normals)
    >>> packet.pixel, packet.point, packet.normal
    ((2, 2), (0.0, 0.0, 0.75), (0.0, 0.0, -1.0))
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from affprobe.taxonomy import AFFORDANCES, NUM_AFFORDANCES, affordance_id
from affprobe.umd import KINECT_V1, UMD_HEIGHT, UMD_WIDTH, Intrinsics
from segmentation.config import DEFAULT_TAU

DEFAULT_MAX_RADIUS = 7
#: How far ``fx / fy`` of the Kinect v1 defaults scaled to an image may be from 1: beyond it the
#: image is not 4:3 and, without ``--intrinsics``, its packets get no 3-D point.
ISOTROPY_TOLERANCE = 0.01


@dataclass(frozen=True)
class GraspPacket:
    """``g_c = (p_c, n_c)`` for one task class, with how it was obtained."""

    task: str
    class_id: int
    found: bool
    mask_pixels: int
    components: int = 0  # connected components of the mask (8-connectivity)
    part_pixels: int = 0  # pixels of the component the packet is on
    pixel: tuple[int, int] | None = None  # (u, v) = (column, row)
    point: tuple[float, float, float] | None = None  # metres, OpenCV camera frame
    normal: tuple[float, float, float] | None = None  # unit, towards the camera
    depth: float | None = None  # Z used for the point, metres
    depth_source: str | None = None  # "pixel" or "window-median"
    message: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def intrinsics_tuple(intrinsics: Any) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` from an object with those attributes, a 4-sequence or a 3x3 K."""
    if all(hasattr(intrinsics, k) for k in ("fx", "fy", "cx", "cy")):
        return tuple(float(getattr(intrinsics, k)) for k in ("fx", "fy", "cx", "cy"))
    arr = np.asarray(intrinsics, dtype=np.float64)
    if arr.shape == (3, 3):
        return float(arr[0, 0]), float(arr[1, 1]), float(arr[0, 2]), float(arr[1, 2])
    if arr.shape == (4,):
        return tuple(float(x) for x in arr)
    raise ValueError(
        f"intrinsics: expected fx, fy, cx, cy (or a 3x3 matrix), got shape {list(arr.shape)}"
    )


def default_intrinsics(height: int, width: int) -> Intrinsics:
    """Kinect v1 intrinsics, scaled to a frame that is not 640 x 480 (per axis)."""
    if (height, width) == (UMD_HEIGHT, UMD_WIDTH):
        return KINECT_V1
    return KINECT_V1.scaled(width / UMD_WIDTH, height / UMD_HEIGHT)


def default_camera(height: int, width: int) -> tuple[tuple[float, float, float, float], str,
                                                     str | None]:
    """The intrinsics used without ``--intrinsics``: Kinect v1 scaled to the image, where they
    came from, and why no 3-D point is given (None for a 4:3 image, where they stay isotropic).

    >>> default_camera(240, 320)[2] is None
    True
    >>> default_camera(512, 512)[2]
    'no --intrinsics and the image is not 4:3 (512x512): the Kinect v1 defaults would be \
anisotropic (fx 420, fy 560); pass --intrinsics FX,FY,CX,CY for a 3-D point'
    """
    k = intrinsics_tuple(default_intrinsics(height, width))
    source = f"default: Kinect v1 (525, 525, 320, 240) for 640x480, scaled to {width}x{height}"
    if abs(k[0] / k[1] - 1.0) <= ISOTROPY_TOLERANCE:
        return k, source, None
    note = (f"no --intrinsics and the image is not 4:3 ({width}x{height}): the Kinect v1 "
            f"defaults would be anisotropic (fx {k[0]:.4g}, fy {k[1]:.4g}); pass --intrinsics "
            "FX,FY,CX,CY for a 3-D point")
    return k, f"{source} (anisotropic: no 3-D point)", note


def mask_centroid(mask: np.ndarray) -> tuple[int, int]:
    """The mask pixel ``(u, v)`` nearest the mean of the mask's pixel coordinates.

    Ties go to the first such pixel in row-major order.
    """
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        raise ValueError("mask_centroid: the mask is empty")
    d2 = (rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2
    k = int(np.argmin(d2))
    return int(cols[k]), int(rows[k])


#: 8-connectivity: pixels touching at an edge or a corner belong to one component.
CONNECTIVITY = np.ones((3, 3), dtype=bool)


def mask_components(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """Component ids [H, W] (0 off the mask, 1.. in row-major order of first pixel) and count,
    with 8-connectivity."""
    labels, count = ndimage.label(np.asarray(mask, dtype=bool), structure=CONNECTIVITY)
    return labels, int(count)


def heaviest_component(mask: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, int]:
    """The component of ``mask`` with the largest sum of ``weights`` over its pixels (ties: the
    most pixels, then the lowest id) as a bool mask, and the number of components.

    >>> mask = np.array([[1, 1, 0, 0, 1], [1, 1, 0, 0, 0]], bool)
    >>> weights = np.array([[0.6, 0.6, 0, 0, 0.99], [0.6, 0.6, 0, 0, 0]])
    >>> part, count = heaviest_component(mask, weights)
    >>> part.astype(int).tolist(), count
    ([[1, 1, 0, 0, 0], [1, 1, 0, 0, 0]], 2)
    """
    labels, count = mask_components(mask)
    if count == 0:
        raise ValueError("heaviest_component: the mask is empty")
    ids = np.arange(1, count + 1)
    mass = ndimage.sum_labels(np.asarray(weights, dtype=np.float64), labels, ids)
    size = np.bincount(labels.ravel(), minlength=count + 1)[1:]
    best = int(np.lexsort((-ids, size, mass))[-1]) + 1  # largest mass, then size, then first
    return labels == best, count


def _window(shape: tuple[int, int], u: int, v: int, r: int) -> tuple[slice, slice]:
    rows = slice(max(v - r, 0), min(v + r + 1, shape[0]))
    return rows, slice(max(u - r, 0), min(u + r + 1, shape[1]))


def robust_depth(
    depth: np.ndarray, u: int, v: int, mask: np.ndarray, max_radius: int = DEFAULT_MAX_RADIUS
) -> tuple[float | None, str | None]:
    """``Z(u, v)``, or the median valid depth of mask pixels in the smallest window that has one."""
    z = float(depth[v, u])
    if z > 0 and np.isfinite(z):
        return z, "pixel"
    for r in range(1, max_radius + 1):
        win = _window(depth.shape, u, v, r)
        values = depth[win][mask[win] & (depth[win] > 0) & np.isfinite(depth[win])]
        if values.size:
            return float(np.median(values)), "window-median"
    return None, None


def _normal_at(normals_hw3: np.ndarray, u: int, v: int, mask: np.ndarray, max_radius: int):
    n = normals_hw3[v, u].astype(np.float64)
    if np.linalg.norm(n) > 1e-6:
        return n / np.linalg.norm(n)
    for r in range(1, max_radius + 1):
        win = _window(mask.shape, u, v, r)
        patch = normals_hw3[win].reshape(-1, 3).astype(np.float64)
        valid = mask[win].ravel() & (np.linalg.norm(patch, axis=1) > 1e-6)
        if valid.any():
            mean = patch[valid].sum(axis=0)
            if np.linalg.norm(mean) > 1e-6:
                return mean / np.linalg.norm(mean)
    return None


def _as_hw3(normals: Any, shape: tuple[int, int]) -> np.ndarray:
    arr = np.asarray(normals, dtype=np.float32)
    if arr.shape == (3, *shape):
        return np.moveaxis(arr, 0, -1)
    if arr.shape == (*shape, 3):
        return arr
    raise ValueError(
        f"normals: expected [3, {shape[0]}, {shape[1]}] or [{shape[0]}, {shape[1]}, 3] to match "
        f"the probability maps, got {list(arr.shape)}"
    )


def grasp_packet(
    probabilities: Any,
    task: str | int,
    *,
    depth: Any | None = None,
    intrinsics: Any | None = None,
    normals: Any | None = None,
    tau: float = DEFAULT_TAU,
    max_radius: int = DEFAULT_MAX_RADIUS,
) -> GraspPacket:
    """The grasp packet of ``task`` (a name such as ``"cut"`` or a label id 1..7).

    Args:
        probabilities: sigmoid maps ``[7, H, W]`` (channel k is label k + 1).
        depth: ``[H, W]`` metres, 0 where invalid; without it the packet has no point.
        intrinsics: ``(fx, fy, cx, cy)``, an object with those fields, or K; for this image's
            pixel grid (after any crop).
        normals: ``[3, H, W]`` or ``[H, W, 3]`` unit normals; without it, no normal.
        tau: the mask threshold (strict, as in Eq. 3).
        max_radius: largest half-width of the window searched around a depth or normal hole.
    """
    probs = np.asarray(probabilities, dtype=np.float32)
    if probs.ndim != 3 or probs.shape[0] != NUM_AFFORDANCES:
        raise ValueError(
            f"probabilities: expected [{NUM_AFFORDANCES}, H, W], got {list(probs.shape)}"
        )
    class_id = affordance_id(task) if isinstance(task, str) else int(task)
    if not 1 <= class_id <= NUM_AFFORDANCES:
        raise ValueError(f"task: expected a class id in 1..{NUM_AFFORDANCES}, got {class_id}")
    name = AFFORDANCES[class_id - 1]
    shape = probs.shape[1:]
    channel = probs[class_id - 1]
    mask = channel > tau
    count = int(mask.sum())
    if count == 0:
        return GraspPacket(
            name,
            class_id,
            False,
            0,
            message=f"no pixel of {name!r} above tau={tau:g} "
            f"(highest probability {float(channel.max()):.3f}); no grasp packet",
        )
    part, components = heaviest_component(mask, channel)
    u, v = mask_centroid(part)
    notes = []
    point = z = source = None
    if depth is None or intrinsics is None:
        notes.append("no depth or intrinsics given: the 3-D point needs depth")
    else:
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != shape:
            raise ValueError(f"depth: expected shape {list(shape)}, got {list(depth.shape)}")
        z, source = robust_depth(depth, u, v, part, max_radius)
        if z is None:
            notes.append(f"no valid depth on the mask within {max_radius} px of the centroid")
        else:
            fx, fy, cx, cy = intrinsics_tuple(intrinsics)
            point = (z * (u - cx) / fx, z * (v - cy) / fy, z)
    normal = None
    if normals is None:
        notes.append("no normals given")
    else:
        n = _normal_at(_as_hw3(normals, shape), u, v, part, max_radius)
        if n is None:
            notes.append(f"no valid normal on the mask within {max_radius} px of the centroid")
        else:
            normal = tuple(float(x) for x in n)
    return GraspPacket(
        name,
        class_id,
        True,
        count,
        components=components,
        part_pixels=int(part.sum()),
        pixel=(u, v),
        point=None if point is None else tuple(float(x) for x in point),
        normal=normal,
        depth=z,
        depth_source=source,
        message="; ".join(notes),
    )


def grasp_packets(
    probabilities: Any,
    tasks: list[str] | None = None,
    **kwargs: Any,
) -> list[GraspPacket]:
    """Packets for ``tasks``; by default for every class whose mask is not empty."""
    probs = np.asarray(probabilities, dtype=np.float32)
    tau = kwargs.get("tau", DEFAULT_TAU)
    if tasks is None:
        if probs.ndim != 3 or probs.shape[0] != NUM_AFFORDANCES:
            raise ValueError(
                f"probabilities: expected [{NUM_AFFORDANCES}, H, W], got {list(probs.shape)}"
            )
        tasks = [AFFORDANCES[k] for k in range(NUM_AFFORDANCES) if (probs[k] > tau).any()]
    return [grasp_packet(probs, task, **kwargs) for task in tasks]
