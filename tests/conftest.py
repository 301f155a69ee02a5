"""Test-wide settings (no network) and fixtures every tier may use.

Tiers: ``tests/core`` (the shared ``affprobe`` package), ``tests/probing`` and
``tests/segmentation``; ``pytest -m "not slow"`` is the fast tier. Fixtures shared by one tier
live in that tier's ``conftest.py``; no test module imports another.
"""

import contextlib
import os
import shutil
import subprocess

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def _mount_tmpfs(where, options: str) -> bool:
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
                          capture_output=True)
    return done.returncode == 0


@pytest.fixture()
def small_disk(tmp_path):
    """A real 2 MiB file system (tmpfs) to fill up; skipped where mounting is not allowed
    (the fault hook, ``AFFPROBE_FAULT=enospc@n``, covers a full disk everywhere)."""
    where = tmp_path / "disk"
    where.mkdir()
    if not _mount_tmpfs(where, "size=2m"):
        pytest.skip("mounting a small tmpfs needs root")
    yield where
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.fixture()
def fill():
    """``fill(where, leave)``: fill the file system holding ``where`` to about ``leave`` free
    bytes."""

    def fill_disk(where, leave: int) -> None:
        free = shutil.disk_usage(where).free
        with open(os.path.join(where, ".filler"), "wb") as fh, contextlib.suppress(OSError):
            fh.write(b"\0" * max(0, free - leave))

    return fill_disk


@pytest.fixture()
def read_only_dir(tmp_path):
    """An existing folder no process can write into: a read-only tmpfs (as root), or a folder
    without write permission (as another user)."""
    where = tmp_path / "read-only"
    where.mkdir()
    if os.geteuid() != 0:
        where.chmod(0o555)
        yield where
        where.chmod(0o755)
        return
    if not _mount_tmpfs(where, "ro,size=64k"):
        pytest.skip("cannot make a read-only folder for root here")
    yield where
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


def _child(target, args, env) -> None:
    from affprobe import faults

    os.environ.update(env)
    faults.reset()
    try:
        import torch

        torch.set_num_threads(1)  # a forked child must not enter the parent's OpenMP pool
    except ImportError:
        pass
    code = target(*args)
    os._exit(int(code or 0))


@pytest.fixture()
def forked():
    """``forked(target, *args, env={...}) -> exit code``: run ``target(*args)`` in a forked child
    (no new interpreter, no re-import) with extra environment, e.g. ``AFFPROBE_FAULT=kill@3``.
    A child killed by the fault hook returns ``-9``; an exception returns 1 with its traceback
    on stderr."""
    import multiprocessing
    import traceback

    def run(target, *args, env=None, timeout: float = 300):
        def guarded(*a):
            try:
                return target(*a)
            except BaseException:
                traceback.print_exc()
                return 1

        context = multiprocessing.get_context("fork")
        process = context.Process(target=_child, args=(guarded, args, dict(env or {})))
        process.start()
        process.join(timeout)
        if process.exitcode is None:
            process.kill()
            process.join()
            raise TimeoutError(f"forked {target!r} did not finish in {timeout} s")
        return process.exitcode

    return run
