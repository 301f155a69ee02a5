"""The shared reliability core: durable commits, the fault hook, folder ownership and locks,
one-line errors."""

from __future__ import annotations

import errno
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from affprobe import faults
from affprobe.cli_util import run_cli
from affprobe.errors import FolderInUseError, FolderOwnershipError, WrongPathError, one_line
from affprobe.io import is_temporary, make_temporary, write_text
from affprobe.kinds import PROBE_SWEEP, SEGMENT_EVAL
from affprobe.runfolder import (
    LOCK_FILE,
    check_writable,
    folder_kind,
    is_within,
    lock_folder,
    mark_folder,
    output_folder,
    remove_within,
)
from probing.cli import main as probe
from segmentation.cli import main as segment

WRITE_THREE = textwrap.dedent(
    """
    import sys
    from affprobe.io import write_text
    for name in ("a", "b", "c"):
        write_text(f"{sys.argv[1]}/{name}.txt", name)
    """
)


def _run(tmp_path, env):
    return subprocess.run([sys.executable, "-c", WRITE_THREE, str(tmp_path)],
                          env={**os.environ, **env}, capture_output=True, text=True)


def test_fault_hook_kills_or_fails_exactly_at_the_nth_boundary(tmp_path) -> None:
    log = tmp_path / "log"
    done = _run(tmp_path, {faults.LOG_ENV: str(log)})
    assert done.returncode == 0
    assert [line.split()[0] for line in log.read_text().splitlines()] == ["1", "2", "3"]
    assert log.read_text().splitlines()[1].endswith("b.txt")
    for path in tmp_path.glob("*.txt"):
        path.unlink()
    killed = _run(tmp_path, {faults.ENV: "kill@2"})
    assert killed.returncode == -signal.SIGKILL
    # Killed just before committing b.txt: a.txt is complete, b.txt absent (only its temp file).
    names = sorted(p.name for p in tmp_path.iterdir() if p.name != "log")
    assert names[1:] == ["a.txt"] and names[0].startswith(".b.txt.") and names[0].endswith(".tmp")
    full = _run(tmp_path, {faults.ENV: "enospc@1"})
    assert full.returncode == 1 and "No space left on device" in full.stderr
    assert "a.txt" in full.stderr.splitlines()[-1]
    with pytest.raises(ValueError, match="AFFPROBE_FAULT='oops@1'"):
        faults.parse_fault("oops@1")


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch) -> None:
    target = write_text(tmp_path / "x.json", "old")
    monkeypatch.setenv(faults.ENV, "enospc@1")
    faults.reset()
    with pytest.raises(OSError) as err:
        write_text(target, "new")
    faults.reset()
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(target)
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_a_real_full_disk_fails_cleanly(small_disk, fill) -> None:
    fill(small_disk, leave=4096)
    with pytest.raises(OSError) as err:
        write_text(small_disk / "big.txt", "x" * 200_000)
    assert err.value.errno == errno.ENOSPC
    assert not [p for p in small_disk.iterdir() if p.name not in (".filler",)]
    assert "free some space" in one_line(err.value)


def test_ownership_rules(tmp_path) -> None:
    with output_folder(tmp_path / "store", "probe extract") as out:
        mark_folder(out, "probe extract", {"model": "tiny"})
    assert folder_kind(tmp_path / "store") == "probe extract"
    with output_folder(tmp_path / "store", "probe extract"):  # the same command may resume
        pass
    with pytest.raises(FolderOwnershipError) as err, output_folder(tmp_path / "store",
                                                                   "probe sweep"):
        pass
    assert f"{tmp_path / 'store'} was made by `probe extract`" in str(err.value)
    assert "`probe sweep` writes only into" in str(err.value)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FolderOwnershipError, match="not made by affprobe"), output_folder(
            foreign, "probe sweep"):
        pass
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]  # nothing written
    with output_folder(tmp_path / "run", "probe report", accept=("probe run",)):
        pass
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "run.json").write_text("{half")
    with pytest.raises(ValueError, match=r"bad/run.json: not valid JSON"), output_folder(
            tmp_path / "bad", "probe sweep"):
        pass


def _hold(folder, ready, release) -> None:
    with lock_folder(folder):
        ready.set()
        release.wait(30)


def test_a_second_process_is_refused_by_name_and_pid_and_a_dead_holder_frees_it(tmp_path):
    context = multiprocessing.get_context("fork")
    ready, release = context.Event(), context.Event()
    holder = context.Process(target=_hold, args=(tmp_path, ready, release))
    holder.start()
    assert ready.wait(30)
    with pytest.raises(FolderInUseError) as err, lock_folder(tmp_path):
        pass
    assert f"{tmp_path} is in use by another affprobe process (PID {holder.pid})" in str(
        err.value)
    os.kill(holder.pid, signal.SIGKILL)  # the OS releases the lock of a killed holder
    holder.join(10)
    with lock_folder(tmp_path):
        assert (tmp_path / LOCK_FILE).read_text().strip() == str(os.getpid())
    with output_folder(tmp_path / "new", "probe sweep"):
        pass  # the lock file alone does not make a folder non-empty
    assert os.listdir(tmp_path / "new") == [LOCK_FILE]


def test_read_only_folder_is_named(read_only_dir) -> None:
    with pytest.raises(OSError) as err:
        check_writable(read_only_dir)
    message = one_line(err.value)
    assert str(read_only_dir) in message and "not writable" in message
    assert err.value.errno in (errno.EROFS, errno.EACCES)


def test_cli_errors_are_one_line_exit_2_and_debug_shows_the_traceback(tmp_path, capsys,
                                                                      monkeypatch) -> None:
    import argparse
    import types

    def register(sub: argparse._SubParsersAction) -> None:
        p = sub.add_parser("read")
        p.add_argument("path")
        p.set_defaults(func=lambda args: json.loads(open(args.path).read()))
        q = sub.add_parser("bug")
        q.set_defaults(func=lambda args: [][1])

    module = types.ModuleType("fake_cli")
    module.register = register
    monkeypatch.setitem(sys.modules, "fake_cli", module)
    missing = tmp_path / "absent.json"
    assert run_cli("x", "", ["fake_cli"], ["read", str(missing)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(missing) in err and err.startswith("x read: error:")
    with pytest.raises(IndexError):
        run_cli("x", "", ["fake_cli"], ["bug"])  # a bug keeps its traceback
    monkeypatch.setenv("AFFPROBE_DEBUG", "1")
    with pytest.raises(FileNotFoundError):
        run_cli("x", "", ["fake_cli"], ["read", str(missing)])


def test_kill_during_a_write_leaves_no_half_file(tmp_path) -> None:
    code = textwrap.dedent(
        f"""
        import os, signal
        from affprobe.io import atomic_path
        with atomic_path({str(tmp_path / 'big.bin')!r}) as tmp:
            with open(tmp, "wb") as fh:
                fh.write(b"x" * 1000)
                fh.flush()
                os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True)
    assert done.returncode == -signal.SIGKILL
    assert not (tmp_path / "big.bin").exists()


def _write_three(folder) -> int:
    for name in ("a", "b", "c"):
        write_text(folder / f"{name}.txt", name)
    return 0


def test_forked_children_count_their_own_boundaries(tmp_path, forked) -> None:
    assert forked(_write_three, tmp_path, env={faults.ENV: "kill@3"}) == -signal.SIGKILL
    assert sorted(p.name for p in tmp_path.glob("*.txt")) == ["a.txt", "b.txt"]
    assert forked(_write_three, tmp_path, env={faults.ENV: "enospc@1"}) == 1
    assert forked(_write_three, tmp_path) == 0
    assert sorted(p.name for p in tmp_path.glob("*.txt")) == ["a.txt", "b.txt", "c.txt"]


def _names(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_cleanup_removes_only_affprobes_temporaries_and_follows_no_link(tmp_path) -> None:
    out = tmp_path / "sweep"
    with output_folder(out, PROBE_SWEEP) as folder:
        mark_folder(folder, PROBE_SWEEP, {})
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("mine")
    make_temporary(out / "results.csv").write_text("half")  # a killed write's file
    (make_temporary(out / "epoch-0001", folder=True) / "w.bin").write_text("x")  # and folder
    (out / ".draft.tmp").write_text("a user's")
    (out / ".x.affprobe-1-abc.tmp").symlink_to(outside)  # a link named like ours: not ours
    (out / "linked").symlink_to(outside, target_is_directory=True)
    with output_folder(out, PROBE_SWEEP, overwrite=True):
        pass
    assert _names(out) == [".affprobe.lock", ".draft.tmp", ".x.affprobe-1-abc.tmp", "linked",
                           "run.json"]
    assert _names(outside) == ["keep.txt"]
    # Nothing below a symbolic link is inside the folder, nor is the link itself.
    assert is_within(out / "run.json", out) and not is_within(out / "linked" / "keep.txt", out)
    assert not remove_within(out / "linked" / "keep.txt", out)
    assert not remove_within(out / "linked", out) and not remove_within(tmp_path / "x", out)
    assert _names(outside) == ["keep.txt"] and (out / "linked").is_symlink()


def test_a_folder_holding_only_a_users_tmp_file_is_refused_untouched(tmp_path, capsys) -> None:
    drafts = tmp_path / "drafts"
    drafts.mkdir()
    (drafts / ".draft.tmp").write_text("mine")
    code = probe(["sweep", "--store", str(tmp_path / "store"), "--out", str(drafts)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "not made by affprobe" in err
    assert _names(drafts) == [".draft.tmp"] and (drafts / ".draft.tmp").read_text() == "mine"


def test_the_lock_file_is_never_opened_through_a_link(tmp_path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / LOCK_FILE).symlink_to(victim)
    with pytest.raises(WrongPathError, match=f"{folder / LOCK_FILE} is a symbolic link"), \
            lock_folder(folder):
        pass
    assert victim.read_text() == "precious"


def test_a_command_that_fails_before_writing_leaves_no_folder_it_made(tmp_path) -> None:
    with pytest.raises(RuntimeError), output_folder(tmp_path / "a" / "b" / "eval", SEGMENT_EVAL):
        raise RuntimeError("the model did not load")
    assert _names(tmp_path) == []  # the parents it made go too
    # Every kind: a run.json alone (a run marked, then failed) is nothing written either.
    with pytest.raises(RuntimeError), output_folder(tmp_path / "sweep", PROBE_SWEEP) as out:
        mark_folder(out, PROBE_SWEEP, {"seeds": [41]})
        raise RuntimeError("the store did not verify")
    assert _names(tmp_path) == []
    # A folder the call did not create is left, and so is one holding anything else.
    (tmp_path / "mine").mkdir()
    with pytest.raises(RuntimeError), output_folder(tmp_path / "mine", PROBE_SWEEP) as out:
        mark_folder(out, PROBE_SWEEP, {"seeds": [41]})
        raise RuntimeError("the store did not verify")
    assert _names(tmp_path / "mine") == [LOCK_FILE, "run.json"]
    with pytest.raises(RuntimeError), output_folder(tmp_path / "new", PROBE_SWEEP) as out:
        (out / "results.csv").write_text("layer\n")
        raise RuntimeError("a later step failed")
    assert _names(tmp_path / "new") == [LOCK_FILE, "results.csv"]


SYNTH = ["--instances-per-category", "1", "--frames-per-instance", "1", "--height", "24",
         "--width", "32", "--categories", "knife,mug", "--no-progress"]


def test_a_rerun_of_segment_synth_removes_what_killed_runs_left_and_nothing_else(tmp_path):
    out = tmp_path / "set"
    killed = subprocess.Popen([sys.executable, "-m", "segmentation.cli", "synth", "--out",
                               str(out), *SYNTH], env={**os.environ, faults.ENV: "kill@2"})
    assert killed.wait(120) == -signal.SIGKILL
    (leftover,) = [p for p in tmp_path.iterdir()]
    assert leftover.is_dir() and is_temporary(leftover, of="set")
    user = tmp_path / ".set.mine.tmp"  # a user's folder that looks like a temporary
    user.mkdir()
    running = make_temporary(out, folder=True)  # a run still going (this process)
    other = tmp_path / f".other.affprobe-{killed.pid}-k2j4.tmp"  # a dead run into another set
    other.mkdir()
    assert segment(["synth", "--out", str(out), *SYNTH]) == 0
    assert _names(tmp_path) == sorted([user.name, running.name, other.name, "set"])
    assert folder_kind(out) == "segment synth"
