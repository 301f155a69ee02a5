"""`segment predict` and ``predict_file``: maps back onto the frame, packets on the mask, files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from segmentation.checkpoint import load_run
from segmentation.collapse import collapse
from segmentation.data import UMDSegmentationDataset
from segmentation.evaluate import read_label_png
from segmentation.predict import predict_file


@pytest.mark.slow
def test_predict_maps_back_to_the_frame_and_packs_on_the_mask(
    eval_scenes, narrow_run, segment, tmp_path
):
    frame = next(iter((eval_scenes / "tools" / "mug_02").glob("*_rgb.jpg")))
    depth_png = frame.with_name(frame.name.replace("_rgb.jpg", "_depth.png"))
    k = (70.0, 70.0, 39.5, 31.5)
    maps = predict_file(narrow_run, frame, depth=depth_png, intrinsics=k).prediction
    probs = maps.probabilities
    # Inside the centre window the maps are the model's output on the evaluation crop.
    model, config = load_run(narrow_run)
    dataset = UMDSegmentationDataset(eval_scenes, "test", config, augment=False)
    index = [f.rgb_path for f in dataset.frames].index(frame)
    with torch.inference_mode():
        expected = torch.sigmoid(model(dataset[index]["image"][None])["logits"])[0].numpy()
    x0, y0, crop = maps.window
    assert (x0, y0, crop) == (12, 4, 56)
    np.testing.assert_allclose(probs[:, y0 : y0 + crop, x0 : x0 + crop], expected, atol=1e-5)
    outside = np.ones(probs.shape[1:], bool)
    outside[y0 : y0 + crop, x0 : x0 + crop] = False
    assert (probs[:, outside] == 0).all()
    # The untrained model is unsure everywhere: pick tau so that about 30% of the window of
    # 'contain' lies above it, which gives a real, non-convex mask to pack.
    tau = float(np.quantile(expected[3], 0.7))
    code, stdout, _ = segment(["predict", str(frame), "--checkpoint", str(narrow_run), "--depth",
                               str(depth_png), "--intrinsics", ",".join(map(str, k)), "--task",
                               "contain,wrap-grasp", "--tau", str(tau), "--out", str(tmp_path)])
    assert code == 0
    printed = json.loads(stdout)
    assert [p["task"] for p in printed["packets"]] == ["contain", "wrap-grasp"]
    result = predict_file(narrow_run, frame, depth=depth_png, intrinsics=k,
                          tasks=("contain", "wrap-grasp"), tau=tau)
    depth = np.asarray(Image.open(depth_png), dtype=np.float64) / 1000.0
    assert result.packets[0].found
    for packet, shown in zip(result.packets, printed["packets"], strict=True):
        assert shown["found"] == packet.found
        if not packet.found:
            continue
        u, v = packet.pixel
        assert probs[packet.class_id - 1, v, u] > tau
        assert x0 <= u < x0 + crop and y0 <= v < y0 + crop
        if depth[v, u] > 0:
            ray = np.array([(u - k[2]) / k[0], (v - k[3]) / k[1], 1.0])
            np.testing.assert_allclose(packet.point, depth[v, u] * ray, atol=1e-6)
        assert np.linalg.norm(packet.normal) == pytest.approx(1.0, abs=1e-6)
    stem = frame.stem
    overlay = Image.open(tmp_path / f"{stem}_overlay.png")
    assert overlay.size == (80, 64) and overlay.mode == "RGB"
    labels = read_label_png(tmp_path / f"{stem}_labels.png")
    np.testing.assert_array_equal(labels, collapse(probs))
    assert json.loads((tmp_path / f"{stem}_packets.json").read_text())["packets"] == json.loads(
        json.dumps(printed["packets"])
    )
    assert json.loads((tmp_path / "run.json").read_text())["config"]["tau"] == tau


def test_predict_rejects_unknown_task_and_mismatched_depth(eval_scenes, narrow_run, segment,
                                                           tmp_path):
    frame = next(iter((eval_scenes / "tools" / "knife_02").glob("*_rgb.jpg")))
    code, _, err = segment(["predict", str(frame), "--checkpoint", str(narrow_run), "--task",
                            "slice"])
    assert code == 2 and "unknown affordance 'slice'" in err
    np.save(tmp_path / "d.npy", np.ones((10, 10), np.float32))
    code, _, err = segment(["predict", str(frame), "--checkpoint", str(narrow_run), "--depth",
                            str(tmp_path / "d.npy")])
    assert code == 2 and "is 10x10 but image" in err
