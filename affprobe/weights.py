"""Safetensors weights read with one contract: a damaged file is a ``CorruptFileError`` naming it.

:func:`load_safetensors` and :func:`safetensors_metadata` read a file directly;
:func:`loading_weights` wraps a library's loader (``transformers``' ``from_pretrained``) so the
file it could not read is named the same way. Safetensors reports every damaged file (truncated,
zeroed, not safetensors at all) as its own ``SafetensorError``; the message keeps its first
sentence and adds what to do.

Example:
    >>> _ = (scratch / "half.safetensors").write_bytes(b"\\x10\\x00\\x00")
    >>> load_safetensors(scratch / "half.safetensors", fix="restore it")
    Traceback (most recent call last):
    ...
    affprobe.errors.CorruptFileError: .../half.safetensors: not a complete safetensors file ...
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from safetensors import SafetensorError, safe_open

from affprobe.errors import CorruptFileError


def error_reason(err: BaseException) -> str:
    """The informative part of a library's error message: its first line, first sentence."""
    text = str(err).strip()
    return text.splitlines()[0].split(". ")[0] if text else type(err).__name__


def _damaged(path: Path, err: BaseException, fix: str) -> CorruptFileError:
    return CorruptFileError(f"{path}: not a complete safetensors file ({error_reason(err)}); "
                            f"{fix}")


def _existing(path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing weights file {path}")
    return path


def safetensors_metadata(path: str | os.PathLike[str], *, fix: str) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors file (only its header is read)."""
    path = _existing(path)
    try:
        with safe_open(str(path), framework="numpy") as fh:
            return fh.metadata() or {}
    except SafetensorError as err:
        raise _damaged(path, err, fix) from None


def load_safetensors(path: str | os.PathLike[str], *, fix: str,
                     framework: str = "pt") -> dict[str, Any]:
    """Every tensor of a safetensors file, as torch tensors (``pt``) or numpy arrays (``numpy``)."""
    if framework == "pt":
        from safetensors.torch import load_file
    elif framework == "numpy":
        from safetensors.numpy import load_file
    else:
        raise ValueError(f"framework must be 'pt' or 'numpy', got {framework!r}")
    path = _existing(path)
    try:
        return load_file(str(path))
    except SafetensorError as err:
        raise _damaged(path, err, fix) from None


@contextlib.contextmanager
def loading_weights(where: str | os.PathLike[str], what: str, fix: str) -> Iterator[None]:
    """Name ``where`` when a library loader in the block cannot read its weights.

    Safetensors' own error, or the ``OSError`` without an errno that ``transformers`` raises
    for a weight file it cannot read, becomes ``CorruptFileError("<where>: cannot load <what>
    (<reason>); <fix>")``; anything else passes unchanged.
    """
    try:
        yield
    except (SafetensorError, OSError) as err:
        if isinstance(err, OSError) and err.errno is not None:
            raise
        raise CorruptFileError(f"{where}: cannot load {what} ({error_reason(err)}); {fix}"
                               ) from None
