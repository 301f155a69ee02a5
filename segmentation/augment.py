"""Joint, geometry-aware augmentation of an image with its labels, depth and normals (Eq. 16).

Every geometric change (in-plane rotation, horizontal flip, scale, crop, resize) is one 2-D
similarity ``M`` acting on pixel-centre coordinates (u = column, v = row): ``u' = M (u, v, 1)``.
For a pinhole camera, such a warp is exactly a camera rotation about its optical axis (or a
mirror) plus new intrinsics: ``f' = s f``, ``c' = M c`` (exact when fx = fy). So depth values
stay, normal *vectors* turn with the image, ``(n_x, n_y) -> (L / s)(n_x, n_y)`` with ``L`` the
linear part of ``M`` (a flip negates n_x), and the intrinsics are carried along; normals
recomputed from the warped depth with the new intrinsics match the warped normals.

Interpolation: image bilinear; labels nearest neighbour; depth and normals bilinear, and only
where all four source pixels are valid (no averaging with holes); normals are renormalised.
Outside the source frame: black image, background label, no depth, no normal.

Example:
    >>> normals = torch.zeros(3, 4, 4); normals[0] = 1.0          # every normal points along +x
    >>> sample = {"image": torch.rand(3, 4, 4), "normals": normals}
    >>> flipped = warp(sample, similarity(flip=True, center=(1.5, 1.5)), (4, 4))
    >>> flipped["normals"][:, 0, 0].tolist()                      # a mirror negates n_x
    [-1.0, 0.0, 0.0]
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from segmentation.config import AugmentConfig

_VALID_EPS = 1e-4


def similarity(
    angle_deg: float = 0.0,
    scale: float = 1.0,
    flip: bool = False,
    center: tuple[float, float] = (0.0, 0.0),
    out_center: tuple[float, float] | None = None,
) -> np.ndarray:
    """3x3 map ``u' = out_center + s R(angle) F (u - center)`` on pixel coordinates.

    ``F`` mirrors u (horizontal flip) when ``flip``; positive angles turn the image clockwise on
    screen (v points down).
    """
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    linear = scale * np.array([[c, -s], [s, c]]) @ np.diag([-1.0 if flip else 1.0, 1.0])
    oc = np.asarray(center if out_center is None else out_center, dtype=np.float64)
    matrix = np.eye(3)
    matrix[:2, :2] = linear
    matrix[:2, 2] = oc - linear @ np.asarray(center, dtype=np.float64)
    return matrix


def crop_matrix(src_hw: tuple[int, int], crop: int, size: int) -> np.ndarray:
    """The centre ``crop`` x ``crop`` window of a ``src_hw`` frame resized to ``size`` x ``size``.

    Pixel centres map as ``u' = (u - x0 + 0.5) size / crop - 0.5`` (as in ``Intrinsics.scaled``).
    """
    height, width = src_hw
    if crop > height or crop > width:
        raise ValueError(f"crop {crop} is larger than the {height}x{width} frame")
    x0, y0 = (width - crop) // 2, (height - crop) // 2
    s = size / crop
    return np.array([[s, 0.0, (0.5 - x0) * s - 0.5], [0.0, s, (0.5 - y0) * s - 0.5], [0, 0, 1.0]])


def random_matrix(
    rng: np.random.Generator, config: AugmentConfig, base: np.ndarray, size: int
) -> np.ndarray:
    """A random rotation / flip / scale / shift about the output centre, after ``base``."""
    centre = ((size - 1) / 2.0, (size - 1) / 2.0)
    shift = rng.uniform(-1.0, 1.0, size=2) * config.translate_frac * size
    jitter = similarity(
        angle_deg=float(rng.uniform(-config.rotate_deg, config.rotate_deg)),
        scale=float(rng.uniform(config.scale_min, config.scale_max)),
        flip=bool(rng.random() < config.flip_prob),
        center=centre,
        out_center=(centre[0] + shift[0], centre[1] + shift[1]),
    )
    return jitter @ base


def _grid(matrix: np.ndarray, src_hw: tuple[int, int], out_hw: tuple[int, int]) -> torch.Tensor:
    """grid_sample grid (align_corners=False) that pulls output pixels from the source."""
    inverse = np.linalg.inv(matrix)
    height, width = out_hw
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    src = np.einsum("ij,jhw->ihw", inverse, np.stack([u, v, np.ones_like(u)]))
    sh, sw = src_hw
    gx = (2.0 * src[0] + 1.0) / sw - 1.0
    gy = (2.0 * src[1] + 1.0) / sh - 1.0
    return torch.from_numpy(np.stack([gx, gy], axis=-1)[None]).float()


def _sample(x: torch.Tensor, grid: torch.Tensor, mode: str) -> torch.Tensor:
    return F.grid_sample(
        x[None].float(), grid, mode=mode, padding_mode="zeros", align_corners=False
    )[0]


def warp(
    sample: dict[str, torch.Tensor], matrix: np.ndarray, out_hw: tuple[int, int]
) -> dict[str, torch.Tensor]:
    """Apply the similarity ``matrix`` to every geometric entry of ``sample``.

    Understood keys: ``image`` [3, H, W], ``label`` [H, W] (long), ``depth`` [H, W] (metres),
    ``valid`` [H, W] (bool, depth validity), ``normals`` [3, H, W] (unit or 0), ``intrinsics``
    [4] (fx, fy, cx, cy). Other keys are passed through unchanged.
    """
    linear = matrix[:2, :2]
    scale = math.sqrt(abs(np.linalg.det(linear)))
    if scale == 0 or abs(matrix[2] - np.array([0, 0, 1])).max() > 1e-12:
        raise ValueError(f"not an invertible 2-D similarity: {matrix.tolist()}")
    ref = sample.get("image", sample.get("label", sample.get("depth")))
    if ref is None:
        raise ValueError("sample has no image, label or depth to warp")
    grid = _grid(matrix, tuple(ref.shape[-2:]), out_hw)
    out = dict(sample)
    if "image" in sample:
        out["image"] = _sample(sample["image"], grid, "bilinear").clamp(0.0, 1.0)
    if "label" in sample:
        out["label"] = _sample(sample["label"][None], grid, "nearest")[0].round().long()
    if "depth" in sample:
        depth = sample["depth"].float()
        valid = sample.get("valid", depth > 0).float()
        both = _sample(torch.stack([depth * valid, valid]), grid, "bilinear")
        ok = both[1] >= 1.0 - _VALID_EPS
        out["depth"] = torch.where(ok, both[0], torch.zeros(()))
        out["valid"] = ok
    elif "valid" in sample:
        out["valid"] = _sample(sample["valid"][None].float(), grid, "bilinear")[0] >= 1 - _VALID_EPS
    if "normals" in sample:
        normals = sample["normals"].float()
        has = (normals.norm(dim=0) > 0.5).float()
        pulled = _sample(torch.cat([normals * has, has[None]]), grid, "bilinear")
        rotation = torch.from_numpy(linear / scale).float()
        xy = torch.einsum("ij,jhw->ihw", rotation, pulled[:2])
        turned = torch.cat([xy, pulled[2:3]])
        ok = (pulled[3] >= 1.0 - _VALID_EPS) & (turned.norm(dim=0) > 1e-6)
        out["normals"] = torch.where(ok[None], F.normalize(turned, dim=0), torch.zeros(()))
    if "intrinsics" in sample:
        fx, fy, cx, cy = (float(v) for v in sample["intrinsics"])
        cx2, cy2 = (matrix @ np.array([cx, cy, 1.0]))[:2]
        out["intrinsics"] = torch.tensor([scale * fx, scale * fy, cx2, cy2], dtype=torch.float32)
    return out


def photometric(
    image: torch.Tensor, rng: np.random.Generator, config: AugmentConfig
) -> torch.Tensor:
    """Random brightness, contrast and saturation of an RGB image in [0, 1]."""
    weights = torch.tensor([0.299, 0.587, 0.114]).view(3, 1, 1)
    b, c, s = (
        float(rng.uniform(1.0 - amount, 1.0 + amount))
        for amount in (config.brightness, config.contrast, config.saturation)
    )
    image = image * b
    mean = (image * weights).sum(0).mean()
    image = (image - mean) * c + mean
    gray = (image * weights).sum(0, keepdim=True)
    return (gray + (image - gray) * s).clamp(0.0, 1.0)


def augment(
    sample: dict[str, torch.Tensor],
    rng: np.random.Generator,
    config: AugmentConfig,
    base: np.ndarray,
    size: int,
) -> dict[str, torch.Tensor]:
    """Random geometric warp (after ``base``, e.g. the centre crop) then photometric jitter."""
    out = warp(sample, random_matrix(rng, config, base, size), (size, size))
    if "image" in out:
        out["image"] = photometric(out["image"], rng, config)
    return out
