"""Fault injection for ``probe causal``: a run on the tiny store (two layers, one seed, two
controls) killed at every write boundary, then resumed to the uninterrupted run's bytes; a
second process on the same folder; a full disk and a read-only folder; a folder of another
command.

Each property and the line that would break it:

- every file the run leaves is committed through a write boundary (``affprobe.io.commit``): a
  ``fig.savefig(path)`` or ``path.write_text`` in ``probing/causality`` would add a file the
  fault log does not list;
- a kill at any boundary resumes to the same ``causal.csv``, chunks, ``session.json``,
  ``causal.png``, ``REPORT.md`` (and erased stores), with no temporary left anywhere below the
  folder: ``_remove_leftovers`` in ``probing/causality/run.py`` removes a killed write's
  temporary in ``chunks/`` and ``states/<store>/`` (``output_folder`` clears the folder itself
  only); without it the resume leaves ``chunks/.probe.csv.affprobe-<pid>-<x>.tmp``;
- a second process is refused by ``lock_folder`` before it touches the first run's files;
- a failed write names its file (``affprobe.io.atomic_path``) and leaves no temporary;
- a read-only folder is refused by ``output_folder``'s ``check_writable`` before ``_load``;
- ``check_ownership`` refuses a store or a sweep folder as ``--out``.
"""

from __future__ import annotations

import errno
import functools
import json
import os
import shutil
import signal
import time
from pathlib import Path

import pytest

from affprobe import faults
from affprobe.errors import FolderInUseError, FolderOwnershipError, one_line
from affprobe.io import is_temporary
from affprobe.runfolder import LOCK_FILE, folder_kind
from probing.causality.config import CausalConfig
from probing.causality.run import causal
from probing.cli import main

#: The smallest run that still has chunks between its records: the store's probes, then leace
#: and patch at two layers (one seed, two random-subspace controls, no refit), one thread.
SETTINGS = dict(layers="1,3", seeds=(41,), controls=2, refit=False, device="cpu", threads=1)
#: ``run.json`` entries that differ between two runs of the same settings.
RUN_VARIES = ("created", "command")


def run_causal(store: Path, out: Path, **settings) -> int:
    """``probe causal`` (in process, or as a forked child): 0 when it finished."""
    causal(CausalConfig(store=str(store), **{**SETTINGS, **settings}), out, progress=False)
    return 0


def argv(store: Path, out: Path) -> list[str]:
    """The same run through the command line."""
    return ["causal", "--store", str(store), "--out", str(out), "--layers", SETTINGS["layers"],
            "--seeds", "41", "--controls", "2", "--no-refit", "--device", "cpu", "--threads",
            "1", "--no-progress"]


def outputs(out: Path) -> dict[str, bytes]:
    """What must be identical to the uninterrupted run: every file but the lock, ``run.json``
    but for its time and command line."""
    files = {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
             if p.is_file() and p.name not in (LOCK_FILE, "run.json")}
    record = json.loads((out / "run.json").read_text())
    for key in RUN_VARIES:
        record.pop(key)
    return {**files, "run.json": json.dumps(record, sort_keys=True).encode()}


def error_line(err: str) -> str:
    """The one line of an expected failure on stderr (beside the model loader's progress bar,
    which redraws with carriage returns)."""
    lines = [line for line in err.replace("\r", "\n").splitlines() if "error:" in line]
    assert len(lines) == 1 and err.endswith(lines[0] + "\n"), err
    return lines[0]


def temporaries(out: Path) -> list[Path]:
    return [p for p in out.rglob("*") if is_temporary(p)]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, tiny_store):
    """The uninterrupted run and its write boundaries (paths relative to the folder)."""
    root = tmp_path_factory.mktemp("causal-faults")
    log, out = root / "boundaries.log", root / "reference"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(faults.LOG_ENV, str(log))
        faults.reset()
        run_causal(tiny_store.path, out)
    faults.reset()
    boundaries = [Path(line.split(" ", 1)[1]).relative_to(out)
                  for line in log.read_text().splitlines()]
    return out, boundaries


def test_every_file_of_the_run_is_committed_at_a_write_boundary(reference):
    out, boundaries = reference
    chunks = [Path("chunks", f"{name}.csv") for name in (
        "probe", "leace-layer001-seed41", "patch-layer001-seed41", "leace-layer003-seed41",
        "patch-layer003-seed41")]
    assert boundaries == [Path("run.json"), chunks[0], Path("chunks", "session.json"),
                          *chunks[1:], Path("causal.csv"), Path("causal.png"),
                          Path("run.json"), Path("REPORT.md")]
    written = {p.relative_to(out) for p in out.rglob("*") if p.is_file()}
    assert written == set(boundaries) | {Path(LOCK_FILE)}


def test_a_kill_at_every_write_boundary_resumes_to_the_uninterrupted_run(
        reference, tiny_store, tmp_path, forked):
    ref, boundaries = reference
    expected = outputs(ref)
    for n in range(1, len(boundaries) + 1):
        out = tmp_path / f"kill-{n}"
        assert forked(run_causal, tiny_store.path, out, env={faults.ENV: f"kill@{n}"}) == -9, n
        # committed: the boundaries before n; the n-th is a temporary beside its target
        assert all((out / b).is_file() for b in boundaries[: n - 1]), n
        target = out / boundaries[n - 1]
        assert [p.parent for p in temporaries(out)] == [target.parent], n
        assert [is_temporary(p, of=target.name) for p in temporaries(out)] == [True], n
        if boundaries[n - 1] not in boundaries[: n - 1]:
            assert not target.exists(), n
        assert folder_kind(out) == ("probe causal" if n > 1 else None), n
        assert forked(run_causal, tiny_store.path, out) == 0, n
        assert not temporaries(out), n
        assert outputs(out) == expected, n


def test_a_kill_while_an_erased_store_is_written_resumes_to_the_same_store(
        tiny_store, tmp_path, forked, monkeypatch):
    """With ``save_states``: the boundaries inside ``states/leace-layer1-seed41/`` too."""
    settings = dict(layers="1", methods=("leace",), save_states=True)
    ref, log = tmp_path / "reference", tmp_path / "boundaries.log"
    monkeypatch.setenv(faults.LOG_ENV, str(log))
    faults.reset()
    run_causal(tiny_store.path, ref, **settings)
    monkeypatch.delenv(faults.LOG_ENV)
    faults.reset()
    boundaries = [Path(line.split(" ", 1)[1]).relative_to(ref)
                  for line in log.read_text().splitlines()]
    inside = [n for n, b in enumerate(boundaries, 1) if b.parts[0] == "states"]
    assert [boundaries[n - 1].name for n in inside] == [
        "full.safetensors", "index.csv", "manifest.json"]
    expected = outputs(ref)
    run = functools.partial(run_causal, **settings)  # forked passes positional arguments
    for n in (*inside, inside[-1] + 1):  # and the leace chunk after its store
        out = tmp_path / f"kill-{n}"
        env = {faults.ENV: f"kill@{n}"}
        assert forked(run, tiny_store.path, out, env=env) == -9, n
        assert len(temporaries(out)) == 1, n
        assert forked(run, tiny_store.path, out) == 0, n
        assert not temporaries(out), n
        assert outputs(out) == expected, n


def run_holding_the_folder(store: Path, out: Path, fifo: Path) -> None:
    """A forked child: ``probe causal`` whose fault log is ``fifo``, so that it blocks at its
    first write boundary (its ``run.json``) until the test reads the FIFO."""
    os.environ[faults.LOG_ENV] = str(fifo)
    faults.reset()
    import torch

    torch.set_num_threads(1)
    os._exit(run_causal(store, out))


def test_a_second_process_on_the_folder_is_refused_and_the_first_is_unaffected(
        reference, tiny_store, tmp_path, capsys, release_holder):
    """The first run holds the lock with its ``run.json`` half committed; this process (through
    the command line) is refused in one line naming the holder's PID, leaves the first run's
    temporary alone, and the first then finishes into the uninterrupted run's bytes."""
    import multiprocessing

    out, fifo = tmp_path / "causal", tmp_path / "log.fifo"
    os.mkfifo(fifo)
    holder = multiprocessing.get_context("fork").Process(
        target=run_holding_the_folder, args=(tiny_store.path, out, fifo))
    holder.start()
    try:
        deadline = time.monotonic() + 60
        while not ((out / LOCK_FILE).exists() and (out / LOCK_FILE).read_text().strip()
                   and temporaries(out)):
            assert time.monotonic() < deadline and holder.is_alive()
            time.sleep(0.01)
        pending = temporaries(out)
        capsys.readouterr()
        assert main(argv(tiny_store.path, out)) == 2
        assert error_line(capsys.readouterr().err) == (
            f"probe causal: error: output folder {out} is in use by another affprobe process "
            f"(PID {holder.pid}); wait for it to finish, or choose another output folder")
        with pytest.raises(FolderInUseError):
            run_causal(tiny_store.path, out, controls=3)  # other settings: refused the same way
        assert temporaries(out) == pending and not (out / "run.json").exists()
        release_holder(holder, fifo)
    finally:
        if holder.is_alive():
            os.kill(holder.pid, signal.SIGKILL)
    assert not temporaries(out)
    assert outputs(out) == outputs(reference[0])


def test_a_failed_write_at_every_boundary_is_one_line_naming_the_file_and_the_rerun_completes(
        reference, tiny_store, tmp_path, monkeypatch, capsys):
    ref, boundaries = reference
    expected = outputs(ref)
    for n in range(1, len(boundaries) + 1):
        out = tmp_path / f"enospc-{n}"
        monkeypatch.setenv(faults.ENV, f"enospc@{n}")
        faults.reset()
        capsys.readouterr()
        assert main(argv(tiny_store.path, out)) == 2, n
        monkeypatch.delenv(faults.ENV)
        faults.reset()
        assert error_line(capsys.readouterr().err) == (
            f"probe causal: error: {out / boundaries[n - 1]}: No space left on device; free "
            "some space and run the same command again (finished work is kept)"), n
        assert not (out.exists() and temporaries(out)), n
        assert main(argv(tiny_store.path, out)) == 0, n
        assert outputs(out) == expected, n


def test_a_real_full_disk_fails_in_one_line_and_the_rerun_with_space_completes(
        reference, tiny_store, small_disk, fill):
    out = small_disk / "causal"
    fill(small_disk, leave=48 * 1024)  # the records and the chunks fit, the figure does not
    with pytest.raises(OSError) as err:
        run_causal(tiny_store.path, out)
    assert err.value.errno == errno.ENOSPC
    line = one_line(err.value)
    assert "\n" not in line and line.startswith(f"{out}/") and "free some space" in line, line
    assert (out / "chunks" / "probe.csv").is_file(), "the disk filled before the first chunk"
    assert not temporaries(out)
    (small_disk / ".filler").unlink()
    run_causal(tiny_store.path, out)
    assert outputs(out) == outputs(reference[0])


def test_a_read_only_output_folder_is_refused_before_the_model_loads(
        tiny_store, tiny_model_dir, tmp_path, read_only_dir):
    """``--model`` names a copy of the tiny model with a broken ``config.json``: loading it
    fails, so a folder error proves the folder was checked first."""
    from affprobe.errors import CorruptFileError

    model = tmp_path / "broken-model"
    shutil.copytree(tiny_model_dir, model)
    (model / "config.json").write_text('{"model_type": ')
    with pytest.raises(CorruptFileError, match="config.json"):
        run_causal(tiny_store.path, tmp_path / "writable", model=str(model))
    for out in (read_only_dir, read_only_dir / "causal"):
        with pytest.raises(OSError) as err:
            run_causal(tiny_store.path, out, model=str(model))
        assert err.value.errno in (errno.EROFS, errno.EACCES)
        line = one_line(err.value)
        assert line is not None and "\n" not in line and str(out) in line, line
    assert not list(read_only_dir.iterdir())


def test_probe_causal_into_another_commands_folder_is_refused_untouched(
        tiny_store, tmp_path, capsys):
    from probing.config import SweepConfig
    from probing.layer_sweep import sweep

    store = tmp_path / "store"
    shutil.copytree(tiny_store.path, store)
    swept = tmp_path / "sweep"
    sweep([tiny_store], swept, SweepConfig(seeds=(41,), layers="1", bootstrap=0,
                                           permutations=0), progress=False)
    for folder, owner in ((store, "probe extract"), (swept, "probe sweep")):
        before = {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}
        capsys.readouterr()
        assert main(argv(tiny_store.path, folder)) == 2
        assert error_line(capsys.readouterr().err) == (
            f"probe causal: error: output folder {folder} was made by `{owner}`; `probe causal` "
            "writes only into a new or empty folder, or one made by `probe causal`: choose "
            "another output folder")
        assert {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()} == before
        with pytest.raises(FolderOwnershipError):
            run_causal(tiny_store.path, folder)
