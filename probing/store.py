"""The activation store: what ``probe extract`` writes and ``probe sweep`` reads.

A store folder holds ``manifest.json`` (model, hashes, versions, conditions, layer convention),
``index.csv`` (one row per sample, columns :data:`INDEX_COLUMNS`) and one
``<condition>.safetensors`` per condition: a tensor ``states`` of shape ``[N, L+1, d]``, rows in
index order. ``docs/store-format.md`` describes every field and how to read a store without this
package.

``probe extract`` writes stores without holding a condition's tensor in memory: chunk files are
memory-mapped (:func:`memmap_states`) and streamed into the final files (:func:`write_states`).

Example:
    >>> store = open_store(tiny_store.path)
    >>> store.model, store.conditions
    ('tiny', ['full', 'instruction_only', 'image_only'])
    >>> store.states("full").shape == (len(store.index), store.manifest["num_layers"], 64)
    True
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from affprobe.io import atomic_path, write_json
from probing.samples import check_condition

INDEX_COLUMNS: tuple[str, ...] = (
    "sample_id",
    "instruction_id",
    "phrasing",
    "object",
    "affordance",
    "affordance_id",
    "image_path",
    "instruction",
)
#: Index columns written by ``probe extract`` beyond the required ones.
OPTIONAL_INDEX_COLUMNS: tuple[str, ...] = ("mismatched_image_path",)
#: Manifest keys naming the sample set: stores swept (or reported) together must agree on them.
SAMPLE_SET_KEYS: tuple[str, ...] = ("prompt_set_hash", "image_set_hash")
STATES_KEY = "states"


@dataclass
class Store:
    """A store opened for reading. ``states(condition)`` loads one condition's tensor."""

    path: Path
    manifest: dict[str, Any]
    index: pd.DataFrame

    @property
    def conditions(self) -> list[str]:
        return [c for c in self.manifest["conditions"] if (self.path / f"{c}.safetensors").exists()]

    @property
    def model(self) -> str:
        return str(self.manifest["model"])

    def states(self, condition: str) -> np.ndarray:
        """The ``[N, L+1, d]`` states of one condition, as stored (float32 or float16)."""
        from safetensors.numpy import load_file

        check_condition(condition)
        file = self.path / f"{condition}.safetensors"
        if not file.exists():
            raise FileNotFoundError(
                f"{file}: no states for condition {condition!r}; this store has {self.conditions}"
            )
        return load_file(file)[STATES_KEY]


def open_store(path: str | os.PathLike[str]) -> Store:
    """Open a store folder, checking that its manifest and index are present and consistent."""
    path = Path(path)
    manifest_file, index_file = path / "manifest.json", path / "index.csv"
    for file in (manifest_file, index_file):
        if not file.exists():
            raise FileNotFoundError(f"{file} is missing: {path} is not a complete activation store")
    try:
        manifest = json.loads(manifest_file.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"{manifest_file}: not valid JSON ({err})") from None
    index = pd.read_csv(index_file, keep_default_na=False)
    missing = [c for c in INDEX_COLUMNS if c not in index.columns]
    if missing:
        raise ValueError(f"{index_file}: missing columns {missing}; expected {list(INDEX_COLUMNS)}")
    return Store(path=path, manifest=manifest, index=index)


def save_store(
    path: str | os.PathLike[str],
    manifest: Mapping[str, Any],
    index: pd.DataFrame,
    states: Mapping[str, np.ndarray],
) -> Store:
    """Write a complete store at once (each file atomically). Used for small or synthetic stores.

    ``manifest`` must name at least ``model``; ``conditions`` is filled from ``states``.
    """
    from safetensors.numpy import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    n = len(index)
    for condition, array in states.items():
        check_condition(condition)
        if array.ndim != 3 or array.shape[0] != n:
            raise ValueError(
                f"states[{condition!r}] has shape {array.shape}; expected [N={n}, L+1, d]"
            )
        with atomic_path(path / f"{condition}.safetensors") as tmp:
            save_file({STATES_KEY: np.ascontiguousarray(array)}, str(tmp))
    with atomic_path(path / "index.csv") as tmp:
        index.loc[:, list(INDEX_COLUMNS)].to_csv(tmp, index=False)
    full_manifest = {"conditions": list(states), **dict(manifest)}
    write_json(path / "manifest.json", full_manifest)
    return open_store(path)


# --- Streaming writes: what ``probe extract`` uses so memory does not grow with N ------------

_SAFETENSORS_DTYPES: dict[str, str] = {"float32": "F32", "float16": "F16"}
_NUMPY_DTYPES: dict[str, str] = {v: k for k, v in _SAFETENSORS_DTYPES.items()}


def _states_header(shape: tuple[int, ...], dtype: np.dtype, metadata: Mapping[str, str] | None):
    if dtype.name not in _SAFETENSORS_DTYPES:
        raise ValueError(f"states dtype {dtype.name} not storable; expected float32 or float16")
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    header: dict[str, Any] = {"__metadata__": dict(metadata)} if metadata else {}
    header[STATES_KEY] = {
        "dtype": _SAFETENSORS_DTYPES[dtype.name],
        "shape": [int(x) for x in shape],
        "data_offsets": [0, nbytes],
    }
    text = json.dumps(header, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text


def write_states(
    path: str | os.PathLike[str],
    blocks: Iterable[np.ndarray],
    shape: tuple[int, ...],
    dtype: str | np.dtype = "float32",
    metadata: Mapping[str, str] | None = None,
) -> Path:
    """Stream row blocks into a safetensors file holding one tensor ``states`` of ``shape``.

    ``blocks`` yields arrays of shape ``[k, *shape[1:]]`` whose rows, concatenated, are the
    tensor. The file is the one ``safetensors.numpy.save_file`` writes, built without holding the
    tensor in memory, and appears atomically.
    """
    dtype = np.dtype(dtype)
    header = _states_header(tuple(shape), dtype, metadata)
    rows = 0
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(header)
        for block in blocks:
            if block.dtype != dtype or tuple(block.shape[1:]) != tuple(shape[1:]):
                raise ValueError(
                    f"{path}: block of dtype {block.dtype} and shape {block.shape} does not fit "
                    f"states of dtype {dtype} and shape {tuple(shape)}"
                )
            fh.write(np.ascontiguousarray(block).tobytes())
            rows += block.shape[0]
        if rows != shape[0]:
            raise ValueError(f"{path}: got {rows} rows, expected {shape[0]}")
    return Path(path)


def _read_header(path: Path) -> tuple[dict[str, Any], int]:
    with open(path, "rb") as fh:
        raw = fh.read(8)
        if len(raw) < 8:
            raise ValueError(f"{path}: not a safetensors file (truncated)")
        (length,) = struct.unpack("<Q", raw)
        try:
            return json.loads(fh.read(length)), 8 + length
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path}: not a safetensors file ({err})") from None


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors file, reading only its header."""
    header, _ = _read_header(Path(path))
    return dict(header.get("__metadata__", {}))


def memmap_states(path: str | os.PathLike[str], mode: str = "r") -> np.ndarray:
    """The ``states`` tensor of a safetensors file as a memory map (no copy): read-only, or
    with ``mode="c"`` copy-on-write (writable in memory, the file never changes)."""
    path = Path(path)
    header, data_start = _read_header(path)
    info = header.get(STATES_KEY)
    if info is None or info.get("dtype") not in _NUMPY_DTYPES:
        raise ValueError(f"{path}: no float32/float16 tensor {STATES_KEY!r}")
    return np.memmap(
        path,
        dtype=np.dtype(_NUMPY_DTYPES[info["dtype"]]),
        mode=mode,
        offset=data_start + int(info["data_offsets"][0]),
        shape=tuple(info["shape"]),
    )


def write_index(path: str | os.PathLike[str], index: pd.DataFrame) -> Path:
    """Write ``index.csv`` atomically: the required columns, then any optional ones present."""
    columns = list(INDEX_COLUMNS) + [c for c in OPTIONAL_INDEX_COLUMNS if c in index.columns]
    missing = [c for c in INDEX_COLUMNS if c not in index.columns]
    if missing:
        raise ValueError(f"index is missing columns {missing}")
    with atomic_path(path) as tmp:
        index.loc[:, columns].to_csv(tmp, index=False)
    return Path(path)
