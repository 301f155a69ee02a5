"""Joint augmentation: Eq. (16) for normal vectors, round trip, recomputation from warped depth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from affprobe.umd import Intrinsics
from segmentation.augment import augment, crop_matrix, similarity, warp
from segmentation.config import AugmentConfig
from segmentation.normals import angular_error_deg, normals_from_depth

K = Intrinsics(200.0, 200.0, 79.5, 59.5)
H, W = 120, 160


def sphere_scene(radius: float = 0.32) -> dict[str, torch.Tensor]:
    """A sphere in front of an invalid (no depth) background, with its depth-derived normals."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    r = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    c = np.array([0.02, -0.01, 1.0])
    b, a = r @ c, (r**2).sum(-1)
    disc = b * b - a * (c @ c - radius**2)
    depth = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0))) / a, 0.0).astype(np.float32)
    normals, valid = normals_from_depth(depth, K, median=0)
    label = np.where(valid, 1 + (u.astype(int) // 20) % 7, 0)
    image = np.stack([u / W, v / H, np.full_like(u, 0.5)]).astype(np.float32)
    return {
        "image": torch.from_numpy(image),
        "label": torch.from_numpy(label),
        "depth": torch.from_numpy(depth),
        "valid": torch.from_numpy(depth > 0),
        "normals": torch.from_numpy(normals).permute(2, 0, 1),
        "intrinsics": torch.tensor([K.fx, K.fy, K.cx, K.cy]),
    }


def hwc(x: torch.Tensor) -> np.ndarray:
    return x.permute(1, 2, 0).numpy().astype(np.float64)


def has_normal(n: np.ndarray) -> np.ndarray:
    return np.linalg.norm(n, axis=-1) > 0.5


CENTRE = ((W - 1) / 2, (H - 1) / 2)
WARPS = [
    similarity(angle_deg=25.0, center=CENTRE),
    similarity(flip=True, center=CENTRE),
    similarity(angle_deg=-17.0, scale=1.2, flip=True, center=CENTRE, out_center=(60.0, 50.0)),
]


@pytest.mark.parametrize("matrix", WARPS)
def test_augment_then_invert_round_trip_below_0_2_degrees(matrix):
    sample = sphere_scene()
    there = warp(sample, matrix, (112, 112))
    back = warp(there, np.linalg.inv(matrix), (H, W))
    n0, n1 = hwc(sample["normals"]), hwc(back["normals"])
    both = has_normal(n0) & has_normal(n1)
    assert both.sum() > 0.5 * has_normal(n0).sum()
    errors = angular_error_deg(n1[both], n0[both])
    assert errors.mean() < 0.2
    assert np.percentile(errors, 95) < 0.5  # worst at the silhouette, where normals turn fastest
    # labels round-trip by nearest neighbour: the ids are the originals, and mostly in place
    assert set(back["label"].unique().tolist()) <= set(sample["label"].unique().tolist())
    inside = back["valid"].numpy() & sample["valid"].numpy()
    assert (back["label"].numpy()[inside] == sample["label"].numpy()[inside]).mean() > 0.9


@pytest.mark.parametrize("matrix", WARPS)
def test_normals_recomputed_from_warped_depth_match_warped_normals(matrix):
    sample = sphere_scene()
    out = warp(sample, matrix, (112, 112))
    k2 = Intrinsics(*out["intrinsics"].tolist())
    recomputed, ok = normals_from_depth(out["depth"].numpy(), k2, median=0)
    warped = hwc(out["normals"])
    both = ok & has_normal(warped)
    errors = angular_error_deg(recomputed[both], warped[both])
    assert np.median(errors) < 0.3 and errors.mean() < 1.0
    # Without Eq. (16) (components warped as a plain image) the two disagree badly.
    naive = hwc(warp({"image": (sample["normals"] + 1) / 2}, matrix, (112, 112))["image"]) * 2 - 1
    naive_errors = angular_error_deg(
        recomputed[both], naive[both] / np.linalg.norm(naive[both], axis=-1, keepdims=True)
    )
    assert naive_errors.mean() > 5 * errors.mean()


def test_pure_flip_negates_nx_exactly():
    sample = sphere_scene()
    out = warp(sample, similarity(flip=True, center=CENTRE), (H, W))
    expected = sample["normals"].flip(-1) * torch.tensor([-1.0, 1.0, 1.0]).view(3, 1, 1)
    torch.testing.assert_close(out["normals"], expected, atol=1e-5, rtol=0)
    assert torch.equal(out["label"], sample["label"].flip(-1))
    fx, fy, cx, cy = out["intrinsics"].tolist()
    assert (fx, fy) == (K.fx, K.fy) and cx == pytest.approx(W - 1 - K.cx) and cy == K.cy


def test_intrinsics_follow_the_warp():
    """A 3-D point projects, with the new intrinsics and the rotated camera, where M sends it."""
    matrix = WARPS[2]
    out = warp(sphere_scene(), matrix, (112, 112))
    fx, fy, cx, cy = out["intrinsics"].tolist()
    point = np.array([0.1, -0.05, 1.3])
    u, v = K.fx * point[0] / point[2] + K.cx, K.fy * point[1] / point[2] + K.cy
    expected = matrix @ np.array([u, v, 1.0])
    rot = matrix[:2, :2] / np.sqrt(abs(np.linalg.det(matrix[:2, :2])))
    xy = rot @ point[:2]
    assert fx * xy[0] / point[2] + cx == pytest.approx(expected[0], abs=1e-6)
    assert fy * xy[1] / point[2] + cy == pytest.approx(expected[1], abs=1e-6)


def test_random_augment_is_seeded_and_photometric_touches_only_the_image():
    sample = sphere_scene()
    base = crop_matrix((H, W), 112, 112)
    config = AugmentConfig()
    a = augment(sample, np.random.default_rng(3), config, base, 112)
    b = augment(sample, np.random.default_rng(3), config, base, 112)
    c = augment(sample, np.random.default_rng(4), config, base, 112)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["normals"], c["normals"])
    no_colour = AugmentConfig(brightness=0, contrast=0, saturation=0)
    geometric = augment(sample, np.random.default_rng(3), no_colour, base, 112)
    for key in ("label", "depth", "normals", "valid", "intrinsics"):
        assert torch.equal(a[key], geometric[key])
    assert not torch.equal(a["image"], geometric["image"])
    assert 0.0 <= float(a["image"].min()) and float(a["image"].max()) <= 1.0


def test_crop_matrix_rejects_a_crop_larger_than_the_frame():
    with pytest.raises(ValueError, match="larger than the 120x160 frame"):
        crop_matrix((120, 160), 448, 448)
