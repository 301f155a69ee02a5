"""Surface normals from depth (Sec. 4.3, Eq. 15) and an audit of that supervision.

Depth Z (metres, 0 = no reading) is median-filtered over valid pixels only (holes stay holes and
never leak into valid pixels), back-projected as ``P(u, v) = Z K^-1 (u, v, 1)``, differentiated
and crossed: ``N ∝ -dP/du x dP/dv``, oriented towards the camera (``<N, P> < 0``). Central
differences are used where both neighbours are usable, a one-sided difference where only one is,
and a neighbour is unusable when it has no depth or lies across a depth jump larger than
``max_jump`` times the depth (an occlusion edge, not a surface). Pixels without a usable
neighbour on each axis get the 0 vector and ``valid = False``.

Example:
    >>> depth = np.full((48, 64), 0.8, np.float32)   # a wall 0.8 m in front of the camera
    >>> normals, valid = normals_from_depth(depth, Intrinsics(52.5, 52.5, 31.5, 23.5))
    >>> normals.shape, bool(valid.all()), np.allclose(normals, (0.0, 0.0, -1.0))
    ((48, 64, 3), True, True)
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from affprobe.umd import Intrinsics, UMDDataset
from segmentation.config import (
    DEFAULT_MAX_JUMP,
    DEFAULT_MEDIAN,
    AuditConfig,
    check_intrinsics,
    configure,
)


def backproject(depth: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """3-D points [H, W, 3] (float64, camera frame) of every pixel; 0 where depth is 0."""
    height, width = depth.shape
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    z = depth.astype(np.float64)
    x = (u - intrinsics.cx) / intrinsics.fx * z
    y = (v - intrinsics.cy) / intrinsics.fy * z
    return np.stack([x, y, z], axis=-1)


def median_filter_depth(depth: np.ndarray, size: int = DEFAULT_MEDIAN) -> np.ndarray:
    """Median of the valid depths in a ``size`` x ``size`` window, at valid pixels only.

    Invalid pixels (0) stay 0 and are left out of every window, so holes are frozen: no
    geometry is invented inside them and their zeros do not pull valid depths down. An even
    number of valid neighbours gives the mean of the two middle values. ``size`` 0 or 1 is a
    no-op.
    """
    _check_depth(depth)
    if size <= 1:
        return depth.astype(np.float32, copy=True)
    if size % 2 == 0:
        raise ValueError(f"median filter size must be odd, got {size}")
    r = size // 2
    valid = depth > 0
    padded = np.pad(np.where(valid, depth, np.inf).astype(np.float32), r, constant_values=np.inf)
    windows = np.sort(sliding_window_view(padded, (size, size)).reshape(*depth.shape, -1), axis=-1)
    count = np.isfinite(windows).sum(axis=-1)  # >= 1 at every valid pixel (itself)
    lo = np.take_along_axis(windows, np.maximum(count - 1, 0)[..., None] // 2, axis=-1)[..., 0]
    hi = np.take_along_axis(windows, (count // 2)[..., None], axis=-1)[..., 0]
    out = np.where(valid, 0.5 * (lo + hi), 0.0)
    return out.astype(np.float32)


def normals_from_depth(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    median: int = DEFAULT_MEDIAN,
    max_jump: float = DEFAULT_MAX_JUMP,
) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals [H, W, 3] (float32, 0 where invalid) and their validity [H, W] (bool)."""
    z = median_filter_depth(depth, median)
    points = backproject(z, intrinsics)
    valid = z > 0
    du = _derivative(points, z, valid, axis=1, max_jump=max_jump)
    dv = _derivative(points, z, valid, axis=0, max_jump=max_jump)
    normals = -np.cross(du, dv)
    norm = np.linalg.norm(normals, axis=-1)
    ok = valid & np.isfinite(norm) & (norm > 0)
    normals = np.where(ok[..., None], normals / np.where(ok, norm, 1.0)[..., None], 0.0)
    facing_away = np.einsum("hwc,hwc->hw", normals, points) > 0
    normals[facing_away] *= -1.0
    return normals.astype(np.float32), ok


def _derivative(
    points: np.ndarray, z: np.ndarray, valid: np.ndarray, axis: int, max_jump: float
) -> np.ndarray:
    """dP along ``axis`` per pixel: central, else one-sided, else NaN."""

    def shifted(a: np.ndarray, step: int, fill) -> np.ndarray:
        out = np.full_like(a, fill)
        n = a.shape[axis]
        dst = [slice(None)] * a.ndim
        src = [slice(None)] * a.ndim
        dst[axis] = slice(max(0, -step), n - max(0, step))
        src[axis] = slice(max(0, step), n - max(0, -step))
        out[tuple(dst)] = a[tuple(src)]
        return out

    usable = []
    for step in (1, -1):
        z_nb = shifted(z, step, 0.0)
        ok = valid & shifted(valid, step, False) & (np.abs(z_nb - z) <= max_jump * z)
        usable.append((shifted(points, step, 0.0), ok))
    (ahead, ok_a), (behind, ok_b) = usable
    central = 0.5 * (ahead - behind)
    forward = ahead - points
    backward = points - behind
    out = np.where((ok_a & ok_b)[..., None], central, np.nan)
    out = np.where((ok_a & ~ok_b)[..., None], forward, out)
    return np.where((~ok_a & ok_b)[..., None], backward, out)


def _check_depth(depth: np.ndarray) -> None:
    if depth.ndim != 2:
        raise ValueError(f"depth must be a 2-D [H, W] array in metres, got shape {depth.shape}")
    if not np.isfinite(depth).all() or (depth < 0).any():
        raise ValueError("depth must be finite and >= 0 (metres, 0 = no reading)")


def normals_to_rgb(normals: np.ndarray) -> np.ndarray:
    """Colour code (n + 1) / 2 -> uint8 RGB; invalid (0) normals become black."""
    valid = np.linalg.norm(normals, axis=-1) > 0.5
    rgb = np.round((normals + 1.0) * 127.5).clip(0, 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def angular_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit vectors along the last axis."""
    cos = np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def neighbour_consistency_deg(
    normals: np.ndarray, valid: np.ndarray, region: np.ndarray | None = None
) -> float:
    """Mean angle between each normal and its right and lower neighbours (both valid).

    The local self-consistency of a normal field: 0 for a plane, a few tenths of a degree per
    pixel for smooth curvature, large for noise. Only pairs whose first pixel is in ``region``
    count, when given.
    """
    mask = valid if region is None else valid & region
    angles = []
    for axis in (0, 1):
        n = normals.shape[axis] - 1
        first = [slice(None)] * 2
        second = [slice(None)] * 2
        first[axis], second[axis] = slice(0, n), slice(1, n + 1)
        pair = mask[tuple(first)] & valid[tuple(second)]
        angles.append(angular_error_deg(normals[tuple(first)][pair], normals[tuple(second)][pair]))
    all_angles = np.concatenate(angles)
    return float(all_angles.mean()) if all_angles.size else float("nan")


def audit_frame(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    *,
    median: int = DEFAULT_MEDIAN,
    region: np.ndarray | None = None,
    exact: np.ndarray | None = None,
) -> dict[str, float]:
    """Consistency of raw (unfiltered) versus filtered normals of one depth map.

    Returns ``consistency_raw_deg`` / ``consistency_filtered_deg`` (the neighbour consistency of
    each field, our reading of the paper's 19.2 / 15.5 degrees), ``raw_vs_filtered_deg`` (mean
    angle between the two fields) and, when ``exact`` normals are given (synthetic scenes),
    ``error_raw_deg`` / ``error_filtered_deg`` against them. ``region`` (e.g. the annotated
    pixels) restricts every figure.
    """
    raw, raw_ok = normals_from_depth(depth, intrinsics, median=0)
    filt, filt_ok = normals_from_depth(depth, intrinsics, median=median)
    both = raw_ok & filt_ok if region is None else raw_ok & filt_ok & region
    result = {
        "pixels": int(both.sum()),
        "consistency_raw_deg": neighbour_consistency_deg(raw, raw_ok, region),
        "consistency_filtered_deg": neighbour_consistency_deg(filt, filt_ok, region),
        "raw_vs_filtered_deg": _mean(angular_error_deg(raw[both], filt[both])),
    }
    if exact is not None:
        exact_ok = both & (np.linalg.norm(exact, axis=-1) > 0.5)
        result["error_raw_deg"] = _mean(angular_error_deg(raw[exact_ok], exact[exact_ok]))
        result["error_filtered_deg"] = _mean(angular_error_deg(filt[exact_ok], exact[exact_ok]))
    return result


def _mean(values: np.ndarray) -> float:
    return float(values.mean()) if values.size else float("nan")


def audit_dataset(
    root: str | os.PathLike[str], config: AuditConfig | None = None, **settings: Any
) -> dict[str, object]:
    """Audit normals over (a seeded sample of ``limit``) frames of a UMD-layout folder.

    ``config`` and/or ``settings`` are :class:`AuditConfig` fields. Figures are pixel-weighted
    means over the frames, restricted to the annotated region Omega (the pixels the normal loss
    uses) unless ``all_pixels``. Synthetic folders (with exact normals) also get the error
    against the exact normals.
    """
    from tqdm.auto import tqdm

    config = configure(AuditConfig, config, **settings)
    split = None if config.split == "all" else config.split
    annotated_only = not config.all_pixels
    intrinsics = None if config.intrinsics is None else Intrinsics(*config.intrinsics)
    dataset = UMDDataset(root, intrinsics)
    frames = dataset.frames(split=split)
    if not frames:
        raise ValueError(f"no frames of split {split!r} in {dataset.root}")
    if config.limit and len(frames) > config.limit:
        rng = np.random.default_rng(config.seed)
        picks = np.sort(rng.choice(len(frames), config.limit, replace=False))
        frames = [frames[i] for i in picks]
    totals: dict[str, float] = {}
    pixels = 0
    for frame in tqdm(frames, desc="audit normals", disable=not config.progress):
        depth = dataset.read_depth(frame)
        region = dataset.read_label(frame) > 0 if annotated_only else None
        if region is not None and region.shape != depth.shape:
            raise ValueError(
                f"label {frame.label_path} is {region.shape}, depth {frame.depth_path} is "
                f"{depth.shape}; they must match"
            )
        exact = dataset.read_normals(frame) if frame.normals_path is not None else None
        stats = audit_frame(depth, dataset.intrinsics, median=config.median, region=region,
                            exact=exact)
        weight = stats.pop("pixels")
        if weight == 0:
            continue
        pixels += weight
        for key, value in stats.items():
            totals[key] = totals.get(key, 0.0) + value * weight
    return {
        "root": str(dataset.root),
        "split": split,
        "frames": len(frames),
        "pixels": pixels,
        "median": config.median,
        "annotated_only": annotated_only,
        **{key: value / max(pixels, 1) for key, value in totals.items()},
    }


def parse_intrinsics(values: Sequence[float] | str) -> Intrinsics:
    """``"525,525,320,240"`` or four numbers -> :class:`Intrinsics` (fx, fy, cx, cy)."""
    if isinstance(values, str):
        try:
            values = [float(v) for v in values.split(",")]
        except ValueError:
            raise ValueError(f"intrinsics must be fx,fy,cx,cy numbers, got {values!r}") from None
    check_intrinsics(values)
    return Intrinsics(*(float(v) for v in values))
