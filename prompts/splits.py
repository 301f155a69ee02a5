"""Train/test splits of the probing samples (Sec. 3.2).

``phrase`` (the paper's protocol): for each of the 34 pairs, 3 of its 10 phrasings are held out,
chosen by the seed, so every test instruction string is unseen in training (238 / 102
instructions; with 4 images each 952 / 408 samples). ``instance`` (the leaking alternative the
paper warns about): 1 of each category's images is held out instead, so every test instruction
string also occurs in training, paired with another image; text-only accuracy is inflated.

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

import numpy as np
import pandas as pd

from affprobe.taxonomy import AFFORDANCES, CATEGORIES, PAIRS

SPLIT_KINDS: tuple[str, ...] = ("phrase", "instance")
N_PHRASINGS = 10
#: Columns :func:`split_samples` reads from the sample index.
REQUIRED_COLUMNS: tuple[str, ...] = (
    "instruction_id",
    "object",
    "affordance",
    "phrasing",
    "image_path",
)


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


def held_out_images(index: pd.DataFrame, seed: int, n_test: int = 1) -> dict[str, tuple[str, ...]]:
    """For every category in ``index``, the image paths held out by the ``instance`` split.

    Each category's distinct ``image_path`` values are sorted, and ``n_test`` of them drawn with
    ``numpy.random.default_rng(seed)``, categories in :data:`affprobe.taxonomy.CATEGORIES` order.
    """
    _check_columns(index)
    rng = np.random.default_rng(seed)
    held: dict[str, tuple[str, ...]] = {}
    for category in CATEGORIES:
        paths = sorted(set(index.loc[index["object"] == category, "image_path"].astype(str)))
        if not paths:
            continue
        if len(paths) <= n_test:
            raise ValueError(
                f"category {category!r} has {len(paths)} image(s); the instance split holds out "
                f"{n_test} per category and needs at least {n_test + 1}"
            )
        chosen = rng.choice(len(paths), size=n_test, replace=False)
        held[category] = tuple(paths[int(k)] for k in sorted(chosen))
    return held


def _check_columns(index: pd.DataFrame) -> None:
    missing = [c for c in REQUIRED_COLUMNS if c not in index.columns]
    if missing:
        raise ValueError(
            f"sample index lacks column(s) {', '.join(missing)}; "
            f"needs {', '.join(REQUIRED_COLUMNS)}"
        )


def split_samples(
    index: pd.DataFrame, seed: int, kind: str = "phrase"
) -> tuple[np.ndarray, np.ndarray]:
    """Boolean ``(train, test)`` masks over the rows of a sample index.

    Args:
        index: one row per sample, with at least :data:`REQUIRED_COLUMNS`.
        seed: chooses the held-out phrasings (``phrase``) or images (``instance``).
        kind: one of :data:`SPLIT_KINDS`.

    Raises:
        ValueError: unknown ``kind``, missing columns, a pair outside the taxonomy, or a split
            that leaves an affordance present in ``index`` without training samples.
    """
    if kind not in SPLIT_KINDS:
        raise ValueError(f"unknown split kind {kind!r}; expected one of {', '.join(SPLIT_KINDS)}")
    _check_columns(index)
    objects = index["object"].astype(str).tolist()
    affordances = index["affordance"].astype(str).to_numpy()
    if kind == "phrase":
        held = held_out_phrasings(seed)
        pairs = list(zip(objects, affordances.tolist(), strict=True))
        unknown = sorted(set(pairs) - set(held))
        if unknown:
            raise ValueError(f"sample index has pair(s) outside the taxonomy: {unknown}")
        phrasings = index["phrasing"].astype(int).tolist()
        test = np.array([k in held[p] for p, k in zip(pairs, phrasings, strict=True)], dtype=bool)
    else:
        held_images = held_out_images(index, seed)
        paths = index["image_path"].astype(str).tolist()
        test = np.array(
            [path in held_images.get(obj, ()) for obj, path in zip(objects, paths, strict=True)],
            dtype=bool,
        )
    train = ~test
    for affordance in AFFORDANCES:
        present = affordances == affordance
        if present.any() and not train[present].any():
            raise ValueError(
                f"the {kind!r} split (seed {seed}) leaves affordance {affordance!r} without "
                f"training samples"
            )
    return train, test
