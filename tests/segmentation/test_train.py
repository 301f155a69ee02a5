"""The trainer: it learns on synthetic scenes, resumes exactly, runs DDP, loads runs back."""

from __future__ import annotations

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from segmentation.checkpoint import load_run, save_weights
from segmentation.trainer import train

#: A finished run folder (see segmentation.epochs).
RUN_FILES = [".affprobe.lock", "best.safetensors", "current.json", "curves.png", "epochs",
             "last.safetensors", "metrics.csv", "run.json"]


def metrics(run: Path) -> list[dict[str, float]]:
    with open(run / "metrics.csv", newline="") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


@pytest.mark.slow
def test_segmentation_learns_on_synthetic_scenes(train_config, tmp_path):
    """Segmentation only, 8 epochs at 84 px: loss falls, val IoU rises."""
    run = train(train_config(tmp_path / "seg", epochs=8, no_normals=True), progress=False)
    rows = metrics(run)
    assert len(rows) == 8
    assert rows[-1]["train_loss"] < 0.8 * rows[0]["train_loss"]
    best_late = max(r["val_miou"] for r in rows[-3:])
    assert best_late > 0.08 and best_late > 2 * rows[0]["val_miou"]


@pytest.mark.slow
def test_multitask_run_layout_and_exact_resume(train_config, tmp_path):
    straight = train(train_config(tmp_path / "straight", epochs=3), progress=False)
    rows = metrics(straight)
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert rows[-1]["train_loss"] < 0.7 * rows[0]["train_loss"]
    assert rows[-1]["val_normal_deg"] < rows[0]["val_normal_deg"] - 8.0
    assert sorted(p.name for p in straight.iterdir()) == RUN_FILES
    assert [p.name for p in (straight / "epochs").iterdir()] == ["epoch-0003"]
    info = json.loads((straight / "run.json").read_text())
    assert info["kind"] == "segment train"
    best_epoch = min(rows, key=lambda r: r["val_loss"])["epoch"]
    assert info["best_epoch"] == best_epoch and info["config"]["lr"] == 5e-3
    assert info["trained_parameters"] == sum(
        v.numel()
        for k, v in load_file(straight / "last.safetensors").items()
        if "running" not in k and "num_batches" not in k
    )
    assert not any(k.startswith("backbone.") for k in load_file(straight / "best.safetensors"))
    state = torch.load(straight / "epochs" / "epoch-0003" / "state.pt", weights_only=True)
    assert state["epoch"] == 3 and state["best"]["epoch"] == best_epoch

    resumed_dir = tmp_path / "resumed"
    train(train_config(resumed_dir, epochs=3), progress=False, stop_after=1)
    assert len(metrics(resumed_dir)) == 1
    with pytest.raises(FileExistsError, match="--resume"):
        train(train_config(resumed_dir, epochs=3), progress=False)
    with pytest.raises(ValueError, match="lr 0.005 -> 0.001"):
        train(train_config(resumed_dir, epochs=3, lr=1e-3, resume=True), progress=False)
    train(train_config(resumed_dir, epochs=3, resume=True), progress=False)
    for name in ("last.safetensors", "best.safetensors"):  # bit-identical on CPU
        a, b = load_file(straight / name), load_file(resumed_dir / name)
        assert a.keys() == b.keys()
        assert all(torch.equal(a[key], b[key]) for key in a), name
    resumed_rows = metrics(resumed_dir)
    for row in (*rows, *resumed_rows):
        del row["seconds"]
    assert resumed_rows == rows

    model, loaded = load_run(straight)
    assert loaded == train_config(tmp_path / "straight", epochs=3)
    assert not model.training
    images = torch.rand(1, 3, 84, 84)
    out = model(images)
    assert out["logits"].shape == (1, 7, 84, 84) and out["normals"].shape == (1, 3, 84, 84)
    save_weights(model, straight / "best.safetensors", arch="deeplabv3")
    with pytest.raises(ValueError, match="holds a 'deeplabv3' model but a 'dinov2-decoder'"):
        load_run(straight)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_torchrun_ddp_two_cpu_processes(training_scenes, seg_cache, tmp_path):
    out = tmp_path / "ddp"
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes",
        "1",
        "--nproc_per_node",
        "2",
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(_free_port()),
        "-m",
        "segmentation.cli",
        "train",
        "--data",
        str(training_scenes),
        "--out",
        str(out),
        "--backbone",
        "tiny",
        "--crop",
        "56",
        "--size",
        "56",
        "--epochs",
        "2",
        "--batch-size",
        "4",
        "--max-frames",
        "8",
        "--num-workers",
        "0",
        "--no-progress",
    ]
    environment = {**os.environ, "AFFPROBE_CACHE": str(seg_cache), "OMP_NUM_THREADS": "1"}
    # Stopped after the first epoch, then resumed: every rank resumes from the committed epoch
    # (rank 0 alone locks the folder, or the second rank would be refused).
    for extra in (["--stop-after", "1"], ["--resume"]):
        command[command.index("--master_port") + 1] = str(_free_port())
        result = subprocess.run(command + extra, env=environment, capture_output=True,
                                text=True, timeout=240)
        assert result.returncode == 0, result.stderr[-3000:]
        assert result.stdout.count("trained parameters:") == 1  # only rank 0 reports, writes
        # one epoch per call, its line printed once (rank 0) although the bars are hidden
        assert sum(line.startswith("epoch ") for line in result.stdout.splitlines()) == 1
    info = json.loads((out / "run.json").read_text())
    assert info["world_size"] == 2
    assert info["max_param_divergence"] == 0.0  # DDP kept both replicas identical
    rows = metrics(out)
    assert [r["epoch"] for r in rows] == [1, 2]
    # both shards together saw every training frame once per epoch, and every val frame
    assert all(r["train_samples"] == 8 and r["val_samples"] == 8 for r in rows)
    assert sorted(p.name for p in out.iterdir()) == RUN_FILES
    assert [p.name for p in (out / "epochs").iterdir()] == ["epoch-0002"]


def test_no_progress_hides_the_bars_not_the_per_epoch_lines(scenes, narrow, segment,
                                                           tmp_path):
    argv = ["train", "--data", str(scenes), "--out", str(tmp_path / "run"), "--crop", "56",
            "--size", "28", "--epochs", "2", "--batch-size", "2", "--num-workers", "0",
            "--normals-source", "file", "--normals-cache", "none", "--no-curves", "--device",
            "cpu", "--no-progress"]
    for key, value in narrow.items():
        argv += [f"--{key.replace('_', '-')}",
                 ",".join(map(str, value)) if isinstance(value, tuple) else str(value)]
    code, stdout, err = segment(argv)
    assert code == 0, err
    lines = stdout.splitlines()
    assert [line.split(":")[0] for line in lines if line.startswith("epoch ")] == [
        "epoch 1", "epoch 2"]
    rows = metrics(tmp_path / "run")
    assert f"val {rows[1]['val_loss']:.4f}" in next(line for line in lines
                                                    if line.startswith("epoch 2:"))
    assert "epoch 1/2" not in err  # no bar
