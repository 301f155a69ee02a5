"""Colours of the label ids and of surface normals, shared by overlays, examples and figures.

Example:
    >>> colorize_labels(np.array([[0, 2]])).tolist()
    [[[0, 0, 0], [0, 130, 200]]]
    >>> colorize_normals(np.array([[[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]]])).tolist()
    [[[128, 128, 0], [0, 0, 0]]]
"""

from __future__ import annotations

import numpy as np

#: RGB colour per label id (0 background).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (0, 0, 0),
    (230, 25, 75),  # grasp
    (0, 130, 200),  # cut
    (255, 225, 25),  # scoop
    (60, 180, 75),  # contain
    (145, 30, 180),  # pound
    (70, 240, 240),  # support
    (245, 130, 48),  # wrap-grasp
)


def colorize_labels(labels: np.ndarray) -> np.ndarray:
    """Label map [H, W] (ids 0..7) -> RGB uint8 [H, W, 3] with :data:`PALETTE`."""
    return np.asarray(PALETTE, dtype=np.uint8)[np.asarray(labels, dtype=np.int64)]


def colorize_normals(normals_hw3: np.ndarray) -> np.ndarray:
    """Unit normals [H, W, 3] -> RGB uint8 with (n + 1) / 2; invalid (0) vectors are black."""
    n = np.asarray(normals_hw3, dtype=np.float32)
    rgb = np.clip((n + 1.0) * 0.5 * 255.0 + 0.5, 0, 255).astype(np.uint8)
    rgb[np.linalg.norm(n, axis=-1) < 1e-6] = 0
    return rgb
