"""The records of evaluations, checked whole before a report uses them.

* An evaluation's ``summary.json`` (:mod:`segmentation.evaluate`) is checked field by field
  before its values reach a table (:func:`check_summary`): every score a report prints is a
  number in its range (Jaccard, F^w_beta and the within-angle shares in [0, 100], angles in
  [0, 180]) or NaN where nothing could be scored, counts are whole numbers >= 0, and the fields
  naming the run are strings. A value out of range (an edited file) is one line naming the file
  and the field, never a "750.00" in a table.
* ``segment run``'s ``evaluated.json`` records, per evaluation, the SHA-256 of the weights it
  scored and of its settings, the epoch, and the SHA-256 of the ``summary.json`` it wrote
  (:func:`read_evaluated`, :func:`evaluation_entry`); a finished evaluation is skipped only
  when its ``summary.json`` still has that digest (:func:`check_recorded_summary`).

Example:
    >>> summary = {"jaccard": 41.5, "fbeta": float("nan"), "beta2": 0.3, "images": 4,
    ...            "per_class": {"grasp": {"jaccard": 750.0, "fbeta": 60.0}}, "normals": None}
    >>> check_summary(summary, "eval/summary.json")
    Traceback (most recent call last):
    ...
    affprobe.errors.CorruptFileError: eval/summary.json: field per_class.grasp.jaccard is 750.0; ...
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from affprobe.errors import CorruptFileError
from affprobe.io import sha256_file
from affprobe.records import read_object, require
from segmentation.config import ISOLATION_FALLBACKS

#: What to do about a summary whose values cannot be right.
SUMMARY_FIX = "evaluate the run again with `segment eval` (or delete the folder and rerun " \
              "`segment run`)"
#: The scores of one model or baseline in a summary's ``normals`` and their ranges.
_NORMAL_SCORES = {"mean": (0.0, 180.0), "within_11.25": (0.0, 100.0),
                  "within_22.5": (0.0, 100.0), "within_30": (0.0, 100.0)}


def _field(keys: Sequence[str]) -> str:
    """``per_class.grasp.jaccard``, ``normals.model["within_22.5"]``: as the core names fields."""
    text = ""
    for key in keys:
        text += (f".{key}" if text else key) if key.isidentifier() else f'["{key}"]'
    return text


def _score(record: dict[str, Any], keys: Sequence[str], path: str | os.PathLike[str],
           low: float, high: float) -> None:
    """A score: a number in [low, high], or NaN (nothing could be scored)."""
    if _is_nan(record, keys):
        return
    value = require(record, tuple(keys), float, path, fix=SUMMARY_FIX)
    if not low <= value <= high:
        raise CorruptFileError(f"{path}: field {_field(keys)} is {value!r}; expected a number "
                               f"in [{low:g}, {high:g}] (or NaN: nothing scored); "
                               f"{SUMMARY_FIX}")


def _is_nan(record: Any, keys: Sequence[str]) -> bool:
    node = record
    for key in keys:
        if not isinstance(node, dict) or key not in node:
            return False
        node = node[key]
    return isinstance(node, float) and math.isnan(node)


def _count(record: dict[str, Any], keys: Sequence[str], path: str | os.PathLike[str],
           optional: bool = False) -> None:
    require(record, tuple(keys), int, path, fix=SUMMARY_FIX, interval="[0, inf)",
            optional=optional)


def check_summary(summary: Any, path: str | os.PathLike[str]) -> dict[str, Any]:
    """``summary`` (the contents of ``path``, a ``summary.json``) if every value a report reads
    is of its type and in its range; else one error naming the file and the field."""
    if not isinstance(summary, dict):  # one line saying what the file holds instead
        require(summary, "jaccard", float, path, fix=SUMMARY_FIX)
    for key in ("jaccard", "fbeta"):
        _score(summary, (key,), path, 0.0, 100.0)
    require(summary, "beta2", float, path, fix=SUMMARY_FIX, interval="(0, inf)")
    _count(summary, ("images",), path)
    for name in require(summary, "per_class", dict, path, fix=SUMMARY_FIX, each=dict):
        for key in ("jaccard", "fbeta"):
            _score(summary, ("per_class", name, key), path, 0.0, 100.0)
    if require(summary, "normals", (dict, type(None)), path, fix=SUMMARY_FIX,
               optional=True) is not None:
        for part in ("model", "constant_baseline"):
            require(summary, ("normals", part), dict, path, fix=SUMMARY_FIX)
            for key, (low, high) in _NORMAL_SCORES.items():
                _score(summary, ("normals", part, key), path, low, high)
            _count(summary, ("normals", part, "pixels"), path)
    for key in ("checkpoint", "arch", "init"):
        require(summary, key, (str, type(None)), path, fix=SUMMARY_FIX, optional=True)
    require(summary, "epoch", (int, type(None)), path, fix=SUMMARY_FIX, optional=True,
            interval="[1, inf)")
    if require(summary, "isolation_frames", (dict, type(None)), path, fix=SUMMARY_FIX,
               optional=True):
        for key in ("frames", "no_box", "empty_mask", "scored"):
            _count(summary, ("isolation_frames", key), path)
        rule = require(summary, ("isolation_frames", "fallback"), str, path, fix=SUMMARY_FIX)
        if rule not in ISOLATION_FALLBACKS:
            raise CorruptFileError(f"{path}: field isolation_frames.fallback is {rule!r}; "
                                   f"expected one of {', '.join(ISOLATION_FALLBACKS)}; "
                                   f"{SUMMARY_FIX}")
    return summary


# --- segment run's evaluated.json ------------------------------------------------------------

#: The fields of an entry of ``evaluated.json`` compared before an evaluation is skipped.
KEY_FIELDS = ("weights", "config")


def read_evaluated(path: Path) -> dict[str, dict[str, Any]]:
    """The entries of ``evaluated.json`` (``{}`` when there is none), every field checked:
    ``weights`` and ``config`` SHA-256 strings, ``summary`` (the digest of the evaluation's
    ``summary.json``) a string or absent, ``epoch`` a whole number or null."""
    if not path.is_file() and not path.is_symlink():
        return {}
    fix = f"delete it; the evaluations of {path.parent} are then redone"
    done = read_object(path, fix=fix)
    for name in done:
        require(done, name, dict, path, fix=fix)
        for key in KEY_FIELDS:
            require(done, (name, key), str, path, fix=fix)
        require(done, (name, "summary"), str, path, fix=fix, optional=True)
        require(done, (name, "epoch"), (int, type(None)), path, fix=fix, optional=True)
    return done


def evaluation_entry(key: dict[str, str], summary: dict[str, Any],
                     summary_path: Path) -> dict[str, Any]:
    """The entry ``evaluated.json`` records for a finished evaluation: its ``key`` (weights and
    settings digests), the epoch it scored and the SHA-256 of its ``summary.json``."""
    return {**key, "epoch": summary.get("epoch"), "summary": sha256_file(summary_path)}


def check_recorded_summary(entry: dict[str, Any], summary_path: Path, record: Path) -> None:
    """Refuse a ``summary.json`` whose bytes are not those ``evaluated.json`` recorded."""
    if sha256_file(summary_path) != entry["summary"]:
        raise CorruptFileError(
            f"{summary_path}: its bytes differ from the SHA-256 that {record} records for it "
            f"(edited after the evaluation), so its values are not what was measured; restore "
            f"it, or delete {summary_path.parent} to evaluate it again")
