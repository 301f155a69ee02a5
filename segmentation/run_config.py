"""The :class:`TrainConfig` of a training run folder: read from its ``run.json``, and resumed.

A run folder's ``run.json`` (kind ``segment train``) holds the config it was trained with.
:func:`read_run_config` reads it back, :func:`changed_settings` says which settings of a new
config would change what the run trains, and :func:`resume_config` is the config that continues
the run, with some settings replaced (``segment train --resume`` with flags). This module
imports neither torch nor numpy: the report and the command line read run folders with it.

Example:
    >>> config, info = read_run_config(seg_run)
    >>> config.backbone, info["kind"]
    ('tiny', 'segment train')
    >>> resumed = resume_config(seg_run, epochs=3)
    >>> resumed.epochs, resumed.resume, changed_settings(config, resumed)
    (3, True, '')
    >>> changed_settings(config, dataclasses.replace(resumed, lr=0.5))
    'lr 0.0001 -> 0.5'
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from pathlib import Path
from typing import Any

from affprobe.io import existing_file
from affprobe.kinds import SEGMENT_TRAIN
from affprobe.records import require
from affprobe.runfolder import RUN_FILE, read_run_record
from segmentation.config import TrainConfig

#: Settings an older ``run.json`` lacks, and the values such a run was trained with: raw taps,
#: and the validation carve-out drawn with the run's own seed.
_LEGACY = {"tap_norm": lambda data: False, "split_seed": lambda data: data.get("seed", 42)}
#: What to do about a malformed ``run.json`` of a training run.
_RESTORE = "restore the file from a copy, or train the run again"
#: Fields that may differ when resuming (they do not change what is trained; ``out`` moves
#: with the folder).
RESUMABLE_CHANGES = ("out", "epochs", "num_workers", "device", "resume", "allow_download",
                     "allow_pickle", "normals_cache", "curves")


def _expected(hint: Any) -> tuple[tuple[type, ...], type | None]:
    """The JSON types of a config field of type ``hint`` and, for a tuple, of its items:
    ``tuple[int, ...] | None`` -> ``((list, NoneType), int)``."""
    args = typing.get_args(hint)
    optional = typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args
    base = next(a for a in args if a is not type(None)) if optional else hint
    if typing.get_origin(base) is tuple:
        found: tuple[tuple[type, ...], type | None] = ((list,), typing.get_args(base)[0])
    else:
        found = ((dict,) if dataclasses.is_dataclass(base) else (base,), None)
    return (found[0] + (type(None),) if optional else found[0]), found[1]


def _checked(cls: type, record: dict[str, Any], keys: tuple[str, ...],
             path: str | os.PathLike[str]) -> dict[str, Any]:
    """The known fields of the object at ``keys`` of ``record`` (read from ``path``) as values
    of ``cls``'s fields, each checked for its type and interval (one line naming the field)."""
    hints = typing.get_type_hints(cls)
    data = require(record, keys, dict, path, fix=_RESTORE)
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        expected, each = _expected(hints[f.name])
        value = require(record, (*keys, f.name), expected, path, fix=_RESTORE,
                        interval=None if each else f.metadata.get("interval"))
        if each is not None and value is not None:
            require(record, (*keys, f.name), list, path, fix=_RESTORE, each=each,
                    interval=f.metadata.get("interval"))
        if dataclasses.is_dataclass(hints[f.name]):
            value = hints[f.name](**_checked(hints[f.name], record, (*keys, f.name), path))
        elif isinstance(value, list):
            value = tuple(value)
        values[f.name] = value
    return values


def config_from_dict(data: dict[str, Any],
                     path: str | os.PathLike[str] = "the run's config") -> TrainConfig:
    """Rebuild a TrainConfig from its JSON form (lists back to tuples; unknown keys ignored;
    a run recorded without a later setting gets the value it was trained with). Every value
    is checked for its field's type and range: a wrong one is one line naming ``path`` (the
    ``run.json`` it came from) and the field (``config.lr``)."""
    if not isinstance(data, dict):
        require({"config": data}, "config", dict, path, fix=_RESTORE)
    data = {**{k: legacy(data) for k, legacy in _LEGACY.items() if k not in data}, **data}
    return TrainConfig(**_checked(TrainConfig, {"config": data}, ("config",), path))


def read_run_config(run_dir: str | os.PathLike[str]) -> tuple[TrainConfig, dict[str, Any]]:
    """The config of a training run folder and the whole ``run.json`` it came from (every
    setting checked: :func:`config_from_dict`)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder {run_dir} does not exist")
    info = read_run_record(run_dir)
    if info is None:
        missing = f"{run_dir} is not a training run: missing {run_dir / RUN_FILE}"
        existing_file(run_dir / RUN_FILE, missing, "the run's record, a JSON file")  # a folder?
        raise FileNotFoundError(missing)
    if info.get("kind") != SEGMENT_TRAIN:
        made_by = f"was made by `{info['kind']}`" if info.get("kind") else "names no command"
        raise ValueError(f"{run_dir} is not a training run: its run.json {made_by}, not "
                         f"`{SEGMENT_TRAIN}`; pass a folder made by `{SEGMENT_TRAIN}`")
    return config_from_dict(require(info, "config", dict, run_dir / RUN_FILE, fix=_RESTORE),
                            run_dir / RUN_FILE), info


def changed_settings(stored: TrainConfig, config: TrainConfig) -> str:
    """The settings that differ and change what is trained (not ``RESUMABLE_CHANGES``), as
    ``"lr 0.001 -> 0.0001, ..."``; empty when a run of ``stored`` can continue as ``config``."""
    return ", ".join(
        f"{f.name} {getattr(stored, f.name)!r} -> {getattr(config, f.name)!r}"
        for f in dataclasses.fields(TrainConfig)
        if f.name not in RESUMABLE_CHANGES and getattr(stored, f.name) != getattr(config, f.name)
    )


def stored_config(run_dir: str | os.PathLike[str]) -> TrainConfig:
    """The settings a resumed run in ``run_dir`` starts from: its stored config, or the defaults
    when the run never started (the folder exists but holds no ``run.json`` yet)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"nothing to resume: {run_dir} does not exist")
    if not (run_dir / RUN_FILE).is_file():
        return TrainConfig()
    return read_run_config(run_dir)[0]


def resume_config(run_dir: str | os.PathLike[str], **settings: Any) -> TrainConfig:
    """The config that continues the run in ``run_dir``: its stored settings with ``settings``
    (:class:`TrainConfig` field values) replaced, ``out`` the folder and ``resume`` on.

    Pass it to :func:`segmentation.trainer.train`, which refuses a setting that changes what is
    trained (:func:`changed_settings`).
    """
    return dataclasses.replace(stored_config(run_dir), out=str(run_dir), resume=True, **settings)
