"""`segment eval` and the evaluation API: checkpoints end to end, label-PNG folders, bad input.

Runs are tiny untrained ones (a narrow decoder over the tiny random DINOv2) saved in the
trainer's run format, on a 2-frame test split. Properties asserted are those of the pipeline
(pairing, export, re-scoring), not model quality.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from segmentation.checkpoint import load_run
from segmentation.config import EvalConfig
from segmentation.data import UMDSegmentationDataset
from segmentation.evaluate import evaluate_checkpoint, evaluate_folders, read_label_png


@pytest.mark.slow
def test_checkpoint_eval_exports_pairable_pngs_that_rescore_identically(
    eval_scenes, narrow_run, segment, tmp_path
):
    out = tmp_path / "eval-ckpt"
    code, stdout, _ = segment(["eval", "--checkpoint", str(narrow_run), "--data",
                               str(eval_scenes), "--out", str(out), "--no-progress"])
    assert code == 0 and "| **Mean** |" in stdout and "normals: mean" in stdout
    dataset = UMDSegmentationDataset(eval_scenes, "test", load_run(narrow_run)[1], augment=False)
    names = sorted(f"{f.instance}_{f.frame}.png" for f in dataset.frames)
    assert sorted(p.name for p in (out / "pred").iterdir()) == names
    assert sorted(p.name for p in (out / "gt").iterdir()) == names
    for i, frame in enumerate(dataset.frames):  # ground truth = the crop the model saw
        gt = read_label_png(out / "gt" / f"{frame.instance}_{frame.frame}.png")
        np.testing.assert_array_equal(gt, dataset[i]["label"].numpy())
    summary = json.loads((out / "summary.json").read_text())
    again = evaluate_folders(out / "pred", out / "gt", progress=False)
    for key in ("jaccard", "fbeta"):
        assert again.summary[key] == pytest.approx(summary[key], abs=1e-12, nan_ok=True)
    # Normals: pooled over annotated pixels (label > 0 with a valid target normal).
    pixels = sum(
        int(((item["label"] > 0) & (item["normals"].norm(dim=0) > 0.5)).sum())
        for item in (dataset[i] for i in range(len(dataset)))
    )
    assert summary["normals"]["model"]["pixels"] == pixels
    assert summary["arch"] == "dinov2-decoder" and summary["split"] == "test"
    per_image = (out / "per_image.csv").read_text().splitlines()
    assert per_image[0].startswith("image,tool,category,grasp_tp,grasp_fp,grasp_fn,grasp_fbeta")
    assert len(per_image) == 1 + len(names)
    assert sorted((out / "examples").glob("*_rgb.png"))
    # The API gives the same scores, from an in-memory config.
    api = evaluate_checkpoint(narrow_run, eval_scenes, tmp_path / "api", EvalConfig(),
                              progress=False)
    assert api.summary["jaccard"] == pytest.approx(summary["jaccard"], nan_ok=True)
    # Evaluated again into the same folder (--overwrite): the earlier outputs are removed first.
    code, _, _ = segment(["eval", "--checkpoint", str(narrow_run), "--data", str(eval_scenes),
                          "--out", str(out), "--limit", "1", "--no-progress", "--overwrite"])
    assert code == 0 and len(list((out / "pred").iterdir())) == 1
    assert json.loads((out / "summary.json").read_text())["images"] == 1
    assert json.loads((out / "run.json").read_text())["kind"] == "segment eval"


def test_checkpoint_of_another_architecture_is_one_clear_error(
    eval_scenes, narrow_run, segment, tmp_path
):
    info = json.loads((narrow_run / "run.json").read_text())
    info["config"]["arch"] = "deeplabv3"
    other = tmp_path / "relabelled"
    other.mkdir()
    (other / "run.json").write_text(json.dumps(info))
    (other / "best.safetensors").write_bytes((narrow_run / "best.safetensors").read_bytes())
    code, _, err = segment(["eval", "--checkpoint", str(other), "--data", str(eval_scenes)])
    assert code == 2
    assert "holds a 'dinov2-decoder' model but a 'deeplabv3' model was asked for" in err
    assert len(err.strip().splitlines()) == 1
    code, _, err = segment(["eval", "--checkpoint", str(tmp_path), "--data", str(eval_scenes)])
    assert code == 2 and "is not a training run" in err


def test_folder_eval_writes_tables_and_matches_the_api(segment, write_pairs, tmp_path):
    rng = np.random.default_rng(0)
    gts = [rng.integers(0, 8, (20, 24)).astype(np.uint8) for _ in range(3)]
    preds = [np.where(rng.random(g.shape) < 0.8, g, 0).astype(np.uint8) for g in gts]
    names = ["knife_02_00000001.png", "knife_02_00000002.png", "mug_02_00000001.png"]
    write_pairs(tmp_path / "gt", names, gts)
    write_pairs(tmp_path / "pred", names, preds)
    code, stdout, _ = segment(["eval", "--pred", str(tmp_path / "pred"), "--gt",
                               str(tmp_path / "gt"), "--out", str(tmp_path / "out"), "--beta2",
                               "1", "--no-progress"])
    assert code == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    api = evaluate_folders(tmp_path / "pred", tmp_path / "gt", beta2=1.0, progress=False)
    assert summary["jaccard"] == pytest.approx(api.summary["jaccard"])
    assert summary["beta2"] == 1.0
    assert f"**{api.summary['jaccard']:.2f}**" in stdout
    rows = (tmp_path / "out" / "per_class.csv").read_text().splitlines()
    assert rows[0].startswith("class_id,class,tp,fp,fn,jaccard,fbeta") and len(rows) == 8
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["config"]["beta2"] == 1.0


def _folder_eval(segment, tmp_path) -> tuple[int, str, str]:
    return segment(["eval", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")])


def test_unpaired_names_are_one_clear_error(segment, write_pairs, tmp_path):
    z = np.zeros((8, 8), np.uint8)
    write_pairs(tmp_path / "gt", ["a_01_1.png", "b_01_1.png"], [z, z])
    write_pairs(tmp_path / "pred", ["a_01_1.png", "c_01_1.png"], [z, z])
    code, _, err = _folder_eval(segment, tmp_path)
    assert code == 2 and "do not pair up" in err
    assert "b_01_1.png" in err and "c_01_1.png" in err and len(err.strip().splitlines()) == 1


def test_sizes_that_differ_are_one_clear_error(segment, write_pairs, tmp_path):
    write_pairs(tmp_path / "gt", ["a_01_1.png"], [np.zeros((8, 8), np.uint8)])
    write_pairs(tmp_path / "pred", ["a_01_1.png"], [np.zeros((8, 9), np.uint8)])
    code, _, err = _folder_eval(segment, tmp_path)
    assert code == 2 and "is 9x8 but ground truth" in err and "a_01_1.png" in err


def test_label_ids_outside_range_are_one_clear_error(segment, write_pairs, tmp_path):
    write_pairs(tmp_path / "gt", ["a_01_1.png"], [np.zeros((8, 8), np.uint8)])
    (tmp_path / "pred").mkdir()
    bad = np.zeros((8, 8), np.uint8)
    bad[2, 2] = 12
    Image.fromarray(bad).save(tmp_path / "pred" / "a_01_1.png")
    code, _, err = _folder_eval(segment, tmp_path)
    assert code == 2 and "label ids must be in 0..7" in err and "[12]" in err
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "pred" / "a_01_1.png")
    code, _, err = _folder_eval(segment, tmp_path)
    assert code == 2 and "single-channel" in err
