"""A concept set written by hand (labels, groups and images the toolkit has never seen) through
extract, sweep, report, router, causal and act, with its own class names throughout."""

from __future__ import annotations

import csv
import json

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from act.cli import main as affprobe_main
from probing.cli import main as probe_main
from prompts.splits import split_samples

MOTIONS = {"toward": ["Bring the {o} closer to me.", "Pull the {o} in my direction.",
                      "Draw the {o} near.", "Get the {o} over here."],
           "away": ["Send the {o} to the far end.", "Shove the {o} off from me.",
                    "Put the {o} out of reach.", "Take the {o} further off."]}


@pytest.fixture(scope="module")
def motion_file(tmp_path_factory) -> object:
    """``motion.csv``: 2 labels x 4 templates (the groups) x 2 objects, each on 2 of 3 scene
    photos drawn here."""
    folder = tmp_path_factory.mktemp("motion")
    (folder / "photos").mkdir()
    for k in range(3):
        image = Image.new("RGB", (96, 72), (60 * k, 120, 220 - 60 * k))
        image.paste((250, 250 - 80 * k, 30), (10 + 20 * k, 20, 50 + 20 * k, 60))
        image.save(folder / "photos" / f"scene{k}.png")
    rows = [dict(instruction=t.format(o=o), label=label, group=f"{label}-{g}",
                 image=f"photos/scene{(g + s) % 3}.png", scene=f"scene{(g + s) % 3}")
            for label, templates in MOTIONS.items() for g, t in enumerate(templates)
            for o in ("cup", "box") for s in range(2)]
    with open(folder / "motion.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return folder / "motion.csv"


@pytest.fixture(scope="module")
def motion_store(motion_file, tmp_path_factory, tiny_model_dir):
    out = tmp_path_factory.mktemp("motion-store") / "store"
    assert probe_main(["extract", "--model", str(tiny_model_dir), "--concepts", str(motion_file),
                       "--held-out-groups", "1", "--out", str(out), "--dtype", "float32",
                       "--device", "cpu", "--no-progress"]) == 0
    return out


def test_the_store_holds_the_files_label_groups_and_columns(motion_store, motion_file):
    index = pd.read_csv(motion_store / "index.csv", keep_default_na=False)
    given = pd.read_csv(motion_file)
    assert list(index.columns) == ["sample_id", "instruction_id", "scene", "object", "motion",
                                   "motion_id", "image_path", "instruction", "group",
                                   "mismatched_image_path"]
    assert index["instruction"].tolist() == given["instruction"].tolist()
    assert index["group"].tolist() == given["group"].tolist()
    assert dict(zip(index["motion"], index["motion_id"], strict=True)) == {"away": 1, "toward": 2}
    assert index["image_path"].tolist() == \
        [str((motion_file.parent / p).resolve()) for p in given["image"]]
    assert index.groupby("instruction")["instruction_id"].nunique().eq(1).all()


def test_sweep_report_router_causal_and_act_use_the_files_classes(motion_store, tmp_path,
                                                                  tiny_model_dir, biased_run):
    sweep = tmp_path / "sweep"
    assert probe_main(["sweep", "--store", str(motion_store), "--out", str(sweep),
                       "--held-out-groups", "1", "--seeds", "41,42", "--bootstrap", "0",
                       "--permutations", "0", "--no-progress"]) == 0
    record = json.loads((sweep / "run.json").read_text())
    assert record["concept"] == "motion" and record["class_names"] == ["away", "toward"]
    assert record["class_counts"] == {"away": 16, "toward": 16}
    index = pd.read_csv(motion_store / "index.csv", keep_default_na=False)
    for seed in (41, 42):
        train, test = split_samples(index, seed, "phrase", held_out=1)
        assert not set(index.loc[train, "group"]) & set(index.loc[test, "group"])
        assert record["class_test_counts"][str(seed)] == {"away": 4, "toward": 4}
    results = pd.read_csv(sweep / "results.csv")
    chance = results.query("metric == 'chance_uniform'")["value"]
    assert np.allclose(chance, 0.5)

    report = tmp_path / "report"
    assert probe_main(["report", "--results", str(sweep), "--out", str(report)]) == 0
    classes = (report / "tables" / "classes.md").read_text()
    assert "| away | 16 | 4 (50.0) | 4 (50.0) |" in classes and "`motion`: 2 classes" in classes
    assert "- label `motion`: 2 classes (away, toward)" in (report / "REPORT.md").read_text()

    router = tmp_path / "router"
    assert probe_main(["router", "--store", str(motion_store), "--out", str(router),
                       "--layer", "2", "--held-out-groups", "1"]) == 0
    fitted = json.loads((router / "router.json").read_text())
    assert fitted["classes"] == ["away", "toward"] and fitted["class_ids"] == [1, 2]

    causal = tmp_path / "causal"
    assert probe_main(["causal", "--store", str(motion_store), "--layers", "2", "--seeds", "41",
                       "--controls", "2", "--method", "leace", "--held-out-groups", "1",
                       "--model", str(tiny_model_dir), "--out", str(causal), "--no-refit",
                       "--dtype", "float32", "--device", "cpu", "--no-progress"]) == 0
    assert json.loads((causal / "run.json").read_text())["class_names"] == ["away", "toward"]
    assert "the motion is" in (causal / "REPORT.md").read_text()

    photo = motion_file_photo(motion_store)
    answer = tmp_path / "act"
    assert affprobe_main(["act", str(photo), "Bring the cup closer to me.", "--vla",
                          str(tiny_model_dir),
                          "--router", str(router), "--segmenter", str(biased_run("grasp")),
                          "--out", str(answer), "--device", "cpu", "--no-progress"]) == 0
    act = json.loads((answer / "act.json").read_text())
    assert act["routed"] in ("away", "toward") and set(act["probabilities"]) == \
        {"away", "toward"}
    assert act["packets"] == [] and "route only" in act["route_note"]


def motion_file_photo(store) -> str:
    return pd.read_csv(store / "index.csv")["image_path"].iloc[0]
