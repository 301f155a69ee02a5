"""`segment predict`: maps back onto the image, packets on the mask, files; images of any size,
folders, isolation before the network."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from affprobe.images import read_rgb
from segmentation.checkpoint import load_run
from segmentation.collapse import collapse
from segmentation.data import UMDSegmentationDataset
from segmentation.evaluate import read_label_png
from segmentation.isolation import GENERIC_PROMPT, Detector, Segmenter, choose_box, composite
from segmentation.overlay import overlay_scale
from segmentation.predict import predict_file, predict_maps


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
    stem = frame.stem
    printed = json.loads((tmp_path / f"{stem}_packets.json").read_text())
    assert stdout.splitlines()[-1] == f"predicted 1 of 1 images: {tmp_path}"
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
    overlay = Image.open(tmp_path / f"{stem}_overlay.png")
    assert overlay.size == (480, 384) and overlay.mode == "RGB"  # 80 x 64, upscaled 6 times
    labels = read_label_png(tmp_path / f"{stem}_labels.png")
    np.testing.assert_array_equal(labels, collapse(probs))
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


@pytest.fixture(scope="module")
def odd_images(eval_scenes, tmp_path_factory) -> Path:
    """A folder of images of odd sizes made from a synthetic frame: 517 x 333 (a JPEG),
    333 x 517 portrait and a 61 x 75 greyscale PNG (width x height)."""
    folder = tmp_path_factory.mktemp("odd-images")
    frame = Image.open(next(iter((eval_scenes / "tools" / "mug_02").glob("*_rgb.jpg"))))
    frame.resize((517, 333), Image.Resampling.BICUBIC).save(folder / "wide.jpg", quality=95)
    frame.resize((333, 517), Image.Resampling.BICUBIC).save(folder / "tall.png")
    frame.convert("L").resize((61, 75)).save(folder / "grey.png")
    (folder / "notes.txt").write_text("not an image")
    return folder


def _square_window(height: int, width: int) -> tuple[int, int, int]:
    side = min(height, width)
    return (width - side) // 2, (height - side) // 2, side


def test_predict_maps_fits_any_image_as_its_largest_centred_square(narrow_run):
    model, config = load_run(narrow_run)
    rgb = np.random.default_rng(0).integers(0, 256, (517, 333, 3), dtype=np.uint8)
    seen: dict = {}
    hooks = [model.register_forward_pre_hook(lambda _m, args: seen.__setitem__("in", args[0])),
             model.register_forward_hook(lambda _m, _a, out: seen.__setitem__("out", out))]
    try:
        maps = predict_maps(model, rgb, config.crop, config.size, fit="square")
    finally:
        for hook in hooks:
            hook.remove()
    x0, y0, side = maps.window
    assert (x0, y0, side) == _square_window(517, 333) == (0, 92, 333) and maps.fit == "square"
    # The network input is the square resized with antialiasing (PIL's bilinear filter, to
    # within PIL's rounding to 8 bits).
    square = Image.fromarray(rgb[y0 : y0 + side, x0 : x0 + side])
    reference = np.asarray(square.resize((56, 56), Image.Resampling.BILINEAR)) / 255.0
    np.testing.assert_allclose(seen["in"][0].permute(1, 2, 0).numpy(), reference, atol=0.004)
    # Back on the image: the output upsampled to the square, zero elsewhere.
    up = torch.nn.functional.interpolate(torch.sigmoid(seen["out"]["logits"]), (side, side),
                                         mode="bilinear", align_corners=False)[0].numpy()
    np.testing.assert_allclose(maps.probabilities[:, y0 : y0 + side, x0 : x0 + side], up,
                               atol=1e-6)
    assert not maps.probabilities[:, :y0].any() and not maps.probabilities[:, y0 + side :].any()
    with pytest.raises(ValueError, match="fit it as the largest centred square"):
        predict_maps(model, rgb[:40, :40], config.crop, config.size, fit="crop")


@pytest.mark.slow
def test_segment_predict_on_a_folder_of_images_of_any_size(narrow_run, odd_images, segment,
                                                          tmp_path):
    out = tmp_path / "zero-shot"
    code, stdout, err = segment(["predict", str(odd_images), "--checkpoint", str(narrow_run),
                                 "--task", "grasp,contain", "--tau", "0.005", "--sheet-rows",
                                 "2", "--out", str(out)])
    assert code == 0, err
    names = ["grey.png", "tall.png", "wide.jpg"]  # sorted; notes.txt is not an image
    printed = [json.loads((out / f"{Path(name).stem}_packets.json").read_text())
               for name in names]
    assert [Path(p["image"]).name for p in printed] == names
    assert [line.split(": ")[0] for line in stdout.splitlines()[:3]] == [
        str(odd_images / name) for name in names]
    model, config = load_run(narrow_run)
    for shown, name in zip(printed, names, strict=True):
        rgb = read_rgb(odd_images / name)
        height, width = rgb.shape[:2]
        x0, y0, side = _square_window(height, width)
        assert shown["fit"] == "square"
        assert shown["window"] == {"x0": x0, "y0": y0, "side": side}
        maps = predict_maps(model, rgb, config.crop, config.size, fit="square")
        stem = Path(name).stem
        np.testing.assert_array_equal(read_label_png(out / f"{stem}_labels.png"), maps.labels)
        k = overlay_scale(height, width)  # 1, or a whole factor for a small image
        assert Image.open(out / f"{stem}_overlay.png").size == (width * k, height * k)
        assert [p["task"] for p in shown["packets"]] == ["grasp", "contain"]
        for packet in shown["packets"]:
            u, v = packet["pixel"]
            assert maps.probabilities[packet["class_id"] - 1, v, u] > 0.005
            assert x0 <= u < x0 + side and y0 <= v < y0 + side
            assert packet["point"] is None and "the 3-D point needs depth" in packet["message"]
            assert np.linalg.norm(packet["normal"]) == pytest.approx(1.0, abs=1e-6)
    sheets = sorted(out.glob("contact_sheet_*.png"))
    assert [p.name for p in sheets] == ["contact_sheet_01.png", "contact_sheet_02.png"]
    assert f"contact sheets: {sheets[0]}, {sheets[1]}" in stdout.splitlines()
    assert json.loads((out / "run.json").read_text())["images"] == [
        str(odd_images / name) for name in names]
    # Predicted again into the folder (--overwrite), for one image: the earlier outputs are gone.
    code, stdout, _ = segment(["predict", str(odd_images / "wide.jpg"), "--checkpoint",
                               str(narrow_run), "--out", str(out), "--overwrite"])
    assert code == 0 and stdout.startswith(f"{odd_images / 'wide.jpg'}: ")
    assert sorted(p.name for p in out.glob("*.png")) == [
        "contact_sheet_01.png", "wide_labels.png", "wide_overlay.png"]


@pytest.mark.slow
def test_segment_predict_isolates_the_object_before_the_network(
    narrow_run, odd_images, tiny_sam, tiny_gdino, segment, tmp_path
):
    out = tmp_path / "isolated"
    code, stdout, err = segment(["predict", str(odd_images / "tall.png"), str(odd_images /
                                 "wide.jpg"), "--checkpoint", str(narrow_run), "--isolation",
                                 "gdino-generic", "--segmenter", str(tiny_sam), "--detector",
                                 str(tiny_gdino), "--box-threshold", "0", "--out", str(out)])
    assert code == 0, err
    model, config = load_run(narrow_run)
    detector = Detector(str(tiny_gdino), box_threshold=0.0)
    segmenter = Segmenter(str(tiny_sam))
    for shown in (json.loads(p.read_text()) for p in sorted(out.glob("*_packets.json"))):
        path = Path(shown["image"])
        rgb = read_rgb(path)
        found = detector(rgb, GENERIC_PROMPT)
        best = found[choose_box([d.box for d in found], [d.score for d in found])]
        isolated = composite(rgb, segmenter(rgb, best.box))
        record = shown["isolation"]
        assert record["prompt"] == GENERIC_PROMPT and record["source"] == "detector"
        assert record["box"] == [round(v, 3) for v in best.box]
        np.testing.assert_array_equal(np.asarray(Image.open(out / f"{path.stem}_isolated.png")),
                                      isolated)
        maps = predict_maps(model, isolated, config.crop, config.size, fit="square")
        np.testing.assert_array_equal(read_label_png(out / f"{path.stem}_labels.png"),
                                      maps.labels)
    assert json.loads((out / "run.json").read_text())["isolation"]["regime"] == "gdino-generic"


@pytest.mark.slow
def test_isolation_fallback_skip_predicts_only_the_images_that_were_isolated(
    narrow_run, odd_images, tiny_sam, tiny_gdino, segment, tmp_path
):
    images = [odd_images / "tall.png", odd_images / "wide.jpg"]
    detector = Detector(str(tiny_gdino), box_threshold=0.0)
    best = [max(d.score for d in detector(read_rgb(path), GENERIC_PROMPT)) for path in images]
    assert best[0] != best[1]
    kept, dropped = (images[0], images[1]) if best[0] > best[1] else (images[1], images[0])
    shown = {}
    for rule in ("raw", "skip"):
        code, stdout, err = segment(
            ["predict", *map(str, images), "--checkpoint", str(narrow_run), "--isolation",
             "gdino-generic", "--segmenter", str(tiny_sam), "--detector", str(tiny_gdino),
             "--box-threshold", repr(min(best)), "--isolation-fallback", rule, "--tau", "1e-6",
             "--out", str(tmp_path / rule)])
        assert code == 0, err
        written = [json.loads(p.read_text()) for p in (tmp_path / rule).glob("*_packets.json")]
        shown[rule] = {Path(r["image"]).name: r for r in written}
        assert ("1 skipped (isolation fell back)" in stdout) == (rule == "skip"), stdout
    raw, skip = shown["raw"], shown["skip"]
    assert raw[dropped.name]["isolation"]["fallback"] == "no-box"
    assert raw[dropped.name]["skipped"] is None and raw[dropped.name]["packets"]
    assert skip[kept.name] == {**raw[kept.name], "files": skip[kept.name]["files"]}
    assert skip[dropped.name]["packets"] == [] and skip[dropped.name]["window"] is None
    assert skip[dropped.name]["skipped"].startswith("not predicted: isolation fell back (no-box")
    assert sorted(p.name for p in (tmp_path / "skip").glob(f"{dropped.stem}_*")) == [
        f"{dropped.stem}_packets.json"]
    assert json.loads((tmp_path / "skip" / f"{dropped.stem}_packets.json").read_text()) == \
        skip[dropped.name]
    assert (tmp_path / "skip" / f"{kept.stem}_overlay.png").is_file()


def test_read_image_turns_a_photo_upright_by_its_exif_orientation(tmp_path):
    rgb = np.random.default_rng(1).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    Image.fromarray(rgb).save(tmp_path / "photo.png", exif=exif.tobytes())
    np.testing.assert_array_equal(read_rgb(tmp_path / "photo.png"), np.rot90(rgb, -1))


def test_predict_refuses_what_it_cannot_do_in_one_line(narrow_run, odd_images, segment,
                                                       tmp_path):
    base = ["predict", str(odd_images / "wide.jpg"), "--checkpoint", str(narrow_run)]
    cases = {
        "give it with --object-name": ["--isolation", "gdino-name"],
        "a depth map goes with a single image; 3 images": [
            "--depth", str(tmp_path / "d.npy")],
    }
    for needle, extra in cases.items():
        argv = [*base, *extra]
        if "--depth" in extra:
            argv[1] = str(odd_images)
        code, _, err = segment(argv)
        assert code == 2 and needle in err and err.count("\n") == 1, err
    (tmp_path / "wide.png").write_bytes((odd_images / "tall.png").read_bytes())
    code, _, err = segment([base[0], str(tmp_path / "wide.png"), *base[1:]])
    assert code == 2 and "share the stem 'wide'" in err
    assert not any(tmp_path.glob("*/run.json"))
