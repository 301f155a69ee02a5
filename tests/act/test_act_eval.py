"""``affprobe act-eval``: the three figures and their oracle-router counterparts.

The expected routing accuracy of a router set by hand is counted here from the prompt set and
the phrase split; a perfect decoder (the exact synthetic maps and normals) checks the scoring
arithmetic: oracle-routed it scores 100 %, 100 % and 0 degrees.
"""

from __future__ import annotations

import json

import numpy as np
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
