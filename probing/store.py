"""The activation store: what ``probe extract`` writes and ``probe sweep`` reads.

Layout of a store folder ``OUT``::

    OUT/manifest.json            model, hashes, versions, conditions, layer convention, ...
    OUT/index.csv                one row per sample (columns: INDEX_COLUMNS)
    OUT/<condition>.safetensors  one tensor "states" of shape [N, L+1, d], rows in index order

Anyone can read it without this package::

    import json, pandas as pd
    from safetensors.numpy import load_file
    index = pd.read_csv("OUT/index.csv")
    states = load_file("OUT/full.safetensors")["states"]   # [N, L+1, d]
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from affprobe.io import atomic_path, write_json

CONDITIONS: tuple[str, ...] = ("full", "instruction_only", "image_only")
OPTIONAL_CONDITIONS: tuple[str, ...] = ("mismatched",)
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
#: Manifest keys that must agree between stores mixed in one sweep.
COMPATIBILITY_KEYS: tuple[str, ...] = ("prompt_set_hash", "image_set_hash")
STATES_KEY = "states"


def check_condition(name: str) -> str:
    """Return ``name`` if it is a known condition, else raise naming the valid ones."""
    if name not in CONDITIONS + OPTIONAL_CONDITIONS:
        valid = ", ".join(CONDITIONS + OPTIONAL_CONDITIONS)
        raise ValueError(f"unknown condition {name!r}; expected one of {valid}")
    return name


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
