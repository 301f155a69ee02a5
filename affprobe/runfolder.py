"""Output folders you can trust: ownership, one process at a time, writability, no leftovers.

Every output folder records the command that made it in its ``run.json`` (``kind``, one of
:data:`affprobe.kinds.FOLDER_KINDS`, e.g. ``"probe extract"``). :func:`output_folder` opens a
folder for a command, the one way every command does:

- it creates the folder, or accepts an empty one, or one the same kind of command made: to
  resume it (the kinds that resume, :attr:`affprobe.kinds.FolderKind.resumable`), or, for the
  others, to replace its outputs only when asked (``overwrite``: the ``--overwrite`` flag); a
  folder made by another kind of command, or a non-empty folder affprobe did not make, is
  refused with a message naming the folder, its owner and what to do;
- it takes an OS advisory lock (``fcntl.flock`` on ``.affprobe.lock``) for the life of the run:
  a second process on the same folder gets one line naming the folder and the holder's PID, and
  the OS releases the lock if the holder dies, so a killed run never leaves a stale lock;
- it checks that the folder is writable before any model loads;
- only then, under the lock, it removes the temporary files and folders a killed run left
  there: names carrying affprobe's mark (``.<name>.affprobe-<pid>-<random>.tmp``, see
  :func:`affprobe.io.make_temporary`), never anything else, and never through a symbolic link
  (:func:`remove_temporaries`). A folder holding nothing but the lock and such names counts as
  empty; a user's ``.draft.tmp`` makes it non-empty, so it is refused untouched;
- a folder this call created is removed again if the command fails before writing anything
  but its ``run.json``.

Cleaning up inside an output folder: :func:`is_within` says whether a path lies in the folder
without a symbolic link on the way, :func:`remove_within` removes a file or folder only then (a
symbolic link is never followed, nor removed).

Example:
    >>> from affprobe.kinds import PROBE_REPORT, PROBE_SWEEP
    >>> with output_folder(scratch / "sweep", PROBE_SWEEP) as out:
    ...     _ = mark_folder(out, PROBE_SWEEP, {"seeds": [41]})
    >>> _ = make_temporary(scratch / "sweep" / "results.csv").write_text("half")  # a killed write
    >>> with output_folder(scratch / "sweep", PROBE_SWEEP, overwrite=True):
    ...     pass
    >>> sorted(p.name for p in (scratch / "sweep").iterdir()), folder_kind(scratch / "sweep")
    (['.affprobe.lock', 'run.json'], 'probe sweep')
    >>> with output_folder(scratch / "sweep", PROBE_REPORT):
    ...     pass
    Traceback (most recent call last):
    ...
    affprobe.errors.FolderOwnershipError: output folder .../sweep was made by `probe sweep`; ...
    >>> with output_folder(scratch / "sweep", PROBE_SWEEP):
    ...     pass
    Traceback (most recent call last):
    ...
    affprobe.errors.FolderOwnershipError: output folder .../sweep already holds the outputs of ...
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from affprobe.errors import FolderInUseError, FolderOwnershipError, WrongPathError
from affprobe.io import is_temporary, make_temporary, temporary_pid, write_run_info
from affprobe.kinds import check_kind, folder_kind_info
from affprobe.records import read_object, require

RUN_FILE = "run.json"
_RESTORE_RUN = "restore it, or delete the folder to start over"
LOCK_FILE = ".affprobe.lock"
#: Names that do not make a folder "non-empty" for the ownership check.
_IGNORED = (LOCK_FILE,)


def read_run_record(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The folder's ``run.json``, or None when it has none; a corrupt one is named."""
    path = Path(folder) / RUN_FILE
    if not path.is_file():
        return None
    record = read_object(path, fix=_RESTORE_RUN)
    require(record, "kind", (str, type(None)), path, fix=_RESTORE_RUN, optional=True)
    return record


def folder_kind(folder: str | os.PathLike[str]) -> str | None:
    """The command that made ``folder`` (its ``run.json`` ``kind``), or None."""
    record = read_run_record(folder)
    return None if record is None else record.get("kind")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_temporaries(folder: str | os.PathLike[str], *, of: str | None = None,
                       dead_only: bool = False) -> list[Path]:
    """Delete the temporary files and folders a killed run left in ``folder`` (not below it).

    Only names carrying affprobe's mark (:func:`affprobe.io.is_temporary`) are touched, and no
    symbolic link (a link is neither followed nor removed). ``of``: only the temporaries of the
    target of that name. Call it while holding the folder's lock, when no other process can be
    writing there; in a folder without a lock (a synthetic set's parent), ``dead_only`` keeps
    the temporaries of every process still running. Returns what was removed.
    """
    stale = []
    with os.scandir(folder) as entries:
        for entry in entries:
            if not is_temporary(entry.name, of=of) or entry.is_symlink():
                continue
            pid = temporary_pid(entry.name)
            if dead_only and pid is not None and (pid == os.getpid() or _alive(pid)):
                continue
            stale.append(Path(entry.path))
    for path in stale:
        remove_within(path, path.parent)
    return stale


def is_within(path: str | os.PathLike[str], root: str | os.PathLike[str]) -> bool:
    """True when ``path`` lies inside ``root`` and no part of it below ``root`` (``path``
    itself included) is a symbolic link: what a cleanup of ``root`` may touch.

    Example:
        >>> (scratch / "run" / "epochs").mkdir(parents=True)
        >>> (scratch / "run" / "linked").symlink_to(scratch / "elsewhere")
        >>> is_within(scratch / "run" / "epochs", scratch / "run")
        True
        >>> is_within(scratch / "run" / "linked" / "x", scratch / "run")
        False
    """
    path, root = Path(path), Path(root)
    try:
        parts = path.relative_to(root).parts
    except ValueError:
        return False
    if ".." in parts:
        return False
    current = root
    for part in parts:
        current = current / part
        if current.is_symlink():
            return False
    return True


def remove_within(path: str | os.PathLike[str], root: str | os.PathLike[str]) -> bool:
    """Remove the file or folder ``path`` if it lies inside ``root`` (:func:`is_within`); a
    folder's contents go with it, links inside it removed, never followed. Returns whether
    anything was removed (a symbolic link, or a path outside ``root``, is left alone)."""
    path = Path(path)
    if not is_within(path, root):
        return False
    try:
        mode = path.lstat().st_mode
    except FileNotFoundError:
        return False
    if stat.S_ISDIR(mode):
        shutil.rmtree(path)  # removes the links inside, never what they point to
    else:
        path.unlink(missing_ok=True)
    return True


def _contents(folder: Path) -> list[Path]:
    """What makes a folder non-empty: not the lock, nor a killed run's temporary."""
    return [p for p in folder.iterdir()
            if p.name not in _IGNORED and (not is_temporary(p) or p.is_symlink())]


def check_ownership(folder: str | os.PathLike[str], kind: str,
                    accept: Iterable[str] = (), *, overwrite: bool = False,
                    resume: bool | None = None) -> None:
    """Refuse ``folder`` unless it is absent, empty, or made by ``kind`` (or one of ``accept``);
    made by ``kind``, it is refused too unless the run resumes (``resume``, by default the
    kind's :attr:`~affprobe.kinds.FolderKind.resumable`) or ``overwrite`` replaces it."""
    folder = Path(folder)
    if not folder.exists():
        if folder.is_symlink():
            raise WrongPathError(
                f"output folder {folder} is a broken symbolic link (to {os.readlink(folder)}); "
                "create its target, remove the link, or choose another output folder")
        return
    if not folder.is_dir():
        raise FolderOwnershipError(f"output folder {folder} is a file; choose a folder path")
    if not _contents(folder):
        return
    owner = folder_kind(folder)
    if owner in set(accept):
        return
    if owner == kind:
        if overwrite or (folder_kind_info(kind).resumable if resume is None else resume):
            return
        raise FolderOwnershipError(
            f"output folder {folder} already holds the outputs of a `{kind}` run; pass "
            "--overwrite to replace them, or choose another output folder")
    if owner is None:
        raise FolderOwnershipError(
            f"output folder {folder} is not empty and was not made by affprobe (no {RUN_FILE}); "
            f"`{kind}` writes only into a new or empty folder, or one it made itself: choose "
            "another output folder"
        )
    raise FolderOwnershipError(
        f"output folder {folder} was made by `{owner}`; `{kind}` writes only into a new or "
        f"empty folder, or one made by `{kind}`: choose another output folder"
    )


def check_writable(folder: str | os.PathLike[str]) -> None:
    """Create a file in ``folder`` and remove it; an unwritable folder raises ``OSError`` naming
    it (read-only file system, no permission, full disk)."""
    folder = Path(folder)
    try:
        probe = make_temporary(folder / "writable")
    except OSError as err:
        raise OSError(err.errno, f"output folder is not writable ({err.strerror})",
                      str(folder)) from None
    probe.unlink()


@contextlib.contextmanager
def lock_folder(folder: str | os.PathLike[str]) -> Iterator[Path]:
    """Hold ``folder``'s advisory lock for the block; another holder is named with its PID.
    The lock file is never opened through a symbolic link."""
    import fcntl

    folder = Path(folder)
    path = folder / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as err:
        if err.errno in (errno.ELOOP, errno.EISDIR):
            what = "a symbolic link" if err.errno == errno.ELOOP else "a folder"
            raise WrongPathError(
                f"{path} is {what}; affprobe's lock file is a plain file it makes itself: "
                "choose another output folder") from None
        raise OSError(err.errno, f"output folder is not writable ({err.strerror})",
                      str(folder)) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
            raise FolderInUseError(
                f"output folder {folder} is in use by another affprobe process (PID {holder}); "
                "wait for it to finish, or choose another output folder"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        yield folder
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def output_folder(
    folder: str | os.PathLike[str],
    kind: str,
    *,
    accept: Iterable[str] = (),
    lock: bool = True,
    overwrite: bool = False,
    resume: bool | None = None,
) -> Iterator[Path]:
    """Open ``folder`` as the output of a ``kind`` command for the block (see the module).

    Creates it, locks it, checks ownership (``accept`` names other kinds whose folders this
    command may write into; ``overwrite`` and ``resume`` as in :func:`check_ownership`) and
    writability, and removes a killed run's temporaries. Ownership is checked again under the
    lock, so two processes cannot both claim an empty folder for different commands. A folder
    this call created (and the parents it created) is removed if the block fails leaving
    nothing but the lock and ``run.json``. ``lock=False`` (non-main ``torchrun`` ranks, whose
    rank 0 holds the lock) only checks: it neither removes temporaries nor the folder, which
    another process owns.
    """
    folder = Path(folder).expanduser()
    rules = {"overwrite": overwrite, "resume": resume}
    check_ownership(folder, kind, accept, **rules)
    created = _missing_folders(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise _cannot_create(folder, err) from None
    if not lock:
        check_ownership(folder, kind, accept, **rules)
        check_writable(folder)
        yield folder
        return
    try:
        with lock_folder(folder):
            check_ownership(folder, kind, accept, **rules)
            check_writable(folder)
            remove_temporaries(folder)
            yield folder
    except BaseException:
        if created:
            _remove_unused(folder, created)
        raise


def _cannot_create(folder: Path, err: OSError) -> Exception:
    """The error of a failed ``mkdir``: a broken link on the way is named as one."""
    for part in (folder, *folder.parents):
        if err.errno == errno.EEXIST and part.is_symlink() and not part.exists():
            return WrongPathError(
                f"cannot create the output folder {folder}: {part} is a broken symbolic link "
                f"(to {os.readlink(part)}); create its target, or choose another output folder")
    return OSError(err.errno, f"cannot create the output folder ({err.strerror})", str(folder))


def _missing_folders(folder: Path) -> list[Path]:
    """``folder`` and those of its parents that do not exist yet, innermost first."""
    missing = []
    while not folder.exists() and not folder.is_symlink() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    return missing


def _remove_unused(folder: Path, created: list[Path]) -> None:
    """Remove the folders :func:`output_folder` created if nothing but the lock and the run
    record was written."""
    with contextlib.suppress(OSError):
        if {p.name for p in folder.iterdir()} <= {LOCK_FILE, RUN_FILE}:
            (folder / RUN_FILE).unlink(missing_ok=True)
            (folder / LOCK_FILE).unlink(missing_ok=True)
            for path in created:  # innermost first; rmdir removes only empty folders
                path.rmdir()


def mark_folder(folder: str | os.PathLike[str], kind: str, config: Any, **extra: Any) -> Path:
    """Write ``run.json`` recording ``kind``, ``config``, the versions and the command line."""
    return write_run_info(folder, config, kind=check_kind(kind), **extra)
