"""What ``affprobe act`` gives a person: no 3-D point from anisotropic guessed intrinsics, a
queries file whose bad rows are listed while the others are answered, and an overlay that says
what happened, its masks the packets' own at the tau used.

References outside the code under test: the packets' masks are the decoder's map ``> tau``
(computed here from the prediction); the upscaled photo is compared pixel by pixel with the
input image.
"""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from act import Actor
from act.cli import main
from act.overlay import MIN_LONG_SIDE
from affprobe.taxonomy import AFFORDANCE_IDS, AFFORDANCES
from affprobe.umd import UMDDataset


def _actor(loaded, router, run: Path, **settings) -> Actor:
    from segmentation.checkpoint import load_run

    decoder, config = load_run(run)
    return Actor(loaded, router, decoder, config, **settings)


def _frame(scenes: Path, category: str):
    return UMDDataset(scenes).frames("test", [category])[0]


@pytest.mark.slow
def test_a_non_4_3_image_without_intrinsics_gets_no_point_and_a_note(
        tmp_path, tiny_loaded, hand_router, biased_run, act_scenes):
    frame = _frame(act_scenes, "mug")
    rgb = UMDDataset(act_scenes).read_rgb(frame)  # 80x64: 5:4, not 4:3
    depth = UMDDataset(act_scenes).read_depth(frame)
    actor = _actor(tiny_loaded, hand_router(tiny_loaded, "contain"), biased_run("contain"))
    square = actor.act(rgb, "Pour me some coffee.", depth)
    record = square.as_dict()["packets"][0]
    assert record["found"] and record["point"] is None and record["depth"] is not None
    assert "not 4:3 (80x64)" in record["point_note"] and "anisotropic" in record["point_note"]
    assert "fx 65.62, fy 70" in record["point_note"]
    # Given intrinsics: the point is there, no note.
    given = actor.act(rgb, "Pour me some coffee.", depth, intrinsics=(60, 60, 40, 32))
    assert given.as_dict()["packets"][0]["point"] is not None
    assert given.as_dict()["packets"][0]["point_note"] is None
    # A 4:3 crop of the same scene (64x48) keeps its point from the Kinect defaults.
    crop = actor.act(rgb[8:56, 8:72], "Pour me some coffee.", depth[8:56, 8:72])
    packet = crop.as_dict()["packets"][0]
    assert packet["found"] and packet["point"] is not None and packet["point_note"] is None
    assert crop.intrinsics[0] == crop.intrinsics[1] == 525 / 10


@pytest.mark.slow
def test_the_cli_warns_in_one_line_when_the_point_is_left_out(
        tmp_path, tiny_loaded, tiny_model_dir, hand_router, biased_run, act_scenes, capsys):
    from probing.router import save_router

    save_router(hand_router(tiny_loaded, "contain"), tmp_path / "router")
    frame = _frame(act_scenes, "mug")
    argv = ["act", str(frame.rgb_path), "Pour me some coffee.", "--depth",
            str(frame.depth_path), "--vla", str(tiny_model_dir), "--router",
            str(tmp_path / "router"), "--segmenter", str(biased_run("contain")), "--out",
            str(tmp_path / "out")]
    capsys.readouterr()
    assert main(argv) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and "no 3-D point" in err[0] and "not 4:3" in err[0], err
    answer = json.loads((tmp_path / "out" / "act.json").read_text())
    assert answer["packets"][0]["point"] is None and answer["packets"][0]["point_note"]


@pytest.mark.slow
def test_a_queries_file_answers_the_good_rows_and_lists_the_bad_ones(
        tmp_path, tiny_loaded, tiny_model_dir, hand_router, biased_run, act_scenes, capsys):
    from probing.router import save_router

    save_router(hand_router(tiny_loaded, "grasp", layer=1), tmp_path / "router")
    knife, mug = _frame(act_scenes, "knife"), _frame(act_scenes, "mug")
    data = tmp_path / "data"
    data.mkdir()
    for frame in (knife, mug):
        (data / frame.rgb_path.name).write_bytes(frame.rgb_path.read_bytes())
    (data / "corrupt.png").write_bytes(knife.rgb_path.read_bytes()[:150])
    csv_file = data / "queries.csv"
    csv_file.write_text("image,instruction\n"
                        f"{knife.rgb_path.name},Slice the bread.\n"
                        "corrupt.png,Cut it.\n"
                        f"{mug.rgb_path.name},Pour me some coffee.\n"
                        "missing.png,Hand me that.\n"
                        f"{knife.rgb_path.name},Hand me that.\n")
    out = tmp_path / "out"
    argv = ["act", "--queries", str(csv_file), "--vla", str(tiny_model_dir), "--router",
            str(tmp_path / "router"), "--segmenter", str(biased_run("grasp")), "--batch-size",
            "2", "--out", str(out), "--no-progress"]
    capsys.readouterr()
    assert main(argv) == 1
    captured = capsys.readouterr()
    records = [json.loads(x) for x in (out / "answers.jsonl").read_text().splitlines()]
    assert [r["row"] for r in records] == [1, 3, 5]
    assert all(r["routed"] == "grasp" and r["packets"][0]["found"] for r in records)
    with (out / "failures.csv").open(newline="") as fh:
        failures = list(csv.DictReader(fh))
    assert [(f["row"], Path(f["image"]).name) for f in failures] == [("2", "corrupt.png"),
                                                                      ("4", "missing.png")]
    assert "corrupt" in failures[0]["error"] and "missing image" in failures[1]["error"]
    summary = captured.out.strip().splitlines()
    assert summary == [f"answered 3 of 5 rows: {out / 'answers.jsonl'}; 2 failed, listed in "
                       f"{out / 'failures.csv'}"]
    assert not re.search(r"(^|\r)act: +\d+%", captured.err, re.M)  # --no-progress: no bar
    assert "2 of 5 rows cannot be answered (row 2: corrupt image" in captured.err
    # Every row fine again: exit 0, and the stale failures.csv is gone.
    (data / "corrupt.png").write_bytes(knife.rgb_path.read_bytes())
    (data / "missing.png").write_bytes(knife.rgb_path.read_bytes())
    assert main(argv) == 0
    assert not (out / "failures.csv").exists()
    assert len((out / "answers.jsonl").read_text().splitlines()) == 5


@pytest.mark.slow
def test_a_small_overlay_is_upscaled_and_its_masks_are_the_packets_at_the_tau_used(
        tiny_loaded, hand_router, shaded_run):
    rgb = np.asarray(Image.new("RGB", (160, 120), (90, 120, 150)))
    router = hand_router(tiny_loaded, "contain")
    for tau in (0.3, 0.5):
        actor = _actor(tiny_loaded, router, shaded_run, tau=tau)
        result = actor.act(rgb, "Pour me some coffee.", top_k=2)
        drawn = actor.render_overlay(result, rgb)
        height, width = drawn.image.shape[:2]
        assert max(height, width) >= MIN_LONG_SIDE and drawn.scale == 3
        expected = result.prediction.probabilities[AFFORDANCE_IDS["contain"] - 1] > tau
        x, y = drawn.panel
        photo = drawn.image[y : y + 120 * 3 : 3, x : x + 160 * 3 : 3].astype(int)
        changed = np.abs(photo - rgb.astype(int)).sum(axis=2) > 0
        if tau == 0.3:
            assert result.packet.found and expected.sum() > 1000
            np.testing.assert_array_equal(drawn.masks["contain"], expected)
            # The photo's pixels show exactly that mask (the markers aside: <3% differ).
            assert (changed != expected).mean() < 0.03
            assert "drawn: contain (routed)" in drawn.texts
            assert any(t.startswith("no packet for grasp: highest p(grasp) = 0.27 < tau 0.3")
                       for t in drawn.texts), drawn.texts
        else:
            assert not result.packet.found and not drawn.masks
            assert (changed & ~_window_frame(result, changed.shape)).sum() == 0
            assert "no packet: highest p(contain) = 0.40 < tau 0.5" in drawn.texts
            assert "drawn: nothing" in drawn.texts
        assert drawn.texts[:2] == ['"Pour me some coffee."', "routed: contain (p "
                                   f"{result.probabilities['contain']:.2f}, layer 2)"]


def _window_frame(result, shape) -> np.ndarray:
    """The pixels of the decoder's window outline (drawn on the photo)."""
    x0, y0, side = result.prediction.window
    frame = np.zeros(shape, bool)
    frame[max(y0, 0) : y0 + side, max(x0, 0) : x0 + side] = True
    inner = np.zeros(shape, bool)
    inner[y0 + 1 : y0 + side - 1, x0 + 1 : x0 + side - 1] = True
    return frame & ~inner


@pytest.mark.slow
def test_the_routed_class_without_a_packet_is_named_when_another_is_drawn(
        tiny_loaded, hand_router, shaded_run):
    rgb = np.asarray(Image.new("RGB", (640, 480), (90, 120, 150)))
    actor = _actor(tiny_loaded, hand_router(tiny_loaded, "grasp"), shaded_run, tau=0.3)
    result = actor.act(rgb, "Hand me that.", top_k=7)
    drawn = actor.render_overlay(result, rgb)
    assert drawn.scale == 1 and drawn.image.shape[1] == 640
    assert result.routed == "grasp" and not result.packet.found
    assert list(drawn.masks) == ["contain"]
    assert any(t.startswith("no packet for the routed class grasp: highest p(grasp) = 0.27 "
                            "< tau 0.3; drawn: contain") for t in drawn.texts), drawn.texts


@pytest.mark.slow
def test_the_photos_a_user_has_are_answered_with_the_right_pixels_and_failures_named(
        tmp_path, photo_set, tiny_loaded, tiny_model_dir, hand_router, seg_run, capsys):
    """16-bit grey, RGBA, an EXIF-turned JPEG, a portrait, a tiny and a large photo through
    ``act --queries``: each answer's router probabilities (within 1e-6) and packets (mask
    size, pixel) equal those of the pixels computed independently (``photo_set``'s
    ``upright``); the truncated JPEG and the text file are listed in failures.csv by name and
    cause, exit 1."""
    from probing.router import save_router

    folder, upright, bad = photo_set
    coef = np.random.default_rng(3).normal(size=(len(AFFORDANCES), tiny_loaded.hidden_size))
    router = hand_router(tiny_loaded, "grasp",
                         weights={"coef": coef, "intercept": np.zeros(len(AFFORDANCES))})
    save_router(router, tmp_path / "router")
    names = sorted([*upright, *bad])
    (folder / "queries.csv").write_text(
        "image,instruction\n" + "".join(f"{name},Hand me that.\n" for name in names))
    out = tmp_path / "out"
    argv = ["act", "--queries", str(folder / "queries.csv"), "--vla", str(tiny_model_dir),
            "--router", str(tmp_path / "router"), "--segmenter", str(seg_run), "--out",
            str(out), "--no-progress", "--no-overlays"]
    capsys.readouterr()
    assert main(argv) == 1
    records = {Path(r["image"]).name: r
               for r in map(json.loads, (out / "answers.jsonl").read_text().splitlines())}
    assert sorted(records) == sorted(upright)
    with (out / "failures.csv").open(newline="") as fh:
        failures = {Path(f["image"]).name: f["error"] for f in csv.DictReader(fh)}
    assert sorted(failures) == sorted(bad)
    for name, word in bad.items():
        assert word in failures[name] and name in failures[name], failures[name]
    actor = _actor(tiny_loaded, router, seg_run)
    for name, pixels in upright.items():
        expected = actor.act(pixels, "Hand me that.")
        got = records[name]["probabilities"]
        np.testing.assert_allclose([got[c] for c in expected.probabilities],
                                   list(expected.probabilities.values()), atol=1e-6,
                                   err_msg=name)
        assert records[name]["routed"] == expected.routed, name
        assert ([(p["found"], p["mask_pixels"], p["pixel"]) for p in records[name]["packets"]]
                == [(p.found, p.mask_pixels, None if p.pixel is None else list(p.pixel))
                    for p in expected.packets]), name
