"""Normals from depth on analytic surfaces, the hole-freezing median, the audit and the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from affprobe.images import read_depth
from affprobe.umd import Intrinsics
from segmentation.normals import (
    angular_error_deg,
    audit_frame,
    median_filter_depth,
    neighbour_consistency_deg,
    normals_from_depth,
    normals_to_rgb,
)

K = Intrinsics(300.0, 300.0, 79.5, 59.5)
H, W = 120, 160


def rays(k: Intrinsics = K, h: int = H, w: int = W) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], axis=-1)


def plane(normal, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth of the plane <n, P> = offset (n towards the camera) and its exact normal field."""
    n = np.asarray(normal, dtype=np.float64)
    n /= np.linalg.norm(n)
    depth = offset / (rays() @ n)
    return depth.astype(np.float32), np.broadcast_to(n, (H, W, 3))


def sphere(center, radius: float) -> tuple[np.ndarray, np.ndarray]:
    r = rays()
    c = np.asarray(center, dtype=np.float64)
    b, a = r @ c, (r**2).sum(-1)
    disc = b * b - a * (c @ c - radius**2)
    hit = disc > 0
    t = np.where(hit, (b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    exact = np.where(hit[..., None], (r * t[..., None] - c) / radius, 0.0)
    return t.astype(np.float32), exact


def cylinder(x0: float, z0: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertical (y-axis) cylinder through (x0, ., z0)."""
    r = rays()
    a = r[..., 0] ** 2 + r[..., 2] ** 2
    b = r[..., 0] * x0 + r[..., 2] * z0
    disc = b * b - a * (x0**2 + z0**2 - radius**2)
    hit = disc > 0
    t = np.where(hit, (b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    p = r * t[..., None]
    exact = np.stack([p[..., 0] - x0, np.zeros_like(t), p[..., 2] - z0], -1) / radius
    return t.astype(np.float32), np.where(hit[..., None], exact, 0.0)


def interior(exact: np.ndarray, max_grazing_deg: float = 70.0, border: int = 3) -> np.ndarray:
    """Pixels away from the image border and silhouettes (viewing angle below a bound)."""
    view = -rays() / np.linalg.norm(rays(), axis=-1, keepdims=True)
    grazing = angular_error_deg(exact, view)
    mask = (np.linalg.norm(exact, axis=-1) > 0.5) & (grazing < max_grazing_deg)
    mask[:border], mask[-border:], mask[:, :border], mask[:, -border:] = False, False, False, False
    return mask


@pytest.mark.parametrize("normal", [(0, 0, -1), (0.4, 0, -1), (0, -0.6, -1), (0.5, 0.5, -1)])
@pytest.mark.parametrize("median", [0, 5])
def test_tilted_planes_are_exact(normal, median):
    depth, exact = plane(normal, offset=-1.0)
    normals, valid = normals_from_depth(depth, K, median=median)
    m = interior(exact, border=3)
    assert valid[m].all()
    # float32 depth limits the precision: 0.05 degrees
    assert angular_error_deg(normals[m], exact[m]).max() < 0.05


def test_sphere_and_cylinder_within_tolerance():
    for depth, exact in (sphere((0.03, -0.02, 1.0), 0.3), cylinder(0.02, 1.2, 0.25)):
        raw, raw_ok = normals_from_depth(depth, K, median=0)
        filt, filt_ok = normals_from_depth(depth, K, median=5)
        m = interior(exact)
        assert m.sum() > 2000
        e_raw = angular_error_deg(raw[m & raw_ok], exact[m & raw_ok])
        e_filt = angular_error_deg(filt[m & filt_ok], exact[m & filt_ok])
        # central differences: second order in the pixel pitch
        assert e_raw.mean() < 0.1 and e_raw.max() < 0.5
        # the 5-px median bends curved depth a little: mean below 0.5, worst below 2 degrees
        assert e_filt.mean() < 0.5 and e_filt.max() < 2.0


def test_normals_face_the_camera_and_are_unit():
    depth, exact = sphere((0.0, 0.0, 1.0), 0.3)
    normals, valid = normals_from_depth(depth, K)
    points = rays() * depth[..., None]
    assert (np.einsum("hwc,hwc->hw", normals, points)[valid] < 0).all()
    np.testing.assert_allclose(np.linalg.norm(normals[valid], axis=-1), 1.0, atol=1e-5)
    assert (normals[~valid] == 0).all()


@pytest.mark.filterwarnings("ignore:All-NaN slice")
def test_median_freezes_holes_against_scipy_nanmedian():
    from scipy.ndimage import generic_filter

    rng = np.random.default_rng(0)
    depth = rng.uniform(0.8, 1.2, (30, 40)).astype(np.float32)
    depth[rng.random((30, 40)) < 0.25] = 0.0
    depth[10:16, 5:12] = 0.0
    filtered = median_filter_depth(depth, 5)
    reference = generic_filter(
        np.where(depth > 0, depth, np.nan), np.nanmedian, size=5, mode="constant", cval=np.nan
    )
    assert (filtered[depth == 0] == 0).all(), "holes must stay holes"
    np.testing.assert_allclose(filtered[depth > 0], reference[depth > 0], rtol=1e-6)


def test_median_reduces_speckle_noise():
    depth, exact = plane((0.3, -0.2, -1.0), offset=-1.0)
    rng = np.random.default_rng(1)
    noisy = (depth + rng.normal(0, 0.003, depth.shape)).astype(np.float32)  # Kinect-like 3 mm
    m = interior(exact, border=6)
    raw, _ = normals_from_depth(noisy, K, median=0)
    filt, _ = normals_from_depth(noisy, K, median=5)
    assert (
        angular_error_deg(filt[m], exact[m]).mean()
        < 0.6 * angular_error_deg(raw[m], exact[m]).mean()
    )
    stats = audit_frame(noisy, K, exact=exact.astype(np.float32))
    assert stats["consistency_filtered_deg"] < stats["consistency_raw_deg"]
    assert stats["error_filtered_deg"] < stats["error_raw_deg"]


def test_depth_jump_uses_the_pixels_own_surface():
    """Across an occlusion edge the difference is one-sided, so edge pixels keep their plane's
    normal instead of a mix of the two surfaces."""
    front, n_front = plane((0, 0, -1), offset=-0.8)
    back, n_back = plane((0.5, 0, -1), offset=-1.5)
    depth = np.where(np.arange(W)[None, :] < W // 2, front, back).astype(np.float32)
    exact = np.where(np.arange(W)[None, :, None] < W // 2, n_front, n_back)
    normals, valid = normals_from_depth(depth, K, median=0)
    edge = slice(W // 2 - 1, W // 2 + 1)
    assert valid[5:-5, edge].all()
    assert angular_error_deg(normals[5:-5, edge], exact[5:-5, edge]).max() < 0.05


def test_neighbour_consistency_zero_on_a_plane_and_rgb_coding():
    depth, exact = plane((0.2, 0.1, -1.0), offset=-1.0)
    normals, valid = normals_from_depth(depth, K, median=0)
    assert neighbour_consistency_deg(normals, valid) < 0.01
    rgb = normals_to_rgb(normals)
    decoded = rgb[valid].astype(np.float64) / 127.5 - 1.0
    assert np.abs(decoded - normals[valid]).max() < 1.0 / 127.5 + 1e-6


def test_cli_normals_writes_png_and_array(tmp_path):
    from segmentation.cli import main

    depth, _ = sphere((0.0, 0.0, 1.0), 0.3)
    mm = np.round(depth * 1000).astype(np.uint16)
    path = tmp_path / "obj_01_00000001_depth.png"
    Image.fromarray(mm).save(path)
    code = main(
        ["normals", str(path), "--intrinsics", "300,300,79.5,59.5", "--out", str(tmp_path / "out")]
    )
    assert code == 0
    array = np.load(tmp_path / "out" / "obj_01_00000001_normals.npy")
    png = np.asarray(Image.open(tmp_path / "out" / "obj_01_00000001_normals.png"))
    expected, _ = normals_from_depth(read_depth(path), K, median=5)
    np.testing.assert_array_equal(array, expected)
    np.testing.assert_array_equal(png, normals_to_rgb(expected))
    assert main(["normals", str(path), "--intrinsics", "1,2,3", "--out", str(tmp_path)]) == 2
