"""The output folders of the ``segment`` commands: ownership, the lock, leftovers of a kill.

Every command that writes a folder opens it with :func:`open_output`:
:func:`affprobe.runfolder.output_folder` (the folder records the command that made it in its
``run.json``; another command's folder, or a non-empty folder affprobe did not make, is
refused; an advisory lock keeps a second process out; the folder is checked for writability
before any model loads), then

- the temporary files a killed run of the same command left (``.<name>.<random>.tmp``, see
  :func:`affprobe.io.atomic_path`) are removed, under the lock, so no running command loses its
  own (a folder holding nothing else counts as empty);
- a folder this call created is removed again if the command fails before writing anything.

Example:
    >>> from affprobe.runfolder import mark_folder
    >>> with open_output(seg_out / "eval", EVAL) as out:
    ...     _ = mark_folder(out, EVAL, {"split": "test"})
    >>> _ = (seg_out / "eval" / ".per_image.csv.x1.tmp").write_text("half")   # a killed write
    >>> with open_output(seg_out / "eval", EVAL):
    ...     pass
    >>> sorted(p.name for p in (seg_out / "eval").iterdir())
    ['.affprobe.lock', 'run.json']
    >>> with open_output(seg_out / "eval", PREDICT):
    ...     pass
    Traceback (most recent call last):
    ...
    affprobe.errors.FolderOwnershipError: output folder .../eval was made by `segment eval`; ...
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

from affprobe.runfolder import LOCK_FILE, output_folder, remove_temporaries

#: The ``run.json`` kinds of the segmentation half's output folders.
TRAIN = "segment train"
EVAL = "segment eval"
PREDICT = "segment predict"
REPORT = "segment report"
NORMALS = "segment normals"
PROTOCOL = "segment run"


@contextlib.contextmanager
def open_output(folder: str | os.PathLike[str], kind: str) -> Iterator[Path]:
    """Open ``folder`` as the output of a ``kind`` command for the block (see the module)."""
    folder = Path(folder).expanduser()
    created = not folder.exists()
    try:
        with output_folder(folder, kind) as out:
            remove_temporaries(out)
            yield out
    except BaseException:
        if created and folder.is_dir() and {p.name for p in folder.iterdir()} <= {LOCK_FILE}:
            shutil.rmtree(folder, ignore_errors=True)
        raise
