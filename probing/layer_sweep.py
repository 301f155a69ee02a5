"""The layer sweep: probes for every (model, condition, layer, probe, seed), and Delta (Eq. 5).

``sweep(stores, out, config)`` reads activation stores (one per model, all built from the same
prompt set and image set), splits the samples once per seed (:mod:`prompts.splits`; the seed also
seeds the MLP), trains all layers and seeds of a condition as one batched computation
(:mod:`probing.probes`), and returns a :class:`~probing.results.SweepResult`, written into ``out``
as ``results.csv``, ``summary.csv``, ``delta.csv`` and ``run.json`` (:mod:`probing.results`).
``out`` is opened before anything is computed (:func:`affprobe.runfolder.output_folder`: new,
empty, or a ``probe sweep`` folder replaced only with ``overwrite``; writable, locked for the
run), and every store file is checked
against the size and SHA-256 its manifest records before a probe is fitted on it: the index
when the stores open, each states file in the one pass that reads it (:meth:`Store.read_states`).

Example:
    >>> config = SweepConfig(layers="1:3", seeds=(41,), bootstrap=100, permutations=100)
    >>> result = sweep([planted_store], None, config, progress=False)
    >>> acc = result.summary.query("metric == 'accuracy' and condition == 'full'")
    >>> (acc.set_index("layer")["mean"] > 0.9).to_dict()     # the signal is planted at layer 1
    {1: True, 2: False, 3: False}
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from affprobe.device import default_threads, resolve_device, torch_threads
from affprobe.io import run_info
from affprobe.kinds import PROBE_SWEEP
from affprobe.runfolder import mark_folder, output_folder
from probing.comparability import check_extraction, extraction_settings, store_extraction
from probing.config import SweepConfig, parse_layers
from probing.probes.linear import fit_linear_stack
from probing.probes.mlp import fit_mlp_stack
from probing.probes.standardize import NonFiniteStates
from probing.results import (
    DELTA_CONDITIONS,
    SweepResult,
    as_written,
    delta_frame,
    delta_rows,
    summarise,
)
from probing.samples import ordered_conditions
from probing.stats import (
    CEILING_RULE,
    control_labels,
    image_only_ceiling,
    macro_f1,
    majority_chance,
)
from probing.store import SAMPLE_SET_KEYS, Store, memmap_states, open_store
from probing.sweep_tables import RESULT_COLUMNS
from prompts.splits import (
    HELD_OUT_GROUPS,
    check_split_kind,
    class_names,
    label_column,
    label_ids,
    split_samples,
)


def load_stores(paths: Sequence[str | os.PathLike[str] | Store],
                allow_mixed: bool = False) -> list[Store]:
    """Open stores, verify their files (:meth:`Store.verify`) and check that they can be swept
    together.

    One store per model; all must come from the same prompt set and image set (manifest
    ``prompt_set_hash``, ``image_set_hash``) and list the same samples in the same order, and
    the stores showing images must be extracted alike (:func:`~probing.comparability.
    check_extraction`: image transform, pooling, dtype, prompt format, ...) unless
    ``allow_mixed``.
    """
    if not paths:
        raise ValueError("no stores given")
    stores = [p if isinstance(p, Store) else open_store(p) for p in paths]
    for store in stores:
        store.verify([])  # the index; each states file as the sweep reads it (_load_layers)
    first = stores[0]
    seen: dict[str, Path] = {}
    for store in stores:
        if store.model in seen:
            raise ValueError(
                f"stores {seen[store.model]} and {store.path} are both of model {store.model!r}; "
                "a sweep takes one store per model"
            )
        seen[store.model] = store.path
        for key in SAMPLE_SET_KEYS:
            if store.manifest.get(key) != first.manifest.get(key):
                what = key.removesuffix("_hash").replace("_", " ")
                raise ValueError(
                    f"stores {first.path} and {store.path} were built from different {what}s "
                    f"({key} {first.manifest.get(key)!r} vs {store.manifest.get(key)!r}); "
                    "extract both with the same prompts and images"
                )
        for what, get in (("sample_id", lambda s: s.index["sample_id"].to_numpy()),
                          ("label", lambda s: label_ids(s.index))):
            if not np.array_equal(get(store), get(first)):
                raise ValueError(
                    f"stores {first.path} and {store.path} list different samples "
                    f"(index column {what!r} differs)"
                )
        if not store.conditions:
            raise ValueError(f"store {store.path} has no condition files")
    check_extraction([store_extraction(s) for s in stores], allow_mixed)
    return stores


def _states_file(store: Store, condition: str) -> Path:
    return store.path / f"{condition}.safetensors"


def _num_states(store: Store, condition: str) -> int:
    """``L + 1`` from the states file's header (no data read)."""
    return int(memmap_states(_states_file(store, condition)).shape[1])


def _load_layers(store: Store, condition: str, layers: Sequence[int]):
    """``[L, N, d]`` torch tensor of the chosen layers: a view of the states file, read into
    memory in one pass that checks its size and SHA-256 (:meth:`Store.read_states`; a damaged
    file raises ``CorruptFileError`` before any probe sees it), or a copy of the chosen layers.

    NaN and inf are refused by the fits (``probing.probes.NonFiniteStates``, turned into a
    message naming the file, layer and sample by ``_bad_states``), in the pass they make anyway.
    """
    rows = memmap_states(_states_file(store, condition)).shape[0]  # the header alone
    if rows != len(store.index):
        raise ValueError(
            f"{store.path}/{condition}.safetensors has {rows} rows; "
            f"the index has {len(store.index)}"
        )
    states = store.read_states(condition)
    X = torch.from_numpy(states).permute(1, 0, 2)  # [L + 1, N, d], a view
    if list(layers) == list(range(layers[0], layers[-1] + 1)):
        return X[layers[0] : layers[-1] + 1]
    return X[list(layers)]


def _bad_states(store: Store, condition: str, layer: int) -> ValueError:
    """The error for a layer whose states a fit refused: where the first NaN or inf is."""
    column = memmap_states(_states_file(store, condition))[:, layer]
    where = f"{store.path}/{condition}.safetensors"
    bad = np.flatnonzero(~np.isfinite(column).all(1))
    if len(bad) == 0:
        return ValueError(f"{where} has states too large to standardise at layer {layer}")
    return ValueError(
        f"{where} has NaN or infinite states (first at layer {layer}, "
        f"sample {store.index['sample_id'].iloc[bad[0]]!r}); re-extract this store"
    )


@contextlib.contextmanager
def _refusing_bad_states(store: Store, condition: str, layers: Sequence[int]) -> Iterator[None]:
    """Turn a fit's ``NonFiniteStates`` into ``_bad_states``'s error (``layers``: the layer
    ids of the states being fitted)."""
    try:
        yield
    except NonFiniteStates as error:
        raise _bad_states(store, condition, layers[error.layer]) from None


def make_splits(
    index: pd.DataFrame, seeds: Sequence[int], kind: str, classes: np.ndarray,
    held_out: int = HELD_OUT_GROUPS,
) -> tuple[np.ndarray, np.ndarray]:
    """``train, test`` masks ``[S, N]`` from ``prompts.splits.split_samples``, one row per seed
    (``held_out``: the groups ``phrase`` holds out of each (object, label) cell).

    Raises ``ValueError`` if a seed's split leaves a class without training or any test samples.
    """
    check_split_kind(kind)
    labels = label_ids(index)
    trains, tests = [], []
    for seed in seeds:
        train, test = split_samples(index, seed, kind, held_out)
        train, test = np.asarray(train, dtype=bool), np.asarray(test, dtype=bool)
        missing = sorted(set(classes) - set(labels[train]))
        if missing:
            raise ValueError(
                f"the {kind!r} split with seed {seed} leaves class id(s) {missing} "
                "without training samples"
            )
        if not test.any():
            raise ValueError(f"the {kind!r} split with seed {seed} has no test samples")
        trains.append(train)
        tests.append(test)
    return np.stack(trains), np.stack(tests)


@dataclass
class Task:
    """Labels and splits shared by every store of a sweep."""

    classes: np.ndarray  # the label ids, sorted; label k means classes[k]
    y: np.ndarray  # [N] labels 0..K-1
    train: np.ndarray  # [S, N] bool
    test: np.ndarray  # [S, N] bool
    controls: np.ndarray | None  # [S, N] control-task labels

    @classmethod
    def build(cls, index: pd.DataFrame, config: SweepConfig) -> Task:
        ids = label_ids(index)
        classes = np.unique(ids)
        y = np.searchsorted(classes, ids)
        train, test = make_splits(index, config.seeds, config.split, classes,
                                  config.held_out_groups)
        controls = None
        if config.control_task:
            controls = np.stack([control_labels(index, y, seed) for seed in config.seeds])
        return cls(classes, y, train, test, controls)


def _fit_predict(probe: str, X, y, task: Task, layers, config: SweepConfig, on_epoch=None):
    """Predictions ``[L, S, N]`` (numpy) of one probe kind for all layers and seeds, and the
    iterations (L-BFGS steps or epochs) each problem ran, ``[L, S]``."""
    device = resolve_device(config.device)
    X = X.to(device)
    y = torch.as_tensor(y).to(device)
    train = torch.as_tensor(task.train).to(device)
    n_classes = len(task.classes)
    if probe == "linear":
        stack = fit_linear_stack(X, y, train, n_classes, config.linear)
    else:
        stack = fit_mlp_stack(X, y, train, n_classes, config.mlp, seeds=config.seeds,
                              layer_ids=layers, on_epoch=on_epoch)
    logits = stack.logits if probe == "linear" else stack.decision_function(X)
    return logits.argmax(-1).cpu().numpy(), stack.n_iter.cpu().numpy()


def _metric_rows(model, condition, probe, layers, config: SweepConfig, task: Task, pred, control):
    rows = []
    y = task.y
    for li, layer in enumerate(layers):
        for si, seed in enumerate(config.seeds):
            tr, te = task.train[si], task.test[si]
            p = pred[li, si, te]
            metrics = {
                "accuracy": float(np.mean(p == y[te])),
                "macro_f1": macro_f1(y[te], p),
                "n_train": int(tr.sum()),
                "n_test": int(te.sum()),
                "chance_uniform": 1.0 / len(task.classes),
                "chance_majority": majority_chance(y[tr], y[te]),
            }
            if control is not None:
                c_pred, c_y = control
                metrics["control_accuracy"] = float(np.mean(c_pred[li, si, te] == c_y[si, te]))
                metrics["selectivity"] = metrics["accuracy"] - metrics["control_accuracy"]
            rows += [(model, condition, layer, probe, seed, k, v) for k, v in metrics.items()]
    return rows


def _threads(config: SweepConfig, hidden_size: int) -> int | None:
    """The torch CPU threads of the fits: the config's, else the sweep's default policy."""
    if config.threads is not None:
        return config.threads
    return default_threads(resolve_device(config.device), hidden_size, few_cores=True)


def _plan(stores: Sequence[Store], config: SweepConfig) -> list[tuple[Store, str, dict]]:
    """``(store, condition, {probe: layers})`` for every condition of every store."""
    plan = []
    for store in stores:
        conditions = ordered_conditions(store.conditions)
        n_states = _num_states(store, conditions[0])
        what = f"store {store.path} (model {store.model})"
        layer_sets = {
            probe: parse_layers(config.layer_spec(probe), n_states, what) for probe in config.probes
        }
        plan += [(store, condition, layer_sets) for condition in conditions]
    return plan


Plan = Sequence[tuple[Store, str, dict[str, list[int]]]]


def _swept(plan: Plan) -> list[dict]:
    """What the sweep fits, as its run record lists it: model, condition, probe, layers."""
    return [
        {"model": store.model, "condition": condition, "probe": probe, "layers": layers}
        for store, condition, layer_sets in plan
        for probe, layers in layer_sets.items()
    ]


def _store_record(store: Store) -> dict[str, Any]:
    """What the sweep's ``run.json`` records of a store: where, its manifest's digest (which
    covers every file's SHA-256; None for a store written without digests), its conditions,
    sample set and layers, and how it was extracted (``extraction``:
    :mod:`probing.comparability`)."""
    extraction = extraction_settings(store.manifest)
    return {
        "model": store.model,
        "path": str(store.path),
        "record_sha256": store.digest,
        "conditions": store.conditions,
        **{k: store.manifest.get(k) for k in (*SAMPLE_SET_KEYS, "num_layers", "pooling")},
        "image_transform": extraction["image_transform"],
        "extraction": extraction,
    }


def ceiling_record(index: pd.DataFrame, task: Task, config: SweepConfig) -> dict[str, Any]:
    """The best image_only accuracy the split allows, per seed (:func:`~probing.stats.
    image_only_ceiling`), as ``run.json`` records it."""
    return {
        "rule": CEILING_RULE,
        "by_seed": {str(seed): image_only_ceiling(index, task.test[i])
                    for i, seed in enumerate(config.seeds)},
    }


def class_record(index: pd.DataFrame, test: np.ndarray | None = None,
                 seeds: Sequence[int] = ()) -> dict[str, Any]:
    """What ``run.json`` says of the label: its column (the concept), the class names in id
    order, each class's number of rows, and with ``test`` (``[S, N]`` masks of ``seeds``) its
    test rows per seed."""
    names = class_names(index)
    ids = label_ids(index)

    def counts(rows: np.ndarray) -> dict[str, int]:
        found = pd.Series(ids[rows]).value_counts()
        return {name: int(found.get(i, 0)) for i, name in names.items()}

    record: dict[str, Any] = {"concept": label_column(index), "class_names": list(names.values()),
                              "class_counts": counts(np.ones(len(ids), dtype=bool))}
    if test is not None:
        record["class_test_counts"] = {str(seed): counts(test[i]) for i, seed in enumerate(seeds)}
    return record


def _run_record(stores: Sequence[Store], config: SweepConfig, plan: Plan, task: Task,
                iterations: dict):
    extra = {}
    if any("image_only" in s.conditions for s in stores):
        extra["image_only_ceiling"] = ceiling_record(stores[0].index, task, config)
    return run_info(
        asdict(config),
        kind=PROBE_SWEEP,
        stores=[_store_record(s) for s in stores],
        mixed_extraction=check_extraction([store_extraction(s) for s in stores], True),
        **extra,
        swept=_swept(plan),
        classes=[int(c) for c in task.classes],
        **class_record(stores[0].index, task.test, config.seeds),
        iterations=iterations,
        split_sizes={
            str(seed): {"train": int(task.train[i].sum()), "test": int(task.test[i].sum())}
            for i, seed in enumerate(config.seeds)
        },
    )


def sweep(
    stores: Sequence[str | os.PathLike[str] | Store],
    out: str | os.PathLike[str] | None,
    config: SweepConfig | None = None,
    *,
    progress: bool = True,
    overwrite: bool = False,
) -> SweepResult:
    """Run the probes over every store, condition, layer and seed; write the tables to ``out``.

    Args:
        stores: store folders (or opened stores), one per model.
        out: output folder (created), or None to keep the result in memory only.
        config: what to run (default ``SweepConfig()``: linear probe, all layers, 3 seeds).
        progress: show a progress bar.
        overwrite: replace the tables of a finished sweep in ``out`` (without it, such a
            folder is refused: ``--overwrite``).
    """
    config = (config or SweepConfig()).validate()
    if out is None:
        return _sweep(stores, None, config, progress)
    with output_folder(out, PROBE_SWEEP, overwrite=overwrite) as folder:
        return _sweep(stores, folder, config, progress)


def _sweep(stores: Sequence[str | os.PathLike[str] | Store], out: Path | None,
           config: SweepConfig, progress: bool) -> SweepResult:
    from tqdm.auto import tqdm

    stores = load_stores(stores, config.allow_mixed)
    task = Task.build(stores[0].index, config)
    plan = _plan(stores, config)
    if out is not None:  # the folder is a sweep's from the start; its tables are recorded last
        mark_folder(out, PROBE_SWEEP, asdict(config), swept=_swept(plan))

    rows = []
    correct: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    swept_layers: dict[tuple[str, str], list[int]] = {}
    iterations: dict[str, dict[str, float]] = {}
    bar = tqdm(plan, desc="sweep", unit="condition", disable=not progress)
    for store, condition, layer_sets in bar:
        wanted = sorted({layer for layers in layer_sets.values() for layer in layers})
        X = _load_layers(store, condition, wanted)
        with torch_threads(_threads(config, X.shape[-1])):
            for probe, layers in layer_sets.items():
                where = f"{store.model}/{condition}/{probe}"
                bar.set_postfix_str(where)

                def on_epoch(epoch: int, where: str = where) -> None:
                    bar.set_postfix_str(f"{where} epoch {epoch}", refresh=False)

                Xs = X if layers == wanted else X[[wanted.index(layer) for layer in layers]]
                with _refusing_bad_states(store, condition, layers):
                    pred, n_iter = _fit_predict(probe, Xs, task.y, task, layers, config, on_epoch)
                iterations[where] = {"mean": round(float(n_iter.mean()), 2),
                                     "max": int(n_iter.max())}
                control = None
                if task.controls is not None:
                    c_pred, _ = _fit_predict(
                        probe, Xs, task.controls, task, layers, config, on_epoch
                    )
                    control = (c_pred, task.controls)
                rows += _metric_rows(
                    store.model, condition, probe, layers, config, task, pred, control
                )
                correct.setdefault((store.model, probe), {})[condition] = pred == task.y
                swept_layers[(store.model, probe)] = layers
        del X
    bar.close()

    deltas = []
    for (model, probe), by_condition in correct.items():
        if all(c in by_condition for c in DELTA_CONDITIONS):
            deltas += delta_rows(model, probe, swept_layers[(model, probe)], by_condition,
                                 task.test, config.seeds, config.bootstrap, config.permutations)
    results = pd.DataFrame(rows, columns=list(RESULT_COLUMNS))
    tables = {
        "results": results,
        "summary": summarise(results, config.seeds),
        "delta": delta_frame(deltas, config.seeds),
    }
    return as_written(tables, _run_record(stores, config, plan, task, iterations), out)
