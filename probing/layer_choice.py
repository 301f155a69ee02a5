"""Choosing a router's layer without looking at its test phrasings (``probe router --layer best``).

A router is scored on the phrasings its seed holds out (3 of each pair's 10,
:func:`prompts.splits.held_out_phrasings`). Its layer is chosen on the training phrasings alone,
split the same phrase-disjoint way: for each validation seed, ``phrasings`` of each pair's
training phrasings are held out as validation rows (:func:`validation_masks`: drawn with
``numpy.random.default_rng(seed)``, pairs in taxonomy order, like the test phrasings), the probe
is fitted on the other training rows at every layer of the store and scored on the validation
rows, and the layer of highest mean validation accuracy over the seeds wins, ties to the lower
(:func:`choose_layer`). The test rows are neither fitted nor scored here, so the router's
accuracy on them is untouched by the choice; :func:`choice_summary` says what was chosen on
what, in the words ``router.json`` (``layer_choice["summary"]``) and ``probe router`` print.

Example:
    >>> import numpy as np
    >>> from prompts.splits import split_samples
    >>> index = planted_store.index
    >>> train, _ = split_samples(index, 42)
    >>> fit, validation, per_pair = validation_masks(index, train, phrasings=2, seeds=(1, 2))
    >>> per_pair, int(train.sum()), validation.sum(1).tolist()   # 34 pairs x 2 x 2 images
    (7, 476, [136, 136])
    >>> all(np.array_equal(f | v, train) and not (f & v).any() for f, v in zip(fit, validation))
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
import torch

from probing.config import RouterConfig
from probing.probes.linear import fit_linear_stack
from probing.probes.mlp import fit_mlp_stack
from prompts.splits import cell_groups, is_paper_index, row_units


def _cells(index: pd.DataFrame) -> tuple[list[tuple[str, str]], list[Any], list[tuple[str, str]]]:
    """Each row's (object, label) cell and group (:func:`prompts.splits.row_units`), and the
    cells present in draw order (the taxonomy's on the paper's set)."""
    rows, groups = row_units(index)
    order = {cell: i for i, cell in enumerate(cell_groups(index))}
    present = sorted(set(rows), key=lambda c: (order.get(c, len(order)), c))
    return rows, groups, present


def validation_masks(
    index: pd.DataFrame, train: np.ndarray, phrasings: int, seeds: Sequence[int]
) -> tuple[np.ndarray, np.ndarray, int | None]:
    """``(fit, validation, per_pair)``: ``[V, N]`` masks, one row per seed, splitting the
    training rows ``train`` group-disjointly: ``phrasings`` of each (object, label) cell's
    training groups (the phrasings of a pair, on the paper's set) are validation rows, the rest
    are fitted on; ``per_pair`` is the number of training groups each cell has (None when cells
    differ).

    Raises ``ValueError`` naming a cell with no more training groups than ``phrasings``.
    """
    train = np.asarray(train, dtype=bool)
    rows, groups, present = _cells(index)
    paper = is_paper_index(index)
    available = {}
    for cell in present:
        mine = [g for r, g, t in zip(rows, groups, train, strict=True) if t and r == cell]
        available[cell] = sorted(set(mine)) if paper else list(dict.fromkeys(mine))
        if len(available[cell]) <= phrasings:
            raise ValueError(
                f"{'pair' if paper else '(object, label)'} {cell} has {len(available[cell])} "
                f"training {'phrasing(s)' if paper else 'group(s)'}; holding out {phrasings} for "
                "validation (--validation-phrasings) leaves none to fit on"
            )
    fits, validations = [], []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        held = {cell: {ks[int(i)] for i in rng.choice(len(ks), size=phrasings, replace=False)}
                for cell, ks in available.items()}
        validation = train & np.array([g in held[r] for r, g in zip(rows, groups, strict=True)])
        validations.append(validation)
        fits.append(train & ~validation)
    counts = {len(ks) for ks in available.values()}
    return np.stack(fits), np.stack(validations), counts.pop() if len(counts) == 1 else None


def _logits(X: torch.Tensor, y: torch.Tensor, fit: torch.Tensor, n_classes: int,
            config: RouterConfig, layer_ids: Sequence[int]) -> torch.Tensor:
    """Logits ``[L, V, N, K]`` of the probe fitted on each validation seed's fit rows."""
    if config.probe == "linear":
        return fit_linear_stack(X, y, fit, n_classes, config.linear).logits
    stack = fit_mlp_stack(X, y, fit, n_classes, config.mlp, seeds=list(config.validation_seeds),
                          layer_ids=list(layer_ids))
    return stack.decision_function(X)


def choose_layer(
    X: torch.Tensor,
    y: np.ndarray,
    train: np.ndarray,
    index: pd.DataFrame,
    config: RouterConfig,
    layer_ids: Sequence[int],
) -> dict[str, Any]:
    """The layer of highest mean validation accuracy (ties to the lower) and how it was chosen.

    Args:
        X: the ``full`` states ``[L, N, d]`` of the candidate layers ``layer_ids``.
        y: labels ``[N]`` (0..K-1); train: the ``[N]`` training rows of the router's seed.
        index: the store's index (pairs and phrasings).
        config: the probe, its settings, ``validation_phrasings`` and ``validation_seeds``.

    Returns the ``layer_choice`` entry of ``router.json`` (but its ``summary``:
    :func:`choice_summary`).
    """
    seeds = [int(s) for s in config.validation_seeds]
    fit, validation, per_pair = validation_masks(index, train, config.validation_phrasings, seeds)
    n_classes = int(y.max()) + 1
    yt = torch.from_numpy(y).to(X.device)
    logits = _logits(X, yt, torch.from_numpy(fit).to(X.device), n_classes, config, layer_ids)
    correct = (logits.argmax(-1).cpu().numpy() == y[None, None])  # [L, V, N]
    accuracy = np.stack([correct[:, v][:, validation[v]].mean(1) for v in range(len(seeds))], 1)
    by_layer = accuracy.mean(1)
    best = int(np.argmax(by_layer))  # the first maximum: ties go to the lower layer
    return {
        "layer": int(layer_ids[best]),
        "rule": f"the layer of highest mean validation accuracy of the {config.probe} probe over "
                "the validation seeds (ties to the lower layer)",
        "chosen_on": "validation phrasings carved from the training phrasings; the test "
                     "phrasings are not used",
        "validation": {
            "unit": "phrasings" if is_paper_index(index) else "groups",
            "phrasings_per_pair": config.validation_phrasings,
            "training_phrasings_per_pair": per_pair,
            "seeds": seeds,
            "n_fit": [int(m.sum()) for m in fit],
            "n_validation": [int(m.sum()) for m in validation],
        },
        "validation_accuracy": float(by_layer[best]),
        "validation_accuracy_by_layer": {int(k): float(v)
                                         for k, v in zip(layer_ids, by_layer, strict=True)},
    }


def choice_summary(choice: dict[str, Any], accuracy: float, seed: int) -> str:
    """One sentence: which layer, chosen on what, and the router's accuracy on what."""
    unit = (choice.get("validation") or {}).get("unit", "phrasings")
    scored = f"accuracy {accuracy:.3f} on the test {unit} (seed {seed})"
    validation = choice.get("validation")
    if not validation:
        return f"layer {choice['layer']} given (--layer); {scored}"
    unit = validation.get("unit", "phrasings")
    cell = "pair" if unit == "phrasings" else "(object, label)"
    of = validation["training_phrasings_per_pair"]
    of = f"each {cell}'s {of}" if of else f"each {cell}'s"
    seeds = ", ".join(str(s) for s in validation["seeds"])
    return (f"layer {choice['layer']} chosen on validation {unit} "
            f"({validation['phrasings_per_pair']} of {of} training {unit}, seeds {seeds}); "
            f"{scored}, unseen by the choice")
