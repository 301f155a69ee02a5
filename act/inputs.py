"""What ``affprobe act``'s answers depend on: checked before a model loads, recorded by content.

:func:`check_query_files` reads every image and depth file of the queries once, fully decoded
as answering will read them, and checks each depth has its image's size: a missing, corrupt or
mismatched file, or a folder where a file belongs, is one line naming the file (and its CSV
row) before the seconds of model loading.

:func:`input_record` is everything the answers depend on, by content: the SHA-256 of the
queries file and of each image and depth file; the router's ``router.json`` and
``weights.safetensors`` and the VLA's config hash and weights fingerprint the router was fitted
on (the loaded VLA must match them, :meth:`probing.router.Router.check_model`); the decoder
run's weights digest and config hash; the settings. Paths are recorded but not compared: the
files are named as the queries name them (relative to the CSV's folder), the parts by content,
so queries, models and output folder moved or copied together resume. :func:`first_change`
names the first difference between two records, so a resume whose inputs changed is refused by
name.

Example:
    >>> a = {"settings": {"models": {"tau": 0.5}}, "files": {"mug.png": "1a2b3c4d5e6f"}}
    >>> first_change(a, {**a, "settings": {"models": {"tau": 0.3}}})
    '--tau was 0.5, now 0.3'
    >>> first_change(a, {**a, "files": {"mug.png": "99aa00bb11cc"}})
    'mug.png, a file the queries name, changed (sha256 1a2b3c4d5e6f then, 99aa00bb11cc now)'
    >>> first_change(a, a) is None
    True
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from act.actor import router_record, segmenter_record
from affprobe.errors import AffprobeError, CorruptFileError
from affprobe.images import IMAGE_EXPECTED, read_depth_file, read_rgb
from affprobe.io import sha256_file, to_jsonable
from probing.router import ROUTER_FILE, WEIGHTS_FILE

#: What a depth file should be, for the error message.
DEPTH_EXPECTED = "a uint16 millimetre PNG or a float .npy [H, W] in metres"
#: Settings not compared on resume: the paths of the parts (compared by content instead, so a
#: moved or copied router, run or checkpoint resumes), whether a download is allowed and
#: whether progress bars show.
_UNCOMPARED = ("vla", "checkpoint", "router", "segmenter", "allow_download", "progress")
#: Entries of a record that say where a part is, for the messages; not compared.
_WHERE = ("folder", "file")


class InputsChangedError(AffprobeError):
    """An unfinished run's inputs (a model, a file or a setting) are not what they were."""


def check_input_file(path: str | os.PathLike[str], what: str, expected: str,
                     where: str = "") -> Path:
    """``path`` as a file that exists: a folder or a missing path is one line naming it."""
    path = Path(path)
    head = f"{where}: " if where else ""
    if path.is_dir():
        raise ValueError(f"{head}{what} {path} is a folder; expected {expected}")
    if not path.is_file():
        raise FileNotFoundError(f"{head}missing {what} {path}; expected {expected}")
    return path


def read_depth_input(path: str | os.PathLike[str]) -> np.ndarray:
    """A depth file in metres (:func:`affprobe.images.read_depth_file`); an unreadable one
    names the file and what was expected."""
    path = check_input_file(path, "depth file", DEPTH_EXPECTED)
    try:
        return read_depth_file(path)
    except (ValueError, EOFError) as err:  # numpy's .npy errors name no file
        if str(path) in str(err):
            raise
        raise CorruptFileError(f"corrupt depth file {path} ({err}); expected "
                               f"{DEPTH_EXPECTED}") from None


def check_query_inputs(image: Any, depth: Any, where: str = "") -> None:
    """An image file (and its depth file) readable and of the same size; errors name the file,
    prefixed with ``where`` (the queries file and row)."""
    head = f"{where}: " if where else ""
    try:
        rgb = read_rgb(check_input_file(image, "image", IMAGE_EXPECTED))
        if depth is None:
            return
        values = read_depth_input(depth)
    except ValueError as err:
        if not where:
            raise
        raise type(err)(f"{head}{err}") from None
    if values.shape != rgb.shape[:2]:
        raise ValueError(f"{head}depth file {depth} is {values.shape[1]}x{values.shape[0]} but "
                         f"image {image} is {rgb.shape[1]}x{rgb.shape[0]}; expected a depth "
                         "map of the image's size")


def check_query_files(queries: Sequence[Any], where: Callable[[int], str]) -> None:
    """:func:`check_query_inputs` for every query (``where(row)`` names its 1-based row); an
    image shared by several rows is read once."""
    seen: set[tuple[str, str | None]] = set()
    for row, query in enumerate(queries, start=1):
        key = (str(query.image), None if query.depth is None else str(query.depth))
        if key not in seen:
            check_query_inputs(query.image, query.depth, where(row))
            seen.add(key)


def query_file_errors(queries: Mapping[int, Any]) -> dict[int, str]:
    """What :func:`check_query_inputs` finds wrong with each query, by row (rows that pass are
    absent); each distinct (image, depth) pair is read once."""
    found: dict[tuple[str, str | None], str | None] = {}
    errors: dict[int, str] = {}
    for row, query in queries.items():
        key = (str(query.image), None if query.depth is None else str(query.depth))
        if key not in found:
            try:
                check_query_inputs(query.image, query.depth)
                found[key] = None
            except (ValueError, OSError) as err:  # a missing, corrupt or mismatched file
                found[key] = str(err)
        if found[key] is not None:
            errors[row] = str(found[key])
    return errors


def settings_record(config: Any) -> dict[str, Any]:
    """The settings an answer depends on: the config as JSON, but the parts' paths and
    ``allow_download``."""
    settings = to_jsonable(config)
    for section in (settings, settings.get("models", {})):
        for name in _UNCOMPARED:
            section.pop(name, None)
    return settings


def input_record(config: Any, queries_file: str | os.PathLike[str], queries: Sequence[Any],
                 router: Any) -> dict[str, Any]:
    """The contents a queries file's answers depend on (see the module docstring), as JSON;
    ``router`` is the loaded router of ``config.models.router``."""
    files: dict[str, str] = {}
    base = Path(queries_file).parent
    for query in queries:
        for path in (query.image, query.depth):
            name = None if path is None else _name(Path(path), base)
            if name is not None and name not in files:  # a missing file (a failed row): None
                files[name] = sha256_file(path) if Path(path).is_file() else None
    m = config.models
    record = {"queries": {"file": str(queries_file), "sha256": sha256_file(queries_file)},
              "router": router_record(m.router),
              "vla": {"config_hash": router.config_hash,
                      "weights_fingerprint": router.weights_fingerprint},
              "segmenter": segmenter_record(m.segmenter, m.weights),
              "files": files, "settings": settings_record(config)}
    return json.loads(json.dumps(to_jsonable(record)))


def _name(path: Path, base: Path) -> str:
    """A file as the queries name it: relative to their folder (a moved set of queries and
    files keeps its names)."""
    try:
        return path.relative_to(base).as_posix()
    except ValueError:  # an absolute path in the CSV
        return str(path)


def _flat(record: Any, path: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    """Every compared leaf of a record, by its key path (not the ``_WHERE`` entries)."""
    if not isinstance(record, dict):
        return {path: record}
    out: dict[tuple[str, ...], Any] = {}
    for key, value in record.items():
        if not (path and path[0] != "files" and key in _WHERE):
            out.update(_flat(value, (*path, str(key))))
    return out


def _short(value: Any) -> str:
    """A digest's first 12 characters, another value as it is."""
    return value[:12] if isinstance(value, str) and len(value) >= 12 else repr(value)


def _describe(path: tuple[str, ...], then: Any, now: Any, recorded: dict[str, Any]) -> str:
    """One difference, named for a user: the flag, the file or the model part that changed."""
    section, name = path[0], path[-1]
    change = f"({_short(then)} then, {_short(now)} now)"
    if section == "settings":
        return f"--{name.replace('_', '-')} was {then!r}, now {now!r}"
    if section == "files":
        if then is None or now is None:
            return f"the queries name other files ({name} {'added' if then is None else 'gone'})"
        return f"{name}, a file the queries name, changed (sha256 {change[1:]}"
    if section == "queries":
        return f"the queries file {recorded['queries'].get('file')} changed (sha256 {change[1:]}"
    if section == "vla":
        return f"the VLA the router was fitted on changed ({name} {change[1:]}"
    what = {"router": "the router", "segmenter": "the decoder run"}.get(section, section)
    folder = Path(str(recorded.get(section, {}).get("folder")))
    if name == "weights":
        return f"{what}'s weights were {then}, now {now}"
    if name == "weights_sha256":
        file = WEIGHTS_FILE if section == "router" else recorded[section].get("weights")
        return f"{what}'s {folder / str(file)} changed (sha256 {change[1:]}"
    if section == "router":
        return f"{what}'s {folder / ROUTER_FILE} changed (sha256 {change[1:]}"
    return f"{what}'s {folder / 'run.json'} changed ({name} {change[1:]}"


def first_change(recorded: dict[str, Any], current: dict[str, Any]) -> str | None:
    """The first difference between two :func:`input_record` records, named; None if equal.
    The queries file is compared first, then the models, the files and the settings."""
    old, new = _flat(recorded), _flat(current)
    order = ("queries", "router", "vla", "segmenter", "files", "settings")
    keys = sorted(old.keys() | new.keys(),
                  key=lambda k: (order.index(k[0]) if k[0] in order else len(order), k))
    for key in keys:
        then, now = old.get(key), new.get(key)
        if then != now:
            return _describe(key, then, now, recorded)
    return None
