"""The synthetic renderer: analytic geometry, determinism, UMD layout, label/depth/normals."""

from __future__ import annotations

import hashlib
import io
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.io import savemat

import affprobe.synth as synth
from affprobe.synth import SynthConfig, default_image_root, render_dataset, render_frame
from affprobe.synth_geometry import Convex, Part, Pose, Quadric, box, cast
from affprobe.synth_objects import cup_shell
from affprobe.taxonomy import AFFORDANCE_IDS, CATEGORIES, CATEGORY_AFFORDANCES
from affprobe.umd import KINECT_V1, UMDDataset, check_taxonomy, pick_images, read_normals
from segmentation.cli import main as segment

H, W = 96, 128


def _expected_ids(category: str) -> set[int]:
    return {AFFORDANCE_IDS[a] for a in CATEGORY_AFFORDANCES[category]}


def _file_hashes(root: Path) -> dict[str, str]:
    """sha256 of every file except run.json (which records the time and versions)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "run.json"
    }


def _points(depth: np.ndarray, K) -> np.ndarray:
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]].astype(np.float64)
    return np.stack([(u - K.cx) / K.fx * depth, (v - K.cy) / K.fy * depth, depth], -1)


@pytest.fixture(scope="module")
def small_set(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_dataset(tmp_path_factory.mktemp("synth") / "set", 2, 2, seed=3, height=H,
                          width=W, progress=False)


# Geometry against closed-form answers.


def test_ray_casting_matches_closed_form_sphere_box_and_cup() -> None:
    rng = np.random.default_rng(0)
    d = np.concatenate([rng.normal(0, 0.08, (500, 2)), np.ones((500, 1))], 1)
    centre, r = np.array([0.03, -0.02, 1.0]), 0.1
    hits = cast([Part(Convex((Quadric((r, r, r)),), Pose.at(centre)), 1)], np.zeros((1, 3)), d)
    b, a = d @ centre, np.einsum("ij,ij->i", d, d)
    disc = b * b - a * (centre @ centre - r * r)
    expected = np.where(disc >= 0, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    np.testing.assert_allclose(hits.t, expected, rtol=1e-12)
    seen = np.isfinite(expected)
    np.testing.assert_allclose(hits.normal[seen], (d[seen] * expected[seen, None] - centre) / r,
                               atol=1e-9)

    # A box turned 30 degrees about the view axis, seen head-on: front face at z = 0.95.
    turned = Pose.at((0.0, 0.0, 1.0), np.array([[np.cos(0.5), -np.sin(0.5), 0],
                                                 [np.sin(0.5), np.cos(0.5), 0], [0, 0, 1]]))
    hits = cast([Part(Convex(box((0.05, 0.05, 0.05)), turned), 2)], np.zeros((1, 3)),
                np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0]]))
    np.testing.assert_allclose(hits.t, [0.95, np.inf])
    np.testing.assert_allclose(hits.normal[0], [0, 0, -1], atol=1e-12)

    # Looking straight down into a cup (z up in its frame): the floor, then the rim and the wall.
    down = Pose.at((0.0, 0.0, 1.0), np.diag([1.0, -1.0, -1.0]))  # cup frame z -> camera -z
    cup = Part(cup_shell(0.04, 0.1, 0.005, 0.01).moved(down), 7, inner_label=4)
    origins = np.array([[0.0, 0.0, 0.0], [0.0375, 0.0, 0.0], [0.0, 0.0, 0.0]])
    dirs = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.037, 0.0, 1.0]])
    hits = cast([cup], origins, dirs)
    # floor at cup z = 0.01 -> camera z = 0.99; rim (cup z = 0.1) at camera z = 0.9; the third
    # ray passes the opening and meets the inner wall (radius 0.035) at z = 0.035 / 0.037.
    np.testing.assert_allclose(hits.t, [0.99, 0.9, 0.035 / 0.037])
    assert hits.inner.tolist() == [True, False, True]
    np.testing.assert_allclose(hits.normal[0], [0, 0, -1], atol=1e-12)  # floor faces up
    np.testing.assert_allclose(hits.normal[1], [0, 0, -1], atol=1e-12)  # rim faces up
    assert hits.normal[2][0] < -0.99  # inner wall faces the axis


# Rendering.


@pytest.mark.slow
def test_full_size_render_is_byte_deterministic(tmp_path: Path) -> None:
    kwargs = dict(instances_per_category=1, frames_per_instance=1, categories=("mug", "saw"),
                  progress=False)
    first = _file_hashes(render_dataset(tmp_path / "a", seed=5, **kwargs))
    second = _file_hashes(render_dataset(tmp_path / "b", seed=5, **kwargs))
    assert len(first) == 2 * 4 + 2 and first == second
    other = _file_hashes(render_dataset(tmp_path / "c", seed=6, **kwargs))
    for name in first:
        if name.endswith(("_rgb.jpg", "_depth.png", "_normals.npz")):
            assert other[name] != first[name], name
    ds = UMDDataset(tmp_path / "a")
    frame = ds.frames()[0]
    assert ds.read_rgb(frame).shape == (480, 640, 3) and ds.intrinsics == KINECT_V1


def test_reader_reads_what_renderer_wrote(small_set: Path) -> None:
    ds = UMDDataset(small_set)
    assert ds.intrinsics.fx == pytest.approx(525 * W / 640)
    assert ds.intrinsics.cy == pytest.approx((240 + 0.5) * H / 480 - 0.5)
    assert ds.instances() == [f"{c}_{k:02d}" for c in CATEGORIES for k in (1, 2)]
    assert ds.split == {f"{c}_{k:02d}": ("train" if k == 1 else "test")
                        for c in CATEGORIES for k in (1, 2)}
    frames = ds.frames()
    assert len(frames) == 17 * 2 * 2
    for frame in frames[::9]:
        k = int(frame.instance[-2:])
        memory = render_frame(frame.category, synth.instance_seed(3, frame.category, k),
                              int(frame.frame), H, W)
        assert memory["intrinsics"] == ds.intrinsics
        np.testing.assert_array_equal(ds.read_label(frame), memory["label"])
        np.testing.assert_array_equal(ds.read_normals(frame), memory["normals"])
        depth = ds.read_depth(frame)
        assert depth.dtype == np.float32 and depth.shape == (H, W)
        np.testing.assert_allclose(depth, memory["depth"], atol=0.0005 + 1e-6)  # whole mm
        buffer = io.BytesIO()
        Image.fromarray(memory["rgb"]).save(buffer, format="JPEG", quality=90)
        np.testing.assert_array_equal(ds.read_rgb(frame), np.asarray(Image.open(buffer)))


def test_every_frame_shows_exactly_its_taxonomy_labels(small_set: Path) -> None:
    ds = UMDDataset(small_set)
    for frame in ds.frames():
        found = set(np.unique(ds.read_label(frame)).tolist()) - {0}
        assert found == _expected_ids(frame.category), frame.rgb_path.name
    assert check_taxonomy(small_set) == []
    assert sum(len(v) for v in pick_images(small_set, per_category=4).values()) == 68


def test_check_taxonomy_reports_planted_label(small_set: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(small_set, copy)
    frame = UMDDataset(copy).frames(categories=["knife"])[0]
    label = UMDDataset(copy).read_label(frame)
    label[:2, :2] = AFFORDANCE_IDS["pound"]
    savemat(frame.label_path, {"gt_label": label})
    assert check_taxonomy(copy) == ["knife: unexpected label ids 5 (pound)"]


def test_corrupt_normals_file_is_named(small_set: Path, tmp_path: Path) -> None:
    frame = UMDDataset(small_set).frames()[0]
    bad = tmp_path / frame.normals_path.name
    bad.write_bytes(frame.normals_path.read_bytes()[:100])  # truncated archive
    with pytest.raises(ValueError, match=str(bad)):
        read_normals(bad)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / (np.linalg.norm(v, axis=-1, keepdims=True) + 1e-300)


@pytest.mark.parametrize("category", CATEGORIES)
def test_labels_depth_and_normals_agree(category: str) -> None:
    sample = render_frame(category, instance_seed=11, frame_seed=4, height=2 * H, width=2 * W)
    depth, normals, label = sample["depth"], sample["normals"].astype(np.float64), sample["label"]
    valid = depth > 0
    assert valid[label > 0].all()  # every labelled pixel has depth
    length = np.linalg.norm(normals, axis=-1)
    np.testing.assert_allclose(length[valid], 1.0, atol=1e-5)
    assert (length[~valid] == 0).all()
    P = _points(depth.astype(np.float64), sample["intrinsics"])
    assert (np.einsum("hwc,hwc->hw", normals, P)[valid] < 0).all()  # facing the camera

    # Normals from the depth map's own geometry: finite differences of back-projected points.
    c = P[1:-1, 1:-1]
    right, left, down, up = P[1:-1, 2:] - c, c - P[1:-1, :-2], P[2:, 1:-1] - c, c - P[:-2, 1:-1]

    def facing(n: np.ndarray) -> np.ndarray:
        n = _unit(n)
        return n * -np.sign(np.einsum("hwc,hwc->hw", n, c))[..., None]

    central = facing(np.cross(right + left, down + up))
    # Away from edges: a 3x3 window of one label, and all four one-sided normals agree.
    smooth = np.ones(central.shape[:2], dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            window = (slice(1 + dy, depth.shape[0] - 1 + dy),
                      slice(1 + dx, depth.shape[1] - 1 + dx))
            smooth &= valid[window] & (label[window] == label[1:-1, 1:-1])
    for a in (right, left):
        for b in (down, up):
            smooth &= np.einsum("hwc,hwc->hw", facing(np.cross(a, b)), central) > np.cos(
                np.deg2rad(5))
    error = np.degrees(np.arccos(np.clip(np.einsum("hwc,hwc->hw", central,
                                                   normals[1:-1, 1:-1]), -1, 1)))
    table, obj = smooth & (label[1:-1, 1:-1] == 0), smooth & (label[1:-1, 1:-1] > 0)
    assert table.sum() > 1000 and obj.sum() > 50
    assert error[table].max() < 0.1  # a plane: exact up to float32 depth
    assert np.median(error[obj]) < 0.5 and np.percentile(error[obj], 90) < 3.0


def test_render_frame_is_deterministic_and_seeds_matter() -> None:
    a = render_frame("spoon", 1, 2, H, W)
    b = render_frame("spoon", 1, 2, H, W)
    for key in ("rgb", "depth", "label", "normals"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(render_frame("spoon", 1, 3, H, W)["depth"], a["depth"])
    assert not np.array_equal(render_frame("spoon", 2, 2, H, W)["depth"], a["depth"])


def test_render_dataset_refuses_non_empty_out_and_cleans_up_on_failure(tmp_path: Path) -> None:
    out = tmp_path / "set"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=str(out)):
        render_dataset(out, 1, 1, height=H, width=W, progress=False)
    with pytest.raises(ValueError, match="too small"):
        render_dataset(tmp_path / "fails", 1, 1, height=4, width=4, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set"]  # no partial output


@pytest.mark.slow
def test_default_image_root_renders_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AFFPROBE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(synth, "DEFAULT_SET", SynthConfig(2, 2, 0, 48, 64))
    root = default_image_root()
    assert root == tmp_path / "cache" / "synthetic-v1"
    picks = pick_images(root, per_category=4)
    assert sum(len(v) for v in picks.values()) == 68
    stamp = os.stat(root / "run.json").st_mtime_ns
    assert default_image_root() == root and os.stat(root / "run.json").st_mtime_ns == stamp


def test_cli_synth_and_check_taxonomy(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "cli"
    assert segment(["synth", "--out", str(out), "--instances-per-category", "1",
                    "--frames-per-instance", "1", "--height", "48", "--width", "64",
                    "--seed", "2", "--no-progress"]) == 0
    assert len(UMDDataset(out).frames()) == 17
    assert segment(["check-taxonomy", "--data", str(out)]) == 0
    frame = UMDDataset(out).frames(categories=["cup"])[0]
    savemat(frame.label_path, {"gt_label": np.ones((48, 64), np.uint8)})
    assert segment(["check-taxonomy", "--data", str(out), "--max-frames-per-instance", "0"]) == 1
    printed = capsys.readouterr().out
    assert "cup: missing label ids 4 (contain), 7 (wrap-grasp)" in printed
    assert "cup: unexpected label ids 1 (grasp)" in printed
    assert segment(["synth", "--out", str(out), "--no-progress"]) == 2  # not empty
