"""Records that check themselves: a digest of their own entries, and the type of each.

The probing half's JSON records (a store's ``manifest.json``, a sweep's ``run.json``, a
router's ``router.json``) carry :data:`SEAL_KEY`, the SHA-256 of their canonical JSON
(:func:`affprobe.io.sha256_json`: sorted keys, no spaces) without that key and without the
entries a record leaves out of its seal (a manifest's ``created`` time). :func:`seal` adds it,
:func:`check_seal` refuses a record edited by hand (or cut short) in one line naming the file.
:func:`check_types` takes every entry a reader uses through the core's
:func:`affprobe.records.require`, so a malformed value (a list where an object belongs, a string
where a number belongs) is one line naming the file and the field, never an ``AttributeError``
or a ``TypeError`` later.

Example:
    >>> record = seal({"layer": 2, "pooling": "last"})
    >>> record[SEAL_KEY] == record_digest({"pooling": "last", "layer": 2})
    True
    >>> check_seal({**record, "layer": 3}, "r/router.json", fix="fit it again")
    Traceback (most recent call last):
    ...
    affprobe.errors.CorruptFileError: r/router.json: its entries differ from the digest it records (record_sha256): the file was edited or damaged; fit it again
    >>> check_types({"layer": "2"}, {"layer": int}, "r/router.json", fix="fit it again")
    Traceback (most recent call last):
    ...
    affprobe.errors.CorruptFileError: r/router.json: field layer is a string ('2'); expected an integer; fit it again
"""  # noqa: E501

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from affprobe.errors import CorruptFileError
from affprobe.io import sha256_json
from affprobe.records import Types, require

#: The key of a record's digest of itself.
SEAL_KEY = "record_sha256"


def record_digest(record: Mapping[str, Any], exclude: Iterable[str] = ()) -> str:
    """SHA-256 of the canonical JSON of ``record`` without :data:`SEAL_KEY` and ``exclude``."""
    left_out = {SEAL_KEY, *exclude}
    return sha256_json({k: v for k, v in record.items() if k not in left_out})


def seal(record: Mapping[str, Any], exclude: Iterable[str] = ()) -> dict[str, Any]:
    """``record`` with its digest of itself (:data:`SEAL_KEY`) as its last entry."""
    body = {k: v for k, v in record.items() if k != SEAL_KEY}
    return {**body, SEAL_KEY: record_digest(body, exclude)}


def check_seal(record: Mapping[str, Any], file: str | os.PathLike[str], *, fix: str,
               exclude: Iterable[str] = ()) -> None:
    """Refuse a record whose :data:`SEAL_KEY` is missing or differs from its entries' digest."""
    recorded = record.get(SEAL_KEY)
    if not isinstance(recorded, str):
        raise CorruptFileError(f"{file}: records no digest of itself ({SEAL_KEY}): it was "
                               f"written by an older affprobe or edited; {fix}")
    if recorded != record_digest(record, exclude):
        raise CorruptFileError(f"{file}: its entries differ from the digest it records "
                               f"({SEAL_KEY}): the file was edited or damaged; {fix}")


def check_types(record: Any, types: Mapping[str, Types], file: str | os.PathLike[str], *,
                fix: str, required: Iterable[str] = (), at: Sequence[str | int] = (),
                each: Mapping[str, Types] | None = None) -> None:
    """Every entry of ``types`` in ``record`` (the object at the keys ``at`` of it, when given)
    of its type, and every ``required`` one present (:func:`affprobe.records.require`: ``float``
    accepts integers, no number is NaN or infinite, no number type accepts true or false);
    ``each`` gives the type of every item of a list entry."""
    required = set(required)
    if at:
        require(record, tuple(at), dict, file, fix=fix)
    elif not isinstance(record, dict):
        require(record, "", dict, file, fix=fix)  # names what the file holds instead
    for key, kind in types.items():
        items = (each or {}).get(key)
        require(record, (*at, key), kind, file, fix=fix, optional=key not in required,
                each=items)
