"""Figures of the segmentation half: Fig. 2 curves, the Fig. 3 bar chart, the Fig. 4 grid.

Every function draws into the axes it is given (``ax=`` or ``axes=`` for several panels) or a
new figure, and returns the matplotlib ``Figure``; ``path=`` also writes it as a PNG.

Example:
    >>> fig = plot_curves([seg_run / "metrics.csv"])
    >>> [ax.get_title() for ax in fig.axes]
    ['validation loss', 'mean IoU @ 0.5', 'normal angular error (deg)']
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from affprobe.figures import figure_and_axes, new_figure, save_figure
from affprobe.images import read_rgb
from affprobe.taxonomy import AFFORDANCES
from segmentation.palette import PALETTE
from segmentation.published import M2F_AFF, M2F_AFF_MEAN

PANELS = (
    ("val_loss", "validation loss"),
    ("val_miou", "mean IoU @ 0.5"),
    ("val_normal_deg", "normal angular error (deg)"),
)
EXAMPLE_COLUMNS = (
    ("rgb", "RGB"),
    ("gt", "Ground truth"),
    ("pred", "Prediction"),
    ("normals", "Predicted normals"),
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


def _width_inches(ax: Any) -> float:
    """The width of an axes in inches (as laid out now)."""
    return ax.get_position().width * ax.get_figure().get_figwidth()


def _tick_label_sizes(ax: Any) -> list[tuple[float, float]]:
    """Width and height of each x tick label of ``ax``, points (measured in its font)."""
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import text_to_path

    labels = ax.get_xticklabels()
    font = FontProperties(size=labels[0].get_fontsize())
    return [text_to_path.get_text_width_height_descent(label.get_text(), font, ismath=False)[:2]
            for label in labels]


def _widest_tick_label_inches(ax: Any) -> float:
    return max(width for width, _ in _tick_label_sizes(ax)) / 72


def _tick_labels_inches(ax: Any, rotation: float) -> float:
    """How far below an axes its x tick labels reach, inches (ticks, padding, the tallest label
    at ``rotation`` degrees)."""
    angle = math.radians(rotation)
    extent = max(w * math.sin(angle) + h * math.cos(angle) for w, h in _tick_label_sizes(ax))
    return (extent + 3.5 + 3.5 + 4.0) / 72  # + tick length, label padding, a gap


def _flat(axes: Any) -> list[Any]:
    return list(np.asarray(axes, dtype=object).ravel())


def plot_curves(
    metrics_files: Sequence[str | os.PathLike[str]],
    labels: Sequence[str] | None = None,
    *,
    axes: Sequence[Any] | None = None,
    path: str | os.PathLike[str] | None = None,
) -> Any:
    """Fig. 2: the three validation curves of each run against its epochs (three panels)."""
    labels = list(labels) if labels is not None else [Path(p).parent.name for p in metrics_files]
    own = axes is None
    if own:
        fig, axes = new_figure(len(PANELS), width=4.2, height=3.2, layout="constrained")
    else:
        fig, axes = figure_and_axes(_flat(axes))
    if len(axes) != len(PANELS):
        raise ValueError(f"plot_curves draws {len(PANELS)} panels, got {len(axes)} axes")
    for metrics, label in zip(metrics_files, labels, strict=True):
        columns = read_metrics(metrics)
        for ax, (key, _) in zip(axes, PANELS, strict=True):
            values = columns.get(key, [])
            if any(not math.isnan(v) for v in values):
                ax.plot(columns["epoch"], values, marker="o", markersize=3, label=label)
    from matplotlib.ticker import MaxNLocator  # lazy: as the module's other matplotlib use

    for ax, (_, title) in zip(axes, PANELS, strict=True):
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole numbers
        ax.set_title(title)
        ax.grid(alpha=0.3)
    if len(metrics_files) > 1 and own:  # below the panels: inside one it hides curves
        fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", ncol=3,
                   fontsize=8, frameon=False)
    elif len(metrics_files) > 1:
        axes[0].legend(fontsize=8)
    if path is not None:
        save_figure(fig, path, dpi=110)
    return fig


def plot_per_class(
    groups: Sequence[Any], *, ax: Any = None, path: str | os.PathLike[str] | None = None
) -> Any:
    """Fig. 3: per-class Jaccard bars of each measured model beside published M2F-AFF.

    In an axes too narrow for the class names side by side they are slanted, so that they never
    overlap. ``groups`` are :class:`segmentation.report.RunGroup`
    (``load_groups({label: [eval_dir]})``); several summaries in a group draw their sample std
    (ddof 1) as error bars.
    """
    from matplotlib.transforms import ScaledTranslation

    fig, (ax,) = figure_and_axes(ax, width=9, height=3.6, layout=None)
    series = []
    for g in groups:
        stats = [g.stat("per_class", cls, "jaccard") for cls in AFFORDANCES]
        series.append((g.label, [m for m, _ in stats], [s for _, s in stats], len(g.summaries)))
    series.append((f"M2F-AFF [3] (published, paper Fig. 3; mean {M2F_AFF_MEAN:.2f})",
                   list(M2F_AFF.values), [0.0] * 7, 1))
    width = 0.8 / len(series)
    x = np.arange(len(AFFORDANCES))
    for i, (label, means, stds, n) in enumerate(series):
        ax.bar(
            x + (i - (len(series) - 1) / 2) * width,
            np.nan_to_num(means),
            width,
            yerr=np.nan_to_num(stds) if n > 1 else None,
            capsize=2,
            label=label,
            color=None if i < len(series) - 1 else "0.6",
        )
    ax.set_xticks(x, AFFORDANCES)
    crowded = _widest_tick_label_inches(ax) + 0.1 > _width_inches(ax) / len(AFFORDANCES)
    rotation = 30.0 if crowded else 0.0
    if rotation:  # a narrow axes: slanted names do not collide
        ax.tick_params(axis="x", labelrotation=rotation)
        for label in ax.get_xticklabels():
            label.set_horizontalalignment("right")
            label.set_rotation_mode("anchor")
    ax.set_ylabel("Jaccard x100")
    ax.set_ylim(0, 100)
    ax.set_title("Per-class Jaccard (aff-seg-eval protocol)")
    # Below the axes and its class names (a fixed distance in inches, whatever the layout
    # makes of the axes), so it hides none of the bars.
    below = ScaledTranslation(0, -_tick_labels_inches(ax, rotation), fig.dpi_scale_trans)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, 0),
              bbox_transform=ax.transAxes + below, ncol=2, frameon=False)
    ax.grid(axis="y", alpha=0.3)
    if path is not None:
        save_figure(fig, path, bbox_inches="tight")
    return fig


def example_names(examples_dir: str | os.PathLike[str]) -> list[str]:
    """Names of the examples in an ``examples/`` folder (each has _rgb, _gt, _pred PNGs)."""
    folder = Path(examples_dir)
    if not folder.is_dir():
        raise FileNotFoundError(
            f"{folder} not found: `segment eval --checkpoint ...` writes examples/ for Fig. 4"
        )
    names = sorted(p.name[: -len("_rgb.png")] for p in folder.glob("*_rgb.png"))
    if not names:
        raise FileNotFoundError(f"{folder} holds no <name>_rgb.png examples")
    return names


def plot_examples(
    examples_dir: str | os.PathLike[str],
    max_examples: int = 6,
    *,
    axes: Any = None,
    path: str | os.PathLike[str] | None = None,
) -> Any:
    """Fig. 4: one example per row: RGB, ground truth, prediction, predicted normals.

    ``axes`` is a grid of (examples x 4) axes (or a flat list, row-major).
    """
    from matplotlib.patches import Patch
    folder = Path(examples_dir)
    names = example_names(folder)[:max_examples]
    columns = len(EXAMPLE_COLUMNS)
    if axes is None:
        fig, grid = new_figure(columns, len(names), width=2.5, height=2.5, layout=None)
    else:
        fig, grid = figure_and_axes(_flat(axes))
    if len(grid) != columns * len(names):
        raise ValueError(f"{len(names)} examples need {len(names)} x {columns} axes, "
                         f"got {len(grid)}")
    for r, name in enumerate(names):
        row = grid[r * columns : (r + 1) * columns]
        for ax, (suffix, title) in zip(row, EXAMPLE_COLUMNS, strict=True):
            ax.axis("off")
            file = folder / f"{name}_{suffix}.png"
            if file.is_file():
                ax.imshow(read_rgb(file, exif=False))
            else:
                ax.text(0.5, 0.5, "no normals", ha="center", va="center", transform=ax.transAxes)
            if r == 0:
                ax.set_title(title, fontsize=9)
        row[0].text(-0.05, 0.5, name, rotation=90, ha="right", va="center", fontsize=7,
                    transform=row[0].transAxes)
    handles = [
        Patch(color=np.array(PALETTE[i]) / 255, label=a) for i, a in enumerate(AFFORDANCES, 1)
    ]
    fig.legend(handles=handles, loc="lower center", ncol=7, fontsize=8, frameon=False)
    if axes is None:
        fig.subplots_adjust(bottom=0.4 / fig.get_figheight(), wspace=0.02, hspace=0.05)
    if path is not None:
        save_figure(fig, path, bbox_inches="tight")
    return fig
