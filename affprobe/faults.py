"""Fault injection at write boundaries, for the reliability tests.

Every durable commit of the toolkit (a file or folder renamed into place, see
:func:`affprobe.io.commit`) is a *write boundary* and calls :func:`write_boundary` just before
the rename. Two environment variables drive it:

``AFFPROBE_FAULT=<what>@<n>``
    at the n-th boundary of the process (1-based), ``kill`` sends SIGKILL to the process (as a
    crash or ``kill -9`` would), ``enospc`` raises ``OSError(ENOSPC)`` (a full disk) and
    ``eacces`` raises ``OSError(EACCES)`` (a folder made read-only), naming the file.
    ``<what>@<pattern>`` (anything but a number after the ``@``) does it at the first boundary
    whose path matches the ``fnmatch`` pattern, e.g. ``kill@*/eval/seed43/summary.json``.
``AFFPROBE_FAULT_LOG=<file>``
    appends ``<n> <path>`` for every boundary, so a test can count a run's boundaries first.

Unset (the normal case), a boundary costs one dictionary lookup.
"""

from __future__ import annotations

import errno
import fnmatch
import os
import signal
import stat
from pathlib import Path

ENV = "AFFPROBE_FAULT"
LOG_ENV = "AFFPROBE_FAULT_LOG"
KINDS = ("kill", "enospc", "eacces")
_count = 0


def parse_fault(spec: str) -> tuple[str, int | str]:
    """``"kill@3"`` -> ``("kill", 3)``, ``"kill@*/x.csv"`` -> ``("kill", "*/x.csv")``, with an
    error naming the variable."""
    kind, _, at = spec.partition("@")
    if kind not in KINDS or not at or (at.isdigit() and int(at) < 1):
        raise ValueError(f"{ENV}={spec!r}: expected <{'|'.join(KINDS)}>@<n>, n >= 1, or "
                         f"<{'|'.join(KINDS)}>@<path pattern>")
    return kind, int(at) if at.isdigit() else at


def write_boundary(path: str | os.PathLike[str]) -> None:
    """Count one write boundary (about to commit ``path``) and inject the fault asked for."""
    global _count
    spec, log = os.environ.get(ENV), os.environ.get(LOG_ENV)
    if not spec and not log:
        return
    _count += 1
    if log:
        with open(log, "a", encoding="utf-8") as fh:
            fh.write(f"{_count} {path}\n")
            fh.flush()
            if stat.S_ISREG(os.fstat(fh.fileno()).st_mode):  # a FIFO (a test's gate) has no fsync
                os.fsync(fh.fileno())
    if not spec:
        return
    kind, at = parse_fault(spec)
    if _count != at and not (isinstance(at, str) and fnmatch.fnmatch(str(path), at)):
        return
    if kind == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    code = errno.ENOSPC if kind == "enospc" else errno.EACCES
    raise OSError(code, os.strerror(code), str(Path(path)))


def reset() -> None:
    """Start counting boundaries from zero again (for a forked or re-used process)."""
    global _count
    _count = 0
