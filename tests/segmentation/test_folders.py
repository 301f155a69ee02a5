"""Output folders of the `segment` commands: each records its command and refuses another's; a
corrupt, truncated, foreign or missing input is one line naming the file, exit 2, and nothing is
left behind. (Training runs killed, starved of disk or shared: ``test_faults.py``.)"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from affprobe.errors import FolderOwnershipError
from affprobe.runfolder import LOCK_FILE, folder_kind
from segmentation.plan import ProtocolConfig
from segmentation.protocol import check_report_folder
from segmentation.report import write_report


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _one_line_error(result: tuple[int, str, str], *needles: str) -> str:
    code, _, err = result
    assert code == 2, err
    assert err.count("\n") == 1, err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


def _frame(data: Path) -> tuple[Path, Path]:
    rgb = sorted((data / "tools" / "mug_02").glob("*_rgb.jpg"))[0]
    return rgb, rgb.with_name(rgb.name.replace("_rgb.jpg", "_depth.png"))


def test_each_command_marks_its_folder_and_writes_into_no_other(
    eval_scenes, narrow_run, segment, write_pairs, tmp_path
):
    names = ["knife_02_00000001.png"]
    write_pairs(tmp_path / "gt", names, [np.zeros((8, 8), np.uint8)])
    write_pairs(tmp_path / "pred", names, [np.ones((8, 8), np.uint8)])
    scored = tmp_path / "scored"
    folders = ["eval", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")]
    assert segment([*folders, "--out", str(scored), "--no-progress"])[0] == 0
    rgb, depth = _frame(eval_scenes)
    predicted = tmp_path / "predicted"
    assert segment(["predict", str(rgb), "--checkpoint", str(narrow_run), "--out",
                    str(predicted)])[0] == 0
    normals = tmp_path / "normals"
    assert segment(["normals", str(depth), "--out", str(normals)])[0] == 0
    kinds = {scored: "segment eval", predicted: "segment predict", normals: "segment normals",
             narrow_run: "segment train"}
    assert {folder: folder_kind(folder) for folder in kinds} == kinds
    before = {folder: _listing(folder) for folder in kinds}

    refused = {
        predicted: [*folders, "--out", str(predicted)],
        scored: ["predict", str(rgb), "--checkpoint", str(narrow_run), "--out", str(scored)],
        narrow_run: ["normals", str(depth), "--out", str(narrow_run)],
        normals: ["train", "--data", str(eval_scenes), "--out", str(normals), "--backbone",
                  "tiny", "--crop", "56", "--size", "56", "--no-progress"],
    }
    for folder, argv in refused.items():
        _one_line_error(segment(argv), f"output folder {folder} was made by `{kinds[folder]}`",
                        f"`segment {argv[0]}` writes only into")
    report = segment(["report", "--run", f"x={scored}", "--out", str(predicted)])
    _one_line_error(report, "was made by `segment predict`")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    _one_line_error(segment([*folders, "--out", str(foreign)]), "not made by affprobe")
    assert {folder: _listing(folder) for folder in kinds} == before  # nothing was written
    assert _listing(foreign) == ["notes.txt"]


def test_a_folder_of_a_command_killed_while_marking_it_counts_as_empty(segment, write_pairs,
                                                                      tmp_path):
    names = ["knife_02_00000001.png"]
    write_pairs(tmp_path / "gt", names, [np.zeros((8, 8), np.uint8)])
    write_pairs(tmp_path / "pred", names, [np.zeros((8, 8), np.uint8)])
    argv = ["eval", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt"), "--out"]
    killed = tmp_path / "killed"
    killed.mkdir()
    (killed / LOCK_FILE).write_text("123\n")
    (killed / ".run.json.affprobe-4242-k2j4.tmp").write_text('{"kind": "segm')
    assert segment([*argv, str(killed), "--no-progress"])[0] == 0
    assert _listing(killed) == [LOCK_FILE, "per_class.csv", "per_class.md", "per_image.csv",
                                "run.json", "summary.json"]
    # a later kill mid-write: removed on redo (which replaces a finished evaluation)
    (killed / ".summary.json.affprobe-4242-x8.tmp").write_text("{")
    assert segment([*argv, str(killed), "--no-progress", "--overwrite"])[0] == 0
    assert ".summary.json.affprobe-4242-x8.tmp" not in _listing(killed)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    (mixed / ".run.json.affprobe-4242-k2j4.tmp").write_text("{")
    (mixed / "notes.txt").write_text("mine")
    _one_line_error(segment([*argv, str(mixed)]), "not made by affprobe")
    assert _listing(mixed) == [".run.json.affprobe-4242-k2j4.tmp", "notes.txt"]


def test_a_finished_evaluation_is_replaced_only_with_overwrite(segment, write_pairs, tmp_path):
    names = ["knife_02_00000001.png"]
    write_pairs(tmp_path / "gt", names, [np.full((8, 8), 2, np.uint8)])
    write_pairs(tmp_path / "good", names, [np.full((8, 8), 2, np.uint8)])
    write_pairs(tmp_path / "bad", names, [np.zeros((8, 8), np.uint8)])
    out = tmp_path / "scored"

    def score(pred: str, *extra: str) -> tuple[int, str, str]:
        return segment(["eval", "--pred", str(tmp_path / pred), "--gt", str(tmp_path / "gt"),
                        "--out", str(out), "--no-progress", *extra])

    def jaccard() -> float:
        return json.loads((out / "summary.json").read_text())["jaccard"]

    assert score("good")[0] == 0 and jaccard() == 100.0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.name != LOCK_FILE}
    _one_line_error(score("bad"), f"output folder {out} already holds the outputs of a "
                    "`segment eval` run", "--overwrite")
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != LOCK_FILE} == before
    assert score("bad", "--overwrite")[0] == 0 and jaccard() == 0.0


def test_training_refuses_a_folder_that_holds_a_run(seg_run, synth_root, segment):
    def state() -> dict[Path, int]:
        return {p: p.stat().st_mtime_ns for p in seg_run.rglob("*") if p.name != LOCK_FILE}

    before = state()
    argv = ["train", "--data", str(synth_root), "--out", str(seg_run), "--backbone", "tiny",
            "--crop", "56", "--size", "56", "--num-workers", "0", "--no-progress"]
    _one_line_error(segment(argv), f"{seg_run} already holds a run",
                    "pass --resume to continue it")
    assert state() == before


def test_a_run_made_by_another_command_is_not_loaded(eval_scenes, narrow_run, segment,
                                                     tmp_path):
    other = tmp_path / "sweep"
    shutil.copytree(narrow_run, other)
    info = json.loads((other / "run.json").read_text())
    (other / "run.json").write_text(json.dumps({**info, "kind": "probe sweep",
                                                "config": {"seeds": [41]}}))
    rgb, _ = _frame(eval_scenes)
    expected = f"{other} is not a training run: its run.json was made by `probe sweep`"
    _one_line_error(segment(["predict", str(rgb), "--checkpoint", str(other)]), expected)
    _one_line_error(segment(["eval", "--checkpoint", str(other), "--data", str(eval_scenes),
                             "--out", str(tmp_path / "ev")]), expected)
    _one_line_error(segment(["train", "--out", str(other), "--resume"]), expected)
    assert not (tmp_path / "ev").exists()


def test_corrupt_truncated_or_missing_run_files_are_named(eval_scenes, narrow_run, segment,
                                                          tmp_path):
    rgb, _ = _frame(eval_scenes)
    run = tmp_path / "run"
    out = tmp_path / "out"

    def use(*needles: str) -> None:
        for argv in (["eval", "--checkpoint", str(run), "--data", str(eval_scenes), "--out",
                      str(out)],
                     ["predict", str(rgb), "--checkpoint", str(run), "--out", str(out)]):
            _one_line_error(segment(argv), *needles)
            assert not out.exists()  # refused before the output folder was made

    use(f"run folder {run} does not exist")
    shutil.copytree(narrow_run, run)
    weights = (run / "best.safetensors").read_bytes()
    (run / "best.safetensors").write_bytes(weights[: len(weights) // 2])
    use(f"{run / 'best.safetensors'}: not a complete safetensors file")
    (run / "best.safetensors").write_bytes(b"\0" * 64)
    use(f"{run / 'best.safetensors'}: not a complete safetensors file")
    text = (run / "run.json").read_text()
    (run / "run.json").write_text(text[: len(text) // 2])
    use(f"{run / 'run.json'}: not valid JSON")


def test_a_damaged_backbone_is_named(eval_scenes, make_run, segment, tmp_path):
    from segmentation.backbone import tiny_backbone_dir

    backbone = tmp_path / "dinov2"
    shutil.copytree(tiny_backbone_dir(), backbone)
    run = make_run(tmp_path / "run", eval_scenes, backbone=str(backbone))
    argv = ["eval", "--checkpoint", str(run), "--data", str(eval_scenes), "--out",
            str(tmp_path / "ev")]
    config = (backbone / "config.json").read_text()
    (backbone / "config.json").write_text(config[:40])
    _one_line_error(segment(argv), f"{backbone / 'config.json'}: not valid JSON",
                    "restore the backbone's checkpoint folder")
    assert not (tmp_path / "ev").exists()  # the folder made for the output is removed again
    (backbone / "config.json").write_text(config)
    weights = (backbone / "model.safetensors").read_bytes()
    (backbone / "model.safetensors").write_bytes(weights[: len(weights) // 3])
    _one_line_error(segment(argv), f"{backbone / 'model.safetensors'}: cannot load the DINOv2")
    assert not (tmp_path / "ev").exists()


def test_predict_names_a_corrupt_image(narrow_run, segment, tmp_path):
    broken = tmp_path / "broken_rgb.jpg"
    Image.fromarray(np.zeros((64, 80, 3), np.uint8)).save(broken)
    broken.write_bytes(broken.read_bytes()[:100])
    _one_line_error(segment(["predict", str(broken), "--checkpoint", str(narrow_run), "--out",
                             str(tmp_path / "out")]), f"corrupt image {broken}")
    assert not (tmp_path / "out").exists()


def test_normals_into_a_finished_folder_need_overwrite_which_removes_the_earlier_ones(
        segment, tmp_path):
    out = tmp_path / "normals"
    depths = []
    for name, mm in (("a_depth.png", 800), ("b_depth.png", 900)):
        depths.append(tmp_path / name)
        Image.fromarray(np.full((24, 32), mm, np.uint16)).save(depths[-1])
    assert segment(["normals", str(depths[0]), "--out", str(out)])[0] == 0
    _one_line_error(segment(["normals", str(depths[1]), "--out", str(out)]), "--overwrite")
    assert segment(["normals", str(depths[1]), "--out", str(out), "--overwrite"])[0] == 0
    assert sorted(p.name for p in out.glob("*_normals.*")) == ["b_normals.npy", "b_normals.png"]


def test_segment_run_rewrites_only_its_own_report_folder(segment, write_pairs, tmp_path):
    names = ["knife_02_00000001.png"]
    write_pairs(tmp_path / "gt", names, [np.full((8, 8), 2, np.uint8)])
    run, moved = tmp_path / "run", tmp_path / "moved"
    for folder in (run / "eval" / "seed42", moved / "eval" / "seed42", tmp_path / "elsewhere"):
        assert segment(["eval", "--pred", str(tmp_path / "gt"), "--gt", str(tmp_path / "gt"),
                        "--out", str(folder), "--no-progress"])[0] == 0
    own, before, other = tmp_path / "own", tmp_path / "before-a-move", tmp_path / "other"
    write_report({"ours": [run / "eval" / "seed42"]}, own)
    write_report({"ours": [moved / "eval" / "seed42"]}, before)
    write_report({"theirs": [tmp_path / "elsewhere"]}, other)
    # a report of the protocol's evaluations (an earlier run, the run folder moved, `segment
    # demo` again on another machine) is its own
    for report in (own, before):
        check_report_folder(ProtocolConfig(data="d", out=str(run), report_dir=str(report)))
    check_report_folder(ProtocolConfig(data="d", out=str(run)))  # OUT/report
    with pytest.raises(FolderOwnershipError, match="holds a `segment report` of evaluations "
                       "outside"):
        check_report_folder(ProtocolConfig(data="d", out=str(run), report_dir=str(other)))
