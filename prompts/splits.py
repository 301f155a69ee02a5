"""Train/test splits of the probing samples (Sec. 3.2), for the paper's set and any concept set.

``phrase`` (the paper's protocol): for each (object, label) cell, ``held_out`` of its groups are
held out, chosen by the seed, so every test instruction is unseen in training. A group is a row's
``group`` (near-paraphrases, one template over several objects) or else its instruction. On the
paper's set (index without a ``group`` column, label ``affordance`` with ``phrasing``) the groups
are the 10 phrasings of each of the 34 pairs, drawn in taxonomy order: 3 of 10 held out, 238 / 102
instructions, with 4 images each 952 / 408 samples. ``column:NAME`` holds out whole values of
another index column (a scene, an object): 30% of its sorted distinct values, at least one.
``instance`` (the leaking alternative the paper warns about): 1 of each object category's images
is held out instead, so every test instruction string also occurs in training, paired with another
image; text-only accuracy is inflated.

Example:
    >>> from prompts import load_instructions
    >>> index = pd.DataFrame([
    ...     dict(instruction_id=i.id, object=i.object, affordance=i.affordance,
    ...          phrasing=i.phrasing, image_path=f"{i.object}_{k}.png")
    ...     for i in load_instructions() for k in range(4)])
    >>> train, test = split_samples(index, seed=0)
    >>> int(train.sum()), int(test.sum())
    (952, 408)
"""

from __future__ import annotations

from collections.abc import Hashable

import numpy as np
import pandas as pd

from affprobe.taxonomy import PAIRS

SPLIT_KINDS: tuple[str, ...] = ("phrase", "instance")
#: Groups the phrase split holds out of each (object, label) cell: the paper's 3 of 10.
HELD_OUT_GROUPS = 3
#: The share of a column's values ``column:NAME`` holds out (at least one).
COLUMN_SHARE = 0.3
N_PHRASINGS = 10
#: Columns :func:`split_samples` reads from the sample index.
REQUIRED_COLUMNS: tuple[str, ...] = ("instruction_id", "object", "image_path")
_NOT_LABELS = ("sample_id", "instruction_id")


def held_out_phrasings(seed: int, n_test: int = 3) -> dict[tuple[str, str], tuple[int, ...]]:
    """For every pair, the sorted phrasing indices held out for testing under ``seed``.

    Drawn with ``numpy.random.default_rng(seed)``, pairs in :data:`affprobe.taxonomy.PAIRS`
    order, ``n_test`` of 0..9 without replacement per pair.
    """
    if not 0 < n_test < N_PHRASINGS:
        raise ValueError(f"n_test must be in 1..{N_PHRASINGS - 1}, got {n_test}")
    rng = np.random.default_rng(seed)
    return {
        pair: tuple(sorted(int(k) for k in rng.choice(N_PHRASINGS, size=n_test, replace=False)))
        for pair in PAIRS
    }


def label_column(index: pd.DataFrame) -> str:
    """The index's label column: the ``X`` beside an ``X_id`` column (the concept set's name;
    ``affordance`` on the paper's set), or ``affordance`` in an index with only one of
    ``affordance`` and ``affordance_id``."""
    found = [c.removesuffix("_id") for c in index.columns
             if c.endswith("_id") and c not in _NOT_LABELS and c.removesuffix("_id") in index]
    if len(found) == 1:
        return found[0]
    if not found and {"affordance", "affordance_id"} & set(index.columns):
        return "affordance"
    raise ValueError(f"the sample index has {'labels ' + ', '.join(found) if found else 'no label'}"
                     "; expected one column X with its ids in X_id (e.g. affordance, "
                     "affordance_id)")


def label_ids(index: pd.DataFrame) -> np.ndarray:
    """The label id of every row (the ``X_id`` column of :func:`label_column`)."""
    column = f"{label_column(index)}_id"
    if column not in index.columns:
        raise ValueError(f"the sample index has no column {column!r} (the label's ids)")
    return index[column].to_numpy()


def class_names(index: pd.DataFrame) -> dict[int, str]:
    """Label id -> label name, in id order, as the index pairs them."""
    names = index[label_column(index)].astype(str).to_numpy()
    ids = label_ids(index)
    pairs = dict(sorted({(int(i), n) for i, n in zip(ids, names, strict=True)}))
    if len(pairs) != len(set(ids.tolist())) or len(set(pairs.values())) != len(pairs):
        raise ValueError(f"the sample index pairs label names and ids inconsistently "
                         f"({label_column(index)}, {label_column(index)}_id)")
    return pairs


def is_paper_index(index: pd.DataFrame) -> bool:
    """The paper's set: label ``affordance`` with ``phrasing`` and no ``group`` column (its phrase
    split draws over the taxonomy's 34 pairs, :func:`held_out_phrasings`)."""
    return ("group" not in index.columns and "phrasing" in index.columns
            and label_column(index) == "affordance")


def row_units(index: pd.DataFrame) -> tuple[list[tuple[str, str]], list[Hashable]]:
    """Each row's (object, label) cell and its group: the ``group`` column, else the
    instruction (on the paper's set, its phrasing index within the pair)."""
    _check_columns(index)
    cells = list(zip(index["object"].fillna("").astype(str),
                     index[label_column(index)].astype(str), strict=True))
    if is_paper_index(index):
        groups: list[Hashable] = [int(k) for k in index["phrasing"]]
    elif "group" in index.columns:
        groups = index["group"].astype(str).tolist()
    else:
        groups = index["instruction_id"].astype(str).tolist()
    return cells, groups


def cell_groups(index: pd.DataFrame) -> dict[tuple[str, str], list[Hashable]]:
    """Every cell's groups in draw order: on the paper's set the 34 taxonomy pairs x phrasings
    0..9; otherwise the cells and their groups in order of first appearance."""
    if is_paper_index(index):
        return {pair: list(range(N_PHRASINGS)) for pair in PAIRS}
    out: dict[tuple[str, str], dict[Hashable, None]] = {}
    for cell, group in zip(*row_units(index), strict=True):
        out.setdefault(cell, {})[group] = None
    return {cell: list(groups) for cell, groups in out.items()}


def held_out_groups(index: pd.DataFrame, seed: int, n_test: int = HELD_OUT_GROUPS
                    ) -> dict[tuple[str, str], set[Hashable]]:
    """For every cell, the groups the phrase split holds out under ``seed``: ``n_test`` drawn
    with ``numpy.random.default_rng(seed)`` per cell, cells in :func:`cell_groups` order (on the
    paper's set exactly :func:`held_out_phrasings`)."""
    rng = np.random.default_rng(seed)
    held = {}
    for cell, groups in cell_groups(index).items():
        if len(groups) <= n_test:
            obj, label = cell
            raise ValueError(
                f"label {label!r}{f' with object {obj!r}' if obj else ''} has {len(groups)} "
                f"group(s); the phrase split holds out {n_test} of each (object, label) and "
                f"needs at least {n_test + 1}"
            )
        chosen = rng.choice(len(groups), size=n_test, replace=False)
        held[cell] = {groups[int(k)] for k in chosen}
    return held


def held_out_images(index: pd.DataFrame, seed: int, n_test: int = 1) -> dict[str, tuple[str, ...]]:
    """For every category in ``index``, the image paths held out by the ``instance`` split.

    Each category's distinct ``image_path`` values are sorted, and ``n_test`` of them drawn with
    ``numpy.random.default_rng(seed)``, categories in sorted order (the taxonomy's on the paper's
    set).
    """
    _check_columns(index)
    rng = np.random.default_rng(seed)
    held: dict[str, tuple[str, ...]] = {}
    objects = index["object"].fillna("").astype(str)
    for category in sorted(set(objects)):
        paths = sorted(set(index.loc[objects == category, "image_path"].astype(str)))
        if len(paths) <= n_test:
            raise ValueError(
                f"category {category!r} has {len(paths)} image(s); the instance split holds out "
                f"{n_test} per category and needs at least {n_test + 1}"
            )
        chosen = rng.choice(len(paths), size=n_test, replace=False)
        held[category] = tuple(paths[int(k)] for k in sorted(chosen))
    return held


def held_out_values(index: pd.DataFrame, column: str, seed: int) -> set[str]:
    """The values of ``column`` a ``column:NAME`` split holds out under ``seed``: 30% of its
    sorted distinct values (at least one), drawn with ``numpy.random.default_rng(seed)``."""
    if column not in index.columns:
        raise ValueError(f"--split column:{column}: the sample index has no column {column!r} "
                         f"(columns: {', '.join(index.columns)})")
    values = sorted(set(index[column].fillna("").astype(str)))
    if len(values) < 2:
        raise ValueError(f"--split column:{column}: the column has {len(values)} value(s); "
                         "holding one out needs at least 2")
    n_test = min(len(values) - 1, max(1, round(COLUMN_SHARE * len(values))))
    chosen = np.random.default_rng(seed).choice(len(values), size=n_test, replace=False)
    return {values[int(k)] for k in chosen}


def check_split_kind(kind: str) -> str:
    """``kind`` if it is ``phrase``, ``instance`` or ``column:NAME``; else a clear error."""
    if kind in ("phrase", "instance") or (kind.startswith("column:") and len(kind) > 7):
        return kind
    raise ValueError(f"unknown split {kind!r}; expected phrase, instance or column:NAME")


def _check_columns(index: pd.DataFrame) -> None:
    missing = [c for c in REQUIRED_COLUMNS if c not in index.columns]
    if missing:
        raise ValueError(
            f"sample index lacks column(s) {', '.join(missing)}; "
            f"needs {', '.join(REQUIRED_COLUMNS)} and a label"
        )


def split_samples(
    index: pd.DataFrame, seed: int, kind: str = "phrase", held_out: int = HELD_OUT_GROUPS
) -> tuple[np.ndarray, np.ndarray]:
    """Boolean ``(train, test)`` masks over the rows of a sample index.

    Args:
        index: one row per sample, with at least :data:`REQUIRED_COLUMNS` and a label
            (:func:`label_column`).
        seed: chooses the held-out groups (``phrase``), images (``instance``) or values
            (``column:NAME``).
        kind: ``phrase``, ``instance`` or ``column:NAME``.
        held_out: the groups ``phrase`` holds out of each (object, label) cell.

    Raises:
        ValueError: unknown ``kind``, missing columns, a pair of the paper's set outside the
            taxonomy, a cell with too few groups, or a split that leaves a label present in
            ``index`` without training samples.
    """
    check_split_kind(kind)
    _check_columns(index)
    label = label_column(index)
    labels = index[label].astype(str).to_numpy()
    if kind == "phrase":
        cells, groups = row_units(index)
        held = held_out_groups(index, seed, held_out)
        unknown = sorted(set(cells) - set(held))
        if unknown:
            raise ValueError(f"sample index has pair(s) outside the taxonomy: {unknown}")
        test = np.array([g in held[c] for c, g in zip(cells, groups, strict=True)], dtype=bool)
    elif kind == "instance":
        held_images = held_out_images(index, seed)
        objects = index["object"].fillna("").astype(str).tolist()
        paths = index["image_path"].astype(str).tolist()
        test = np.array(
            [path in held_images.get(obj, ()) for obj, path in zip(objects, paths, strict=True)],
            dtype=bool,
        )
    else:
        column = kind.removeprefix("column:")
        values = held_out_values(index, column, seed)
        test = index[column].fillna("").astype(str).isin(values).to_numpy()
    train = ~test
    for name in dict.fromkeys(labels):
        present = labels == name
        if not train[present].any():
            raise ValueError(
                f"the {kind!r} split (seed {seed}) leaves {label} {name!r} without "
                f"training samples"
            )
    return train, test
