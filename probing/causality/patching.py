"""Interchange interventions: pairs of test instructions on one image that need different
affordances, and what patching the source's state into the base run moves.

:func:`interchange_pairs` pairs every test row (the base) with one test row of the same image
whose affordance differs (the source), drawn with ``numpy.random.default_rng(seed)`` in row
order; a row with no such partner is left out. The base run with the source's state at layer
``l`` (last prompt token) in place is then read: does the downstream probe follow the source
(interchange accuracy), and is its next-token distribution nearer the source's than the base's?

Example:
    >>> import pandas as pd
    >>> index = pd.DataFrame({"image_path": ["a", "a", "a", "b", "b"]})
    >>> labels = np.array([0, 0, 1, 0, 0])
    >>> test = np.array([True, True, True, True, True])
    >>> base, source = interchange_pairs(index, test, labels, seed=0)
    >>> base.tolist(), source.tolist()          # image b has one affordance: no pairs there
    ([0, 1, 2], [2, 2, 1])
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def interchange_pairs(index: pd.DataFrame, test: np.ndarray, labels: np.ndarray,
                      seed: int, image_column: str = "image_path"
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``(base rows, source rows)``: each test row with a test row of the same image and
    another label (see the module)."""
    rng = np.random.default_rng(seed)
    images = index[image_column].astype(str).to_numpy()
    rows = np.flatnonzero(test)
    base, source = [], []
    for row in rows:
        partners = rows[(images[rows] == images[row]) & (labels[rows] != labels[row])]
        if len(partners):
            base.append(row)
            source.append(int(partners[rng.integers(len(partners))]))
    return np.array(base, dtype=np.int64), np.array(source, dtype=np.int64)
