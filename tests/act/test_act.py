"""``affprobe act``: one instruction to a grasp packet, end to end on the tiny models.

References outside the code under test: the router's probabilities are the softmax of its hand-set
intercept (computed here with numpy); a packet is checked against the decoder's own mask and the
pinhole model ``p = Z K^-1 (u, v, 1)``; the end-to-end answer against ``segment predict``'s
packet of the same class on the same image.
"""

from __future__ import annotations

import json
from dataclasses import astuple
from pathlib import Path

import numpy as np
import pytest

from act import Actor, read_queries
from act.cli import main
from affprobe.taxonomy import AFFORDANCES
from affprobe.umd import UMDDataset
from segmentation.predict import default_intrinsics

#: Kinect v1 scaled to the 80x64 scenes (what segment predict uses without intrinsics); the
#: scenes are not 4:3, so act gives a 3-D point only with intrinsics given.
KINECT_80X64 = ",".join(map(repr, astuple(default_intrinsics(64, 80))))


def _frame(scenes: Path, category: str):
    return UMDDataset(scenes).frames("test", [category])[0]


def _actor(loaded, router, run: Path) -> Actor:
    from segmentation.checkpoint import load_run

    decoder, config = load_run(run)
    return Actor(loaded, router, decoder, config)


@pytest.mark.slow
def test_hand_set_router_routes_as_set_and_the_packet_lands_on_its_mask(
        tiny_loaded, hand_router, biased_run, act_scenes):
    frame = _frame(act_scenes, "mug")
    actor = _actor(tiny_loaded, hand_router(tiny_loaded, "contain"), biased_run("contain"))
    # The scenes are 80x64, not 4:3: a 3-D point needs intrinsics given (Kinect v1 scaled).
    kinect = default_intrinsics(*UMDDataset(act_scenes).read_rgb(frame).shape[:2])
    result = actor.act(frame.rgb_path, "Pour me some coffee.", frame.depth_path, top_k=2,
                       intrinsics=kinect)

    expected = np.exp(np.where(np.array(AFFORDANCES) == "contain", 4.0, 0.0))
    expected /= expected.sum()
    assert list(result.probabilities) == list(AFFORDANCES)
    np.testing.assert_allclose(list(result.probabilities.values()), expected, rtol=1e-12)
    assert result.routed == "contain" and result.routed_id == 4
    # The routed class's map is sigmoid(8) on the decoder's window and 0 outside it.
    x0, y0, side = result.window
    mask = result.prediction.probabilities[3] > actor.tau
    window = np.zeros_like(mask)
    window[y0 : y0 + side, x0 : x0 + side] = True
    np.testing.assert_array_equal(mask, window)
    packet = result.packet
    u, v = packet.pixel
    assert packet.found and packet.task == "contain" and mask[v, u]
    assert abs(u - (x0 + (side - 1) / 2)) <= 0.5 and abs(v - (y0 + (side - 1) / 2)) <= 0.5
    depth = UMDDataset(act_scenes).read_depth(frame)
    fx, fy, cx, cy = result.intrinsics
    z = depth[v, u]
    np.testing.assert_allclose(packet.point, (z * (u - cx) / fx, z * (v - cy) / fy, z),
                               rtol=1e-6)
    assert abs(np.linalg.norm(packet.normal) - 1) < 1e-6
    # The second most probable class has no pixel above tau: no packet, and it says why.
    assert result.ranked[1] == "grasp" and not result.packets[1].found
    # Routed elsewhere, the same decoder gives no packet: the route chooses the map.
    other = _actor(tiny_loaded, hand_router(tiny_loaded, "cut"), biased_run("contain"))
    assert not other.act(frame.rgb_path, "Slice the bread.").packet.found


@pytest.mark.slow
def test_a_router_of_another_vla_is_refused_by_name(tiny_loaded, hand_router, seg_run):
    from probing.router import ModelMismatchError

    router = hand_router(tiny_loaded, "cut", weights_fingerprint="sha256:another-vla")
    with pytest.raises(ModelMismatchError, match="sha256:another-vla") as err:
        _actor(tiny_loaded, router, seg_run)
    assert tiny_loaded.weights_fingerprint in str(err.value)


@pytest.mark.slow
def test_act_answers_end_to_end_as_segment_predict(tmp_path, tiny_model_dir, act_store,
                                                   seg_run, act_scenes, capsys):
    from probing.config import RouterConfig
    from probing.router import fit_router, load_router
    from segmentation.predict import predict_file

    fit_router(act_store, tmp_path / "router", RouterConfig(layer="3", seed=42))
    frame = _frame(act_scenes, "knife")
    out = tmp_path / "act"
    argv = ["act", str(frame.rgb_path), "Slice the bread.", "--depth", str(frame.depth_path),
            "--vla", str(tiny_model_dir), "--router", str(tmp_path / "router"),
            "--segmenter", str(seg_run), "--top-k", "3", "--tau", "1e-6", "--out", str(out),
            "--intrinsics", KINECT_80X64]
    assert main(argv) == 0
    assert "Slice the bread." in capsys.readouterr().out
    answer = json.loads((out / "act.json").read_text())
    assert json.loads((out / "run.json").read_text())["kind"] == "affprobe act"
    assert (out / "overlay.png").is_file()
    router = load_router(tmp_path / "router")
    probs = answer["probabilities"]
    assert list(probs) == list(router.classes) and abs(sum(probs.values()) - 1) < 1e-9
    assert answer["routed"] == max(probs, key=probs.get) == answer["top_k"][0]
    assert answer["layer"] == 3 and len(answer["packets"]) == 3
    assert set(answer["timings"]) == {"vla", "router", "decoder", "packet", "total"}
    models = answer["models"]
    assert models["vla"]["weights_fingerprint"] == router.weights_fingerprint
    assert models["segmenter"]["weights_sha256"] and models["router"]["layer"] == 3
    # segment predict's packets of the same classes on the same image (tau 1e-6: the window).
    reference = predict_file(seg_run, frame.rgb_path, depth=frame.depth_path,
                             tasks=tuple(answer["top_k"]), tau=1e-6,
                             intrinsics=default_intrinsics(64, 80))
    for mine, theirs in zip(answer["packets"], reference.packets, strict=True):
        assert mine["task"] == theirs.task and mine["pixel"] == list(theirs.pixel)
        np.testing.assert_allclose(mine["point"], theirs.point, rtol=1e-6)
        np.testing.assert_allclose(mine["normal"], theirs.normal, atol=1e-6)


@pytest.mark.slow
def test_queries_file_gives_one_line_per_row_in_order_and_resumes(
        tmp_path, tiny_loaded, tiny_model_dir, hand_router, biased_run, act_scenes):
    from probing.router import save_router

    save_router(hand_router(tiny_loaded, "grasp", layer=1), tmp_path / "router")
    knife, mug = _frame(act_scenes, "knife"), _frame(act_scenes, "mug")
    rows = [(knife.rgb_path, "Slice the bread.", knife.depth_path),
            (mug.rgb_path, "Pour me some coffee.", ""), (knife.rgb_path, "Hand me that.", "")]
    csv = tmp_path / "queries.csv"
    csv.write_text("image,instruction,depth\n" + "".join(
        f"{i},{t},{d}\n" for i, t, d in rows))
    argv = ["act", "--queries", str(csv), "--vla", str(tiny_model_dir), "--router",
            str(tmp_path / "router"), "--segmenter", str(biased_run("grasp")), "--batch-size",
            "2", "--out", str(tmp_path / "out"), "--intrinsics", KINECT_80X64]
    assert main(argv) == 0
    answers = tmp_path / "out" / "answers.jsonl"
    lines = answers.read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert [r["row"] for r in records] == [1, 2, 3]
    assert [(r["image"], r["instruction"]) for r in records] == [(str(i), t) for i, t, _ in rows]
    assert records[0]["packets"][0]["point"] is not None and records[1]["depth"] is None
    assert all(r["routed"] == "grasp" and r["packets"][0]["found"] for r in records)
    # A killed run: one complete line and a torn one; the same command continues after line 1.
    partial = tmp_path / "out" / ".answers.jsonl.partial"
    partial.write_text(lines[0] + "\n" + lines[1][:40])
    answers.unlink()
    assert main(argv) == 0
    again = answers.read_text().splitlines()
    assert again[0] == lines[0] and [json.loads(x)["row"] for x in again] == [1, 2, 3]
    assert [json.loads(x)["packets"] for x in again] == [r["packets"] for r in records]


def test_queries_file_errors_name_the_row(tmp_path):
    image = tmp_path / "a.png"
    image.write_bytes(b"")
    csv = tmp_path / "q.csv"
    csv.write_text("image,instruction\na.png,Cut it.\nmissing.png,Pour it.\n")
    with pytest.raises(FileNotFoundError, match=r"q.csv row 2: missing image .*missing.png"):
        read_queries(csv)
    csv.write_text("image,instruction\na.png,\n")
    with pytest.raises(ValueError, match="row 1: the image and the instruction"):
        read_queries(csv)
    csv.write_text("picture,instruction\na.png,Cut it.\n")
    with pytest.raises(ValueError, match="expected the columns image, instruction"):
        read_queries(csv)


def test_a_segmenter_that_is_not_a_training_run_is_one_line(tmp_path, capsys):
    from affprobe.runfolder import mark_folder
    from probing.router import Router, save_router

    mark_folder(tmp_path / "eval", "segment eval", {})
    (tmp_path / "img.png").write_bytes(b"")
    save_router(Router(classes=("grasp", "cut"), class_ids=(1, 2), layer=1, pooling="last",
                       image_transform="native", model="tiny", config_hash="c",
                       weights_fingerprint="w", probe="linear", accuracy=1.0, seed=42,
                       weights={"coef": np.eye(2), "intercept": np.zeros(2)}),
                tmp_path / "router")
    argv = ["act", str(tmp_path / "img.png"), "Cut it.", "--vla", "tiny", "--router",
            str(tmp_path / "router"), "--segmenter", str(tmp_path / "eval")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is not a training run" in err and "eval" in err


@pytest.mark.slow
def test_an_exif_turned_photo_reaches_the_vla_and_the_decoder_upright(
        tmp_path, tiny_loaded, hand_router, seg_run, act_scenes):
    """A photo stored sideways with EXIF Orientation 6 is answered as the upright array: the
    router (VLA side) and the decoder see the same, upright pixels."""
    from PIL import Image

    frame = _frame(act_scenes, "mug")
    upright = UMDDataset(act_scenes).read_rgb(frame)
    stored = np.ascontiguousarray(np.rot90(upright, 1))  # what a camera held sideways writes
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: turn 90 degrees clockwise to view
    path = tmp_path / "turned.png"
    Image.fromarray(stored).save(path, exif=exif)
    coef = np.random.default_rng(0).normal(size=(len(AFFORDANCES), tiny_loaded.hidden_size))
    router = hand_router(tiny_loaded, "contain",
                         weights={"coef": coef, "intercept": np.zeros(len(AFFORDANCES))})
    actor = _actor(tiny_loaded, router, seg_run)

    def probabilities(result) -> np.ndarray:
        return np.array(list(result.probabilities.values()))

    from_file = actor.act(path, "Pour me some coffee.")
    from_array = actor.act(upright, "Pour me some coffee.")
    sideways = actor.act(stored, "Pour me some coffee.")
    np.testing.assert_allclose(probabilities(from_file), probabilities(from_array), atol=1e-6)
    np.testing.assert_allclose(from_file.prediction.probabilities,
                               from_array.prediction.probabilities, atol=1e-6)
    # The orientation matters to this router: the stored (sideways) pixels route otherwise.
    assert np.abs(probabilities(from_file) - probabilities(sideways)).max() > 1e-3
