"""Output folders you can trust: ownership, one process at a time, writability, no leftovers.

Every output folder records the command that made it in its ``run.json`` (``kind``, one of
:data:`affprobe.kinds.FOLDER_KINDS`, e.g. ``"probe extract"``). :func:`output_folder` opens a
folder for a command, the one way every command does:

- it creates the folder, or accepts an empty one, or one the same kind of command made (to
  resume or redo it); a folder made by another kind of command, or a non-empty folder affprobe
  did not make, is refused with a message naming the folder, its owner and what to do;
- it takes an OS advisory lock (``fcntl.flock`` on ``.affprobe.lock``) for the life of the run:
  a second process on the same folder gets one line naming the folder and the holder's PID, and
  the OS releases the lock if the holder dies, so a killed run never leaves a stale lock;
- it checks that the folder is writable before any model loads;
- under the lock, it removes the temporary files a killed run left (``.<name>.<random>.tmp``,
  see :func:`affprobe.io.atomic_path`; a folder holding nothing else counts as empty);
- a folder this call created is removed again if the command fails before writing anything,
  where the kind says so (:attr:`affprobe.kinds.FolderKind.remove_unused`: the segment
  commands').

Example:
    >>> from affprobe.kinds import PROBE_REPORT, PROBE_SWEEP
    >>> with output_folder(scratch / "sweep", PROBE_SWEEP) as out:
    ...     _ = mark_folder(out, PROBE_SWEEP, {"seeds": [41]})
    >>> _ = (scratch / "sweep" / ".results.csv.x1.tmp").write_text("half")   # a killed write
    >>> with output_folder(scratch / "sweep", PROBE_SWEEP):
    ...     pass
    >>> sorted(p.name for p in (scratch / "sweep").iterdir()), folder_kind(scratch / "sweep")
    (['.affprobe.lock', 'run.json'], 'probe sweep')
    >>> with output_folder(scratch / "sweep", PROBE_REPORT):
    ...     pass
    Traceback (most recent call last):
    ...
    affprobe.errors.FolderOwnershipError: output folder .../sweep was made by `probe sweep`; ...
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from affprobe.errors import CorruptFileError, FolderInUseError, FolderOwnershipError
from affprobe.io import read_json, write_run_info
from affprobe.kinds import check_kind, folder_kind_info

RUN_FILE = "run.json"
LOCK_FILE = ".affprobe.lock"
#: Names that do not make a folder "non-empty" for the ownership check.
_IGNORED = (LOCK_FILE,)


def read_run_record(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The folder's ``run.json``, or None when it has none; a corrupt one is named."""
    path = Path(folder) / RUN_FILE
    if not path.is_file():
        return None
    record = read_json(path, fix="restore it, or delete the folder to start over")
    if not isinstance(record, dict):
        raise CorruptFileError(f"{path}: expected a JSON object; restore it or delete the folder")
    return record


def folder_kind(folder: str | os.PathLike[str]) -> str | None:
    """The command that made ``folder`` (its ``run.json`` ``kind``), or None."""
    record = read_run_record(folder)
    return None if record is None else record.get("kind")


def is_temporary(path: str | os.PathLike[str]) -> bool:
    """True for the temporary name of an unfinished atomic write (``.<name>.<random>.tmp``)."""
    name = Path(path).name
    return name.startswith(".") and name.endswith(".tmp")


def remove_temporaries(folder: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporaries a killed run left in ``folder`` (not below it); call it while
    holding the folder's lock, when no other process can be writing there. Returns them."""
    stale = [p for p in Path(folder).iterdir() if is_temporary(p) and p.is_file()]
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


def _contents(folder: Path) -> list[Path]:
    """What makes a folder non-empty: not the lock, nor a killed write's temporary."""
    return [p for p in folder.iterdir() if p.name not in _IGNORED and not is_temporary(p)]


def check_ownership(folder: str | os.PathLike[str], kind: str,
                    accept: Iterable[str] = ()) -> None:
    """Refuse ``folder`` unless it is absent, empty, or made by ``kind`` (or one of ``accept``)."""
    folder = Path(folder)
    if not folder.exists():
        return
    if not folder.is_dir():
        raise FolderOwnershipError(f"output folder {folder} is a file; choose a folder path")
    if not _contents(folder):
        return
    owner = folder_kind(folder)
    if owner == kind or owner in set(accept):
        return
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
        fd, probe = tempfile.mkstemp(prefix=".writable.", suffix=".tmp", dir=folder)
    except OSError as err:
        raise OSError(err.errno, f"output folder is not writable ({err.strerror})",
                      str(folder)) from None
    os.close(fd)
    os.unlink(probe)


@contextlib.contextmanager
def lock_folder(folder: str | os.PathLike[str]) -> Iterator[Path]:
    """Hold ``folder``'s advisory lock for the block; another holder is named with its PID."""
    import fcntl

    folder = Path(folder)
    path = folder / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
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
) -> Iterator[Path]:
    """Open ``folder`` as the output of a ``kind`` command for the block (see the module).

    Creates it, locks it, checks ownership (``accept`` names other kinds whose folders this
    command may write into) and writability, and removes a killed run's temporaries. Ownership
    is checked again under the lock, so two processes cannot both claim an empty folder for
    different commands. A folder this call created is removed if the block fails leaving
    nothing but the lock, for the kinds whose :class:`~affprobe.kinds.FolderKind` says
    ``remove_unused``. ``lock=False`` (non-main ``torchrun`` ranks, whose rank 0 holds the
    lock) only checks: it neither removes temporaries nor the folder, which another process owns.
    """
    remove_unused = folder_kind_info(kind).remove_unused
    folder = Path(folder).expanduser()
    check_ownership(folder, kind, accept)
    created = not folder.exists()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OSError(err.errno, f"cannot create the output folder ({err.strerror})",
                      str(folder)) from None
    if not lock:
        check_ownership(folder, kind, accept)
        check_writable(folder)
        yield folder
        return
    try:
        with lock_folder(folder):
            check_ownership(folder, kind, accept)
            check_writable(folder)
            remove_temporaries(folder)
            yield folder
    except BaseException:
        unused = folder.is_dir() and {p.name for p in folder.iterdir()} <= {LOCK_FILE}
        if remove_unused and created and unused:
            shutil.rmtree(folder, ignore_errors=True)
        raise


def mark_folder(folder: str | os.PathLike[str], kind: str, config: Any, **extra: Any) -> Path:
    """Write ``run.json`` recording ``kind``, ``config``, the versions and the command line."""
    return write_run_info(folder, config, kind=check_kind(kind), **extra)
