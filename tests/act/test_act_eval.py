"""``affprobe act-eval``: the three figures and their oracle-router counterparts.

The expected routing accuracy of a router set by hand is counted here from the prompt set and
the phrase split; a perfect decoder (the exact synthetic maps and normals) checks the scoring
arithmetic: oracle-routed it scores 100 %, 100 % and 0 degrees. Which rows are scored (and which
seeds are refused) is counted here from ``prompts.splits``; on a UMD-layout folder without exact
normals, the normal error is recomputed here from ``segmentation.normals`` on each frame's depth.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from act.evaluate import angle_deg, exact_maps, score_packet, summarise
from affprobe.umd import UMDDataset


def _held_out(objects, seed):
    from prompts import load_instructions
    from prompts.splits import held_out_phrasings

    held = held_out_phrasings(seed)
    return [i for i in load_instructions()
            if i.object in objects and i.phrasing in held[(i.object, i.affordance)]]


def test_scoring_arithmetic_on_known_maps():
    label = np.zeros((6, 6), np.uint8)
    label[1:4, 1:4], label[4:, :] = 4, 1
    normals = np.zeros((6, 6, 3), np.float32)
    normals[..., 2] = -1.0
    tilted = normals.copy()
    tilted[...] = (0.0, np.sin(np.radians(30)), -np.cos(np.radians(30)))
    assert score_packet(exact_maps(label), normals, "contain", label, normals, 4, 0.5) == \
        (True, 0.0)
    on, err = score_packet(exact_maps(label), tilted, "contain", label, normals, 4, 0.5)
    assert on and abs(err - 30.0) < 1e-5  # float32 normals
    # The packet of the wrong class lies on another part; an empty map gives no packet.
    assert score_packet(exact_maps(label), normals, "grasp", label, normals, 4, 0.5)[0] is False
    assert score_packet(exact_maps(label), normals, "cut", label, normals, 2, 0.5) == \
        (False, None)
    assert angle_deg((1, 0, 0), (0, 1, 0)) == pytest.approx(90.0, abs=1e-12)


@pytest.mark.slow
def test_act_eval_reports_three_figures_and_the_oracle(tmp_path, tiny_loaded, tiny_model_dir,
                                                       hand_router, biased_run, act_scenes):
    from act import Actor
    from act.cli import main
    from act.evaluate import evaluate
    from probing.router import save_router
    from segmentation.checkpoint import load_run

    save_router(hand_router(tiny_loaded, "contain"), tmp_path / "router")
    run = biased_run("contain")
    out = tmp_path / "eval"
    argv = ["act-eval", "--vla", str(tiny_model_dir), "--router", str(tmp_path / "router"),
            "--segmenter", str(run), "--data", str(act_scenes), "--out", str(out)]
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    held = _held_out(("knife", "mug"), 42)
    contain = sum(i.affordance == "contain" for i in held)
    for who in ("router", "oracle"):
        assert summary[who]["queries"] == len(held) == 15
    assert summary["router"]["routing_accuracy"] == pytest.approx(100 * contain / len(held))
    assert summary["oracle"]["routing_accuracy"] == 100.0
    # The decoder marks only contain, on its whole window: a packet exists only for contain.
    items = (out / "items.csv").read_text().splitlines()
    assert len(items) == 1 + len(held)
    for name in ("act_eval.md", "act_eval.csv", "act_eval.tex", "act_eval_classes.md",
                 "act_eval.png", "REPORT.md"):
        assert (out / name).is_file(), name
    assert json.loads((out / "run.json").read_text())["kind"] == "affprobe act-eval"

    # A perfect decoder, oracle-routed: 100 % on part, 0 degrees.
    decoder, config = load_run(run)
    actor = Actor(tiny_loaded, hand_router(tiny_loaded, "contain"), decoder, config)
    exact = evaluate(actor, act_scenes, decode=lambda ds, f: (exact_maps(ds.read_label(f)),
                                                              ds.read_normals(f)))
    scores = summarise(exact)
    assert scores["oracle"]["on_part_rate"] == 100.0
    assert scores["oracle"]["normals_scored"] == len(held)
    assert scores["oracle"]["normal_error_mean"] < 1e-9  # degrees: exact up to rounding
    assert scores["router"]["on_part_rate"] == pytest.approx(100 * contain / len(held))
    frames = {f"{f.instance}_{f.frame}" for f in UMDDataset(act_scenes).frames("test")}
    assert set(exact["frame"]) == frames


# --- Which rows: the router's held-out phrasings, none that it saw --------------------------

#: What a router fitted by ``probe router`` records (router.json): its split and layer choice.
_RECORDED = {"split": {"kind": "phrase", "seed": 42, "n_train": 35, "n_test": 15},
             "layer_choice": {"layer": 2, "rule": "the sweep's best layer",
                              "summary": "layer 2: best full-condition accuracy on validation "
                                         "phrasings carved from the training side (seed 42)"}}


def _argv(tiny_model_dir, router, run, data, out, *extra):
    return ["act-eval", "--vla", str(tiny_model_dir), "--router", str(router),
            "--segmenter", str(run), "--data", str(data), "--out", str(out), *extra]


@pytest.mark.slow
def test_a_seed_whose_phrasings_the_router_saw_is_refused_in_one_line(
        tmp_path, capsys, tiny_loaded, tiny_model_dir, hand_router, biased_run, act_scenes):
    from act.cli import main
    from probing.router import save_router
    from prompts.splits import held_out_phrasings

    save_router(hand_router(tiny_loaded, "contain", details=_RECORDED), tmp_path / "router")
    shown = _held_out(("knife", "mug"), 41)
    router_held = held_out_phrasings(42)
    seen = [i for i in shown if i.phrasing not in router_held[(i.object, i.affordance)]]
    assert 0 < len(seen) < len(shown) == 15  # seed 41 shares some phrasings with 42, not all
    out = tmp_path / "eval"
    argv = _argv(tiny_model_dir, tmp_path / "router", biased_run("contain"), act_scenes, out)
    assert main([*argv, "--seed", "41"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert f"--seed 41: {len(seen)} of the {len(shown)} instructions" in err
    assert "seed 42" in err and repr(seen[0].text) in err and seen[0].id in err
    assert not out.exists()
    assert main([*argv, "--seed", "-1"]) == 2
    assert "--seed: expected a whole number >= 0, got -1" in capsys.readouterr().err
    assert main([*argv, "--frames", "0"]) == 2
    assert "--frames: expected a whole number >= 1, got 0" in capsys.readouterr().err
    assert not out.exists()

    # The router's own seed, given or not: its held-out rows, stated in the report.
    assert main([*argv, "--seed", "42"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    held = _held_out(("knife", "mug"), 42)
    frames = UMDDataset(act_scenes).frames("test")
    assert summary["rows"]["seed"] == summary["rows"]["router_seed"] == 42
    assert (summary["rows"]["instructions"], summary["rows"]["frames"],
            summary["rows"]["pairs"]) == (len(held), len(frames), len(held))
    assert summary["rows"]["split_source"] == "the phrase split router.json records"
    assert summary["layer_choice"] == {"layer": 2,
                                       "chosen_on": _RECORDED["layer_choice"]["summary"]}
    report = (out / "REPORT.md").read_text()
    assert (f"the router's held-out phrasings of seed 42 ({len(held)} instructions, never used "
            "to fit it") in report
    assert f"of `{act_scenes}` ({len(frames)} frames)" in report
    assert f"Router layer 2; how it was chosen: {_RECORDED['layer_choice']['summary']}" in report
    assert summary["normals"]["source"] == "exact"
    assert "against the exact normals of the synthetic set" in report


def test_the_layer_choice_is_read_defensively():
    from types import SimpleNamespace

    from act.eval_rows import NO_CHOICE, layer_choice

    def router(details):
        return SimpleNamespace(layer=3, details=details)

    rule = {"layer": 3, "rule": "given (--layer)"}
    assert layer_choice(router({"layer_choice": rule})) == {"layer": 3,
                                                             "chosen_on": "given (--layer)"}
    noted = {**rule, "note": "seen in the choice"}
    assert layer_choice(router({"layer_choice": noted}))["chosen_on"] == \
        "given (--layer) (seen in the choice)"
    assert layer_choice(router({"layer_choice": {**rule, "summary": "on validation"}})) == \
        {"layer": 3, "chosen_on": "on validation"}
    assert layer_choice(router({}))["chosen_on"] == NO_CHOICE
    assert layer_choice(router({"layer_choice": "odd"}))["chosen_on"] == NO_CHOICE


# --- What the normal error is compared with --------------------------------------------


def _without_normals(scenes, folder):
    """A UMD-layout copy of ``scenes`` with depth and no exact normals (as real UMD)."""
    import shutil

    shutil.copytree(scenes, folder)
    for path in folder.rglob("*_normals.npz"):
        path.unlink()
    return folder


@pytest.mark.slow
def test_a_umd_folder_with_depth_is_scored_against_depth_derived_normals(
        tmp_path, tiny_loaded, tiny_model_dir, hand_router, biased_run, act_scenes):
    from act.config import ActEvalConfig, ModelsConfig
    from act.evaluate import run_act_eval
    from affprobe.umd import KINECT_V1
    from probing.router import save_router
    from segmentation.config import DEFAULT_MAX_JUMP, DEFAULT_MEDIAN
    from segmentation.grasp import grasp_packet
    from segmentation.normals import normals_from_depth

    save_router(hand_router(tiny_loaded, "contain"), tmp_path / "router")
    data = _without_normals(act_scenes, tmp_path / "umd")
    synthetic = UMDDataset(act_scenes)
    exact = {f"{f.instance}_{f.frame}": synthetic.read_normals(f) for f in synthetic.frames()}

    def decode(dataset, frame):  # exact maps and exact normals: a perfect decoder
        return exact_maps(dataset.read_label(frame)), exact[f"{frame.instance}_{frame.frame}"]

    config = ActEvalConfig(models=ModelsConfig(vla=str(tiny_model_dir),
                                               router=str(tmp_path / "router"),
                                               segmenter=str(biased_run("contain"))),
                           data=str(data))
    summary = run_act_eval(config, tmp_path / "eval", decode=decode)
    dataset = UMDDataset(data)
    assert summary["normals"] == {
        "source": "depth",
        "measured_against": "normal error against normals derived from depth (Sec. 4.3), not "
                            "exact normals",
        "intrinsics": [dataset.intrinsics.fx, dataset.intrinsics.fy, dataset.intrinsics.cx,
                       dataset.intrinsics.cy],
        "median": DEFAULT_MEDIAN, "max_jump": DEFAULT_MAX_JUMP}
    report = (tmp_path / "eval" / "REPORT.md").read_text()
    assert "normal error against normals derived from depth (Sec. 4.3), not exact normals" \
        in report
    assert "against the exact normals" not in report

    # Each oracle packet's error, computed here from segmentation.normals on the frame's depth.
    items = pd.read_csv(tmp_path / "eval" / "items.csv")
    frames = {f"{f.instance}_{f.frame}": f for f in dataset.frames()}
    expected, kinect = [], []
    for _, row in items.iterrows():
        frame = frames[row["frame"]]
        depth = dataset.read_depth(frame)
        packet = grasp_packet(exact_maps(dataset.read_label(frame)), row["affordance"],
                              normals=exact[row["frame"]], tau=0.5)
        u, v = packet.pixel
        derived = normals_from_depth(depth, dataset.intrinsics)[0][v, u]
        expected.append(angle_deg(exact[row["frame"]][v, u], derived))
        kinect.append(angle_deg(exact[row["frame"]][v, u],
                                normals_from_depth(depth, KINECT_V1)[0][v, u]))
    assert items["oracle_normal_error_deg"].to_numpy() == pytest.approx(expected, abs=1e-9)
    assert max(expected) > 0.01  # not the exact normals: depth is rounded to millimetres
    # The dataset's intrinsics matter: the default camera would give other errors.
    assert np.abs(np.subtract(kinect, expected)).max() > 0.01


def test_a_frame_with_neither_depth_nor_normals_is_one_line(
        tmp_path, capsys, tiny_loaded, hand_router, seg_run, act_scenes):
    from act.cli import main
    from probing.router import save_router

    save_router(hand_router(tiny_loaded, "contain"), tmp_path / "router")
    data = _without_normals(act_scenes, tmp_path / "umd")
    frame = UMDDataset(data).frames("test", ["mug"])[0]
    frame.depth_path.unlink()
    out = tmp_path / "eval"
    assert main(_argv("tiny", tmp_path / "router", seg_run, data, out)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert f"frame {frame.instance}_{frame.frame}" in err and "neither depth" in err
    assert not out.exists()
