"""The epoch commit of a training run: what an epoch writes becomes visible together or not at all.

Run folder layout::

    run.json              kind "segment train", the TrainConfig, versions, counts, best epoch
    current.json          the committed epoch: its number, its folder, the SHA-256 of its files
    epochs/epoch-0003/    everything epoch 3 wrote:
        last.safetensors      trained weights after the epoch
        best.safetensors      weights of the best validation loss so far (a hard link)
        state.pt              optimizer state, epochs done, best so far, torch RNG state
        metrics.csv           one row per epoch up to this one
    last.safetensors      the committed epoch's weights, hard-linked (or copied) into place
    best.safetensors      for ``load_run``, ``segment eval`` and ``segment predict``
    metrics.csv           a copy of the committed epoch's
    curves.png            Fig. 2, drawn from metrics.csv (unless ``--no-curves``)
    .affprobe.lock        the lock of the command using the folder

An epoch is committed in steps, each durable before the next:

1. its files are written into ``epochs/.epoch-0003.<random>.tmp/`` and flushed;
2. that folder is renamed to ``epochs/epoch-0003``;
3. ``current.json`` is replaced (atomically) by one naming it: **the commit point**;
4. the other epoch folders are removed;
5. the run folder's own files are refreshed from it (each renamed into place), and the curve
   is drawn.

A kill or a failed write before step 3 leaves the previous epoch current and whole; after it,
the new one. The next start removes whatever is not the committed epoch (:func:`tidy`) and
redoes steps 4-5 (:func:`publish`). Resuming reads exactly the folder ``current.json`` names,
after checking every file against its SHA-256. Paths in ``current.json`` are relative, so a
moved or copied run folder resumes.

Example:
    >>> committed = current(seg_run)
    >>> committed.epoch, committed.folder.relative_to(seg_run).as_posix()
    (1, 'epochs/epoch-0001')
    >>> sorted(committed.sha256) == sorted(EPOCH_FILES)
    True
    >>> os.path.samefile(seg_run / BEST, committed.folder / BEST)   # a hard link
    True
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from affprobe.errors import CorruptFileError
from affprobe.io import atomic_path, commit, fsync_tree, read_json, sha256_file, write_json
from segmentation.config import weights_file
from segmentation.plots import plot_curves

POINTER = "current.json"
EPOCHS = "epochs"
LAST = weights_file("last")
BEST = weights_file("best")
STATE = "state.pt"
METRICS = "metrics.csv"
CURVES = "curves.png"
#: The files of an epoch folder (each checked against its SHA-256 on resume).
EPOCH_FILES = (LAST, BEST, STATE, METRICS)
POINTER_FORMAT = "affprobe-segmentation-epoch-1"
#: Errors of ``os.link`` that mean "no hard links here": the file is copied instead.
_NO_LINKS = {errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP,
             errno.ENOSYS}


@dataclass(frozen=True)
class Committed:
    """The committed epoch of a run: its number, its folder and the SHA-256 of its files."""

    epoch: int
    folder: Path
    sha256: dict[str, str]


def epoch_folder(run_dir: str | os.PathLike[str], epoch: int) -> Path:
    """``<run>/epochs/epoch-0003`` for epoch 3."""
    return Path(run_dir) / EPOCHS / f"epoch-{epoch:04d}"


def _fix(run_dir: Path) -> str:
    return f"restore it, or delete {run_dir} to start the run over"


def current(run_dir: str | os.PathLike[str]) -> Committed | None:
    """The committed epoch named by ``current.json``, or None before the first commit."""
    run_dir = Path(run_dir)
    path = run_dir / POINTER
    if not path.exists():
        return None
    record = read_json(path, fix=_fix(run_dir))
    try:
        epoch = int(record["epoch"])
        folder = run_dir / record["folder"]
        sha256 = {name: str(record["sha256"][name]) for name in EPOCH_FILES}
        valid = record["format"] == POINTER_FORMAT and folder == epoch_folder(run_dir, epoch)
    except (KeyError, TypeError, ValueError):
        valid = False
    if not valid:
        raise CorruptFileError(f"{path}: not an epoch pointer of {POINTER_FORMAT!r}; "
                               f"{_fix(run_dir)}")
    return Committed(epoch, folder, sha256)


def verify(run_dir: str | os.PathLike[str], committed: Committed) -> None:
    """Check every file of the committed epoch against the SHA-256 in ``current.json``."""
    run_dir = Path(run_dir)
    for name, digest in committed.sha256.items():
        path = committed.folder / name
        if not path.is_file():
            raise CorruptFileError(f"{path} is missing, though {run_dir / POINTER} names it; "
                                   f"{_fix(run_dir)}")
        if sha256_file(path) != digest:
            raise CorruptFileError(
                f"{path}: its bytes differ from the SHA-256 recorded in {run_dir / POINTER} "
                f"(damaged or changed after it was saved); {_fix(run_dir)}")


def _named(err: OSError, path: Path) -> OSError:
    """``err`` with the file name it lacks (a failed write() names no file)."""
    if err.filename or err.errno is None:
        return err
    return OSError(err.errno, err.strerror, str(path))


def _write(path: Path, data: bytes) -> None:
    try:
        with open(path, "wb") as fh:
            fh.write(data)
    except OSError as err:
        raise _named(err, path) from None


def link_or_copy(source: Path, target: Path) -> None:
    """Hard-link ``source`` as ``target``; copy it where the file system has no hard links."""
    try:
        os.link(source, target)
        return
    except OSError as err:
        if err.errno not in _NO_LINKS:
            raise _named(err, target) from None
    try:
        shutil.copyfile(source, target)
    except OSError as err:
        raise _named(err, target) from None


def _usual_mode(folder: Path) -> None:
    umask = os.umask(0)
    os.umask(umask)
    folder.chmod(0o777 & ~umask)  # mkdtemp makes it private


def commit_epoch(run_dir: str | os.PathLike[str], epoch: int, *, weights: bytes, state: bytes,
                 metrics: str, improved: bool) -> Committed:
    """Commit epoch ``epoch`` (steps 1-3 of the module docstring); return it.

    ``weights`` and ``state`` are the bytes of ``last.safetensors`` and ``state.pt``,
    ``metrics`` the text of ``metrics.csv``; ``improved`` says whether this epoch is the best
    so far (its weights become ``best.safetensors``; else the previous epoch's best carries
    over). On any failure the previous epoch stays current and nothing of this one is left.
    """
    run_dir = Path(run_dir)
    previous = current(run_dir)
    if not improved and previous is None:
        raise ValueError("the first committed epoch is the best so far: pass improved=True")
    final = epoch_folder(run_dir, epoch)
    final.parent.mkdir(exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    data = metrics.encode("utf-8")
    sha256 = {LAST: hashlib.sha256(weights).hexdigest(), STATE: hashlib.sha256(state).hexdigest(),
              METRICS: hashlib.sha256(data).hexdigest()}
    try:
        _write(tmp / LAST, weights)
        link_or_copy(tmp / LAST if improved else previous.folder / BEST, tmp / BEST)
        sha256[BEST] = sha256[LAST] if improved else previous.sha256[BEST]
        _write(tmp / STATE, state)
        _write(tmp / METRICS, data)
        _usual_mode(tmp)
        fsync_tree(tmp)
        if final.exists():  # left by a run killed between steps 2 and 3
            shutil.rmtree(final)
        commit(tmp, final)
        write_json(run_dir / POINTER, {
            "format": POINTER_FORMAT,
            "epoch": epoch,
            "folder": final.relative_to(run_dir).as_posix(),
            "sha256": {name: sha256[name] for name in EPOCH_FILES},
        })
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            named = current(run_dir)
        except (OSError, ValueError):
            named = previous
        if final.exists() and (named is None or named.folder != final):
            shutil.rmtree(final, ignore_errors=True)
        where = str(getattr(err, "filename", None) or "")
        if isinstance(err, OSError) and where.startswith(str(tmp)):  # name the epoch's file
            raise OSError(err.errno, err.strerror, str(final) + where[len(str(tmp)):]) from None
        raise
    return Committed(epoch, final, sha256)


def tidy(run_dir: str | os.PathLike[str]) -> Committed | None:
    """Remove every epoch folder and temporary that is not the committed epoch; return it.

    Call it only while holding the run folder's lock.
    """
    run_dir = Path(run_dir)
    committed = current(run_dir)
    epochs = run_dir / EPOCHS
    if epochs.is_dir():
        for path in epochs.iterdir():
            if committed is not None and path == committed.folder:
                continue
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
    return committed


def _holds(path: Path, source: Path, digest: str) -> bool:
    """True when ``path`` already holds the bytes of ``source`` (whose SHA-256 is ``digest``)."""
    if not path.is_file():
        return False
    if os.path.samefile(path, source):
        return True
    return path.stat().st_size == source.stat().st_size and sha256_file(path) == digest


def publish(run_dir: str | os.PathLike[str], committed: Committed, curves: bool = True) -> None:
    """Refresh the run folder's own files from the committed epoch (step 5); each file is
    renamed into place, so a reader sees the old or the new one. Files already up to date are
    kept; ``metrics.csv`` goes last, so an up-to-date one means everything before it is."""
    run_dir = Path(run_dir)
    for name in (LAST, BEST):
        source, target = committed.folder / name, run_dir / name
        if not _holds(target, source, committed.sha256[name]):
            with atomic_path(target) as tmp:
                tmp.unlink()
                link_or_copy(source, tmp)
    metrics = committed.folder / METRICS
    fresh = _holds(run_dir / METRICS, metrics, committed.sha256[METRICS])
    if curves and not (fresh and (run_dir / CURVES).is_file()):
        try:
            plot_curves([metrics], labels=[run_dir.name], path=run_dir / CURVES)
        except OSError as err:
            raise _named(err, run_dir / CURVES) from None
    if not fresh:  # a copy: an editor saving the run's metrics.csv must not change the epoch's
        with atomic_path(run_dir / METRICS) as tmp:
            try:
                shutil.copyfile(metrics, tmp)
            except OSError as err:
                raise _named(err, run_dir / METRICS) from None
