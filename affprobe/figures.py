"""Figures without pyplot state: new figures on the Agg canvas, drawing into a given axes, and
atomic PNG saving.

Plot functions in both halves follow one convention: ``plot_x(data, ..., ax=None)`` draws into
``ax`` (or a new figure) and returns the matplotlib ``Figure``; ``save_figure(fig, path)`` writes
it. A notebook keeps drawing on the returned figure.

Example:
    >>> fig, (ax,) = new_figure()
    >>> _ = ax.plot([0, 1], [1, 0])
    >>> fig is figure_and_axes(ax)[0]
    True
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from affprobe.io import atomic_path


def new_figure(ncols: int = 1, nrows: int = 1, *, width: float = 5.0, height: float = 3.6,
               layout: str | None = "constrained") -> tuple[Any, list[Any]]:
    """A new figure on the Agg canvas (no pyplot, no GUI) and its axes, row-major."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height * nrows), layout=layout)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, [ax for row in axes for ax in row]


def figure_and_axes(ax: Any = None, **kwargs: Any) -> tuple[Any, list[Any]]:
    """``(ax.figure, [ax])`` when an axes is given, else :func:`new_figure` ``(**kwargs)``."""
    if ax is None:
        return new_figure(**kwargs)
    axes = list(ax) if isinstance(ax, (list, tuple)) else [ax]
    return axes[0].get_figure(), axes


def save_figure(fig: Any, path: str | os.PathLike[str], *, dpi: int = 120, **kwargs: Any) -> Path:
    """Write ``fig`` to ``path`` atomically; the format comes from the suffix (``.png``...)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=dpi, **kwargs)
    return path
