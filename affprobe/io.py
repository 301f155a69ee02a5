"""Small I/O helpers shared by both halves: durable atomic writes, the cache folder, run records.

Temporary names. Every file or folder affprobe writes is first written under a temporary name
beside its target that carries affprobe's mark and the writer's PID,
``.<name>.affprobe-<pid>-<random>.tmp`` (:func:`make_temporary`), so a killed run's leftovers are
recognisable as affprobe's (:func:`is_temporary`) and nothing else is ever taken for one: a
user's ``.draft.tmp`` is not. :func:`affprobe.runfolder.remove_temporaries` removes them.

Example:
    >>> tmp = make_temporary(scratch / "table.csv")
    >>> is_temporary(tmp), temporary_pid(tmp) == os.getpid(), is_temporary(".draft.tmp")
    (True, True, False)
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import platform
import re
import stat
import sys
import tempfile
from collections.abc import Iterator
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

from affprobe.errors import CorruptFileError, WrongPathError
from affprobe.faults import write_boundary

_VERSIONED = (
    "affprobe",
    "torch",
    "torchvision",
    "transformers",
    "tokenizers",
    "safetensors",
    "numpy",
    "scikit-learn",
    "pandas",
    "scipy",
    "pillow",
    "matplotlib",
)


#: The mark in the name of every temporary file and folder affprobe writes.
TEMP_MARK = "affprobe"
_TEMP_NAME = re.compile(rf"^\..+\.{TEMP_MARK}-(\d+)-[A-Za-z0-9_]+\.tmp$", re.DOTALL)
#: Characters of the target's name kept in a temporary name (a name is at most 255 bytes).
_TEMP_STEM = 120


def temporary_prefix(name: str) -> str:
    """The start of a temporary name for target ``name`` (``.<name>.affprobe-<pid>-``); pass it
    with ``suffix=".tmp"`` to ``tempfile.mkstemp`` / ``mkdtemp`` (or use :func:`make_temporary`)."""
    return f".{name[:_TEMP_STEM]}.{TEMP_MARK}-{os.getpid()}-"


def make_temporary(path: str | os.PathLike[str], *, folder: bool = False) -> Path:
    """Create an empty temporary file (or, with ``folder``, folder) beside ``path``, private to
    this user (mode 0600 / 0700), named as affprobe's (see the module)."""
    path = Path(path)
    prefix, parent = temporary_prefix(path.name), path.parent
    if folder:
        return Path(tempfile.mkdtemp(prefix=prefix, suffix=".tmp", dir=parent))
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=parent)
    os.close(fd)
    return Path(tmp)


def is_temporary(path: str | os.PathLike[str], *, of: str | None = None) -> bool:
    """True for a name :func:`make_temporary` makes (``.<name>.affprobe-<pid>-<random>.tmp``);
    with ``of``, only for a temporary of the target named ``of``."""
    name = Path(path).name
    if of is not None and not name.startswith(f".{of[:_TEMP_STEM]}.{TEMP_MARK}-"):
        return False
    return _TEMP_NAME.match(name) is not None


def temporary_pid(path: str | os.PathLike[str]) -> int | None:
    """The PID of the process that made the temporary ``path``; None for other names."""
    match = _TEMP_NAME.match(Path(path).name)
    return int(match.group(1)) if match else None


def cache_dir() -> Path:
    """Folder for things built on first use (tiny models, synthetic images).

    ``$AFFPROBE_CACHE`` if set, else ``$XDG_CACHE_HOME/affprobe`` or ``~/.cache/affprobe``.
    """
    if env := os.environ.get("AFFPROBE_CACHE"):
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "affprobe"


def shown_path(path: str | os.PathLike[str]) -> str:
    """``path`` as a report shows it: inside :func:`cache_dir`, relative to ``$AFFPROBE_CACHE``
    (so a report reads the same on every machine), else as given.

    Example:
        >>> shown_path(cache_dir() / "synthetic-v1")
        '$AFFPROBE_CACHE/synthetic-v1'
        >>> shown_path("runs/synth")
        'runs/synth'
    """
    resolved, cache = Path(path).resolve(), cache_dir().resolve()
    if resolved.is_relative_to(cache):
        return "$AFFPROBE_CACHE/" + resolved.relative_to(cache).as_posix()
    return str(path)


def fsync_path(path: str | os.PathLike[str]) -> None:
    """Flush a file's or a folder's data to the disk (``fsync``)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: str | os.PathLike[str]) -> None:
    """``fsync`` every file and folder under ``root`` (before the folder is renamed into place)."""
    for folder, _, files in os.walk(root):
        for name in files:
            fsync_path(os.path.join(folder, name))
        fsync_path(folder)


def commit(tmp: str | os.PathLike[str], path: str | os.PathLike[str]) -> Path:
    """Rename a finished temporary file or folder onto ``path`` durably (a write boundary).

    The caller has flushed ``tmp`` (:func:`fsync_path` / :func:`fsync_tree`); after the rename
    the parent folder is flushed too, so the new name survives a power cut.
    """
    path = Path(path)
    write_boundary(path)
    os.replace(tmp, path)
    fsync_path(path.parent)
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; flush and rename it onto ``path`` only on success.

    Example:
        >>> with atomic_path(scratch / "notes.txt") as tmp:
        ...     _ = tmp.write_text("complete")
        >>> sorted(p.name for p in scratch.iterdir())
        ['notes.txt']
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        tmp_path = make_temporary(path)
    except OSError as err:  # name the target, not the temporary name it could not create
        raise OSError(err.errno, err.strerror or str(err), str(path)) from None
    try:
        yield tmp_path
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp creates 0600; give the usual mode
        fsync_path(tmp_path)
        commit(tmp_path, path)
    except OSError as err:
        if err.filename in (None, str(tmp_path)):  # e.g. a full disk: name the target instead
            raise OSError(err.errno, err.strerror or str(err), str(path)) from err
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically (dataclasses and paths are converted)."""
    return write_text(path, json.dumps(to_jsonable(obj), indent=2, sort_keys=False) + "\n")


def to_jsonable(obj: Any) -> Any:
    """Convert dataclasses, paths, tuples and numpy scalars into JSON-ready values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and callable(obj.item):  # numpy / torch scalars
        return obj.item()
    return obj


def library_versions() -> dict[str, str]:
    """Versions of Python and of the libraries a result depends on."""
    versions = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return versions


def run_info(config: Any, **extra: Any) -> dict[str, Any]:
    """The record written next to every output: config, versions, command line, time."""
    return {
        "config": to_jsonable(config),
        "versions": library_versions(),
        "command": sys.argv,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        **to_jsonable(extra),
    }


def write_run_info(out_dir: str | os.PathLike[str], config: Any, **extra: Any) -> Path:
    """Write ``run.json`` (config + versions) into ``out_dir``."""
    return write_json(Path(out_dir) / "run.json", run_info(config, **extra))


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def sha256_json(obj: Any) -> str:
    """Hex SHA-256 of the canonical JSON form of ``obj``."""
    text = json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def existing_file(path: str | os.PathLike[str], missing: str, expected: str) -> Path:
    """``path`` if it is a file (or a link to one); else one error that says what stands there.

    Absent: ``FileNotFoundError(missing)``. A folder, a broken symbolic link or anything else
    that is not a regular file (a pipe would block a reader): a
    :class:`~affprobe.errors.WrongPathError` naming it and ``expected`` (e.g. ``"a JSON file"``).

    Example:
        >>> existing_file(scratch, "no such file", "a JSON file")
        Traceback (most recent call last):
        ...
        affprobe.errors.WrongPathError: ... is a folder; expected a JSON file
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        if path.is_symlink():
            raise WrongPathError(f"{path} is a broken symbolic link (to {os.readlink(path)}); "
                                 f"expected {expected}") from None
        raise FileNotFoundError(missing) from None
    except NotADirectoryError:
        raise FileNotFoundError(missing) from None
    if stat.S_ISDIR(mode):
        raise WrongPathError(f"{path} is a folder; expected {expected}")
    if not stat.S_ISREG(mode):
        raise WrongPathError(f"{path} is not a regular file; expected {expected}")
    return path


def read_json(path: str | os.PathLike[str], *, fix: str = "restore it or recreate it") -> Any:
    """Parse a JSON file; a missing or corrupt file raises one error naming it and ``fix``.

    Example:
        >>> _ = write_text(scratch / "half.json", '{"a": 1')
        >>> read_json(scratch / "half.json", fix="delete the folder")
        Traceback (most recent call last):
        ...
        affprobe.errors.CorruptFileError: .../half.json: not valid JSON (...); delete the folder
    """
    path = existing_file(path, f"{Path(path)} is missing; {fix}", f"a JSON file; {fix}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CorruptFileError(f"{path}: not valid JSON ({err}); {fix}") from None
