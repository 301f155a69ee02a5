"""Object isolation (Tab. 5) on tiny random SAM and Grounding DINO checkpoints.

The models are random, so nothing here is about mask quality: the tests check the wiring
against hand computations: a box in the image's pixels reaches SAM's prompt encoder at the
processor's rescaled coordinates, SAM's low-resolution mask comes back through the processor's
upsampling, the detector's boxes come back in the image's pixels with the post-processor's
scores, the box chosen (highest score, then the largest, then the first), the fallback, and
the compositing (outside the mask exactly gray, inside unchanged).
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from affprobe.checkpoints import CheckpointNotFoundError
from affprobe.errors import CorruptFileError
from segmentation.checkpoint import load_run
from segmentation.collapse import collapse
from segmentation.config import IsolationConfig
from segmentation.data import UMDSegmentationDataset
from segmentation.evaluate import evaluate_checkpoint, read_label_png
from segmentation.isolation import (
    GENERIC_PROMPT,
    Detector,
    Isolator,
    Segmenter,
    choose_box,
    composite,
    object_prompt,
    oracle_box,
)
from segmentation.published import PUBLISHED_TAB5
from segmentation.report import write_report

#: The tiny SAM's processor: longest side to 64, padded to 64 x 64.
SAM_SIDE = 64


def test_the_chosen_box_is_the_best_scored_then_the_largest_then_the_first():
    boxes = np.array([[0, 0, 4, 4], [0, 0, 10, 2], [5, 5, 9, 9], [1, 1, 3, 3]], float)
    assert choose_box(boxes, np.array([0.2, 0.9, 0.5, 0.1])) == 1
    # 0.7 three times: areas 16, 20 and 16 -> the 10 x 2 box
    assert choose_box(boxes, np.array([0.7, 0.7, 0.7, 0.1])) == 1
    # equal scores and equal areas (16 and 16): the first
    assert choose_box(boxes, np.array([0.7, 0.1, 0.7, 0.1])) == 0
    assert choose_box(np.zeros((0, 4)), np.zeros(0)) is None


def test_the_oracle_box_is_the_tight_inclusive_box_of_the_labelled_pixels():
    rng = np.random.default_rng(0)
    label = np.zeros((37, 53), np.uint8)
    label[rng.integers(5, 30, 12), rng.integers(3, 50, 12)] = rng.integers(1, 8, 12)
    rows = [r for r in range(37) if label[r].any()]
    cols = [c for c in range(53) if label[:, c].any()]
    assert oracle_box(label) == (cols[0], rows[0], cols[-1], rows[-1])
    assert oracle_box(np.zeros((4, 4), np.uint8)) is None


@pytest.mark.parametrize("gray", [128, 0, 255])
def test_compositing_keeps_the_mask_and_grays_the_rest_exactly(gray):
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (21, 34, 3), dtype=np.uint8)
    mask = rng.random((21, 34)) < 0.4
    out = composite(rgb, mask, gray)
    assert out.dtype == np.uint8 and out.shape == rgb.shape
    assert (out[~mask] == gray).all()
    np.testing.assert_array_equal(out[mask], rgb[mask])
    with pytest.raises(ValueError, match=r"mask \[21, 33\] does not match image \[21, 34\]"):
        composite(rgb, mask[:, :33])


def test_object_prompts_follow_grounding_dinos_caption_format():
    assert object_prompt("knife") == "a knife."
    assert object_prompt("  Wooden_Spoon. ") == "a wooden spoon."
    with pytest.raises(ValueError, match="empty"):
        object_prompt(" . ")


def _capture(module: torch.nn.Module, store: dict, key: str, inputs: bool = False):
    """Keep a module's keyword inputs (``inputs``) or its output under ``store[key]``."""
    if inputs:
        return module.register_forward_pre_hook(
            lambda _m, _a, kwargs: store.__setitem__(key, kwargs), with_kwargs=True)
    return module.register_forward_hook(lambda _m, _a, out: store.__setitem__(key, out))


def _sam_scale(height: int, width: int) -> tuple[float, float, int, int]:
    """SAM's resize: longest side to 64, the other rounded half up; the box's x and y factors."""
    scale = SAM_SIDE / max(height, width)
    new_h, new_w = int(height * scale + 0.5), int(width * scale + 0.5)
    return new_w / width, new_h / height, new_h, new_w


def _hand_mask(pred_masks: torch.Tensor, height: int, width: int) -> np.ndarray:
    """SAM's low-resolution logits -> the padded input size, unpadded, -> the image, > 0."""
    _, _, new_h, new_w = _sam_scale(height, width)
    up = F.interpolate(pred_masks[0].float(), (SAM_SIDE, SAM_SIDE), mode="bilinear",
                       align_corners=False)[..., :new_h, :new_w]
    full = F.interpolate(up, (height, width), mode="bilinear", align_corners=False)
    return (full > 0)[0, 0].numpy()


@pytest.mark.parametrize("shape", [(33, 51), (51, 33)])
def test_sam_sees_the_box_rescaled_and_its_mask_grays_the_background(tiny_sam, shape):
    height, width = shape
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    label = np.zeros(shape, np.uint8)
    label[8:20, 5:25] = 1
    label[22, 27] = 4
    segmenter = Segmenter(str(tiny_sam))
    seen: dict = {}
    hooks = [_capture(segmenter.model.prompt_encoder, seen, "prompt", inputs=True),
             _capture(segmenter.model, seen, "out")]
    try:
        isolation = Isolator("oracle", segmenter)(rgb, label=label)
    finally:
        for hook in hooks:
            hook.remove()
    box = (5.0, 8.0, 27.0, 22.0)  # columns 5..27, rows 8..22, inclusive
    assert isolation.box == box and isolation.source == "oracle" and not isolation.warning
    sx, sy, _, _ = _sam_scale(height, width)
    expected = torch.tensor([[[box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy]]])
    torch.testing.assert_close(seen["prompt"]["input_boxes"].double(), expected.double(),
                               rtol=0, atol=1e-5)
    mask = _hand_mask(seen["out"].pred_masks, height, width)
    assert 0 < mask.sum() < mask.size, "the random SAM should give a partial mask"
    np.testing.assert_array_equal(isolation.mask, mask)
    assert (isolation.image[~mask] == 128).all()
    np.testing.assert_array_equal(isolation.image[mask], rgb[mask])
    assert isolation.record()["mask_pixels"] == int(mask.sum())


def test_a_frame_without_labelled_pixels_is_left_as_it_is(tiny_sam):
    rgb = np.random.default_rng(3).integers(0, 256, (20, 24, 3), dtype=np.uint8)
    isolation = Isolator("oracle", Segmenter(str(tiny_sam)))(rgb, label=np.zeros((20, 24)))
    assert isolation.source == "fallback" and isolation.box is None and isolation.mask.all()
    np.testing.assert_array_equal(isolation.image, rgb)
    assert "no labelled pixel: the whole image is used" in isolation.warning


@pytest.mark.slow
def test_detector_boxes_come_back_in_image_pixels_and_the_best_one_prompts_sam(
    tiny_sam, tiny_gdino
):
    height, width = 333, 517
    rgb = np.random.default_rng(4).integers(0, 256, (height, width, 3), dtype=np.uint8)
    detector = Detector(str(tiny_gdino), box_threshold=0.0)
    segmenter = Segmenter(str(tiny_sam))
    seen: dict = {}
    hooks = [_capture(detector.model, seen, "detector_in", inputs=True),
             _capture(detector.model, seen, "detector_out"),
             _capture(segmenter.model.prompt_encoder, seen, "prompt", inputs=True)]
    try:
        isolation = Isolator("gdino-name", segmenter, detector)(rgb, name="knife")
        found = detector(rgb, GENERIC_PROMPT)
    finally:
        for hook in hooks:
            hook.remove()
    ids = seen["detector_in"]["input_ids"][0].tolist()
    assert detector.processor.tokenizer.decode(ids, skip_special_tokens=True) == GENERIC_PROMPT
    # By hand from the raw outputs of the generic prompt (the last call): scores are the
    # largest sigmoid over the tokens, boxes (cx, cy, w, h) in [0, 1] times the image size.
    raw = seen["detector_out"]
    scores = torch.sigmoid(raw.logits[0]).max(dim=-1).values.numpy()
    cx, cy, w, h = raw.pred_boxes[0].double().numpy().T
    boxes = np.stack([(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width,
                      (cy + h / 2) * height], axis=1)
    boxes = np.clip(boxes, 0, [width, height, width, height])
    keep = scores > 0.0
    assert len(found) == keep.sum() == 10
    np.testing.assert_allclose([d.box for d in found], boxes[keep], atol=1e-3)
    np.testing.assert_allclose([d.score for d in found], scores[keep], atol=1e-6)
    # The name prompt: its best box, rescaled for SAM, was the prompt.
    assert isolation.prompt == "a knife." and isolation.source == "detector"
    assert isolation.detections == 10
    sx, sy, _, _ = _sam_scale(height, width)
    x0, y0, x1, y1 = isolation.box
    torch.testing.assert_close(seen["prompt"]["input_boxes"][0, 0].double(),
                               torch.tensor([x0 * sx, y0 * sy, x1 * sx, y1 * sy]).double(),
                               rtol=0, atol=1e-4)
    named = detector(rgb, "a knife.")
    best = choose_box(np.array([d.box for d in named]), np.array([d.score for d in named]))
    assert isolation.box == named[best].box and isolation.score == named[best].score
    assert isolation.score == max(d.score for d in named)
    # No box above the threshold (the best score itself: kept boxes score strictly above it).
    detector.box_threshold = max(d.score for d in named)
    empty = Isolator("gdino-name", segmenter, detector)(rgb, name="knife")
    assert empty.source == "fallback" and empty.detections == 0 and empty.mask.all()
    np.testing.assert_array_equal(empty.image, rgb)
    assert "Grounding DINO found no box scoring above" in empty.warning
    assert "'a knife.': the whole image is used" in empty.warning


def test_missing_foreign_or_damaged_checkpoints_are_one_clear_error(tiny_sam, tmp_path):
    with pytest.raises(CheckpointNotFoundError) as err:
        Segmenter("sam-vit-huge")
    assert "facebook/sam-vit-huge" in str(err.value) and "--allow-download" in str(err.value)
    with pytest.raises(CheckpointNotFoundError, match="IDEA-Research/grounding-dino-base"):
        Detector("grounding-dino-base")
    with pytest.raises(ValueError, match="holds a 'sam' checkpoint, not the Grounding DINO"):
        Detector(str(tiny_sam))
    damaged = tmp_path / "sam"
    damaged.mkdir()
    for path in tiny_sam.iterdir():
        (damaged / path.name).write_bytes(path.read_bytes())
    weights = damaged / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(CorruptFileError, match=f"{damaged}: cannot load the SAM segmenter"):
        Segmenter(str(damaged))
    weights.rename(damaged / "pytorch_model.bin")
    with pytest.raises(FileNotFoundError, match="holds no safetensors weights"):
        Segmenter(str(damaged))


def _frames_by_hand(dataset, segmenter, crop: int) -> dict[str, np.ndarray]:
    """Each test frame isolated by hand (oracle box, SAM mask, gray), then the centre crop."""
    windows = {}
    for frame in dataset.frames:
        rgb, label = dataset.umd.read_rgb(frame), dataset.umd.read_label(frame)
        isolated = composite(rgb, segmenter(rgb, oracle_box(label)))
        y0, x0 = (rgb.shape[0] - crop) // 2, (rgb.shape[1] - crop) // 2
        windows[f"{frame.instance}_{frame.frame}"] = isolated[y0 : y0 + crop, x0 : x0 + crop]
    return windows


@pytest.mark.slow
def test_segment_eval_isolates_each_full_frame_before_the_crop(
    eval_scenes, narrow_run, make_run, tiny_sam, tiny_gdino, segment, tmp_path
):
    out = tmp_path / "eval-oracle"
    code, _, err = segment(["eval", "--checkpoint", str(narrow_run), "--data", str(eval_scenes),
                            "--isolation", "oracle", "--segmenter", str(tiny_sam), "--tau", "1e-6",
                            "--out", str(out), "--no-progress"])
    assert code == 0, err
    model, config = load_run(narrow_run)
    dataset = UMDSegmentationDataset(eval_scenes, "test", config, augment=False)
    windows = _frames_by_hand(dataset, Segmenter(str(tiny_sam)), config.crop)
    rows = list(csv.DictReader((out / "isolation.csv").open()))
    assert [row["image"] for row in rows] == list(windows)
    for frame, row in zip(dataset.frames, rows, strict=True):
        box = oracle_box(dataset.umd.read_label(frame))
        assert tuple(float(row[k]) for k in ("x0", "y0", "x1", "y1")) == box
        assert row["source"] == "oracle" and row["warning"] == ""
    # What the network saw is the hand-isolated crop; the ground truth is the frame's own.
    for name, window in windows.items():
        shown = np.asarray(Image.open(out / "examples" / f"{name}_rgb.png"))
        np.testing.assert_array_equal(shown, window)
    batch = torch.stack([torch.from_numpy(w).permute(2, 0, 1).float() / 255.0
                         for w in windows.values()])
    with torch.inference_mode():
        labels = collapse(torch.sigmoid(model(batch)["logits"]), 0.0).numpy()
    for i, (name, item) in enumerate(zip(windows, dataset, strict=True)):
        np.testing.assert_array_equal(read_label_png(out / "pred" / f"{name}.png"), labels[i])
        np.testing.assert_array_equal(read_label_png(out / "gt" / f"{name}.png"),
                                      item["label"].numpy())
    summary = json.loads((out / "summary.json").read_text())
    assert summary["isolation"] == {"regime": "oracle", "segmenter": str(tiny_sam), "gray": 128,
                                    "fallbacks": 0}
    assert json.loads((out / "run.json").read_text())["config"]["isolation"] == "oracle"
    # Grounding DINO with each frame's category; the default folder names the regime.
    run = make_run(tmp_path / "run", eval_scenes)
    isolator = IsolationConfig(segmenter=str(tiny_sam), detector=str(tiny_gdino),
                               box_threshold=0.0)
    result = evaluate_checkpoint(run, eval_scenes, isolation="gdino-name", isolator=isolator,
                                 progress=False)
    assert result.out_dir == run / "eval-test-gdino-name"
    rows = list(csv.DictReader((result.out_dir / "isolation.csv").open()))
    assert [row["prompt"] for row in rows] == [f"a {f.category}." for f in dataset.frames]
    assert {row["source"] for row in rows} == {"detector"}
    assert result.summary["isolation"]["detector"] == str(tiny_gdino)


def test_isolation_is_refused_for_label_png_folders(segment, tmp_path):
    code, _, err = segment(["eval", "--pred", str(tmp_path), "--gt", str(tmp_path),
                            "--isolation", "oracle"])
    assert code == 2 and err.count("\n") == 1 and "applies to checkpoint evaluations" in err


# --- fallbacks: no box, an empty mask; scored raw or skipped (Tab. 5) ----------------------


def test_each_fallback_records_its_reason(tiny_sam, blind_sam):
    rgb = np.random.default_rng(5).integers(0, 256, (20, 24, 3), dtype=np.uint8)
    label = np.zeros((20, 24), np.uint8)
    label[4:12, 6:15] = 3
    no_box = Isolator("oracle", Segmenter(str(tiny_sam)))(rgb, label=np.zeros((20, 24)))
    assert no_box.fallback == "no-box" and no_box.record()["fallback"] == "no-box"
    empty = Isolator("oracle", Segmenter(str(blind_sam)))(rgb, label=label)
    assert empty.source == "fallback" and empty.fallback == "empty-mask"
    assert empty.box == oracle_box(label) and empty.mask.all()
    np.testing.assert_array_equal(empty.image, rgb)
    assert "SAM's mask for the box is empty" in empty.warning
    isolated = Isolator("oracle", Segmenter(str(tiny_sam)))(rgb, label=label)
    assert isolated.source == "oracle" and isolated.fallback is None


def _rows_by_image(result) -> dict[str, dict]:
    """Per-image rows by image, NaN (a class absent from the ground truth) as None."""
    def cell(value):
        return None if isinstance(value, float) and math.isnan(value) else value

    return {row["image"]: {k: cell(v) for k, v in row.items()} for row in result.per_image}


@pytest.mark.slow
def test_fallback_frames_are_scored_raw_or_skipped_and_counted_in_tab5(
    eval_scenes, narrow_run, tiny_sam, tiny_gdino, blind_sam, tmp_path
):
    """Two test frames; Grounding DINO's threshold set between their best scores, so one frame
    has a box and the other none. ``raw`` scores the box-less frame on its raw image (its row is
    the plain evaluation's), ``skip`` leaves it out of every score and output but
    isolation.csv; both count it, and Tab. 5 shows the counts and the rule."""
    dataset = UMDSegmentationDataset(eval_scenes, "test", load_run(narrow_run)[1], augment=False)
    names = [f"{f.instance}_{f.frame}" for f in dataset.frames]
    detector = Detector(str(tiny_gdino), box_threshold=0.0)
    best = [max(d.score for d in detector(dataset.umd.read_rgb(f), object_prompt(f.category)))
            for f in dataset.frames]
    assert best[0] != best[1]
    kept, dropped = (names[0], names[1]) if best[0] > best[1] else (names[1], names[0])
    isolator = IsolationConfig(segmenter=str(tiny_sam), detector=str(tiny_gdino),
                               box_threshold=min(best))  # kept boxes score strictly above it
    plain = evaluate_checkpoint(narrow_run, eval_scenes, tmp_path / "plain", tau=1e-6,
                                progress=False)
    results = {rule: evaluate_checkpoint(narrow_run, eval_scenes, tmp_path / rule, tau=1e-6,
                                         isolation="gdino-name", isolator=isolator,
                                         isolation_fallback=rule, progress=False)
               for rule in ("raw", "skip")}
    raw, skip = results["raw"], results["skip"]
    assert raw.summary["isolation_frames"] == {"frames": 2, "no_box": 1, "empty_mask": 0,
                                               "fallback": "raw", "scored": 2}
    assert skip.summary["isolation_frames"] == {**raw.summary["isolation_frames"],
                                                "fallback": "skip", "scored": 1}
    assert raw.summary["images"] == 2 and skip.summary["images"] == 1
    # raw: the box-less frame is the raw image, scored as in the plain evaluation
    assert _rows_by_image(raw)[dropped] == _rows_by_image(plain)[dropped]
    # skip: only the isolated frame is scored, exactly as under raw; nothing else of the other
    assert list(_rows_by_image(skip)) == [kept]
    assert _rows_by_image(skip)[kept] == _rows_by_image(raw)[kept]
    assert [p.stem for p in (skip.out_dir / "pred").iterdir()] == [kept]
    assert [p.stem for p in (skip.out_dir / "gt").iterdir()] == [kept]
    assert not list((skip.out_dir / "examples").glob(f"{dropped}_*"))
    rows = {row["image"]: row for row in csv.DictReader((skip.out_dir / "isolation.csv").open())}
    assert (rows[kept]["fallback"], rows[kept]["scored"]) == ("", "True")
    assert (rows[dropped]["fallback"], rows[dropped]["scored"]) == ("no-box", "False")
    # SAM returning empty masks for every oracle box: raw is the plain evaluation, skip scores
    # nothing (NaN scores, not an error).
    blind = IsolationConfig(segmenter=str(blind_sam))
    empty = {rule: evaluate_checkpoint(narrow_run, eval_scenes, tmp_path / f"blind-{rule}",
                                       tau=1e-6, isolation="oracle", isolator=blind,
                                       isolation_fallback=rule, progress=False)
             for rule in ("raw", "skip")}
    assert empty["raw"].summary["jaccard"] == plain.summary["jaccard"]
    assert empty["skip"].summary["isolation_frames"] == {
        "frames": 2, "no_box": 0, "empty_mask": 2, "fallback": "skip", "scored": 0}
    assert empty["skip"].summary["images"] == 0 and math.isnan(empty["skip"].summary["jaccard"])
    # Tab. 5: frames scored and the fallbacks per row, the rule under the table.
    written = write_report({"Ours": [tmp_path / "plain"]}, tmp_path / "report",
                           isolation={"gdino-name": tmp_path / "skip",
                                      "oracle": tmp_path / "blind-skip"})
    table = list(csv.reader(written["tab5_isolation.csv"].open()))
    assert table[0][3:6] == ["Frames scored", "No box", "Empty mask"]
    assert table[1][3:6] == ["2", "—", "—"]
    assert table[2][0] == PUBLISHED_TAB5["gdino-name"].method
    assert table[2][1:6] == [f"{skip.summary['jaccard']:.2f}", f"{skip.summary['fbeta']:.2f}",
                             "1 of 2", "1", "0"]
    assert table[3][1:6] == ["—", "—", "0 of 2", "0", "2"]
    notes = written["REPORT.md"].read_text().split("**Tab. 5")[1]
    assert "fallback: isolation falls back where it finds no box" in notes
    assert "skip: a frame whose isolation fell back is left out of that regime's scores" in notes
    assert "raw: a frame" not in notes
    raw_report = write_report({"Ours": [tmp_path / "plain"]}, tmp_path / "report-raw",
                              isolation={"gdino-name": tmp_path / "raw"})
    raw_table = list(csv.reader(raw_report["tab5_isolation.csv"].open()))
    assert raw_table[2][3:6] == ["2 of 2", "1", "0"]
    assert "raw: a frame whose isolation fell back is scored on its raw image" in \
        raw_report["REPORT.md"].read_text()
