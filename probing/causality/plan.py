"""The plan of a ``probe causal`` run, from its config and store alone (no model is loaded).

:func:`plan_run` checks the config against the store (last-token pooling, the condition, the
layers, the model's fingerprints recorded) and fixes what the run computes: the labels and the
sweep's phrase splits (:func:`probing.layer_sweep.make_splits`), each row's model input (rows
sharing an input, as ``instruction_only`` rows of one instruction do, run once), the interchange
pairs per seed (:mod:`probing.causality.patching`), and the chunks: ``("probe", -1, -1)``, then
``(method, layer, seed)`` for every layer, seed and method.

Example:
    >>> plan = plan_run(CausalConfig(store=str(tiny_store.path), layers="1,3", seeds=(41,)))
    >>> plan.layers, plan.n_classes, plan.chunks[:3]
    ([1, 3], 3, [('probe', -1, -1), ('leace', 1, 41), ('patch', 1, 41)])
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from probing.causality.config import CausalConfig
from probing.causality.patching import interchange_pairs
from probing.config import parse_layers
from probing.layer_sweep import make_splits
from probing.samples import InputKey
from probing.store import Store, memmap_states, open_store
from prompts.splits import label_column, label_ids


@dataclass
class Plan:
    """What a run computes, from the config and the store alone (no model): the layers, the
    labels and splits, each row's model input, the interchange pairs, the chunks."""

    config: CausalConfig
    store: Store
    layers: list[int]
    num_states: int
    classes: np.ndarray  # label ids, sorted; label k means classes[k]
    y: np.ndarray  # [N]
    train: np.ndarray  # [S, N]
    test: np.ndarray  # [S, N]
    keys: list[InputKey]  # the distinct model inputs
    row_key: np.ndarray  # [N] index into keys
    pairs: list[tuple[np.ndarray, np.ndarray]]  # per seed: base rows, source rows
    chunks: list[tuple[str, int, int]] = field(default_factory=list)  # (method, layer, seed)

    @property
    def n_classes(self) -> int:
        return len(self.classes)


def _row_keys(store: Store, condition: str) -> tuple[list[InputKey], np.ndarray]:
    index = store.index
    ids = index["instruction_id"].astype(str).tolist()
    if condition == "instruction_only":
        images = [""] * len(ids)
    else:
        column = "mismatched_image_path" if condition == "mismatched" else "image_path"
        if column not in index.columns:
            raise ValueError(f"{store.path}/index.csv has no column {column!r} for the "
                             f"{condition} condition; re-extract the store")
        images = index[column].astype(str).tolist()
    per_row = [InputKey(image, i) for image, i in zip(images, ids, strict=True)]
    keys = list(dict.fromkeys(per_row))
    position = {key: k for k, key in enumerate(keys)}
    return keys, np.array([position[key] for key in per_row], dtype=np.int64)


def _check_store(store: Store, config: CausalConfig) -> None:
    manifest = store.manifest
    if manifest.get("pooling", "last") != "last":
        raise ValueError(f"store {store.path} pools {manifest['pooling']!r}; probe causal "
                         "intervenes on the last prompt token and needs a store of last-token "
                         "states (probe extract --pool last)")
    if config.condition not in store.conditions:
        raise ValueError(f"store {store.path} has no {config.condition} condition (it has "
                         f"{', '.join(store.conditions)}); pass --condition")
    missing = [k for k in ("config_hash", "weights_fingerprint") if k not in manifest]
    if missing:
        raise ValueError(f"{store.path}/manifest.json records no {', '.join(missing)}: probe "
                         "causal reruns the store's model and needs a store made by probe extract")


def plan_run(config: CausalConfig) -> Plan:
    """Check the config against the store and plan the run (no model is loaded)."""
    config.validate()
    store = open_store(config.store)
    _check_store(store, config)
    num_states = int(memmap_states(store.states_file(config.condition)).shape[1])
    layers = parse_layers(config.layers, num_states, f"store {store.path}")
    ids = label_ids(store.index)
    classes = np.unique(ids)
    if len(classes) < 2:
        raise ValueError(f"store {store.path} holds one {label_column(store.index)} only "
                         f"({classes.tolist()}); an eraser needs at least two")
    train, test = make_splits(store.index, config.seeds, "phrase", classes,
                              config.held_out_groups)
    y = np.searchsorted(classes, ids)
    keys, row_key = _row_keys(store, config.condition)
    pairs = [interchange_pairs(store.index, test[i], y, seed)
             for i, seed in enumerate(config.seeds)]
    plan = Plan(config, store, layers, num_states, classes, y, train, test, keys, row_key, pairs)
    plan.chunks = [("probe", -1, -1)] + [(method, layer, seed) for layer in layers
                                         for seed in config.seeds for method in config.methods]
    return plan


