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

from probing.config import ExtractConfig
from probing.extract import extract_store
from probing.extract.plan import PARTIAL_DIR

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow
CONDITIONS = ("full", "instruction_only", "image_only", "mismatched")
BATCH_SIZE = 2

SCRIPT = """
import json, sys
from prompts import load_instructions
from probing.config import ExtractConfig
from probing.extract import extract_store

args = json.loads(open(sys.argv[1]).read())
by_id = {i.id: i for i in load_instructions()}
config = ExtractConfig(
    model="tiny", out=args["out"], conditions=args["conditions"], batch_size=args["batch_size"]
)
extract_store(
    config,
    images=args["images"],
    instructions=[by_id[i] for i in args["instructions"]],
    progress=False,
)
"""


def extract(out, batch_size, instructions, images):
    config = ExtractConfig(model="tiny", out=str(out), conditions=CONDITIONS, batch_size=batch_size)
    return extract_store(config, images=images, instructions=instructions, progress=False)


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_cache, small_set):
    """The tiny model's cache, the small set, and the one-process reference store."""
    cache = tiny_cache
    instructions, images = small_set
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
        reference = extract(root / "reference", BATCH_SIZE, instructions, images)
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
    with pytest.raises(ValueError, match="partial run with other settings: batch_size: 2 there"):
        extract(out, 3, instructions, images)
    assert sorted(p.name for p in partial.glob("*.safetensors")) == chunks

    extract(out, BATCH_SIZE, instructions, images)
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
