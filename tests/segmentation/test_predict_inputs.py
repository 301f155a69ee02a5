"""`segment predict` on the photos a person has: every readable one predicted from the right
pixels, every unreadable one named (failures.csv, exit 1, one summary line), nothing loaded when
nothing can be read, no 3-D point from guessed anisotropic intrinsics, a finished folder
replaced only with --overwrite."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from affprobe.runfolder import folder_kind
from segmentation.checkpoint import load_run
from segmentation.evaluate import read_label_png
from segmentation.grasp import grasp_packets
from segmentation.predict import image_files, predict_maps

TASKS = ["grasp", "contain"]


def _packets_json(out: Path, name: str) -> dict:
    return json.loads((out / f"{Path(name).stem}_packets.json").read_text())


def _failures(out: Path) -> dict[str, str]:
    with (out / "failures.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert all(list(row) == ["image", "error"] for row in rows)
    return {Path(row["image"]).name: row["error"] for row in rows}


@pytest.mark.slow
def test_every_readable_photo_is_predicted_from_its_upright_pixels_and_the_rest_are_named(
        photo_set, narrow_run, segment, tmp_path):
    folder, upright, bad = photo_set
    model, config = load_run(narrow_run)
    # The untrained run is unsure everywhere: a tau inside its range of 'grasp' on one photo
    # gives masks whose shape, size and contact pixel depend on every pixel the model saw.
    maps = {name: predict_maps(model, rgb, config.crop, config.size, fit="square")
            for name, rgb in upright.items()}
    x0, y0, side = maps["large.png"].window
    tau = float(np.median(maps["large.png"].probabilities[0, y0:y0 + side, x0:x0 + side]))
    out = tmp_path / "out"
    code, stdout, err = segment(["predict", str(folder), "--checkpoint", str(narrow_run),
                                 "--task", ",".join(TASKS), "--tau", repr(tau), "--out",
                                 str(out), "--no-progress"])
    assert code == 1, err
    lines = stdout.splitlines()
    assert lines[-1] == (f"predicted {len(upright)} of {len(upright) + len(bad)} images: {out}; "
                         f"{len(bad)} failed, listed in {out / 'failures.csv'}")
    # one warning line, before the work
    assert f"{len(bad)} of {len(upright) + len(bad)} images cannot be predicted" in err
    assert err.count("\n") == 1
    failures = _failures(out)
    assert sorted(failures) == sorted(bad)
    for name, word in bad.items():
        assert word in failures[name] and name in failures[name]
    assert not list(out.glob("truncated*")) and not list(out.glob("not_an_image*"))
    for name in upright:
        # The pixels that reached the model are `upright[name]` exactly (PNG and JPEG alike:
        # the JPEG's upright array is its own decoded pixels turned), so the label map is equal
        # and each packet is the one computed from them (normals to 1e-6, the JSON's floats).
        np.testing.assert_array_equal(read_label_png(out / f"{Path(name).stem}_labels.png"),
                                      maps[name].labels)
        expected = grasp_packets(maps[name].probabilities, TASKS, normals=maps[name].normals,
                                 tau=tau)
        shown = _packets_json(out, name)
        assert shown["window"] == dict(zip(("x0", "y0", "side"), maps[name].window, strict=True))
        for packet, written in zip(expected, shown["packets"], strict=True):
            for key in ("found", "mask_pixels", "components", "part_pixels"):
                assert written[key] == getattr(packet, key), (name, key)
            if packet.found:
                assert tuple(written["pixel"]) == packet.pixel
                np.testing.assert_allclose(written["normal"], packet.normal, atol=1e-6)
        line = next(line for line in lines if line.startswith(f"{folder / name}:"))
        assert line.endswith(f"-> {out / (Path(name).stem + '_packets.json')}")
    sheets = sorted(out.glob("contact_sheet_*.png"))
    assert sheets and f"contact sheets: {', '.join(map(str, sheets))}" in lines
    assert len(lines) == len(upright) + 2  # a line per image, the sheets, the summary: no JSON
    assert json.loads((out / "run.json").read_text())["failed"] == [
        str(folder / name) for name in sorted(bad)]

    # The same command again is refused in one line; --overwrite replaces the folder, and a run
    # where every image is read leaves no failures.csv behind.
    listing = sorted(p.name for p in out.iterdir())
    code, _, err = segment(["predict", str(folder), "--checkpoint", str(narrow_run), "--out",
                            str(out), "--no-progress"])
    assert code == 2 and "--overwrite" in err and err.count("\n") == 1, err
    assert sorted(p.name for p in out.iterdir()) == listing
    code, stdout, err = segment(["predict", str(folder / "portrait.png"), str(folder / "tiny.png"),
                                 "--checkpoint", str(narrow_run), "--out", str(out),
                                 "--overwrite", "--no-progress"])
    assert code == 0, err
    assert stdout.splitlines()[-1] == f"predicted 2 of 2 images: {out}"
    assert not (out / "failures.csv").exists() and folder_kind(out) == "segment predict"
    assert sorted(p.name for p in out.glob("*_packets.json")) == [
        "portrait_packets.json", "tiny_packets.json"]


def test_nothing_loads_when_no_input_can_be_read(photo_set, segment, tmp_path):
    folder, _, bad = photo_set
    only_bad = tmp_path / "bad"
    only_bad.mkdir()
    for name in bad:
        (only_bad / name).write_bytes((folder / name).read_bytes())
    not_a_run = tmp_path / "not-a-run"
    not_a_run.mkdir()
    out = tmp_path / "out"
    # The inputs are checked before the run folder (which would fail next) and any model.
    code, _, err = segment(["predict", str(only_bad), "--checkpoint", str(not_a_run), "--out",
                            str(out)])
    assert code == 2 and err.count("\n") == 1, err
    assert f"none of the {len(bad)} images can be predicted" in err
    for name, word in bad.items():
        assert str(only_bad / name) in err and word in err
    assert "not a training run" not in err and not out.exists()
    code, _, err = segment(["predict", str(only_bad / "truncated.jpg"), "--checkpoint",
                            str(not_a_run)])
    assert code == 2 and f"corrupt image {only_bad / 'truncated.jpg'}" in err, err


def test_a_portrait_gets_no_3d_point_from_guessed_intrinsics(photo_set, narrow_run, segment,
                                                           tmp_path):
    folder, upright, _ = photo_set
    image = folder / "portrait.png"
    height, width = upright["portrait.png"].shape[:2]
    depth = tmp_path / "portrait_depth.png"
    Image.fromarray(np.full((height, width), 800, np.uint16)).save(depth)
    argv = ["predict", str(image), "--checkpoint", str(narrow_run), "--depth", str(depth),
            "--task", "grasp", "--tau", "1e-6", "--no-progress", "--out"]
    code, stdout, err = segment([*argv, str(tmp_path / "guessed")])
    assert code == 0, err
    note = (f"no --intrinsics and the image is not 4:3 ({width}x{height}): the Kinect v1 "
            "defaults would be anisotropic")
    assert err.count("\n") == 1 and note in err and str(image) in err
    packet, = _packets_json(tmp_path / "guessed", "portrait.png")["packets"]
    assert packet["found"] and packet["point"] is None and note in packet["point_note"]
    assert f"{image}: packets: grasp -> " in stdout  # the details are in the JSON file
    k = (60.0, 60.0, 23.5, 47.5)  # given: isotropic, so the point is computed from them
    code, _, err = segment([*argv, str(tmp_path / "given"), "--intrinsics", ",".join(map(str, k))])
    assert code == 0 and err == "", err
    packet, = _packets_json(tmp_path / "given", "portrait.png")["packets"]
    u, v = packet["pixel"]
    np.testing.assert_allclose(packet["point"], [0.8 * (u - k[2]) / k[0], 0.8 * (v - k[3]) / k[1],
                                                 0.8], atol=1e-6)
    assert packet["point_note"] is None


def test_flags_that_do_not_apply_are_refused(narrow_run, segment, capsys, tmp_path):
    from segmentation.cli import main

    image = tmp_path / "photo.png"
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(image)
    base = ["predict", str(image), "--checkpoint", str(narrow_run)]
    code, _, err = segment([*base, "--object-name", "mug"])
    assert code == 2 and "--object-name 'mug'" in err and "gdino-name" in err, err
    with pytest.raises(SystemExit) as exit_:  # a usage error: argparse's one line
        main([*base, "--isolation", "oracle"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "takes its box from the ground truth" in err, err
    with pytest.raises(SystemExit):
        main(["predict", "--help"])
    shown = capsys.readouterr().out
    assert "{none,gdino-name,gdino-generic}" in shown and "oracle" not in shown


def test_a_umd_frame_folder_yields_its_photos_not_their_depth_maps(eval_scenes, tmp_path):
    folder = eval_scenes / "tools" / "mug_02"
    assert list(folder.glob("*_depth.png"))  # beside each *_rgb.jpg
    assert image_files(folder) == sorted(folder.glob("*_rgb.jpg"))
    alone = tmp_path / "scan_depth.png"  # a depth-like name with no photo beside it is an image
    Image.fromarray(np.zeros((4, 4), np.uint16)).save(alone)
    assert image_files(tmp_path) == [alone]
