"""Fig. 2: validation curves (loss, mean IoU at 0.5, normal angular error) of one or more runs.

Example:
    >>> plot_curves(["runs/s1/metrics.csv", "runs/s2/metrics.csv"], "fig2.png")  # doctest: +SKIP
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from pathlib import Path

from affprobe.io import atomic_path

PANELS = (
    ("val_loss", "validation loss"),
    ("val_miou", "mean IoU @ 0.5"),
    ("val_normal_deg", "normal angular error (deg)"),
)


def read_metrics(path: str | os.PathLike[str]) -> dict[str, list[float]]:
    """Columns of a ``metrics.csv`` as float lists."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing metrics file {path}")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise ValueError(f"{path} has no epochs yet")
    return {key: [float(row[key]) for row in rows] for key in rows[0]}


def plot_curves(
    metrics_files: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    labels: Sequence[str] | None = None,
) -> Path:
    """Plot the three validation curves of each run against its epochs into ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(labels) if labels is not None else [Path(p).parent.name for p in metrics_files]
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.2))
    for path, label in zip(metrics_files, labels, strict=True):
        columns = read_metrics(path)
        for ax, (key, _) in zip(axes, PANELS, strict=True):
            values = columns.get(key, [])
            if any(not math.isnan(v) for v in values):
                ax.plot(columns["epoch"], values, marker="o", markersize=3, label=label)
    for ax, (_, title) in zip(axes, PANELS, strict=True):
        ax.set_xlabel("epoch")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    if len(metrics_files) > 1:
        axes[0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return Path(out)
