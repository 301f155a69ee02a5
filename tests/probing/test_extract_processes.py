"""Extraction across processes: a killed run resumes to the uninterrupted result, and a
2-process ``torchrun`` (gloo on CPU) writes the same store as one process, bit for bit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_extract_helpers import small_image_set, tiny_cache_dir

from probing.extract import PARTIAL_DIR, extract_store

REPO = Path(__file__).resolve().parents[1]
CONDITIONS = ("full", "instruction_only", "image_only", "mismatched")
BATCH_SIZE = 2

SCRIPT = """
import json, sys
from prompts import load_instructions
from probing.extract import extract_store

args = json.loads(open(sys.argv[1]).read())
by_id = {i.id: i for i in load_instructions()}
extract_store(
    "tiny",
    args["out"],
    conditions=args["conditions"],
    images=args["images"],
    instructions=[by_id[i] for i in args["instructions"]],
    batch_size=args["batch_size"],
    progress=False,
)
"""


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """The tiny model's cache, the small set, and the one-process reference store."""
    cache = tiny_cache_dir(tmp_path_factory)
    instructions, images = small_image_set(tmp_path_factory)
    root = tmp_path_factory.mktemp("processes")
    args = {
        "conditions": list(CONDITIONS),
        "images": {c: [str(p) for p in paths] for c, paths in images.items()},
        "instructions": [i.id for i in instructions],
        "batch_size": BATCH_SIZE,
    }
    (root / "script.py").write_text(SCRIPT)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("AFFPROBE_CACHE", str(cache))
        reference = extract_store(
            "tiny",
            root / "reference",
            conditions=CONDITIONS,
            images=images,
            instructions=instructions,
            batch_size=BATCH_SIZE,
            progress=False,
        )
    env = {**os.environ, "AFFPROBE_CACHE": str(cache), "HF_HUB_OFFLINE": "1"}
    return {"root": root, "args": args, "env": env, "reference": reference.path, "set": (
        instructions, images)}  # fmt: skip


def store_bytes(path: Path) -> dict[str, bytes]:
    names = ["index.csv", *(f"{c}.safetensors" for c in CONDITIONS)]
    return {name: (path / name).read_bytes() for name in names}


def write_args(setup, name: str) -> tuple[Path, Path]:
    out = setup["root"] / name
    args_file = setup["root"] / f"{name}.json"
    args_file.write_text(json.dumps({**setup["args"], "out": str(out)}))
    return out, args_file


def test_a_killed_run_resumes_to_the_uninterrupted_store(setup, monkeypatch):
    out, args_file = write_args(setup, "killed")
    process = subprocess.Popen(
        [sys.executable, str(setup["root"] / "script.py"), str(args_file)],
        cwd=REPO,
        env=setup["env"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    partial = out / PARTIAL_DIR
    deadline = time.monotonic() + 240
    try:
        while len(list(partial.glob("*.safetensors"))) < 3:
            assert process.poll() is None, process.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "the run never wrote a chunk"
            time.sleep(0.01)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
        process.stderr.close()
    assert not (out / "manifest.json").exists(), "the run finished before it was killed"
    chunks = sorted(p.name for p in partial.glob("*.safetensors"))

    monkeypatch.setenv("AFFPROBE_CACHE", setup["env"]["AFFPROBE_CACHE"])
    instructions, images = setup["set"]
    kwargs = dict(images=images, instructions=instructions, progress=False)
    with pytest.raises(ValueError, match="partial run with other settings: batch_size: 2 there"):
        extract_store("tiny", out, conditions=CONDITIONS, batch_size=3, **kwargs)
    assert sorted(p.name for p in partial.glob("*.safetensors")) == chunks

    extract_store("tiny", out, conditions=CONDITIONS, batch_size=BATCH_SIZE, **kwargs)
    assert store_bytes(out) == store_bytes(setup["reference"])
    assert not partial.exists()


def test_two_torchrun_processes_write_the_one_process_store(setup):
    out, args_file = write_args(setup, "torchrun")
    env = {**setup["env"], "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    command += ["--nproc_per_node", "2", str(setup["root"] / "script.py"), str(args_file)]
    result = subprocess.run(command, cwd=REPO, env=env, capture_output=True, timeout=300)
    assert result.returncode == 0, result.stderr.decode()[-3000:]
    assert store_bytes(out) == store_bytes(setup["reference"])
    run = json.loads((out / "run.json").read_text())
    assert run["world_size"] == 2
