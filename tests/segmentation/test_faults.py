"""Fault injection on `segment train`: a kill at every write boundary, full and read-only disks,
two processes on one run folder, a moved folder, corrupt inputs.

The run is the smallest that still has several epochs: the tiny backbone under a narrow decoder,
7 train / 3 val frames at 28 px, 2 epochs of 2 steps at a learning rate high enough that the
second epoch is worse than the first (so the best weights are carried over from an older epoch
folder). Every interrupted run is resumed and compared with the uninterrupted one:
weights bit-identical (CPU), the same metrics rows apart from the wall-clock ``seconds``, and no
temporary file or folder left. Runs go through the command line, in forked children where a
child must be killed.
"""

from __future__ import annotations

import csv
import hashlib
import json
import multiprocessing
import os
import shutil
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from affprobe import faults
from affprobe.device import torch_threads
from affprobe.runfolder import LOCK_FILE
from segmentation.cli import main
from segmentation.config import DataConfig
from segmentation.data import UMDSegmentationDataset
from segmentation.epochs import BEST, EPOCH_FILES, LAST, METRICS, POINTER, STATE, current, verify

pytestmark = pytest.mark.slow

SETTINGS = ["--backbone", "tiny", "--detail-channels", "4,4,4,4", "--proj-channels", "8",
            "--fusion-channels", "8", "--decoder-channels", "8,8,8,8", "--normal-hidden", "4",
            "--crop", "56", "--size", "28", "--epochs", "2", "--batch-size", "4", "--lr", "0.1",
            "--warmup-epochs", "1", "--num-workers", "0", "--normals-source", "file",
            "--normals-cache", "none", "--no-curves", "--device", "cpu", "--no-progress"]
#: A finished run folder without curves, and the write boundaries of its run, in order.
RUN_FILES = [LOCK_FILE, BEST, POINTER, "epochs", LAST, METRICS, "run.json"]
BOUNDARIES = [
    "run.json",
    "epochs/epoch-0001", POINTER, LAST, BEST, METRICS,
    "epochs/epoch-0002", POINTER, LAST, METRICS,  # not the best: best.safetensors stays
    "run.json",
]


def _argv(data: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--data", str(data), "--out", str(out), *SETTINGS, *extra]


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(fh)]


@dataclass
class Reference:
    """The uninterrupted run."""

    folder: Path
    boundaries: list[str]
    weights: dict[str, dict[str, torch.Tensor]]
    rows: list[dict[str, str]]


@pytest.fixture(scope="module")
def reference(scenes: Path, seg_cache: Path, tmp_path_factory) -> Reference:
    folder = tmp_path_factory.mktemp("reference") / "run"
    log = folder.parent / "boundaries.log"
    with pytest.MonkeyPatch.context() as mp, torch_threads(1):  # as every run below
        mp.setenv("AFFPROBE_CACHE", str(seg_cache))
        mp.setenv(faults.LOG_ENV, str(log))
        faults.reset()
        assert main(_argv(scenes, folder)) == 0
    faults.reset()
    paths = [Path(line.split(" ", 1)[1]) for line in log.read_text().splitlines()]
    # A first run also caches the split's pixel counts (outside the run folder); the runs
    # below find them cached, so only the run folder's boundaries are numbered.
    boundaries = [p.relative_to(folder).as_posix() for p in paths if p.is_relative_to(folder)]
    rows = _rows(folder / METRICS)
    assert json.loads((folder / "run.json").read_text())["best_epoch"] == 1
    assert float(rows[1]["val_loss"]) > float(rows[0]["val_loss"])
    weights = {name: load_file(folder / name) for name in (LAST, BEST)}
    assert not all(torch.equal(weights[LAST][k], weights[BEST][k]) for k in weights[LAST])
    return Reference(folder, boundaries, weights, rows)


def assert_same_run(folder: Path, reference: Reference) -> None:
    """``folder`` holds the reference run: same weights and rows, nothing else left over."""
    assert _listing(folder) == RUN_FILES
    committed = current(folder)
    assert committed.epoch == 2 and _listing(folder / "epochs") == ["epoch-0002"]
    assert _listing(committed.folder) == sorted(EPOCH_FILES)
    verify(folder, committed)
    for name in (LAST, BEST):
        got, expected = load_file(folder / name), reference.weights[name]
        assert got.keys() == expected.keys()
        assert all(torch.equal(got[k], expected[k]) for k in got), name
        assert (folder / name).read_bytes() == (committed.folder / name).read_bytes()
    assert _rows(folder / METRICS) == reference.rows == _rows(committed.folder / METRICS)
    assert json.loads((folder / "run.json").read_text())["best_epoch"] == 1


def test_a_kill_at_any_write_boundary_then_resume_gives_the_uninterrupted_run(
        reference, scenes, forked, tmp_path):
    assert reference.boundaries == BOUNDARIES
    for n, where in enumerate(reference.boundaries, start=1):
        out, log = tmp_path / f"kill-{n}", tmp_path / f"kill-{n}.log"
        env = {faults.ENV: f"kill@{n}", faults.LOG_ENV: str(log)}
        assert forked(main, _argv(scenes, out), env=env) == -signal.SIGKILL, n
        assert log.read_text().splitlines()[-1] == f"{n} {out / where}"
        assert forked(main, _argv(scenes, out, "--resume")) == 0, n
        assert_same_run(out, reference)


@pytest.mark.parametrize(("fault", "where", "held", "said"), [
    ("enospc", "epochs/epoch-0001", 0, "epoch 1 was not saved; {out} holds no finished epoch: "
                                       "free some space"),
    ("enospc", "epochs/epoch-0002", 1, "epoch 2 was not saved; {out} holds epoch 1: free some "
                                       "space"),
    ("eacces", POINTER, 1, "epoch 2 was not saved; {out} holds epoch 1: make the run folder "
                           "writable"),
    ("eacces", LAST, 2, "epoch 2 is saved: make the run folder writable"),
    ("enospc", "run.json", 2, "epoch 2 is saved: free some space"),
])
def test_a_failed_write_says_what_is_saved_and_the_run_resumes(
        reference, scenes, segment, tmp_path, monkeypatch, fault, where, held, said):
    """The failure hits the last epoch's boundary of ``where`` (after the epoch-2 folder, for
    the files of every epoch). A run that holds no finished epoch may also start again."""
    epoch2 = reference.boundaries.index("epochs/epoch-0002")
    hits = [i for i, b in enumerate(reference.boundaries, 1) if b == where]
    n = hits[-1] if where.startswith(("run.json", "epochs/")) else next(
        i for i in hits if i > epoch2)
    out = tmp_path / "run"
    monkeypatch.setenv(faults.ENV, f"{fault}@{n}")
    faults.reset()
    code, _, err = segment(_argv(scenes, out))
    monkeypatch.delenv(faults.ENV)
    assert code == 2 and err.count("\n") == 1, err
    assert f"{out / where}: " in err and said.format(out=out) in err, err
    assert f"continue with `segment train --resume --out {out}`" in err
    committed = current(out)
    assert (committed.epoch if committed else 0) == held
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert len(_listing(out / "epochs")) == min(held, 1)
    assert segment(_argv(scenes, out, *(("--resume",) if held else ())))[0] == 0
    assert_same_run(out, reference)


def test_a_real_full_disk_keeps_the_last_epoch_and_the_run_resumes(
        reference, scenes, segment, small_disk, fill):
    out = small_disk / "run"
    assert segment(_argv(scenes, out, "--stop-after", "1"))[0] == 0
    fill(small_disk, leave=16 * 1024)
    code, _, err = segment(_argv(scenes, out, "--resume"))
    assert code == 2 and err.count("\n") == 1, err
    assert "No space left on device" in err and "epoch 2 was not saved" in err
    assert str(out / "epochs" / "epoch-0002") in err  # names the epoch's file, not a temporary
    assert current(out).epoch == 1 and _listing(out / "epochs") == ["epoch-0001"]
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    (small_disk / ".filler").unlink()
    assert segment(_argv(scenes, out, "--resume"))[0] == 0
    assert_same_run(out, reference)


def test_a_read_only_output_folder_is_refused_before_the_model_loads(scenes, segment,
                                                                     read_only_dir):
    for out, said in ((read_only_dir / "run", "cannot create the output folder"),
                      (read_only_dir, "output folder is not writable")):
        code, _, err = segment(_argv(scenes, out))
        assert code == 2 and err.count("\n") == 1 and said in err and str(out) in err, err
    assert _listing(read_only_dir) == []


def _run_child(argv: list[str], env: dict[str, str]) -> None:
    os.environ.update(env)
    faults.reset()
    torch.set_num_threads(1)
    os._exit(main(argv))


def test_a_second_process_is_refused_by_name_and_pid_and_the_first_is_unaffected(
        reference, scenes, segment, tmp_path):
    out, log = tmp_path / "run", tmp_path / "log"
    first = multiprocessing.get_context("fork").Process(
        target=_run_child, args=(_argv(scenes, out), {faults.LOG_ENV: str(log)}))
    first.start()
    deadline = time.monotonic() + 120
    while not (log.is_file() and log.read_text()) and first.is_alive():
        assert time.monotonic() < deadline, "the first run never reached its first write"
        time.sleep(0.05)
    os.kill(first.pid, signal.SIGSTOP)  # hold it inside its run, folder locked
    try:
        for extra in ((), ("--resume",)):
            code, _, err = segment(_argv(scenes, out, *extra))
            assert code == 2 and err.count("\n") == 1, err
            assert f"output folder {out} is in use by another affprobe process (PID " \
                   f"{first.pid})" in err
    finally:
        os.kill(first.pid, signal.SIGCONT)
    first.join(300)
    assert first.exitcode == 0
    assert_same_run(out, reference)


def test_a_moved_or_copied_run_folder_resumes(reference, scenes, segment, tmp_path):
    started = tmp_path / "started"
    assert segment(_argv(scenes, started, "--stop-after", "1"))[0] == 0
    copied = tmp_path / "copied"
    shutil.copytree(started, copied)  # hard links become copies
    moved = tmp_path / "elsewhere" / "moved"
    moved.parent.mkdir()
    started.rename(moved)
    for folder in (moved, copied):  # the stored settings, with the folder's new place
        code, _, err = segment(["train", "--out", str(folder), "--resume", "--no-progress"])
        assert code == 0, err
        assert_same_run(folder, reference)
        assert json.loads((folder / "run.json").read_text())["config"]["out"] == str(folder)


@pytest.fixture
def one_epoch(scenes, segment, tmp_path) -> Path:
    """A run stopped after its first epoch."""
    out = tmp_path / "one-epoch"
    assert segment(_argv(scenes, out, "--stop-after", "1"))[0] == 0
    return out


class _Touch:
    """Unpickling this object would create a file."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def test_damaged_run_files_are_named_and_nothing_is_trained(one_epoch, scenes, segment,
                                                            tmp_path):
    resume = _argv(scenes, one_epoch, "--resume")
    epoch = one_epoch / "epochs" / "epoch-0001"
    pointer = json.loads((one_epoch / POINTER).read_text())

    def refused(*needles: str) -> None:
        before = (one_epoch / POINTER).read_bytes()
        code, _, err = segment(resume)
        assert code == 2 and err.count("\n") == 1, err
        assert all(needle in err for needle in needles), err
        assert (one_epoch / POINTER).read_bytes() == before
        assert _listing(one_epoch / "epochs") == ["epoch-0001"]

    good = (epoch / STATE).read_bytes()
    marker = tmp_path / "unpickled"
    torch.save({"optimizer": _Touch(marker), "epoch": 1}, epoch / STATE)
    digest = {**pointer["sha256"], STATE: hashlib.sha256((epoch / STATE).read_bytes()).hexdigest()}
    (one_epoch / POINTER).write_text(json.dumps({**pointer, "sha256": digest}))
    refused(f"{epoch / STATE}: refused to unpickle it", "Unsupported global")
    assert not marker.exists()
    (epoch / STATE).write_bytes(good)
    (one_epoch / POINTER).write_text(json.dumps(pointer))
    weights = bytearray((epoch / LAST).read_bytes())
    weights[-1] ^= 0xFF  # one flipped bit in a tensor: still a valid safetensors file
    (epoch / LAST).write_bytes(bytes(weights))
    refused(f"{epoch / LAST}: its bytes differ from the SHA-256 recorded in "
            f"{one_epoch / POINTER}")
    weights[-1] ^= 0xFF
    (epoch / LAST).write_bytes(bytes(weights))
    (one_epoch / POINTER).write_text('{"format": ')
    refused(f"{one_epoch / POINTER}: not valid JSON")
    (one_epoch / POINTER).write_text(json.dumps(pointer))
    info = (one_epoch / "run.json").read_text()
    (one_epoch / "run.json").write_text(info[:100])
    refused(f"{one_epoch / 'run.json'}: not valid JSON")
    (one_epoch / "run.json").write_text(info)
    assert segment(resume)[0] == 0  # undamaged again: it resumes


@pytest.mark.parametrize("workers", [0, 1])
def test_corrupt_data_files_are_named(scenes, segment, tmp_path, workers):
    data = tmp_path / "data"
    shutil.copytree(scenes, data)
    frame = UMDSegmentationDataset(data, "train", DataConfig(crop=56, size=28)).frames[0]
    argv = [*_argv(data, tmp_path / "run"), "--num-workers", str(workers)]
    cases = [(frame.rgb_path, f"corrupt image {frame.rgb_path}"),
             (frame.depth_path, f"corrupt image {frame.depth_path}"),
             (frame.label_path, f"corrupt label file {frame.label_path}")]
    for path, said in cases[: 3 if workers == 0 else 1]:
        good = path.read_bytes()
        path.write_bytes(good[:60])
        code, _, err = segment(argv)
        path.write_bytes(good)
        assert code == 2 and err.count("\n") == 1 and said in err, err
        shutil.rmtree(tmp_path / "run", ignore_errors=True)
