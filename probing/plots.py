"""Layer-wise plots of a sweep (Fig. 5), drawn on matplotlib's Agg canvas (no display needed).

* :func:`plot_accuracy_by_layer`: Fig. 5 left, probe accuracy against layer for every condition
  (mean over seeds, +-1 sample std band), one panel per model, with the uniform and majority
  chance levels; a text-only model (a sentence encoder) has its own panel, titled "text only".
* :func:`plot_delta_by_layer`: Fig. 5 right, Delta(l) = full - instruction_only for every model
  that has both conditions, with its paired-bootstrap 95% interval band.

Both take a :class:`~probing.results.SweepResult` (or its ``summary`` / ``delta`` table), draw into
``ax`` when given (else a new figure) and return the matplotlib ``Figure``; ``path=`` also writes
it as a PNG (atomically), ``note=`` writes a footnote under the axes (the report's note on stores
extracted differently).

Example:
    >>> fig = plot_accuracy_by_layer(sweep_result)
    >>> [ax.get_title() for ax in fig.axes]
    ['planted (linear probe)']
    >>> from affprobe.figures import new_figure
    >>> fig, (ax,) = new_figure()
    >>> plot_delta_by_layer(sweep_result, ax=ax) is fig
    True
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Sequence
from typing import Any

import pandas as pd

from affprobe.figures import figure_and_axes, save_figure
from probing.results import text_only_models

CONDITION_STYLE: dict[str, tuple[str, str]] = {
    "full": ("full (image + instruction)", "#1f77b4"),
    "instruction_only": ("instruction_only", "#ff7f0e"),
    "image_only": ("image_only", "#2ca02c"),
    "mismatched": ("mismatched", "#9467bd"),
}
MODEL_COLORS: tuple[str, ...] = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#e377c2")
Source = Any  # a SweepResult, or its summary or delta table


def _table(data: Source, name: str) -> pd.DataFrame:
    return data if isinstance(data, pd.DataFrame) else getattr(data, name)


def _axes(ax: Any, n_panels: int, width: float) -> tuple[Any, list[Any]]:
    from matplotlib.ticker import MaxNLocator

    fig, axes = figure_and_axes(ax, ncols=n_panels, width=width)
    if len(axes) != n_panels:
        raise ValueError(f"the plot has {n_panels} panel(s); got {len(axes)} axes")
    for a in axes:
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
    return fig, axes


def add_footnote(fig: Any, note: str | None, width: int = 110) -> Any:
    """Write ``note`` under the figure's axes (wrapped at ``width`` characters); saved with
    ``bbox_inches="tight"`` the figure grows to hold it."""
    if note:
        fig.text(0.01, 0.0, textwrap.fill(note, width), fontsize=7, ha="left", va="top",
                 color="#444444")
    return fig


def _finish(fig: Any, path: str | os.PathLike[str] | None, note: str | None = None) -> Any:
    add_footnote(fig, note)
    if path is not None:
        save_figure(fig, path, **({"bbox_inches": "tight"} if note else {}))
    return fig


def _ordered(values: Sequence[str], order: Sequence[str]) -> list[str]:
    return [v for v in order if v in set(values)] + sorted(set(values) - set(order))


def plot_accuracy_by_layer(
    data: Source,
    probe: str = "linear",
    models: Sequence[str] | None = None,
    *,
    ax: Any = None,
    path: str | os.PathLike[str] | None = None,
    note: str | None = None,
    decoded: str | None = None,
) -> Any:
    """Accuracy (%) against layer per condition, one panel per model (Fig. 5 left).

    ``ax``: one axes per model (a single axes for one model); default: a new figure.
    ``note``: a footnote under the axes (:func:`add_footnote`). ``decoded``: what is decoded
    (e.g. ``"named_object, 17 classes"``), in the first panel's y-axis label.
    """
    summary = _table(data, "summary")
    rows = summary[(summary["probe"] == probe)]
    if rows.empty:
        raise ValueError(f"no {probe!r} probe results to plot")
    models = list(models or dict.fromkeys(rows["model"]))
    text_only = set(text_only_models(rows))
    fig, axes = _axes(ax, len(models), 5.0)
    for i, (ax, model) in enumerate(zip(axes, models, strict=True)):
        mine = rows[rows["model"] == model]
        acc = mine[mine["metric"] == "accuracy"]
        for condition in _ordered(acc["condition"].unique(), list(CONDITION_STYLE)):
            label, color = CONDITION_STYLE.get(condition, (condition, None))
            part = acc[acc["condition"] == condition].sort_values("layer")
            mean, std = 100 * part["mean"].to_numpy(), 100 * part["std"].to_numpy()
            ax.plot(part["layer"], mean, marker="o", markersize=3, color=color, label=label)
            ax.fill_between(part["layer"], mean - std, mean + std, color=color, alpha=0.2, lw=0)
        for metric, style, text in (
            ("chance_uniform", "--", "chance (1/K)"),
            ("chance_majority", ":", "majority class"),
        ):
            level = mine[mine["metric"] == metric]["mean"]
            if not level.empty:
                ax.axhline(100 * level.mean(), color="gray", ls=style, lw=1, label=text)
        ax.set_title(f"{model} ({probe} probe{', text only' if model in text_only else ''})")
        ax.set_xlabel("layer (hidden-state index)")
        ax.set_ylabel("test accuracy (%)" + (f": {decoded}" if decoded and i == 0 else ""))
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    return _finish(fig, path, note)


def plot_delta_by_layer(
    data: Source,
    probe: str = "linear",
    models: Sequence[str] | None = None,
    *,
    ax: Any = None,
    path: str | os.PathLike[str] | None = None,
    note: str | None = None,
) -> Any:
    """Delta(l) (points) per model with its 95% interval band (Fig. 5 right); ``note``: a
    footnote under the axes."""
    delta = _table(data, "delta")
    rows = delta[delta["probe"] == probe]
    if rows.empty:
        raise ValueError(f"no {probe!r} Delta to plot (needs full and instruction_only)")
    present = set(rows["model"])  # text-only models have no Delta
    models = [m for m in (models or dict.fromkeys(rows["model"])) if m in present]
    fig, (ax,) = _axes(ax, 1, 5.5)
    for i, model in enumerate(models):
        part = rows[rows["model"] == model].sort_values("layer")
        color = MODEL_COLORS[i % len(MODEL_COLORS)]
        ax.plot(
            part["layer"], 100 * part["mean"], marker="o", markersize=3, color=color, label=model
        )
        if part["ci_low"].notna().all():
            ax.fill_between(
                part["layer"],
                100 * part["ci_low"],
                100 * part["ci_high"],
                color=color,
                alpha=0.2,
                lw=0,
            )
    ax.axhline(0, color="gray", lw=1)
    ax.set_title(f"visual contribution Δ = full − instruction_only ({probe})")
    ax.set_xlabel("layer (hidden-state index)")
    ax.set_ylabel("Δ (accuracy points)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _finish(fig, path, note)
