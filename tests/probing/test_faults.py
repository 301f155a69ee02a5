"""Fault injection for the probing half: a small extraction killed, or failed with a full disk or
a read-only folder, at every write boundary, then resumed to the uninterrupted store; a real full
disk; a read-only output folder; two processes on one folder; every corrupt input refused in one
line naming the file."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from affprobe import faults
from affprobe.errors import CorruptFileError, FolderInUseError, FolderOwnershipError, one_line
from affprobe.runfolder import LOCK_FILE, folder_kind
from probing.cli import main
from probing.config import ExtractConfig, ReportConfig, SweepConfig
from probing.extract import extract_store
from probing.extract.plan import PARTIAL_DIR, PLAN_FILE
from probing.layer_sweep import sweep
from probing.reports import report
from probing.store import open_store, save_store

pytestmark = pytest.mark.slow
CONDITIONS = ("full", "instruction_only", "image_only")
DATA_FILES = ("index.csv", *(f"{c}.safetensors" for c in CONDITIONS))
#: With one image and one instruction per category: 3 image and 2 text chunks.
EXTRACT = dict(batch_size=2)


def extract(out, instructions, images, conditions=CONDITIONS, **settings):
    config = ExtractConfig(model="tiny", out=str(out), conditions=conditions,
                           **{**EXTRACT, **settings})
    return extract_store(config, instructions=instructions, images=images, progress=False)


def extract_exit(out, instructions, images) -> int:
    """``extract`` for a forked child: exit code 0 when the store is complete."""
    extract(out, instructions, images)
    return 0


def extract_reporting(out, instructions, images, report_file) -> int:
    """``extract`` for a forked child that writes the one line of an expected failure."""
    try:
        extract(out, instructions, images)
    except Exception as err:
        Path(report_file).write_text(str(one_line(err)))
        return 2
    return 0


@pytest.fixture(scope="module")
def fault_set(small_set):
    """Three instructions and three images of the small set, one of each category."""
    instructions, images = small_set
    chosen = [next(i for i in instructions if i.object == c) for c in images]
    return chosen, {c: paths[:1] for c, paths in images.items()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory, tiny_cache, fault_set):
    """The uninterrupted store and the write boundaries of its run (the fault log)."""
    root = tmp_path_factory.mktemp("faults")
    log = root / "boundaries.log"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("AFFPROBE_CACHE", str(tiny_cache))
        mp.setenv(faults.LOG_ENV, str(log))
        faults.reset()
        extract(root / "reference", *fault_set)
    faults.reset()
    out = root / "reference"
    boundaries = [Path(line.split(" ", 1)[1]).relative_to(out)
                  for line in log.read_text().splitlines()]
    return out, boundaries


def store_bytes(out: Path) -> dict[str, bytes]:
    """What must be identical to the uninterrupted run: the data files, and the manifest but
    for the time it was completed."""
    files = {name: (out / name).read_bytes() for name in DATA_FILES}
    manifest = json.loads((out / "manifest.json").read_text())
    manifest.pop("created")
    return {**files, "manifest": json.dumps(manifest, sort_keys=True).encode()}


def assert_clean_and_identical(out: Path, reference: Path) -> None:
    names = {p.name for p in out.iterdir()}
    assert names == {*DATA_FILES, "manifest.json", "run.json", LOCK_FILE}, names
    assert store_bytes(out) == store_bytes(reference)
    assert folder_kind(out) == "probe extract"


def test_the_extraction_has_several_chunks_between_its_records(reference):
    _, boundaries = reference
    chunks = [b for b in boundaries if b.parent.name == PARTIAL_DIR and b.name != PLAN_FILE]
    assert len(chunks) == 5  # 3 images (full and image_only suffixes) + 2 text batches
    # The ownership record comes first, the manifest (the store is complete) last.
    assert boundaries[:2] == [Path("run.json"), Path(PARTIAL_DIR, PLAN_FILE)]
    assert boundaries[-1] == Path("manifest.json")
    assert {b.name for b in boundaries} >= set(DATA_FILES)


def test_a_kill_at_every_write_boundary_resumes_to_the_uninterrupted_store(
    reference, fault_set, tiny_env, tmp_path, forked
):
    ref, boundaries = reference
    for n in range(1, len(boundaries) + 1):
        out = tmp_path / f"kill-{n}"
        assert forked(extract_exit, out, *fault_set, env={faults.ENV: f"kill@{n}"}) == -9, n
        assert not (out / "manifest.json").exists()
        if n > 1:  # recognisable as a store from its first write on
            assert folder_kind(out) == "probe extract"
        if n == len(boundaries) // 2:  # a moved partial store resumes as well
            moved = tmp_path / "moved" / out.name
            shutil.copytree(out, moved)
            shutil.rmtree(out)
            out = moved
        assert forked(extract_exit, out, *fault_set) == 0, n
        assert_clean_and_identical(out, ref)


@pytest.mark.parametrize("kind", ["enospc", "eacces"])
def test_a_failed_write_is_one_line_naming_the_file_and_the_run_resumes(
    reference, fault_set, tiny_env, tmp_path, monkeypatch, kind
):
    ref, boundaries = reference
    picks = [1, 3, boundaries.index(Path("full.safetensors")) + 1, len(boundaries)]
    for n in picks:
        out = tmp_path / f"{kind}-{n}"
        monkeypatch.setenv(faults.ENV, f"{kind}@{n}")
        faults.reset()
        with pytest.raises(OSError) as err:
            extract(out, *fault_set)
        monkeypatch.delenv(faults.ENV)
        faults.reset()
        line = one_line(err.value)
        assert err.value.errno == {"enospc": errno.ENOSPC, "eacces": errno.EACCES}[kind]
        assert "\n" not in line and line.startswith(f"{out / boundaries[n - 1]}: ")
        assert ("free some space" if kind == "enospc" else "make it writable") in line
        assert not [p for p in out.rglob("*.tmp")], "a temporary file was left"
        extract(out, *fault_set)
        assert_clean_and_identical(out, ref)


def test_a_full_disk_fails_in_one_line_and_the_run_resumes_once_space_is_freed(
    reference, fault_set, tiny_env, small_disk, fill
):
    ref, _ = reference
    out = small_disk / "store"
    fill(small_disk, leave=6 * 4096)  # a few pages: the records and the first chunks fit
    with pytest.raises(OSError) as err:
        extract(out, *fault_set)
    assert err.value.errno == errno.ENOSPC
    line = one_line(err.value)
    assert line.startswith(str(out)) and "free some space" in line
    assert list((out / PARTIAL_DIR).glob("*.safetensors")), "no chunk was written first"
    assert not [p for p in out.rglob("*.tmp")]
    (small_disk / ".filler").unlink()
    extract(out, *fault_set)
    assert_clean_and_identical(out, ref)


def damaged_checkpoint(tiny_env, where: Path) -> Path:
    """A copy of the tiny model whose weights are a truncated pickle: it passes the cheap
    checkpoint checks (with ``allow_pickle``) and fails only when the weights load."""
    import torch
    from safetensors.torch import load_file

    model = where / "damaged"
    shutil.copytree(tiny_env, model)
    weights = load_file(model / "model.safetensors")
    (model / "model.safetensors").unlink()
    torch.save(weights, model / "pytorch_model.bin")
    with open(model / "pytorch_model.bin", "r+b") as fh:
        fh.truncate(50_000)
    return model


def test_a_read_only_output_folder_fails_in_one_line_before_the_model_loads(
    fault_set, tiny_env, tmp_path, read_only_dir, planted
):
    model = damaged_checkpoint(tiny_env, tmp_path)
    instructions, images = fault_set

    def run(out):
        config = ExtractConfig(model=str(model), out=str(out), allow_pickle=True, **EXTRACT)
        return extract_store(config, instructions=instructions, images=images, progress=False)

    with pytest.raises(CorruptFileError, match="damaged: cannot read the weights"):
        run(tmp_path / "writable")  # what loading this model gives
    for out in (read_only_dir, read_only_dir / "store"):
        with pytest.raises(OSError) as err:
            run(out)
        assert str(out) in one_line(err.value) and "\n" not in one_line(err.value)
        assert err.value.errno in (errno.EROFS, errno.EACCES)
    # The sweep checks its folder before it fits a probe (this store's NaN would stop the fit),
    # the report before it draws.
    index = planted.index()
    bad = planted.states(index, {}, 0)
    bad[7, 2, 3] = np.nan
    info = dict(model="nan", prompt_set_hash="p1", image_set_hash="i1")
    store = save_store(tmp_path / "nan", info, index, {"full": bad})
    with pytest.raises(ValueError, match="NaN or infinite"):
        sweep([store.path], tmp_path / "sweep", SweepConfig(seeds=(41,)), progress=False)
    with pytest.raises(OSError, match="not writable") as err:
        sweep([store.path], read_only_dir, SweepConfig(seeds=(41,)), progress=False)
    assert str(read_only_dir) in one_line(err.value)
    good = sweep([planted.store(tmp_path / "good")], tmp_path / "good-sweep",
                 SweepConfig(seeds=(41,), layers="1", bootstrap=0, permutations=0),
                 progress=False)
    with pytest.raises(OSError, match="not writable"):
        report(good, read_only_dir)


def test_a_second_process_on_the_folder_is_refused_and_the_first_is_unaffected(
    reference, fault_set, tiny_env, tmp_path, forked, release_holder
):
    """The first run blocks at its first write boundary (its fault log is a FIFO nobody reads
    yet), holding the folder's lock; a second run is refused by folder and PID; then the first
    finishes into the uninterrupted store."""
    import multiprocessing

    ref, _ = reference
    out, fifo, line = tmp_path / "store", tmp_path / "log.fifo", tmp_path / "line.txt"
    os.mkfifo(fifo)

    def first() -> None:
        os.environ[faults.LOG_ENV] = str(fifo)
        faults.reset()
        import torch

        torch.set_num_threads(1)
        os._exit(extract_exit(out, *fault_set))

    holder = multiprocessing.get_context("fork").Process(target=first)
    holder.start()
    try:
        deadline = time.monotonic() + 60
        while not ((out / LOCK_FILE).exists() and (out / LOCK_FILE).read_text().strip()):
            assert time.monotonic() < deadline and holder.is_alive()
            time.sleep(0.01)
        assert forked(extract_reporting, out, *fault_set, line) == 2
        assert line.read_text() == (
            f"output folder {out} is in use by another affprobe process (PID {holder.pid}); "
            "wait for it to finish, or choose another output folder"
        )
        with pytest.raises(FolderInUseError):  # this process too
            extract(out, *fault_set)
        release_holder(holder, fifo)
    finally:
        if holder.is_alive():
            os.kill(holder.pid, signal.SIGKILL)
    assert_clean_and_identical(out, ref)


def test_a_complete_store_removes_its_leftovers_and_adds_only_the_new_condition(
    reference, fault_set, tiny_env, tmp_path, monkeypatch, forked
):
    ref, boundaries = reference
    # A run killed while it removed its .partial: the store is complete, half the chunks and
    # the plan remain (a kill just before the manifest leaves the same .partial).
    killed = tmp_path / "killed"
    assert forked(extract_exit, killed, *fault_set,
                  env={faults.ENV: f"kill@{len(boundaries)}"}) == -9
    out = tmp_path / "store"
    shutil.copytree(ref, out)
    shutil.copytree(killed / PARTIAL_DIR, out / PARTIAL_DIR)
    for chunk in sorted((out / PARTIAL_DIR).glob("*.safetensors"))[::2]:
        chunk.unlink()
    (out / ".index.csv.affprobe-4242-abc123.tmp").write_text("a killed write")
    before = {name: (out / name).stat().st_mtime_ns for name in DATA_FILES}
    extract(out, *fault_set)
    assert_clean_and_identical(out, ref)
    assert {name: (out / name).stat().st_mtime_ns for name in DATA_FILES} == before

    shutil.copytree(killed / PARTIAL_DIR, out / PARTIAL_DIR)  # again, then add a condition
    log = tmp_path / "add.log"
    monkeypatch.setenv(faults.LOG_ENV, str(log))
    faults.reset()
    store = extract(out, *fault_set, conditions=(*CONDITIONS, "mismatched"))
    faults.reset()
    written = [Path(line.split(" ", 1)[1]) for line in log.read_text().splitlines()]
    chunks = [p.name for p in written if p.parent.name == PARTIAL_DIR and p.name != PLAN_FILE]
    shown = store.index["mismatched_image_path"].unique()
    assert len(chunks) == len(shown) and all(c.startswith("image-") for c in chunks)
    assert not any(p.name in DATA_FILES[1:] for p in written)
    assert {name: (out / name).read_bytes() for name in DATA_FILES} == {
        name: (ref / name).read_bytes() for name in DATA_FILES}
    assert store.conditions == [*CONDITIONS, "mismatched"] and not (out / PARTIAL_DIR).exists()
    store.verify()


# --- Corrupt inputs: one line naming the file, nothing written -----------------------------


def test_a_corrupt_checkpoint_is_named_before_anything_is_written(fault_set, tiny_env, tmp_path):
    bad_config = tmp_path / "config"
    shutil.copytree(tiny_env, bad_config)
    (bad_config / "config.json").write_text('{"model_type": "qwen3_vl", ')
    truncated = tmp_path / "truncated"
    shutil.copytree(tiny_env, truncated)
    with open(truncated / "model.safetensors", "r+b") as fh:
        fh.truncate(100_000)
    pickled = damaged_checkpoint(tiny_env, tmp_path)
    instructions, images = fault_set
    cases = [
        (bad_config, {}, rf"{bad_config}/config.json: not valid JSON .*restore the checkpoint"),
        (truncated, {}, rf"{truncated}/model.safetensors holds 100000 bytes, its header "
                        r"describes \d+: the file is truncated"),
        (pickled, {}, rf"{pickled} holds only pickled weights .*--allow-pickle"),
    ]
    for model, settings, message in cases:
        out = tmp_path / f"out-{model.name}"
        config = ExtractConfig(model=str(model), out=str(out), **EXTRACT, **settings)
        with pytest.raises((ValueError, OSError)) as err:
            extract_store(config, instructions=instructions, images=images, progress=False)
        line = one_line(err.value)
        assert line is not None and "\n" not in line
        assert re.match(message, line), line
        assert not out.exists()


@pytest.fixture()
def swept(tmp_path, planted):
    """A planted store and its (quick) sweep folder."""
    store = planted.store(tmp_path / "store")
    config = SweepConfig(seeds=(41, 42), layers="1:3", bootstrap=0, permutations=0)
    sweep([store], tmp_path / "sweep", config, progress=False)
    return store.path, tmp_path / "sweep"


def damage(path: Path, offset: int, data: bytes) -> None:
    with open(path, "r+b") as fh:
        fh.seek(offset)
        fh.write(data)


def test_a_damaged_store_is_refused_by_name_before_any_probe(swept, tmp_path):
    store, _ = swept
    states = store / "full.safetensors"
    assert states.stat().st_size > 200_000
    config = SweepConfig(seeds=(41,), layers="1", bootstrap=0, permutations=0)
    cases = {
        "zeroed": lambda p: damage(p / "full.safetensors", 8_000, bytes(200_000)),
        "altered": lambda p: damage(p / "image_only.safetensors", 5_000, b"\x01"),
        "index": lambda p: damage(p / "index.csv", 300, b"X"),
        "truncated": lambda p: os.truncate(p / "full.safetensors", 100_000),
    }
    for name, harm in cases.items():
        copy = tmp_path / name
        shutil.copytree(store, copy)
        harm(copy)
        with pytest.raises(CorruptFileError) as err:
            sweep([copy], tmp_path / f"sweep-{name}", config, progress=False)
        line = one_line(err.value)
        file = {"altered": "image_only.safetensors", "index": "index.csv"}.get(
            name, "full.safetensors")
        assert line.startswith(f"{copy / file}") and "\n" not in line
        assert ("truncated" if name == "truncated" else "SHA-256 differs") in line
        assert "probe extract" in line
        assert not (tmp_path / f"sweep-{name}").exists()  # the folder it created is removed
    # A store from another tool (no digests in its manifest: neither the files' nor its own)
    # still gets the structural check.
    foreign = tmp_path / "foreign"
    shutil.copytree(store, foreign)
    manifest = json.loads((foreign / "manifest.json").read_text())
    del manifest["files"], manifest["record_sha256"]
    (foreign / "manifest.json").write_text(json.dumps(manifest))
    os.truncate(foreign / "full.safetensors", 100_000)
    with pytest.raises(CorruptFileError, match=rf"{foreign}/full.safetensors holds 100000 bytes"):
        sweep([foreign], None, config, progress=False)
    (foreign / "manifest.json").write_text('{"model": ')
    with pytest.raises(CorruptFileError, match=rf"{foreign}/manifest.json: not valid JSON"):
        open_store(foreign)


def test_a_damaged_or_incomplete_sweep_is_refused_by_the_report(swept, tmp_path, capsys):
    """Through the command line: one line, exit 2, naming the file and the fix."""
    _, folder = swept

    def copy(name: str) -> Path:
        target = tmp_path / name
        shutil.copytree(folder, target)
        return target

    half = copy("half")
    data = (half / "summary.csv").read_bytes()
    (half / "summary.csv").write_bytes(data[: len(data) // 2])
    keyless = copy("keyless")
    run = json.loads((keyless / "run.json").read_text())
    del run["stores"][0]["model"]
    (keyless / "run.json").write_text(json.dumps(run))
    broken = copy("broken")
    (broken / "run.json").write_text('{"config": ')
    claims = copy("claims")  # a run record listing a layer the tables lack
    run = json.loads((claims / "run.json").read_text())
    run["swept"][0]["layers"].append(4)
    (claims / "run.json").write_text(json.dumps(run))
    unfinished = copy("unfinished")
    run = json.loads((unfinished / "run.json").read_text())
    del run["tables"]
    (unfinished / "run.json").write_text(json.dumps(run))
    cases = [
        (half, rf"{half}/summary.csv holds {len(data) // 2} bytes, {half}/run.json records "
               rf"{len(data)}: the file is truncated"),
        (keyless, rf"{keyless}/run.json: stores\[0\] lacks 'model'"),
        (broken, rf"{broken}/run.json: not valid JSON"),
        (claims, rf"{claims}/results.csv lacks 2 of the rows its sweep ran \(first: A, full, "
                 r"linear, 4, 41\)"),
        (unfinished, rf"{unfinished}/run.json records no finished tables"),
    ]
    for source, message in cases:
        out = tmp_path / f"report-{source.name}"
        assert main(["report", "--results", str(source), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("probe report: error: "), err
        assert re.search(message, err), err
        assert f"probe sweep` again with --out {source}" in err
        assert not out.exists()


def test_no_command_writes_into_another_commands_folder(reference, swept, tmp_path):
    store, folder = tmp_path / "extracted", swept[1]
    shutil.copytree(reference[0], store)
    made = {p: p.read_bytes() for p in (store / "run.json", folder / "run.json")}
    config = SweepConfig(seeds=(41,), layers="1", bootstrap=0, permutations=0)
    with pytest.raises(FolderOwnershipError, match=f"{store} was made by `probe extract`"):
        sweep([store], store, config, progress=False)
    with pytest.raises(FolderOwnershipError, match=f"{folder} was made by `probe sweep`"):
        report(folder, folder, ReportConfig())
    with pytest.raises(FolderOwnershipError, match=f"{store} was made by `probe extract`"):
        report(folder, store, ReportConfig())
    assert {p: p.read_bytes() for p in made} == made
