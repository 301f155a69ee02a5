"""Nothing lost, nothing silently wrong: the records of training runs and evaluations checked
whole, cleanup that touches only what a run wrote, every number flag in range.

Runs are the fault suite's (the tiny backbone under a narrow decoder, 7 train / 3 val frames
at 28 px, 2 epochs), through the command line; ``segment run`` is the protocol cut to one seed
without ablations or audit. Every refusal is exit 2 and one line naming the file (and field)
or the flag, with nothing written, deleted or rewritten.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
from safetensors.torch import load_file, save_file

from affprobe.runfolder import LOCK_FILE
from segmentation.epochs import BEST, LAST, POINTER, current
from segmentation.protocol import EVALUATED

pytestmark = pytest.mark.slow

TRAIN = ["--backbone", "tiny", "--detail-channels", "4,4,4,4", "--proj-channels", "8",
         "--fusion-channels", "8", "--decoder-channels", "8,8,8,8", "--normal-hidden", "4",
         "--crop", "56", "--size", "28", "--epochs", "2", "--batch-size", "4", "--lr", "0.1",
         "--warmup-epochs", "1", "--num-workers", "0", "--normals-source", "file",
         "--normals-cache", "none", "--no-curves", "--device", "cpu", "--no-progress"]
#: ``segment run`` on one seed: one training, its evaluation, the report.
RUN = [*TRAIN[: TRAIN.index("--no-progress")], "--seeds", "42", "--skip-ablations",
       "--no-normals-audit", "--examples", "1", "--no-progress"]
#: What `segment run` marks again on every start (its own record).
MARKED = ("run.json",)


def _train(data: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--data", str(data), "--out", str(out), *TRAIN, *extra]


def _snapshot(folder: Path, but: tuple[str, ...] = ()) -> dict[str, str]:
    """Every file below ``folder`` (links as their targets), by its SHA-256; not the lock, nor
    the files named in ``but``."""
    found = {}
    for path in sorted(folder.rglob("*")):
        key = path.relative_to(folder).as_posix()
        if key in but:
            continue
        if path.is_symlink():
            found[key] = "-> " + os.readlink(path)
        elif path.is_file() and path.name != LOCK_FILE:
            found[key] = hashlib.sha256(path.read_bytes()).hexdigest()
    return found


def _refused(result: tuple[int, str, str], *needles: str) -> str:
    code, _, err = result
    assert code == 2 and err.count("\n") == 1, err
    assert all(needle in err for needle in needles), err
    return err


@pytest.fixture(scope="module")
def runs(scenes: Path, seg_cache: Path, tmp_path_factory) -> dict[str, Path]:
    """A finished 2-epoch run and the same run stopped after its first epoch."""
    from affprobe.device import torch_threads
    from segmentation.cli import main

    root = tmp_path_factory.mktemp("records")
    with pytest.MonkeyPatch.context() as mp, torch_threads(1):
        mp.setenv("AFFPROBE_CACHE", str(seg_cache))
        assert main(_train(scenes, root / "finished")) == 0
        assert main(_train(scenes, root / "stopped", "--stop-after", "1")) == 0
    return {"finished": root / "finished", "stopped": root / "stopped"}


@pytest.fixture
def finished(runs, tmp_path) -> Path:
    """A copy of the finished run (epoch 2 committed)."""
    return Path(shutil.copytree(runs["finished"], tmp_path / "run", symlinks=True))


@pytest.fixture(scope="module")
def protocol(scenes: Path, seg_cache: Path, tmp_path_factory) -> Path:
    """A finished `segment run` folder."""
    from affprobe.device import torch_threads
    from segmentation.cli import main

    out = tmp_path_factory.mktemp("protocol") / "run"
    with pytest.MonkeyPatch.context() as mp, torch_threads(1):
        mp.setenv("AFFPROBE_CACHE", str(seg_cache))
        assert main(["run", "--data", str(scenes), "--out", str(out), *RUN]) == 0
    return out


@pytest.fixture
def protocol_copy(protocol, tmp_path) -> Path:
    return Path(shutil.copytree(protocol, tmp_path / "protocol", symlinks=True))


# --- cleanup touches only what the run wrote, and only after every refusal ------------------


def test_a_symlinked_epochs_folder_is_refused_and_what_it_points_to_survives(
        finished, scenes, segment, tmp_path):
    outside = tmp_path / "outside"
    (finished / "epochs").rename(outside)
    (outside / "precious.txt").write_text("not the run's")
    shutil.copytree(outside / "epoch-0002", outside / "epoch-0001")  # looks like a leftover
    (finished / "epochs").symlink_to(outside)
    before, run_before = _snapshot(outside), _snapshot(finished)
    for extra in (("--resume",), ("--resume", "--epochs", "3")):
        _refused(segment(_train(scenes, finished, *extra)), f"{finished / 'epochs'} is a "
                 "symbolic link", "nothing was removed")
        assert _snapshot(outside) == before and _snapshot(finished) == run_before


def test_a_users_files_in_epochs_survive_and_the_run_resumes(runs, finished, scenes, segment):
    epochs = finished / "epochs"
    (epochs / "notes.txt").write_text("mine")
    (epochs / ".draft.tmp").write_text("mine too")
    (epochs / "backup").mkdir()
    (epochs / "backup" / "last.safetensors").write_bytes(b"a user's copy")
    # What killed runs leave: an older epoch of this run (killed after the commit) and the
    # marked temporary of an epoch folder (killed while writing it).
    shutil.copytree(runs["stopped"] / "epochs" / "epoch-0001", epochs / "epoch-0001")
    (epochs / ".epoch-0003.affprobe-999999-k1ll3d.tmp").mkdir()
    (epochs / ".epoch-0003.affprobe-999999-k1ll3d.tmp" / "last.safetensors").write_bytes(b"x")
    # An epoch-NNNN the run did not write: refused by name, nothing removed.
    (epochs / "epoch-0007").mkdir()
    (epochs / "epoch-0007" / "notes.txt").write_text("mine")
    before = _snapshot(finished)
    _refused(segment(_train(scenes, finished, "--resume", "--epochs", "3")),
             f"{epochs / 'epoch-0007'} is not an epoch folder this run wrote",
             "nothing was removed")
    assert _snapshot(finished) == before
    shutil.rmtree(epochs / "epoch-0007")
    code, _, err = segment(_train(scenes, finished, "--resume", "--epochs", "3"))
    assert code == 0, err
    assert sorted(p.name for p in epochs.iterdir()) == [".draft.tmp", "backup", "epoch-0003",
                                                       "notes.txt"]
    assert (epochs / "notes.txt").read_text() == "mine"
    assert (epochs / ".draft.tmp").read_text() == "mine too"
    assert (epochs / "backup" / "last.safetensors").read_bytes() == b"a user's copy"
    assert current(finished).epoch == 3


def test_a_missing_current_json_is_refused_before_anything_is_deleted(finished, scenes,
                                                                       segment):
    (finished / POINTER).unlink()
    before = _snapshot(finished)
    _refused(segment(_train(scenes, finished, "--resume")),
             f"{finished / POINTER} is missing, though {finished / 'epochs'} holds epoch-0002",
             "nothing was removed", f"restore {POINTER} from a copy", f"delete {finished}")
    assert _snapshot(finished) == before
    _refused(segment(_train(scenes, finished)), f"{finished} already holds a run")
    assert _snapshot(finished) == before


def test_segment_run_refuses_a_training_without_current_json_before_deleting(
        protocol_copy, scenes, segment):
    run = protocol_copy / "train" / "seed42"
    (run / POINTER).unlink()
    before = _snapshot(protocol_copy, but=MARKED)
    _refused(segment(["run", "--data", str(scenes), "--out", str(protocol_copy), *RUN]),
             f"{run / POINTER} is missing")
    assert _snapshot(protocol_copy, but=MARKED) == before


# --- records checked whole -------------------------------------------------------------------


def _replace_weights(path: Path) -> None:
    """Other weights of the same model under the same name, as a new file (the epoch's hard
    link keeps the committed bytes)."""
    tensors = load_file(path)
    with open(path, "rb") as fh:
        header = json.loads(fh.read(int.from_bytes(fh.read(8), "little")))
    name = sorted(tensors)[0]
    tensors[name] = tensors[name] + 1.0
    other = path.with_name("other.safetensors")
    save_file(tensors, other, metadata=header["__metadata__"])
    other.replace(path)


def test_an_evaluation_records_the_epoch_and_weights_it_scored(finished, scenes, segment,
                                                                tmp_path):
    out = tmp_path / "eval"
    code, _, err = segment(["eval", "--checkpoint", str(finished), "--data", str(scenes),
                            "--out", str(out), "--examples", "1", "--no-progress"])
    assert code == 0, err
    committed = current(finished)
    digest = hashlib.sha256((finished / BEST).read_bytes()).hexdigest()
    assert digest == committed.sha256[BEST]
    record = json.loads((out / "run.json").read_text())
    assert (record["epoch"], record["weights_sha256"]) == (committed.epoch, digest)
    assert json.loads((out / "summary.json").read_text())["epoch"] == committed.epoch


def test_replaced_weights_are_refused_before_they_are_scored(protocol_copy, scenes, segment,
                                                             tmp_path):
    run = protocol_copy / "train" / "seed42"
    evaluation = protocol_copy / "eval" / "seed42"
    _replace_weights(run / BEST)
    (evaluation / "summary.json").unlink()  # as after a kill mid-evaluation: it is redone
    before = _snapshot(protocol_copy, but=MARKED)
    said = (f"{run / BEST}: its bytes differ from the SHA-256 that {run / POINTER} records for "
            "epoch 2")
    _refused(segment(["run", "--data", str(scenes), "--out", str(protocol_copy), *RUN]), said,
             f"segment train --resume --out {run}")
    assert _snapshot(protocol_copy, but=MARKED) == before
    _refused(segment(["eval", "--checkpoint", str(run), "--data", str(scenes), "--out",
                      str(tmp_path / "ev"), "--no-progress"]), said)
    assert not (tmp_path / "ev").exists()
    # As the message says: a resume restores the committed weights; the evaluation is redone.
    assert segment(["train", "--out", str(run), "--resume", "--no-progress"])[0] == 0
    assert segment(["run", "--data", str(scenes), "--out", str(protocol_copy), *RUN])[0] == 0
    scored = json.loads((evaluation / "run.json").read_text())["weights_sha256"]
    assert scored == current(run).sha256[BEST]
    recorded = json.loads((protocol_copy / EVALUATED).read_text())["seed42"]
    assert recorded["weights"] == scored and recorded["epoch"] == 2


def test_an_edited_summary_is_refused_by_segment_run_and_segment_report(
        protocol_copy, scenes, segment, tmp_path):
    summary_path = protocol_copy / "eval" / "seed42" / "summary.json"
    summary = json.loads(summary_path.read_text())
    report = (protocol_copy / "report" / "REPORT.md").read_text()
    summary_path.write_text(json.dumps({**summary, "jaccard": 75.0}))  # in range: the digest
    _refused(segment(["run", "--data", str(scenes), "--out", str(protocol_copy), *RUN]),
             f"{summary_path}: its bytes differ from the SHA-256 that "
             f"{protocol_copy / EVALUATED} records", f"delete {summary_path.parent}")
    assert (protocol_copy / "report" / "REPORT.md").read_text() == report
    edits = [({"jaccard": 750.0}, "field jaccard is 750.0; expected a number in [0, 100]"),
             ({"per_class": {**summary["per_class"], "grasp": {"jaccard": "high", "fbeta": 1.0}}},
              "field per_class.grasp.jaccard is a string ('high')"),
             ({"normals": {**summary["normals"], "model": {**summary["normals"]["model"],
                                                           "mean": -3.0}}},
              "field normals.model.mean is -3.0; expected a number in [0, 180]"),
             ({"images": 2.5}, "field images is a number (2.5); expected an integer"),
             ({"fbeta": None}, "field fbeta is null")]
    for edit, said in edits:
        summary_path.write_text(json.dumps({**summary, **edit}))
        _refused(segment(["report", "--run", f"ours={summary_path.parent}", "--out",
                          str(tmp_path / "report")]), f"{summary_path}: {said}")
        assert not (tmp_path / "report").exists()
    summary_path.write_text(json.dumps(summary))


def test_malformed_record_values_are_one_line_naming_the_file_and_field(
        finished, protocol_copy, scenes, segment, tmp_path):
    info_path = finished / "run.json"
    info = json.loads(info_path.read_text())
    evaluate = ["eval", "--checkpoint", str(finished), "--data", str(scenes), "--out",
                str(tmp_path / "ev"), "--no-progress"]
    for field, value, said in [
            ("lr", "fast", "field config.lr is a string ('fast'); expected a finite number in "
                           "(0, 1]"),
            ("lr", 50.0, "field config.lr is a number (50.0); expected a finite number in (0, 1]"),
            ("taps", "abc", "field config.taps is a string ('abc'); expected a list"),
            ("taps", [2, "5"], "field config.taps[1] is a string ('5'); expected an integer"),
            ("augmentation", [1], "field config.augmentation is a list; expected an object"),
            ("no_normals", 1, "field config.no_normals is an integer (1); expected true or "
                              "false")]:
        info_path.write_text(json.dumps({**info, "config": {**info["config"], field: value}}))
        _refused(segment(evaluate), f"{info_path}: {said}")
        assert not (tmp_path / "ev").exists()
    info_path.write_text(json.dumps({**info, "config": "lr=0.1"}))
    _refused(segment(evaluate), f"{info_path}: field config is a string")
    info_path.write_text(json.dumps(info))

    pointer_path = finished / POINTER
    pointer = json.loads(pointer_path.read_text())
    resume = _train(scenes, finished, "--resume")
    for edit, said in [({"epoch": "2"}, "field epoch is a string ('2'); expected an integer"),
                       ({"epoch": 0}, "field epoch is an integer (0); expected an integer "
                                      "in [1, inf)"),
                       ({"folder": "../elsewhere"}, "field folder is '../elsewhere'"),
                       ({"sha256": {**pointer["sha256"], LAST: 5}},
                        'field sha256["last.safetensors"] is an integer (5)'),
                       ({"sha256": []}, "field sha256 is a list; expected an object")]:
        pointer_path.write_text(json.dumps({**pointer, **edit}))
        before = _snapshot(finished)
        _refused(segment(resume), f"{pointer_path}: {said}")
        assert _snapshot(finished) == before
    pointer_path.write_text(json.dumps(pointer))

    argv = ["run", "--data", str(scenes), "--out", str(protocol_copy), *RUN]
    record = protocol_copy / EVALUATED
    done = json.loads(record.read_text())
    for edit, said in [({"seed42": ["weights"]}, "field seed42 is a list; expected an object"),
                       ({"seed42": {**done["seed42"], "weights": 7}},
                        "field seed42.weights is an integer (7); expected a string")]:
        record.write_text(json.dumps(edit))
        _refused(segment(argv), f"{record}: {said}")
    record.write_text(json.dumps(done))
    train_info = protocol_copy / "train" / "seed42" / "run.json"
    data = json.loads(train_info.read_text())
    train_info.write_text(json.dumps({**data, "epochs_done": "2"}))
    _refused(segment(argv), f"{train_info}: field epochs_done is a string ('2')")


# --- numbers --------------------------------------------------------------------------------


TRAIN_CASES = [("--lr", "50", "(0, 1]"), ("--lr", "0", "(0, 1]"), ("--lr", "nan", "finite"),
               ("--lambda-n", "1e30", "[0, 100]"), ("--lambda-s", "-1", "[0, 100]"),
               ("--weight-decay", "-0.1", "[0, 1]"), ("--gamma", "inf", "finite"),
               ("--weight-cap", "0", "(0, 1000]"), ("--warmup-epochs", "-1", "[0, inf)"),
               ("--epochs", "0", "[1, inf)"), ("--seed", "-1", "[0, inf)"),
               ("--split-seed", "-3", "[0, inf)"), ("--max-jump", "0", "(0, inf)"),
               ("--aug-rotate-deg", "400", "[0, 180]"), ("--aug-flip-prob", "2", "[0, 1]"),
               ("--aug-brightness", "1", "[0, 1)"), ("--aug-scale-min", "0", "(0, 10]"),
               ("--taps", "5,-1,8,11", "[0, inf)"), ("--proj-channels", "0", "[1, inf)"),
               ("--max-frames", "0", "[1, inf)"), ("--num-workers", "-1", "[0, inf)"),
               ("--intrinsics", "0.5,0.5,0.5,0.5", "fx, fy >= 1"),
               ("--intrinsics", "525,nan,320,240", "finite"),
               ("--stop-after", "0", "an epoch >= 1")]


@pytest.mark.parametrize(("flag", "value", "expected"), TRAIN_CASES)
def test_a_bad_number_for_training_is_one_line_naming_the_flag(scenes, segment, tmp_path, flag,
                                                                value, expected):
    out = tmp_path / "run"
    _refused(segment([*_train(scenes, out), flag, value]), f"{flag}: expected", expected)
    assert not out.exists()


@pytest.mark.parametrize(("argv", "flag", "expected"), [
    (["run", "--lr", "50"], "--lr", "(0, 1]"),
    (["run", "--seeds", "41,-1"], "--seeds", "[0, inf)"),
    (["run", "--ablation-seed", "-2"], "--ablation-seed", "[0, inf)"),
    (["run", "--control-epochs", "0"], "--control-epochs", "[1, inf)"),
    (["run", "--audit-seed", "-1"], "--audit-seed", "[0, inf)"),
    (["run", "--box-threshold", "1.5"], "--box-threshold", "[0, 1)"),
    (["run", "--beta2", "nan"], "--beta2", "finite"),
    (["eval", "--gray", "300"], "--gray", "[0, 255]"),
    (["eval", "--beta2", "0"], "--beta2", "(0, inf)"),
    (["eval", "--limit", "0"], "--limit", "[1, inf)"),
    (["eval", "--examples", "-1"], "--examples", "[0, inf)"),
    (["eval", "--batch-size", "0"], "--batch-size", "[1, inf)"),
    (["eval", "--tau", "nan"], "--tau", "finite"),
    (["predict", "--tau", "inf"], "--tau", "finite"),
    (["predict", "--sheet-rows", "-1"], "--sheet-rows", "[0, inf)"),
    (["predict", "--intrinsics", "0,0,0,0"], "--intrinsics", "fx, fy >= 1"),
    (["normals", "--median", "-1"], "--median", "[0, inf)"),
    (["normals", "--max-jump", "nan"], "--max-jump", "finite"),
    (["normals", "--intrinsics", "1e-300,1e-300,0,0"], "--intrinsics", "fx, fy >= 1"),
    (["normals-audit", "--seed", "-1"], "--seed", "[0, inf)"),
    (["report", "--max-examples", "0"], "--max-examples", "must be >= 1"),
])
def test_a_bad_number_for_any_other_command_is_one_line_naming_the_flag(
        runs, scenes, segment, tmp_path, argv, flag, expected):
    out = tmp_path / "out"
    command, rest = argv[0], argv[1:]
    given = {"run": ["--data", str(scenes), "--out", str(out), *RUN],
             "eval": ["--checkpoint", str(runs["finished"]), "--data", str(scenes), "--out",
                      str(out)],
             "predict": [str(next(scenes.rglob("*_rgb.jpg"))), "--checkpoint",
                         str(runs["finished"]), "--out", str(out)],
             "normals": [str(next(scenes.rglob("*_depth.png"))), "--out", str(out)],
             "normals-audit": ["--data", str(scenes), "--out", str(out / "audit.json")],
             "report": ["--run", f"a={out}", "--out", str(out)]}[command]
    code, _, err = segment([command, *given, *rest])
    assert code == 2 and err.count("\n") == 1 and flag in err and expected in err, err
    assert not out.exists()
