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

1. its files are written into a temporary folder carrying affprobe's mark,
   ``epochs/.epoch-0003.affprobe-<pid>-<random>.tmp/`` (:func:`affprobe.io.make_temporary`),
   and flushed;
2. that folder is renamed to ``epochs/epoch-0003``;
3. ``current.json`` is replaced (atomically) by one naming it: **the commit point**;
4. the other epoch folders this run wrote are removed (each renamed to a marked temporary
   first, so a kill mid-removal leaves no half epoch folder);
5. the run folder's own files are refreshed from it (each renamed into place), and the curve
   is drawn.

A kill or a failed write before step 3 leaves the previous epoch current and whole; after it,
the new one. The next start first checks the run (:func:`leftovers`: nothing is removed
before every refusal), then removes what a killed run left (:func:`tidy`): the marked
temporaries of epoch folders and the epoch folders it can tell it wrote that are not the
committed one (:func:`written_here`), never anything else in ``epochs/`` and never through a
symbolic link; a linked ``epochs/``, an ``epoch-NNNN`` it did not write, and epoch folders
without ``current.json`` are refused with nothing removed. Then it redoes steps 4-5
(:func:`publish`). Resuming reads exactly the folder ``current.json`` names (every field of
it checked), after checking every file against its SHA-256. Paths in ``current.json`` are
relative, so a moved or copied run folder resumes.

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

import csv
import errno
import hashlib
import os
import re
import shutil
import stat
from dataclasses import dataclass
from pathlib import Path

from affprobe.errors import CorruptFileError, FolderOwnershipError
from affprobe.io import (
    atomic_path,
    commit,
    fsync_tree,
    is_temporary,
    make_temporary,
    sha256_file,
    write_json,
)
from affprobe.records import read_object, require
from affprobe.runfolder import is_within, remove_within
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
_SHA256 = re.compile(r"[0-9a-f]{64}")
#: The name of an epoch folder, ``epoch-0003``.
_EPOCH_NAME = re.compile(r"epoch-(\d{4,})")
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
    """The committed epoch named by ``current.json``, or None before the first commit.

    Every field is checked (:func:`affprobe.records.require`): a malformed one is one line
    naming the file and the field.
    """
    run_dir = Path(run_dir)
    path = run_dir / POINTER
    if not path.exists() and not path.is_symlink():
        return None
    fix = _fix(run_dir)
    record = read_object(path, fix=fix)
    kind = require(record, "format", str, path, fix=fix)
    if kind != POINTER_FORMAT:
        raise CorruptFileError(f"{path}: field format is {kind!r}; expected {POINTER_FORMAT!r} "
                               f"(an epoch pointer of affprobe's); {fix}")
    epoch = require(record, "epoch", int, path, fix=fix, interval="[1, inf)")
    folder = epoch_folder(run_dir, epoch)
    named = require(record, "folder", str, path, fix=fix)
    if named != folder.relative_to(run_dir).as_posix():
        raise CorruptFileError(f"{path}: field folder is {named!r}; expected "
                               f"{folder.relative_to(run_dir).as_posix()!r} (the folder of its "
                               f"epoch {epoch}); {fix}")
    require(record, "sha256", dict, path, fix=fix)
    sha256 = {}
    for name in EPOCH_FILES:
        digest = require(record, ("sha256", name), str, path, fix=fix)
        if not _SHA256.fullmatch(digest):
            raise CorruptFileError(f"{path}: field sha256[\"{name}\"] is {digest[:70]!r}; "
                                   f"expected a SHA-256 (64 hex digits); {fix}")
        sha256[name] = digest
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
    _check_epochs_folder(run_dir)
    tmp = make_temporary(final, folder=True)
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
        if final.exists() or final.is_symlink():  # left by a run killed between steps 2 and 3
            if not written_here(final, run_dir):
                raise FolderOwnershipError(_foreign(final))
            discard(final, run_dir)
        commit(tmp, final)
        write_json(run_dir / POINTER, {
            "format": POINTER_FORMAT,
            "epoch": epoch,
            "folder": final.relative_to(run_dir).as_posix(),
            "sha256": {name: sha256[name] for name in EPOCH_FILES},
        })
    except BaseException as err:
        remove_within(tmp, run_dir)
        try:
            named = current(run_dir)
        except (OSError, ValueError):
            named = previous
        if written_here(final, run_dir) and (named is None or named.folder != final):
            discard(final, run_dir)
        where = str(getattr(err, "filename", None) or "")
        if isinstance(err, OSError) and where.startswith(str(tmp)):  # name the epoch's file
            raise OSError(err.errno, err.strerror, str(final) + where[len(str(tmp)):]) from None
        raise
    return Committed(epoch, final, sha256)


def _epoch_number(name: str) -> int | None:
    """3 for ``epoch-0003``; None for any other name."""
    found = _EPOCH_NAME.fullmatch(name)
    return int(found.group(1)) if found else None


def _is_epoch_temporary(name: str) -> bool:
    """True for the temporary of an epoch folder (``.epoch-0003.affprobe-<pid>-<random>.tmp``),
    left by a run killed while writing or discarding it."""
    return is_temporary(name) and _epoch_number(name[1:].partition(".")[0]) is not None


def written_here(folder: str | os.PathLike[str], run_dir: str | os.PathLike[str]) -> bool:
    """Whether ``folder`` is an epoch folder as :func:`commit_epoch` writes it: a folder (not a
    link) inside ``run_dir`` named ``epoch-NNNN``, holding exactly :data:`EPOCH_FILES` as plain
    files, whose ``metrics.csv`` (the epoch's own record) has one row per epoch, the last of
    epoch NNNN. Only such folders (and marked temporaries) are ever removed from ``epochs/``."""
    folder = Path(folder)
    number = _epoch_number(folder.name)
    if number is None or not is_within(folder, run_dir):
        return False
    try:
        if not stat.S_ISDIR(folder.lstat().st_mode):
            return False
        with os.scandir(folder) as scan:
            entries = {entry.name: entry.is_file(follow_symlinks=False) for entry in scan}
        if sorted(entries) != sorted(EPOCH_FILES) or not all(entries.values()):
            return False
        with open(folder / METRICS, newline="", encoding="utf-8") as fh:
            epochs = [row.get("epoch") for row in csv.DictReader(fh)]
    except (OSError, UnicodeDecodeError, csv.Error):
        return False
    return epochs == [str(n) for n in range(1, number + 1)]


def discard(folder: Path, run_dir: Path) -> None:
    """Remove an epoch folder of this run: first renamed to a marked temporary (so a kill while
    it is removed leaves a name the next start removes, never half an epoch folder), then
    removed, never through a symbolic link."""
    tmp = make_temporary(folder, folder=True)
    try:
        os.replace(folder, tmp)  # onto the empty temporary folder
    except OSError:
        tmp.rmdir()
        raise
    remove_within(tmp, run_dir)


def _foreign(path: Path) -> str:
    return (f"{path} is not an epoch folder this run wrote (one holds exactly "
            f"{', '.join(EPOCH_FILES)}, with a metrics row per epoch); nothing was removed: "
            f"move it out of {path.parent} and run the same command again")


def _check_epochs_folder(run_dir: Path) -> Path:
    """``run_dir/epochs``, refused in one line when it is a link or a file."""
    epochs = run_dir / EPOCHS
    if epochs.is_symlink():
        raise FolderOwnershipError(
            f"{epochs} is a symbolic link (to {os.readlink(epochs)}); a run's epoch folders lie "
            f"in its own folder: nothing was removed; replace the link by the folder it points "
            f"to, or delete {run_dir} to start the run over")
    if epochs.exists() and not epochs.is_dir():
        raise FolderOwnershipError(f"{epochs} is a file; expected the run's folder of epochs: "
                                   "move it away and run the same command again")
    return epochs


def leftovers(run_dir: str | os.PathLike[str]) -> tuple[Committed | None, list[Path]]:
    """The committed epoch and what a killed run left in ``epochs/``: the epoch folders this run
    wrote that are not the committed one (:func:`written_here`) and the marked temporaries of
    epoch folders. Nothing is removed here; anything else in ``epochs/`` (a user's file) is
    left alone. Refused in one line, before anything is removed: a linked ``epochs/`` or
    committed epoch folder, an ``epoch-NNNN`` this run did not write, and epoch folders without
    the ``current.json`` that names the committed one (unless it is the first epoch, renamed
    into place by a run killed before its pointer was written and before any of the run
    folder's own files: nothing was committed yet)."""
    run_dir = Path(run_dir)
    committed = current(run_dir)
    epochs = _check_epochs_folder(run_dir)
    if committed is not None and not is_within(committed.folder, run_dir):
        raise FolderOwnershipError(f"{committed.folder}, the epoch {run_dir / POINTER} names, is "
                                   f"a symbolic link; a run's epoch folders lie in its own folder: "
                                   f"replace the link by the folder it points to")
    if not epochs.is_dir():
        return committed, []
    stale, folders = [], []
    for entry in sorted(epochs.iterdir()):
        if committed is not None and entry.name == committed.folder.name:
            continue
        if _is_epoch_temporary(entry.name) and not entry.is_symlink():
            stale.append(entry)
        elif _epoch_number(entry.name) is not None:
            if not written_here(entry, run_dir):
                raise FolderOwnershipError(_foreign(entry))
            folders.append(entry)
    published = any((run_dir / name).exists() for name in (LAST, BEST, METRICS))
    first_only = [f.name for f in folders] == [epoch_folder(run_dir, 1).name] and not published
    if committed is None and folders and not first_only:
        raise CorruptFileError(
            f"{run_dir / POINTER} is missing, though {epochs} holds "
            f"{', '.join(f.name for f in folders)}: the record of which epoch is committed is "
            f"lost, so nothing was removed; restore {POINTER} from a copy of the run, or delete "
            f"{run_dir} to start the run over")
    return committed, stale + folders


def tidy(run_dir: str | os.PathLike[str]) -> Committed | None:
    """Remove what :func:`leftovers` finds; return the committed epoch.

    Call it only while holding the run folder's lock, after every check of the run.
    """
    committed, stale = leftovers(run_dir)
    remove_leftovers(run_dir, stale)
    return committed


def remove_leftovers(run_dir: str | os.PathLike[str], stale: list[Path]) -> None:
    """Remove what :func:`leftovers` found (``stale``); under the run folder's lock."""
    run_dir = Path(run_dir)
    for path in stale:
        if _is_epoch_temporary(path.name):
            remove_within(path, run_dir)
        else:
            discard(path, run_dir)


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


def scored_weights(run_dir: str | os.PathLike[str], which: str) -> tuple[int | None, str | None]:
    """The committed epoch and the SHA-256 of the run's ``best`` or ``last`` weights file, as an
    evaluation about to score it records them. A file whose bytes are not the committed epoch's
    (replaced or edited after training) is refused in one line; a run without ``current.json``
    (weights saved by other means) gives epoch None. (None, None) where the file is absent:
    loading it says so."""
    run_dir = Path(run_dir)
    name = weights_file(which)
    path = run_dir / name
    if not path.is_file():
        return None, None
    digest = sha256_file(path)
    committed = current(run_dir)
    if committed is None:
        return None, digest
    if digest != committed.sha256[name]:
        raise CorruptFileError(
            f"{path}: its bytes differ from the SHA-256 that {run_dir / POINTER} records for "
            f"epoch {committed.epoch} (replaced or edited after training), so it is not the "
            f"run's weights; `segment train --resume --out {run_dir}` restores it from the "
            f"committed epoch, or train the run again")
    return committed.epoch, digest
