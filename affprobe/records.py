"""Checking a JSON record's shape: a malformed field is one line naming the file and the field.

A record (a ``run.json``, a store's manifest, ``router.json``, ``current.json``...) is read with
:func:`read_object` (:func:`affprobe.io.read_json`, and a JSON object at the top), and every field
a reader uses is taken through :func:`require`. It checks the field's type (a number: finite,
and inside ``interval`` if one is given) and raises :class:`~affprobe.errors.CorruptFileError`
``<file>: field <name> is <what it is>; expected <what>; <fix>`` otherwise, so a record with a
wrong value is one line, never an ``AttributeError`` or ``TypeError`` later. A field is required
unless ``optional``: a missing entry is an error, never a skipped check.

Example:
    >>> record = {"kind": "probe sweep", "seeds": [41, "42"], "scale": float("nan"),
    ...           "files": {"index.csv": {"size": 120}}}
    >>> require(record, "kind", str, "run.json")
    'probe sweep'
    >>> require(record, ("files", "index.csv", "size"), int, "manifest.json", interval="[0, inf)")
    120
    >>> require(record, "seeds", list, "run.json", each=int)
    Traceback (most recent call last):
    ...
    affprobe.errors.CorruptFileError: run.json: field seeds[1] is a string ('42'); expected an ...
    >>> require(record, "scale", float, "router.json", fix="refit the router")
    Traceback (most recent call last):
    ...
    affprobe.errors.CorruptFileError: router.json: field scale is nan; expected a finite ...
    >>> require(record, ("files", "full.safetensors"), dict, "manifest.json")
    Traceback (most recent call last):
    ...
    affprobe.errors.CorruptFileError: manifest.json: field files["full.safetensors"] is ...
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from typing import Any, NoReturn

from affprobe.config import Interval
from affprobe.errors import CorruptFileError
from affprobe.io import read_json

#: What to do about a malformed record, unless the reader says better.
DEFAULT_FIX = "restore it or recreate it"
_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false",
          list: "a list", dict: "an object", type(None): "null"}
Types = type | tuple[type, ...]


def read_object(path: str | os.PathLike[str], *, fix: str = DEFAULT_FIX) -> dict[str, Any]:
    """A JSON file that must hold an object (``{...}``); anything else is one line naming it."""
    record = read_json(path, fix=fix)
    if not isinstance(record, dict):
        raise CorruptFileError(f"{path}: holds {_describe(record)}; expected a JSON object; "
                               f"{fix}")
    return record


def _describe(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    name = next((n for t, n in _NAMES.items() if type(value) is t), type(value).__name__)
    if isinstance(value, (dict, list)):
        return name
    text = repr(value)
    return f"{name} ({text[:40]}{'...' if len(text) > 40 else ''})"


def _expected(expected: Types, interval: str | None) -> str:
    types = expected if isinstance(expected, tuple) else (expected,)
    names = [_NAMES.get(t, t.__name__) for t in types]
    if float in types:
        names[types.index(float)] = "a finite number"
    text = " or ".join(names)
    return f"{text} in {Interval.parse(interval)}" if interval else text


def _fits(value: Any, expected: Types, interval: str | None) -> bool:
    types = expected if isinstance(expected, tuple) else (expected,)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(value, bool):
        fits = bool in types
    elif number:
        fits = float in types or (int in types and isinstance(value, int))
        if fits and isinstance(value, float):
            fits = math.isfinite(value)
    else:
        fits = isinstance(value, types)
    if fits and number and interval is not None:
        fits = value in Interval.parse(interval)
    return fits


def _field_name(keys: Sequence[str | int]) -> str:
    text = ""
    for key in keys:
        if isinstance(key, int):
            text += f"[{key}]"
        elif key.isidentifier():
            text += f".{key}" if text else key
        else:
            text += f'["{key}"]'
    return text


def require(record: Any, key: str | Sequence[str | int], expected: Types,
            path: str | os.PathLike[str], *, fix: str = DEFAULT_FIX, interval: str | None = None,
            each: Types | None = None, optional: bool = False) -> Any:
    """The field ``key`` of ``record`` (read from ``path``), checked; see the module.

    Args:
        key: a field name, or the keys (and list indices) down to a nested field.
        expected: the type(s) the value must have; ``float`` accepts integers too, and no
            number type accepts ``true`` / ``false``; a float must be finite.
        interval: the range a number (or, with ``each``, every item) must lie in, e.g.
            ``"(0, inf)"``.
        each: the type(s) every item of a list (or every value of an object) must have.
        optional: a missing field (or a missing parent) gives None instead of an error.
    """
    keys = (key,) if isinstance(key, str) else tuple(key)
    value = record
    for depth, part in enumerate(keys):
        container = dict if isinstance(part, str) else list
        if not isinstance(value, container):
            if not depth:
                raise CorruptFileError(f"{path}: holds {_describe(value)}; expected "
                                       f"{_expected(container, None)}; {fix}")
            _fail(path, keys[:depth], value, container, None, fix)
        if (part not in value) if container is dict else not -len(value) <= part < len(value):
            if optional:
                return None
            raise CorruptFileError(f"{path}: field {_field_name(keys[: depth + 1])} is missing; "
                                   f"expected {_expected(expected, interval)}; {fix}")
        value = value[part]
    if not _fits(value, expected, None if each else interval):
        _fail(path, keys, value, expected, None if each else interval, fix)
    if each is not None and value is not None:  # a null allowed by `expected` has no items
        items = value.items() if isinstance(value, dict) else enumerate(value)
        for index, item in items:
            if not _fits(item, each, interval):
                _fail(path, (*keys, index), item, each, interval, fix)
    return value


def _fail(path: str | os.PathLike[str], keys: Sequence[str | int], value: Any, expected: Types,
          interval: str | None, fix: str) -> NoReturn:
    raise CorruptFileError(f"{path}: field {_field_name(keys)} is {_describe(value)}; "
                           f"expected {_expected(expected, interval)}; {fix}")
