"""The UMD segmentation Dataset: splits, crop, targets, cached normals, class counts, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from affprobe.umd import UMDDataset, write_frame_files
from segmentation.config import DataConfig
from segmentation.data import UMDSegmentationDataset, split_frames
from segmentation.losses import class_weights
from segmentation.normals import normals_from_depth


@pytest.fixture
def synth(scenes, tmp_path, monkeypatch):
    """The scenes, with a cache of this test's own (so cache files can be checked)."""
    monkeypatch.setenv("AFFPROBE_CACHE", str(tmp_path / "cache"))
    return scenes


def test_carve_out_is_seeded_disjoint_and_30_percent(synth):
    umd = UMDDataset(synth)
    official = {(f.instance, f.frame) for f in umd.frames(split="train")}
    train = {(f.instance, f.frame) for f in split_frames(umd, "train", seed=42)}
    val = {(f.instance, f.frame) for f in split_frames(umd, "val", seed=42)}
    assert train | val == official and not train & val
    assert len(val) == round(0.3 * len(official))
    assert val == {(f.instance, f.frame) for f in split_frames(umd, "val", seed=42)}
    assert val != {(f.instance, f.frame) for f in split_frames(umd, "val", seed=7)}
    test = {f.instance for f in split_frames(umd, "test")}
    assert not test & {i for i, _ in official}


def test_the_carve_out_and_class_weights_follow_the_split_seed_not_the_run_seed(synth):
    """Seeds 41/42/43 train on the same frames with the same class weights (the paper varies
    only the training seed); another split seed draws another carve-out."""

    def carve_out(**settings) -> tuple[list[tuple[str, str]], list[float]]:
        ds = UMDSegmentationDataset(synth, "train", DataConfig(crop=84, size=84, **settings))
        frames = [(f.instance, f.frame) for f in ds.frames]
        return frames, class_weights(*ds.pixel_counts()).tolist()

    frames, weights = carve_out(seed=41)
    assert DataConfig().split_seed == 0
    for seed in (42, 43):
        assert carve_out(seed=seed) == (frames, weights)
    assert frames == [(f.instance, f.frame)
                      for f in split_frames(UMDDataset(synth), "train", seed=0)]
    other_frames, other_weights = carve_out(seed=41, split_seed=1)
    assert other_frames != frames and other_weights != weights


def test_item_is_the_centre_crop_of_the_files(synth):
    config = DataConfig(crop=84, size=84)
    ds = UMDSegmentationDataset(synth, "val", config)
    item = ds[1]
    frame = ds.frames[1]
    rgb, depth, label = ds.umd.read_rgb(frame), ds.umd.read_depth(frame), ds.umd.read_label(frame)
    y0, x0 = (96 - 84) // 2, (128 - 84) // 2
    window = (slice(y0, y0 + 84), slice(x0, x0 + 84))
    assert item["image"].shape == (3, 84, 84) and item["image"].dtype == torch.float32
    np.testing.assert_allclose(
        item["image"].permute(1, 2, 0).numpy(), rgb[window] / 255.0, atol=1e-6
    )
    assert torch.equal(item["label"], torch.from_numpy(label[window].astype(np.int64)))
    assert torch.equal(item["depth"], torch.from_numpy(depth[window]))
    assert torch.equal(item["valid"], torch.from_numpy(depth[window] > 0))
    for c in range(7):
        assert torch.equal(item["target"][c].bool(), item["label"] == c + 1)
    k = ds.umd.intrinsics
    assert item["intrinsics"].tolist() == pytest.approx([k.fx, k.fy, k.cx - x0, k.cy - y0])
    full, _ = normals_from_depth(depth, k, median=5)  # normals of the full frame, then cropped
    np.testing.assert_allclose(item["normals"].permute(1, 2, 0).numpy(), full[window], atol=2e-3)
    assert item["frame"] == {
        "category": frame.category,
        "instance": frame.instance,
        "frame": frame.frame,
    }


def test_normals_cache_is_used_and_file_normals_are_exact(synth, tmp_path):
    config = DataConfig(crop=84, size=84, normals_cache=str(tmp_path / "normals"))
    ds = UMDSegmentationDataset(synth, "val", config)
    first = ds[0]["normals"]
    files = list((tmp_path / "normals").rglob("*.npy"))
    assert len(files) == 1
    assert torch.equal(ds[0]["normals"], first)
    np.save(files[0], np.zeros((96, 128, 3), dtype=np.float16))  # the cache is really read
    assert float(ds[0]["normals"].abs().max()) == 0.0
    exact = UMDSegmentationDataset(
        synth, "val", DataConfig(crop=84, size=84, normals_source="file")
    )
    frame = exact.frames[0]
    np.testing.assert_array_equal(
        exact[0]["normals"].permute(1, 2, 0).numpy(), exact.umd.read_normals(frame)[6:90, 22:106]
    )


def test_training_items_are_augmented_per_epoch_and_resized(synth):
    config = DataConfig(crop=84, size=56)
    ds = UMDSegmentationDataset(synth, "train", config)
    a, b = ds[0], ds[0]
    assert a["image"].shape == (3, 56, 56) and torch.equal(a["image"], b["image"])
    ds.set_epoch(1)
    assert not torch.equal(ds[0]["image"], a["image"])
    plain = UMDSegmentationDataset(synth, "val", config)[0]
    assert plain["intrinsics"][0] == pytest.approx(plain["intrinsics"][1])
    assert float(plain["intrinsics"][0]) == pytest.approx(UMDDataset(synth).intrinsics.fx * 56 / 84)


def test_pixel_counts_match_the_label_files_and_are_cached(synth, tmp_path):
    ds = UMDSegmentationDataset(synth, "train", DataConfig(crop=84, size=84))
    positive, total = ds.pixel_counts()
    expected = np.zeros(8, dtype=np.int64)
    for frame in ds.frames:
        expected += np.bincount(ds.umd.read_label(frame)[6:90, 22:106].ravel(), minlength=8)
    assert positive == expected[1:].tolist() and total == len(ds) * 84 * 84
    assert list((tmp_path / "cache" / "pixel-counts").glob("*.json"))
    assert class_weights(positive, total).min() > 1.0


def _write_frame(root, instance, frame, depth_shape=(48, 64), label=None):
    rgb = np.zeros((48, 64, 3), dtype=np.uint8)
    depth = np.full(depth_shape, 1.0, dtype=np.float32)
    label = np.zeros((48, 64), dtype=np.uint8) if label is None else label
    write_frame_files(root / "tools" / instance, f"{instance}_{frame}", rgb, depth, label)


def test_bad_input_gets_one_clear_error(tmp_path):
    root = tmp_path / "bad"
    _write_frame(root, "knife_01", "00000001")
    _write_frame(root, "knife_01", "00000002", depth_shape=(40, 64))
    (root / "category_split.txt").write_text("1 knife_01\n")
    ds = UMDSegmentationDataset(root, "trainval", DataConfig(crop=32, size=32))
    with pytest.raises(ValueError, match=r"sizes differ: .*depth .*00000002_depth.png is 40x64"):
        ds[1]
    with pytest.raises(ValueError, match="crop 448 is larger than frame"):
        UMDSegmentationDataset(root, "trainval", DataConfig())[0]
    positive, total = UMDSegmentationDataset(
        root, "trainval", DataConfig(crop=32, size=32), frames=ds.frames[:1]
    ).pixel_counts()
    with pytest.raises(ValueError, match="grasp, cut, scoop, contain, pound, support, wrap-grasp"):
        class_weights(positive, total)
    label = np.zeros((48, 64), dtype=np.uint8)
    label[0, 0] = 9
    _write_frame(root, "knife_01", "00000003", label=label)
    ds = UMDSegmentationDataset(root, "trainval", DataConfig(crop=32, size=32))
    with pytest.raises(ValueError, match=r"00000003_label.mat holds ids \[9\]"):
        ds[2]
    with pytest.raises(ValueError, match="unknown split"):
        UMDSegmentationDataset(root, "validation")
