"""Statistics of a sweep: seed aggregates, paired bootstrap intervals and permutation p-values for
Delta (Eq. 5), chance levels, the image_only ceiling a split allows, and the control task of
Hewitt & Liang (2019).

Delta at a layer compares two conditions scored on the *same* test items (one split per seed), so
both tests are paired over items:

* ``paired_bootstrap_ci``: resample each seed's test items with replacement (the same resample for
  both conditions), average the per-seed Delta over seeds, take percentiles.
* ``paired_permutation_pvalue``: under "the condition does not matter", swapping an item's full and
  instruction-only outcomes is equally likely; flip each item's sign at random and count how often
  ``|mean Delta|`` reaches the observed one (two-sided, ``(1 + hits) / (1 + n)``).

Example:
    >>> import numpy as np
    >>> d = [np.array([[1.0, 0.0, 1.0, 1.0]])]          # one seed, one layer, four items
    >>> low, high = paired_bootstrap_ci(d, 200, np.random.default_rng(0))
    >>> bool(low[0] <= 0.75 <= high[0])
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from prompts.splits import label_ids


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (``ddof=1``; 0 for a single value)."""
    arr = np.asarray(values, dtype=np.float64)
    # Identical values give exactly 0, not the rounding residue of their mean.
    std = float(arr.std(ddof=1)) if len(arr) > 1 and np.ptp(arr) > 0 else 0.0
    return float(arr.mean()), std


def macro_f1(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Unweighted mean of per-class F1 over the classes in ``y_true`` or ``y_pred``.

    The definition of ``sklearn.metrics.f1_score(average="macro", zero_division=0)``, without
    its per-call overhead (a sweep scores thousands of (layer, seed) pairs).
    """
    labels, inverse = np.unique(np.concatenate([y_true, y_pred]), return_inverse=True)
    t, p = inverse[: len(y_true)], inverse[len(y_true) :]
    k = len(labels)
    tp = np.bincount(t[t == p], minlength=k)
    denominator = np.bincount(t, minlength=k) + np.bincount(p, minlength=k)  # 2tp + fp + fn
    f1 = np.divide(2 * tp, denominator, out=np.zeros(k), where=denominator > 0)
    return float(f1.mean())


def majority_chance(y_train: np.ndarray, y_test: np.ndarray) -> float:
    """Test accuracy of always predicting the most frequent training label (lowest on ties)."""
    labels, counts = np.unique(y_train, return_counts=True)
    return float(np.mean(y_test == labels[np.argmax(counts)]))


CEILING_RULE = (
    "the image alone cannot tell apart the labels of one image's instructions, so at best each "
    "image gets its most frequent label among its test rows"
)


def image_only_ceiling(index: pd.DataFrame, test: np.ndarray) -> float:
    """The best test accuracy an image_only probe can reach under a split (``test``: the
    ``[N]`` test mask over the rows of the sample ``index``).

    An image_only input is the image alone, so every test row of one image gets the same
    prediction: at best that image's most frequent test label. Under the phrase split the
    images of a category carry the same test rows, so this is, per category, the majority
    affordance's test rows; on the paper's set every pair has 12 test rows (3 phrasings x 4
    images), so the 17 categories give exactly 17 x 12 / 408 = 0.5.
    """
    test = np.asarray(test, dtype=bool)
    if not test.any():
        raise ValueError("the split has no test rows")
    rows = pd.DataFrame({"image_path": index["image_path"].to_numpy(),
                         "label": label_ids(index)})[test]
    counts = rows.groupby(["image_path", "label"]).size()
    return float(counts.groupby(level=0).max().sum() / len(rows))


def paired_bootstrap_ci(
    diffs: Sequence[np.ndarray], n_boot: int, rng: np.random.Generator, level: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile interval of the seed-averaged mean of paired per-item differences.

    Args:
        diffs: one array per seed, ``[layers, n_test_items]``, e.g. ``correct_full -
            correct_instruction_only`` (values -1, 0, 1).
        n_boot: resamples; each resamples every seed's items, shared by all layers.
        rng: the generator (the caller seeds it).
        level: coverage of the interval.

    Returns:
        ``low, high`` arrays ``[layers]``.
    """
    stats = 0.0
    for d in diffs:
        idx = rng.integers(0, d.shape[1], size=(n_boot, d.shape[1]))
        stats = stats + np.stack([row[idx].mean(1) for row in d], 0)  # [layers, n_boot]
    stats = stats / len(diffs)
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(stats, [tail, 100 - tail], axis=1)
    return low, high


def paired_permutation_pvalue(
    diffs: Sequence[np.ndarray], n_perm: int, rng: np.random.Generator
) -> np.ndarray:
    """Two-sided sign-flip p-value of the seed-averaged mean difference, per layer.

    Args:
        diffs: as in ``paired_bootstrap_ci``.
        n_perm: random relabellings (each flips every item's pair, shared by all layers).

    Returns:
        p-values ``[layers]``, each in ``[1 / (n_perm + 1), 1]``.
    """
    observed = np.mean([d.mean(1) for d in diffs], 0)  # [layers]
    null = 0.0
    for d in diffs:
        signs = rng.choice(np.array([-1.0, 1.0]), size=(n_perm, d.shape[1]))
        null = null + d @ signs.T / d.shape[1]  # [layers, n_perm]
    null = null / len(diffs)
    hits = (np.abs(null) >= np.abs(observed)[:, None] - 1e-12).sum(1)
    return (1 + hits) / (1 + n_perm)


def control_labels(index: pd.DataFrame, labels: np.ndarray, seed: int) -> np.ndarray:
    """Control task: every instruction gets one fixed random label (Hewitt & Liang, 2019).

    The instructions' true labels are randomly permuted across instructions, so the control task
    keeps the real task's label frequencies but relates to the states only through the
    instruction's identity. A probe can only score above chance on it by
    memorising instructions seen in training, which the phrase split never tests (so there the
    control accuracy sits at chance); under the instance split it measures memorisation.

    Args:
        index: the store index (``instruction_id`` column), one row per sample.
        labels: the true labels per row (encoded ``0..K-1``).
        seed: the sweep seed.
    """
    instructions, first = np.unique(index["instruction_id"].to_numpy(), return_index=True)
    true_per_instruction = labels[first]
    rng = np.random.default_rng([seed, 2])
    mapping = dict(zip(instructions, rng.permutation(true_per_instruction), strict=True))
    return np.array([mapping[i] for i in index["instruction_id"].to_numpy()], dtype=np.int64)
