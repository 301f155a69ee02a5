"""Layer-wise plots of a sweep (Fig. 5), drawn with matplotlib's Agg canvas (no display needed).

* ``plot_accuracy_by_layer``: Fig. 5 left, probe accuracy against layer for every condition
  (mean over seeds, +-1 std band), one panel per model, with the uniform and majority chance
  levels.
* ``plot_delta_by_layer``: Fig. 5 right, Delta(l) = full - instruction_only for every model with
  its paired-bootstrap 95% interval band.

Both take the tables ``probing.sweep`` writes (``summary.csv``, ``delta.csv``) and write a PNG
atomically.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from affprobe.io import atomic_path

CONDITION_STYLE: dict[str, tuple[str, str]] = {
    "full": ("full (image + instruction)", "#1f77b4"),
    "instruction_only": ("instruction_only", "#ff7f0e"),
    "image_only": ("image_only", "#2ca02c"),
    "mismatched": ("mismatched", "#9467bd"),
}
MODEL_COLORS: tuple[str, ...] = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#e377c2")


def _figure(n_panels: int, width: float = 5.0, height: float = 3.6):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * n_panels, height), layout="constrained")
    FigureCanvasAgg(fig)
    from matplotlib.ticker import MaxNLocator

    axes = list(fig.subplots(1, n_panels, squeeze=False)[0])
    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    return fig, axes


def _save(fig, path: str | os.PathLike[str]) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return Path(path)


def _ordered(values: Sequence[str], order: Sequence[str]) -> list[str]:
    return [v for v in order if v in set(values)] + sorted(set(values) - set(order))


def plot_accuracy_by_layer(
    summary: pd.DataFrame,
    path: str | os.PathLike[str],
    probe: str = "linear",
    models: Sequence[str] | None = None,
) -> Path:
    """Accuracy (%) against layer per condition, one panel per model (Fig. 5 left)."""
    rows = summary[(summary["probe"] == probe)]
    if rows.empty:
        raise ValueError(f"no {probe!r} probe results to plot")
    models = list(models or dict.fromkeys(rows["model"]))
    fig, axes = _figure(len(models))
    for ax, model in zip(axes, models, strict=True):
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
        ax.set_title(f"{model} ({probe} probe)")
        ax.set_xlabel("layer (hidden-state index)")
        ax.set_ylabel("test accuracy (%)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def plot_delta_by_layer(
    delta: pd.DataFrame,
    path: str | os.PathLike[str],
    probe: str = "linear",
    models: Sequence[str] | None = None,
) -> Path:
    """Delta(l) (points) per model with its 95% interval band (Fig. 5 right)."""
    rows = delta[delta["probe"] == probe]
    if rows.empty:
        raise ValueError(f"no {probe!r} Delta to plot (needs full and instruction_only)")
    models = list(models or dict.fromkeys(rows["model"]))
    fig, (ax,) = _figure(1, width=5.5)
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
    return _save(fig, path)
