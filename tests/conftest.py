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


@pytest.fixture()
def photo_set(tmp_path):
    """The photos a new user has on disk, in one folder: ``(folder, upright, bad)``.

    ``upright`` maps each readable file's name to the 8-bit RGB pixels a model must see, computed
    here without the reader under test: 16-bit grey scaled by 65535 -> 255, transparent pixels
    on the stated gray (128), an EXIF Orientation=6 JPEG turned a quarter clockwise
    (``np.rot90(k=-1)`` of its stored pixels); a portrait (not 4:3), a tiny and a large 4:3
    photo as they are. ``bad`` maps each unreadable file (a truncated JPEG, a text file named
    .png) to a word its error must contain.
    """
    import numpy as np
    from PIL import Image

    folder = tmp_path / "photos"
    folder.mkdir()
    rng = np.random.default_rng(7)

    def scene(width: int, height: int) -> np.ndarray:
        y, x = np.mgrid[0:height, 0:width]
        rgb = np.stack([x * 255 // max(width - 1, 1), y * 255 // max(height - 1, 1),
                        (x + y) % 64 * 4], axis=-1).astype(np.uint8)
        rgb[height // 4: 3 * height // 4, width // 3: 2 * width // 3] = (200, 40, 40)
        return rgb

    upright: dict = {}
    grey = (np.linspace(0, 65535, 80 * 60).reshape(60, 80)).astype(np.uint16)
    Image.fromarray(grey).save(folder / "grey16.png")
    eight = np.floor(grey.astype(np.float64) * 255 / 65535 + 0.5).astype(np.uint8)
    upright["grey16.png"] = np.repeat(eight[..., None], 3, axis=-1)

    rgba = np.dstack([scene(80, 60), np.full((60, 80), 255, np.uint8)])
    rgba[:, :40, 3] = 0
    Image.fromarray(rgba, "RGBA").save(folder / "rgba.png")
    expected = scene(80, 60).copy()
    expected[:, :40] = 128
    upright["rgba.png"] = expected

    stored = scene(96, 72)
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(stored).save(folder / "exif_rotated.jpg", quality=95, exif=exif)
    as_stored = np.asarray(Image.open(folder / "exif_rotated.jpg").convert("RGB"))
    upright["exif_rotated.jpg"] = np.rot90(as_stored, k=-1)

    for name, (width, height) in {"portrait.png": (48, 96), "tiny.png": (8, 6),
                                  "large.png": (2400, 1800)}.items():
        pixels = scene(width, height)
        pixels[::7, ::5] = rng.integers(0, 255, pixels[::7, ::5].shape, dtype=np.uint8)
        Image.fromarray(pixels).save(folder / name)
        upright[name] = pixels

    Image.fromarray(scene(64, 48)).save(folder / "whole.jpg", quality=90)
    data = (folder / "whole.jpg").read_bytes()
    (folder / "truncated.jpg").write_bytes(data[: len(data) // 2])
    (folder / "whole.jpg").unlink()
    (folder / "not_an_image.png").write_text("these are notes, not pixels\n")
    bad = {"truncated.jpg": "corrupt", "not_an_image.png": "corrupt"}
    return folder, upright, bad
