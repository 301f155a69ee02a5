"""The UMD reader, on folders written here directly with PIL and scipy (not with affprobe)."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.io import savemat

from affprobe.taxonomy import AFFORDANCE_IDS, CATEGORIES, CATEGORY_AFFORDANCES
from affprobe.umd import (
    KINECT_V1,
    Intrinsics,
    UMDDataset,
    check_taxonomy,
    image_set_hash,
    pick_images,
)

H, W = 12, 16
FRAMES = ("00000001", "00000002", "00000003")


def _write_frame(folder: Path, stem: str, rng: np.random.Generator, ids: list[int]) -> None:
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(folder / f"{stem}_rgb.jpg", quality=95)
    depth_mm = rng.integers(400, 2000, (H, W)).astype(np.uint16)
    depth_mm[0, :3] = 0
    Image.fromarray(depth_mm).save(folder / f"{stem}_depth.png")
    label = np.zeros((H, W), np.uint8)
    for k, label_id in enumerate(ids):
        label[2 + 3 * k : 4 + 3 * k, 2:10] = label_id
    savemat(folder / f"{stem}_label.mat", {"gt_label": label}, do_compression=True)


def _taxonomy_ids(category: str) -> list[int]:
    return [AFFORDANCE_IDS[a] for a in CATEGORY_AFFORDANCES[category]]


@pytest.fixture()
def umd_root(tmp_path: Path) -> Path:
    """A real-UMD-shaped tree: part-affordance-dataset/, 2 instances x 3 frames per category."""
    base = tmp_path / "part-affordance-dataset"
    rng = np.random.default_rng(0)
    lines = []
    for category in CATEGORIES:
        for k in (1, 2):
            name = f"{category}_{k:02d}"
            folder = base / "tools" / name
            folder.mkdir(parents=True)
            for frame in FRAMES:
                _write_frame(folder, f"{name}_{frame}", rng, _taxonomy_ids(category))
            lines.append(f"{k} {name}")
    (base / "category_split.txt").write_text("\n".join(lines) + "\n")
    return tmp_path


def test_reads_layout_values_and_split(umd_root: Path) -> None:
    ds = UMDDataset(umd_root)
    assert ds.root == umd_root / "part-affordance-dataset"
    assert ds.intrinsics == KINECT_V1  # no intrinsics.json: Kinect v1
    assert len(ds.instances()) == 34 and ds.categories() == list(CATEGORIES)
    frames = ds.frames()
    assert len(frames) == 34 * 3
    assert [f.frame for f in frames[:3]] == list(FRAMES)
    assert {f.split for f in ds.frames(split="train")} == {"train"}
    assert {f.instance for f in ds.frames(split="test")} == {f"{c}_02" for c in CATEGORIES}

    frame = ds.frames(categories=["mug"])[1]
    assert (frame.category, frame.instance, frame.frame) == ("mug", "mug_01", "00000002")
    assert frame.normals_path is None
    depth = ds.read_depth(frame)
    raw = np.asarray(Image.open(frame.depth_path)).astype(np.float64)
    assert depth.dtype == np.float32 and depth.shape == (H, W)
    np.testing.assert_allclose(depth, raw / 1000.0, rtol=0, atol=1e-6)
    assert (depth[0, :3] == 0).all()
    label = ds.read_label(frame)
    assert label.dtype == np.uint8 and set(np.unique(label)) == {0, 1, 4, 7}
    rgb = ds.read_rgb(frame)
    assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
    with pytest.raises(FileNotFoundError, match="mug_01_00000002_normals.npz"):
        ds.read_normals(frame)


def test_frames_filters_reject_unknown_names(umd_root: Path) -> None:
    ds = UMDDataset(umd_root)
    with pytest.raises(ValueError, match="'val'"):
        ds.frames(split="val")
    with pytest.raises(ValueError, match="'fork'"):
        ds.frames(categories=["fork"])


def test_intrinsics_helpers_match_projection_geometry() -> None:
    K = Intrinsics(500.0, 480.0, 310.0, 245.0)
    P = np.array([0.12, -0.05, 0.8])
    u, v = (K.matrix() @ P)[:2] / P[2]
    # Resizing maps pixel centres u -> (u + 0.5) * s - 0.5; cropping shifts them.
    scaled = K.scaled(0.25, 0.5).matrix() @ P
    np.testing.assert_allclose(scaled[:2] / P[2], [(u + 0.5) * 0.25 - 0.5, (v + 0.5) * 0.5 - 0.5])
    cropped = K.cropped(96, 16).matrix() @ P
    np.testing.assert_allclose(cropped[:2] / P[2], [u - 96, v - 16])
    assert KINECT_V1.matrix().tolist() == [[525, 0, 320], [0, 525, 240], [0, 0, 1]]


def test_explicit_intrinsics_override(umd_root: Path) -> None:
    custom = Intrinsics(600.0, 600.0, 300.0, 200.0)
    assert UMDDataset(umd_root, intrinsics=custom).intrinsics == custom


def test_split_file_accepts_category_names_and_rejects_bad_lines(umd_root: Path) -> None:
    split = umd_root / "part-affordance-dataset" / "category_split.txt"
    split.write_text("2 knife\n1 mug_01\n2 mug_02\n")
    ds = UMDDataset(umd_root)
    assert ds.split == {"knife_01": "test", "knife_02": "test", "mug_01": "train",
                        "mug_02": "test"}
    assert ds.frames(categories=["bowl"])[0].split is None  # not listed
    for text, message in (("1 mug_01\n3 knife_01\n", ":2:"), ("1\n", ":1:"),
                          ("1 fork_01x\n", "fork_01x"), ("1 knife\n2 knife_01\n", "both")):
        split.write_text(text)
        with pytest.raises(ValueError, match=message):
            _ = UMDDataset(umd_root).split


def test_non_umd_root_and_stray_folder(tmp_path: Path, umd_root: Path) -> None:
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "empty")):
        UMDDataset(tmp_path / "empty")
    (umd_root / "part-affordance-dataset" / "tools" / "Fork-1").mkdir()
    with pytest.raises(ValueError, match="Fork-1"):
        UMDDataset(umd_root)


def test_missing_and_corrupt_files_name_the_file(umd_root: Path) -> None:
    ds = UMDDataset(umd_root)
    frame = ds.frames(categories=["knife"])[0]
    frame.depth_path.unlink()
    with pytest.raises(FileNotFoundError, match=str(frame.depth_path)):
        ds.read_depth(frame)
    frame.label_path.write_bytes(b"MATLAB? no, garbage" * 20)
    with pytest.raises(ValueError, match=str(frame.label_path)):
        ds.read_label(frame)
    frame.rgb_path.write_bytes(b"\xff\xd8\xff not really a jpeg")
    with pytest.raises(ValueError, match=str(frame.rgb_path)):
        ds.read_rgb(frame)
    Image.fromarray(np.zeros((H, W), np.uint8)).save(frame.depth_path)  # 8-bit, not mm
    with pytest.raises(ValueError, match=str(frame.depth_path)):
        ds.read_depth(frame)
    frame.depth_path.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(ValueError, match=str(frame.depth_path)):
        ds.read_depth(frame)


def test_label_out_of_range_or_missing_variable(umd_root: Path) -> None:
    ds = UMDDataset(umd_root)
    frame = ds.frames(categories=["saw"])[0]
    label = np.zeros((H, W), np.uint8)
    label[3, 3] = 9
    savemat(frame.label_path, {"gt_label": label})
    with pytest.raises(ValueError, match=rf"{frame.label_path}.*\[9\]"):
        ds.read_label(frame)
    savemat(frame.label_path, {"labels": label})
    with pytest.raises(ValueError, match="no 'gt_label'"):
        ds.read_label(frame)
    label[3, 3] = 2
    savemat(frame.label_path, {"gt_label": label.astype(np.float64)})  # MATLAB doubles
    read = ds.read_label(frame)
    assert read.dtype == np.uint8 and read[3, 3] == 2 and read.sum() == 2
    savemat(frame.label_path, {"gt_label": label + 0.5})
    with pytest.raises(ValueError, match="expected integer"):
        ds.read_label(frame)


def test_pick_images_deterministic_and_spread(umd_root: Path) -> None:
    picks = pick_images(umd_root, per_category=4, seed=0)
    assert list(picks) == list(CATEGORIES)
    for category, paths in picks.items():
        assert len(paths) == 4 == len(set(paths))
        instances = [p.parent.name for p in paths]
        assert sorted(instances) == [f"{category}_01"] * 2 + [f"{category}_02"] * 2
        assert all(p.name.endswith("_rgb.jpg") and p.is_file() for p in paths)
    assert pick_images(umd_root, per_category=4, seed=0) == picks
    other = pick_images(umd_root, per_category=4, seed=1)
    assert any(set(other[c]) != set(picks[c]) for c in CATEGORIES)
    with pytest.raises(ValueError, match="'bowl' has 6 images"):
        pick_images(umd_root, per_category=7)


def test_image_set_hash_is_content_and_order_sensitive(umd_root: Path, tmp_path: Path) -> None:
    paths = [p for ps in pick_images(umd_root, per_category=2).values() for p in ps]
    digest = image_set_hash(paths)
    reference = hashlib.sha256(
        b"".join(hashlib.sha256(p.read_bytes()).digest() for p in paths)
    ).hexdigest()
    assert digest == reference
    copies = []
    for i, path in enumerate(paths):
        copies.append(tmp_path / f"copy_{i}.jpg")
        shutil.copy(path, copies[-1])
    assert image_set_hash(copies) == digest  # bytes, not names
    assert image_set_hash(paths[::-1]) != digest
    data = bytearray(copies[0].read_bytes())
    data[-3] ^= 0xFF
    copies[0].write_bytes(bytes(data))
    assert image_set_hash(copies) != digest


def test_check_taxonomy_agrees_then_reports_planted_differences(umd_root: Path) -> None:
    assert check_taxonomy(umd_root) == []
    ds = UMDDataset(umd_root)
    knife = ds.frames(categories=["knife"])[2]
    label = np.zeros((H, W), np.uint8)
    label[1, 1], label[2, 2], label[3, 3] = 1, 2, 3  # scoop on a knife
    savemat(knife.label_path, {"gt_label": label})
    for frame in ds.frames(categories=["mug"]):  # mugs lose wrap-grasp
        savemat(frame.label_path, {"gt_label": np.where(ds.read_label(frame) == 7, 0, 1)
                                   .astype(np.uint8)})
    assert check_taxonomy(umd_root, max_frames_per_instance=None) == [
        "knife: unexpected label ids 3 (scoop)",
        "mug: missing label ids 4 (contain), 7 (wrap-grasp)",
    ]
    # Reading one frame per instance (the first) misses the knife's third frame.
    assert check_taxonomy(umd_root, max_frames_per_instance=1) == [
        "mug: missing label ids 4 (contain), 7 (wrap-grasp)",
    ]
