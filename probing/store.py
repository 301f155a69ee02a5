"""The activation store: what ``probe extract`` writes and ``probe sweep`` reads.

A store folder holds ``manifest.json`` (model, hashes, versions, conditions, layer convention),
``index.csv`` (one row per sample, columns :data:`INDEX_COLUMNS`) and one
``<condition>.safetensors`` per condition: a tensor ``states`` of shape ``[N, L+1, d]``, rows in
index order. ``docs/store-format.md`` describes every field and how to read a store without this
package.

``probe extract`` writes stores without holding a condition's tensor in memory: chunk files are
memory-mapped (:func:`memmap_states`) and streamed into the final files (:func:`write_states`),
whose size and SHA-256 are computed while they are written and recorded in the manifest
(``files``). :meth:`Store.read_states` checks a states file in the pass that reads it (how the
sweep reads), :meth:`Store.verify` checks files in a pass of their own. The manifest
carries its own digest (``record_sha256``, :mod:`probing.record_checks`) and is checked as a whole
when the store opens (:func:`check_manifest`): the JSON type of every entry, the seal, a
``files`` entry for exactly the index and each condition's file, and the folder's states files
exactly those of its conditions.

Example:
    >>> store = open_store(tiny_store.path)
    >>> store.model, store.conditions
    ('tiny', ['full', 'instruction_only', 'image_only'])
    >>> store.states("full").shape == (len(store.index), store.manifest["num_layers"], 64)
    True
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from affprobe.errors import CorruptFileError
from affprobe.io import atomic_path, read_json, write_json
from probing.record_checks import SEAL_KEY, check_seal, check_types, seal
from probing.samples import CONDITIONS, OPTIONAL_CONDITIONS, check_condition
from probing.vocab import missing_input
from prompts.splits import is_paper_index, label_ids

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
#: The columns every index has; a concept set's index (:mod:`prompts.concepts`) has them, its
#: label ``<name>`` and ``<name>_id``, and its kept columns, in the order ``probe extract`` wrote.
CORE_INDEX_COLUMNS: tuple[str, ...] = ("sample_id", "instruction_id", "object", "image_path",
                                       "instruction")
#: Manifest keys naming the sample set: stores swept (or reported) together must agree on them.
SAMPLE_SET_KEYS: tuple[str, ...] = ("prompt_set_hash", "image_set_hash")
STATES_KEY = "states"
#: Manifest key: ``{file name: {"bytes": size, "sha256": hex digest}}`` of the index and states.
FILES_KEY = "files"
INDEX_FILE = "index.csv"
MANIFEST_FILE = "manifest.json"
#: Manifest entries its seal (``record_sha256``) leaves out: the time the store was completed,
#: so two extractions of the same states carry the same seal.
UNSEALED_KEYS: tuple[str, ...] = ("created",)
#: The JSON type of every manifest entry the toolkit reads (each may be absent but ``model`` and
#: ``conditions``; ``float`` accepts integers).
MANIFEST_TYPES: dict[str, type | tuple[type, ...]] = {
    "model": str, "conditions": list, FILES_KEY: dict, SEAL_KEY: str, "created": str,
    "model_path": str, "processor_path": str, "config_hash": str, "weights_fingerprint": str,
    "versions": dict, "prompt_set_hash": str, "image_set_hash": str, "pooling": str,
    "layer_convention": str, "num_layers": int, "hidden_size": int, "dtype": str,
    "model_dtype": str, "num_samples": int, "instruction_transform": str,
    "image_transform": (dict, str), "mismatch": dict, "engine": str, "prompt_format": str,
    "templates": dict,
}
_BLOCK = 1 << 20
_REEXTRACT = "run the same `probe extract` again with --no-resume to re-extract the store"
_REMAKE = "delete the store folder and run the same `probe extract` again"
_HEX = frozenset("0123456789abcdef")


class Digest:
    """Size and SHA-256 of bytes seen in order: ``update(block)``, then :meth:`record`."""

    def __init__(self) -> None:
        self._hash = hashlib.sha256()
        self.size = 0

    def update(self, data: bytes | np.ndarray) -> None:
        self._hash.update(data)
        self.size += len(data)

    def record(self) -> dict[str, Any]:
        """The manifest entry: ``{"bytes": size, "sha256": hex digest}``."""
        return {"bytes": self.size, "sha256": self._hash.hexdigest()}


def data_record(data: bytes) -> dict[str, Any]:
    """``{"bytes", "sha256"}`` of bytes about to be written."""
    digest = Digest()
    digest.update(data)
    return digest.record()


def file_record(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``{"bytes", "sha256"}`` of a file, read in 1-MiB blocks."""
    digest = Digest()
    with open(path, "rb") as fh:
        while block := fh.read(_BLOCK):
            digest.update(block)
    return digest.record()


def _fix(name: str) -> str:
    """What to do about a damaged store file."""
    if name.endswith(".safetensors"):
        return ("delete it and run the same `probe extract` again: it recomputes that condition "
                "alone")
    return _REEXTRACT


def check_record(path: Path, actual: Mapping[str, Any], expected: Mapping[str, Any],
                 recorded_in: Path, fix: str) -> None:
    """Refuse ``path`` unless its ``actual`` size (and SHA-256, if given) are the ``expected``
    ones that ``recorded_in`` records; the error names the file and ``fix``."""
    if actual["bytes"] != expected.get("bytes"):
        raise CorruptFileError(
            f"{path} holds {actual['bytes']} bytes, {recorded_in} records {expected.get('bytes')}: "
            f"the file is truncated or damaged; {fix}"
        )
    if "sha256" in actual and actual["sha256"] != expected.get("sha256"):
        raise CorruptFileError(
            f"{path}: its SHA-256 differs from the one {recorded_in} records: the file is damaged "
            f"or was altered; {fix}"
        )


def seal_manifest(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """``manifest`` with its digest of itself (``record_sha256``, all but :data:`UNSEALED_KEYS`)."""
    return seal(manifest, exclude=UNSEALED_KEYS)


def owned_files(conditions: Iterable[str]) -> list[str]:
    """The files a store's manifest describes: ``index.csv`` and each condition's states."""
    return [INDEX_FILE, *(f"{c}.safetensors" for c in conditions)]


def check_manifest(manifest: Any, file: Path) -> dict[str, Any]:
    """``manifest`` (read from ``file``) checked as a whole; returns it.

    Every entry the toolkit reads has its JSON type; ``conditions`` lists known conditions
    once each. A manifest recording digests (``files`` or ``record_sha256``: every store that
    ``probe extract`` or :func:`save_store` writes) must record both, its seal must match its
    entries, and ``files`` must hold a size and SHA-256 for exactly :func:`owned_files`. A
    manifest recording neither (a store written by another tool) gets no digest checks.
    Raises ``CorruptFileError`` naming the file and the entry.
    """
    check_types(manifest, MANIFEST_TYPES, file, fix=_REMAKE, required=("model", "conditions"),
                each={"conditions": str})
    conditions = manifest["conditions"]
    known = CONDITIONS + OPTIONAL_CONDITIONS
    for i, condition in enumerate(conditions):
        if condition not in known or conditions.index(condition) != i:
            raise CorruptFileError(f"{file}: conditions[{i}] is {condition!r}; expected each of "
                                   f"{', '.join(known)} at most once; {_REMAKE}")
    if FILES_KEY not in manifest and SEAL_KEY not in manifest:
        return manifest
    check_seal(manifest, file, fix=_REMAKE, exclude=UNSEALED_KEYS)
    if FILES_KEY not in manifest:
        raise CorruptFileError(f"{file}: records no {FILES_KEY!r} (the size and SHA-256 of each "
                               f"file); {_REMAKE}")
    files, owned = manifest[FILES_KEY], owned_files(conditions)
    for name in owned:
        if name not in files:
            raise CorruptFileError(f"{file}: {FILES_KEY!r} has no entry for {name}; {_REMAKE}")
    for name, record in files.items():
        if name not in owned:
            raise CorruptFileError(f"{file}: {FILES_KEY!r} lists {name}, which is neither "
                                   f"{INDEX_FILE} nor the file of a condition it lists "
                                   f"({', '.join(conditions)}); {_REMAKE}")
        check_types(manifest, {"bytes": int, "sha256": str}, file, fix=_REMAKE,
                    required=("bytes", "sha256"), at=(FILES_KEY, name))
        digest = record["sha256"]
        if record["bytes"] < 0 or len(digest) != 64 or not set(digest) <= _HEX:
            raise CorruptFileError(f"{file}: {FILES_KEY}[{name!r}] is {record}; expected a size "
                                   f">= 0 and a hex SHA-256; {_REMAKE}")
    return manifest


def check_listing(path: Path, conditions: Sequence[str]) -> None:
    """The states files in ``path`` are exactly those of ``conditions``: a listed one missing,
    or one the manifest does not list, is an error naming it."""
    manifest = path / MANIFEST_FILE
    listed = {f"{c}.safetensors": c for c in conditions}
    for name, condition in listed.items():
        if not (path / name).is_file():
            raise CorruptFileError(
                f"{path / name} is missing: {manifest} lists condition {condition!r}; run the "
                "same `probe extract` again: it recomputes that condition alone")
    present = sorted(p.name for p in path.iterdir() if p.name.endswith(".safetensors"))
    for name in present:
        if name not in listed:
            unfinished = (path / ".partial").is_dir()
            fix = ("an extraction into this store did not finish: run the same `probe extract` "
                   "again" if unfinished else "remove it, or extract its condition into the "
                   "store with `probe extract --conditions`")
            raise CorruptFileError(f"{path / name}: a states file {manifest} does not list (its "
                                   f"conditions: {', '.join(conditions) or 'none'}); {fix}")


@dataclass
class Store:
    """A store opened for reading. ``states(condition)`` loads one condition's tensor."""

    path: Path
    manifest: dict[str, Any]
    index: pd.DataFrame

    @property
    def conditions(self) -> list[str]:
        """The conditions the manifest lists (:func:`open_store` checked their files exist)."""
        return list(self.manifest["conditions"])

    @property
    def digest(self) -> str | None:
        """The manifest's digest of itself (``record_sha256``), which covers the size and
        SHA-256 of every file; None for a store written without digests."""
        return self.manifest.get(SEAL_KEY)

    @property
    def model(self) -> str:
        return str(self.manifest["model"])

    def states_file(self, condition: str) -> Path:
        """The file holding one condition's states (an error if the store has none)."""
        check_condition(condition)
        file = self.path / f"{condition}.safetensors"
        if not file.exists():
            raise FileNotFoundError(
                f"{file}: no states for condition {condition!r}; this store has {self.conditions}"
            )
        return file

    def states(self, condition: str) -> np.ndarray:
        """The ``[N, L+1, d]`` states of one condition, as stored (float32 or float16)."""
        return np.array(memmap_states(self.states_file(condition)))

    def read_states(self, condition: str) -> np.ndarray:
        """:meth:`states`, checked as it is read: one pass over the file hashes its bytes and
        refuses it (``CorruptFileError`` naming it) unless they have the size and SHA-256 the
        manifest records, what :meth:`verify` checks in a pass of its own (only the structure,
        for a store whose manifest records none)."""
        file = self.states_file(condition)
        records = self.manifest.get(FILES_KEY)
        record = None if records is None else records[file.name]
        return read_states(file, record, self.path / MANIFEST_FILE)

    def describe(self) -> str:
        """One line: the folder, its conditions, ``samples x layers x width``, the dtype, the
        pooling and the model (what ``probe extract`` prints)."""
        m = self.manifest
        shape = f"{len(self.index)} x {m['num_layers']} x {m['hidden_size']}"
        return (f"{self.path}: {', '.join(self.conditions)} ({shape}, {m['dtype']}, "
                f"{m['pooling']} token) from {m['model']}")

    def verify(self, conditions: Iterable[str] | None = None) -> None:
        """Check the index and the states files of ``conditions`` (default: all) against the
        sizes and SHA-256 digests the manifest records; a store whose manifest records none (one
        written by another tool, :func:`check_manifest`) gets the structural check of
        :func:`memmap_states` only.

        Raises ``CorruptFileError`` naming the first damaged file and what to do.
        """
        names = owned_files(self.conditions if conditions is None else conditions)
        records = self.manifest.get(FILES_KEY)
        for name in names:
            if records is not None:
                check_record(self.path / name, file_record(self.path / name), records[name],
                             self.path / MANIFEST_FILE, _fix(name))
            elif name.endswith(".safetensors"):
                memmap_states(self.path / name)


def open_store(path: str | os.PathLike[str]) -> Store:
    """Open a store folder: its manifest and index must be present and readable, the manifest
    whole (:func:`check_manifest`), the states files exactly those of its conditions
    (:func:`check_listing`), and every file the manifest records must have the recorded size (a
    cheap check; :meth:`Store.verify` also compares the digests)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(missing_input(path, "activation store", "probe extract --out"))
    manifest_file, index_file = path / MANIFEST_FILE, path / INDEX_FILE
    for file in (manifest_file, index_file):
        if not file.exists():
            raise FileNotFoundError(f"{file} is missing: {path} is not a complete activation store")
    manifest = check_manifest(read_json(manifest_file, fix=_REMAKE), manifest_file)
    check_listing(path, manifest["conditions"])
    for name, record in manifest.get(FILES_KEY, {}).items():
        size = {"bytes": (path / name).stat().st_size}
        check_record(path / name, size, record, manifest_file, _fix(name))
    try:
        index = pd.read_csv(index_file, keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
        raise CorruptFileError(f"{index_file}: not a readable CSV file ({err}); "
                               f"{_REEXTRACT}") from None
    check_index_columns(index, index_file)
    return Store(path=path, manifest=manifest, index=index)


def check_index_columns(index: pd.DataFrame, where: str | os.PathLike[str]) -> None:
    """Refuse an index without the columns every index has or without one label (``X`` and
    ``X_id``, :func:`prompts.splits.label_column`), naming ``where``."""
    missing = [c for c in CORE_INDEX_COLUMNS if c not in index.columns]
    if missing:
        raise ValueError(f"{where}: missing columns {missing}; expected {list(INDEX_COLUMNS)} "
                         "(or a concept set's: the label X and X_id in place of affordance, "
                         "affordance_id and phrasing)")
    try:
        label_ids(index)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None


def index_columns(index: pd.DataFrame) -> list[str]:
    """The columns ``index.csv`` keeps: on the paper's layout :data:`INDEX_COLUMNS` and the
    optional ones present; a concept set's index whole, in its order."""
    if is_paper_index(index):
        missing = [c for c in INDEX_COLUMNS if c not in index.columns]
        if missing:
            raise ValueError(f"index is missing columns {missing}")
        return list(INDEX_COLUMNS) + [c for c in OPTIONAL_INDEX_COLUMNS if c in index.columns]
    check_index_columns(index, "index")
    return list(index.columns)


def save_store(
    path: str | os.PathLike[str],
    manifest: Mapping[str, Any],
    index: pd.DataFrame,
    states: Mapping[str, np.ndarray],
) -> Store:
    """Write a complete store at once (each file atomically). Used for small or synthetic stores.

    ``manifest`` must name at least ``model``; ``conditions`` and ``files`` (sizes and digests)
    are filled from ``states`` and ``index``, and the manifest is sealed (:func:`seal_manifest`).
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    n = len(index)
    for condition, array in states.items():
        check_condition(condition)
        if array.ndim != 3 or array.shape[0] != n:
            raise ValueError(
                f"states[{condition!r}] has shape {array.shape}; expected [N={n}, L+1, d]"
            )
    files = {}
    for condition, array in states.items():
        name = f"{condition}.safetensors"
        files[name] = write_states(path / name, [array], array.shape, array.dtype)
    files[INDEX_FILE] = write_index(path / INDEX_FILE, index.loc[:, index_columns(index)])
    full_manifest = {"conditions": list(states), **dict(manifest), FILES_KEY: files}
    write_json(path / MANIFEST_FILE, seal_manifest(full_manifest))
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
    tensor in memory, and appears atomically. Returns its manifest entry (``{"bytes",
    "sha256"}``), computed from the bytes as they are written.
    """
    dtype = np.dtype(dtype)
    header = _states_header(tuple(shape), dtype, metadata)
    digest = Digest()
    rows = 0
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:

        def write(data: bytes | np.ndarray) -> None:
            fh.write(data)
            digest.update(data)

        write(header)
        for block in blocks:
            if block.dtype != dtype or tuple(block.shape[1:]) != tuple(shape[1:]):
                raise ValueError(
                    f"{path}: block of dtype {block.dtype} and shape {block.shape} does not fit "
                    f"states of dtype {dtype} and shape {tuple(shape)}"
                )
            write(np.ascontiguousarray(block).reshape(-1).view(np.uint8))
            rows += block.shape[0]
        if rows != shape[0]:
            raise ValueError(f"{path}: got {rows} rows, expected {shape[0]}")
    return digest.record()


def _read_header(path: Path) -> tuple[dict[str, Any], int]:
    with open(path, "rb") as fh:
        raw = fh.read(8)
        if len(raw) < 8:
            raise CorruptFileError(f"{path}: not a safetensors file (truncated); {_fix(path.name)}")
        (length,) = struct.unpack("<Q", raw)
        try:
            header = json.loads(fh.read(min(length, 100_000_000)))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise CorruptFileError(
                f"{path}: not a safetensors file ({err}); {_fix(path.name)}"
            ) from None
    if not isinstance(header, dict):
        raise CorruptFileError(f"{path}: not a safetensors file; {_fix(path.name)}")
    return header, 8 + length


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors file, reading only its header."""
    header, _ = _read_header(Path(path))
    return dict(header.get("__metadata__", {}))


#: Bytes per read of :func:`read_states`: hashed while still in cache.
_READ_BLOCK = 8 << 20


def read_states(path: str | os.PathLike[str], record: Mapping[str, Any] | None = None,
                recorded_in: Path | None = None) -> np.ndarray:
    """The ``states`` tensor of a safetensors file read into memory (its header checked as by
    :func:`memmap_states`). With ``record`` (the file's manifest entry, ``{"bytes", "sha256"}``,
    from ``recorded_in``) every byte is hashed as it is read, in the same pass, and the file is
    refused (``CorruptFileError`` naming it) unless it matches: no states of a damaged file
    reach the caller. A second thread hashes each block while the next one is read (both
    release the GIL)."""
    path = Path(path)
    layout = memmap_states(path)  # the header's checks; maps, reads no data
    states, offset = np.empty(layout.shape, layout.dtype), layout.offset
    del layout
    digest = Digest()
    data = memoryview(states.reshape(-1).view(np.uint8))
    with open(path, "rb") as fh, ThreadPoolExecutor(1) as hasher:
        digest.update(fh.read(offset))
        hashed = hasher.submit(lambda: None)
        for lo in range(0, len(data), _READ_BLOCK):
            block = data[lo : lo + _READ_BLOCK]
            if fh.readinto(block) != len(block):
                raise CorruptFileError(f"{path}: shorter than its header describes (changed "
                                       f"while read?); {_fix(path.name)}")
            hashed.result()  # the blocks are hashed in order
            hashed = hasher.submit(digest.update, block)
        hashed.result()
        digest.update(fh.read())
    if record is not None:
        check_record(path, digest.record(), record, recorded_in or path.parent, _fix(path.name))
    return states


def memmap_states(path: str | os.PathLike[str], mode: str = "r") -> np.ndarray:
    """The ``states`` tensor of a safetensors file as a memory map (no copy): read-only, or
    with ``mode="c"`` copy-on-write (writable in memory, the file never changes)."""
    path = Path(path)
    header, data_start = _read_header(path)
    info = header.get(STATES_KEY)
    if not isinstance(info, dict) or info.get("dtype") not in _NUMPY_DTYPES:
        raise CorruptFileError(
            f"{path}: no float32/float16 tensor {STATES_KEY!r}; {_fix(path.name)}"
        )
    dtype = np.dtype(_NUMPY_DTYPES[info["dtype"]])
    try:
        shape = tuple(int(x) for x in info["shape"])
        begin, end = (int(x) for x in info["data_offsets"])
    except (KeyError, TypeError, ValueError):
        raise CorruptFileError(f"{path}: a malformed safetensors header; "
                               f"{_fix(path.name)}") from None
    size, needed = path.stat().st_size, data_start + end
    if end - begin != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize or size != needed:
        raise CorruptFileError(
            f"{path} holds {size} bytes, its header describes {needed}: the file is truncated "
            f"or damaged; {_fix(path.name)}"
        )
    return np.memmap(path, dtype=dtype, mode=mode, offset=data_start + begin, shape=shape)


def write_index(path: str | os.PathLike[str], index: pd.DataFrame) -> dict[str, Any]:
    """Write ``index.csv`` atomically, the columns :func:`index_columns` keeps. Returns its
    manifest entry (``{"bytes", "sha256"}``)."""
    frame = index.loc[:, index_columns(index)]
    data = frame.to_csv(index=False, lineterminator="\n").encode("utf-8")
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return data_record(data)
