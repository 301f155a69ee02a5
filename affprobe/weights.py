"""Weights read with one contract: a damaged file is a ``CorruptFileError`` naming it, and
pickled weights load only when asked for.

:func:`load_safetensors` and :func:`safetensors_metadata` read a file directly;
:func:`loading_weights` wraps a library's loader (``transformers``' ``from_pretrained``) so the
file it could not read is named the same way. Safetensors reports every damaged file (truncated,
zeroed, not safetensors at all) as its own ``SafetensorError``; the message keeps its first
sentence and adds what to do.

Pickled weights (``.bin``, ``.pt``, ``.pth``, ``.ckpt``, ``.pkl``: ``torch.save`` files) can run
code when they are loaded. One rule holds for every loader of a checkpoint a user names (a VLA,
a backbone, a control's weights): such a file is read only with ``allow_pickle=True`` (the
commands' ``--allow-pickle``), and then through ``torch.load(weights_only=True)``;
otherwise one line names the file and the flag (:class:`~affprobe.errors.PickleRefusedError`).
:func:`weight_files` applies the rule to a checkpoint folder (safetensors first),
:func:`check_pickle` to given files and :func:`load_pickled` loads one. A file that holds more
than tensors is refused by name with what it holds; no message ever suggests
``weights_only=False``. (Files a run writes for itself, such as a training state, are checked by
their SHA-256 instead and need no flag.)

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
import pickle
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from safetensors import SafetensorError, safe_open

from affprobe.errors import CorruptFileError, PickleRefusedError
from affprobe.io import existing_file

#: Suffixes of pickled weight files.
PICKLED_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl")
#: The flag of every command that may read pickled weights.
PICKLE_FLAG = "--allow-pickle"
_GLOBAL = re.compile(r"Unsupported global: GLOBAL ([\w.]+)")


def error_reason(err: BaseException) -> str:
    """The informative part of a library's error message: its first line, first sentence (for
    an unpickling error, what the file holds that is not a tensor)."""
    text = str(err).strip()
    if isinstance(err, pickle.UnpicklingError) or "weights_only" in text:
        found = _GLOBAL.search(text)
        return (f"it holds {found.group(1)}, not only tensors" if found
                else "it holds more than tensors, or is damaged")
    return text.splitlines()[0].split(". ")[0] if text else type(err).__name__


def _damaged(path: Path, err: BaseException, fix: str) -> CorruptFileError:
    return CorruptFileError(f"{path}: not a complete safetensors file ({error_reason(err)}); "
                            f"{fix}")


def _existing(path: str | os.PathLike[str]) -> Path:
    return existing_file(path, f"missing weights file {Path(path)}", "a weights file")


def is_pickled(path: str | os.PathLike[str]) -> bool:
    """True for a pickled weights file (by its suffix, :data:`PICKLED_SUFFIXES`)."""
    return Path(path).suffix in PICKLED_SUFFIXES


def check_pickle(files: Iterable[str | os.PathLike[str]], allow_pickle: bool, *,
                 where: str | os.PathLike[str] | None = None) -> None:
    """Refuse pickled weight files unless ``allow_pickle``: one line naming them (or the folder
    ``where`` that holds only them) and :data:`PICKLE_FLAG`."""
    pickled = [Path(f) for f in files if is_pickled(f)]
    if not pickled or allow_pickle:
        return
    names = ", ".join(p.name for p in pickled)
    head = (f"{where} holds only pickled weights ({names})" if where is not None
            else f"{', '.join(str(p) for p in pickled)}: pickled weights")
    raise PickleRefusedError(f"{head}, which can run arbitrary code when loaded; pass "
                             f"{PICKLE_FLAG} (allow_pickle=True) if you trust it, or convert it "
                             "to safetensors")


def weight_files(folder: str | os.PathLike[str], allow_pickle: bool = False) -> list[Path]:
    """The weight files of a checkpoint folder: its safetensors, or else its pickled files if
    ``allow_pickle`` (:func:`check_pickle`); a folder with neither is named."""
    folder = Path(folder)
    safetensors = sorted(folder.glob("*.safetensors"))
    if safetensors:
        return safetensors
    pickled = sorted(p for p in folder.iterdir() if is_pickled(p))
    if not pickled:
        raise FileNotFoundError(f"{folder}: no weight files (*.safetensors) found")
    check_pickle(pickled, allow_pickle, where=folder)
    return pickled


def load_pickled(path: str | os.PathLike[str], *, allow_pickle: bool, fix: str) -> Any:
    """A pickled weights file, read with ``torch.load(weights_only=True)`` on the CPU if
    ``allow_pickle`` (else refused, :func:`check_pickle`); a damaged file, or one that holds
    more than tensors, is a ``CorruptFileError`` naming it and ``fix``."""
    import torch

    path = _existing(path)
    check_pickle([path], allow_pickle)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as err:
        raise CorruptFileError(f"{path}: cannot load the pickled weights ({error_reason(err)}); "
                               f"{fix}") from None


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

    Safetensors' own error, torch's unpickling error, or the ``OSError`` without an errno that
    ``transformers`` raises for a weight file it cannot read, becomes ``CorruptFileError("<where>:
    cannot load <what> (<reason>); <fix>")``; anything else passes unchanged.
    """
    try:
        yield
    except (SafetensorError, OSError, pickle.UnpicklingError) as err:
        if isinstance(err, OSError) and err.errno is not None:
            raise
        raise CorruptFileError(f"{where}: cannot load {what} ({error_reason(err)}); {fix}"
                               ) from None
