"""Expected failures, and the one line a command prints for each.

Anything a user can cause or fix (a missing or corrupt file, a read-only or full output folder,
a folder owned by another command, a refused pickle, bad settings) becomes one line naming the
file or value and what to do, and exit code 2. :func:`one_line` recognises exactly these:

- the project's own errors, :class:`AffprobeError` and its subclasses;
- an ``OSError`` with one of the errnos of ``_OS_HINTS`` (no space, no permission, read-only,
  a missing path, a name too long for the file system, a loop of links...), with the hint for
  it;
- ``ValueError``, ``FileNotFoundError`` and ``FileExistsError``: the configs' ``validate()``,
  the flag parsers and the readers raise these with a message naming the value or file (a bad
  flag, a missing input), and the commands' tests expect one line for them.

Anything else (``KeyError``, ``AttributeError``, ``TypeError``, ...) is a bug and keeps its
traceback. ``AFFPROBE_DEBUG=1`` shows the traceback of an expected failure too.

Example:
    >>> import errno
    >>> print(one_line(OSError(errno.ENOSPC, "No space left on device", "/runs/x/last.pt")))
    /runs/x/last.pt: No space left on device; free some space and run the same command again ...
    >>> one_line(KeyError("layer")) is None
    True
"""

from __future__ import annotations

import errno
import os

DEBUG_ENV = "AFFPROBE_DEBUG"


class AffprobeError(Exception):
    """An expected failure whose message is the one line to show (names the file and the fix)."""


class FolderInUseError(AffprobeError):
    """Another process holds the output folder's lock."""


class FolderOwnershipError(AffprobeError):
    """The output folder was made by another command, or holds things affprobe did not write."""


class CorruptFileError(AffprobeError, ValueError):
    """A file exists but cannot be read as what it should be (truncated, altered, not JSON, a
    record with a malformed field...)."""


class WrongPathError(AffprobeError, ValueError):
    """A path exists but is not what it must be: a folder where a file is expected, a broken
    symbolic link, a pipe."""


class ImageTooLargeError(AffprobeError, ValueError):
    """An image declares more pixels than the reader's limit (a decompression bomb, or a limit
    to raise: :data:`affprobe.images.MAX_PIXELS_ENV`)."""


class PickleRefusedError(AffprobeError, ValueError):
    """Pickled weights, which can run code when loaded, given without ``--allow-pickle``."""


_OS_HINTS = {
    errno.ENOSPC: "free some space and run the same command again (finished work is kept)",
    errno.EDQUOT: "free some space and run the same command again (finished work is kept)",
    errno.EACCES: "make it writable or choose another output folder",
    errno.EPERM: "make it writable or choose another output folder",
    errno.EROFS: "the file system is read-only; choose another output folder",
    errno.ENOENT: "check the path",
    errno.ENOTDIR: "a file stands where a folder is expected; check the path",
    errno.EISDIR: "a folder stands where a file is expected; check the path",
    errno.EEXIST: "choose another output folder",
    errno.ENOTEMPTY: "choose another output folder",
    errno.ENAMETOOLONG: "a name in the path is longer than the file system allows (255 bytes "
                        "per name, usually): choose a shorter path",
    errno.ELOOP: "the path runs through a loop of symbolic links; check the path",
}


def debug() -> bool:
    """True when ``AFFPROBE_DEBUG`` asks for tracebacks."""
    return os.environ.get(DEBUG_ENV, "") not in ("", "0")


def one_line(err: BaseException) -> str | None:
    """The message to show for an expected failure, or None for a bug (keep the traceback)."""
    if isinstance(err, AffprobeError):
        return str(err)
    if isinstance(err, OSError) and err.errno in _OS_HINTS:
        where = err.filename or ""
        text = err.strerror or str(err)
        if where and str(where) in text:
            where = ""
        head = f"{where}: {text}" if where else text
        hint = _OS_HINTS[err.errno]
        return head if hint in head else f"{head}; {hint}"
    if isinstance(err, (ValueError, FileNotFoundError, FileExistsError)):
        return str(err)
    return None
