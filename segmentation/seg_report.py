"""Tab. 2-4 style tables, the Fig. 3 per-class bar chart and the Fig. 4 qualitative grid.

Inputs are evaluation folders written by :mod:`segmentation.evaluate` (``summary.json`` and,
for Fig. 4, ``examples/``). Runs sharing a label (e.g. three seeds of one model) are reported
as mean +- std, as in the paper. Published figures (Tab. 2, Tab. 3, M2F-AFF per class for
Fig. 3, Tab. 4) are printed beside the measured ones, marked as published.

Example:
    >>> write_report({"ours": ["runs/eval-41", "runs/eval-42"]}, "reports/seg")  # doctest: +SKIP
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from affprobe.io import atomic_path, write_run_info, write_text
from affprobe.taxonomy import AFFORDANCES

#: RGB colour per label id (0 background); used by overlays, examples and Fig. 4.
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

#: Published rows of Tab. 2: method, Jaccard x100, F^w_beta x100 (as printed in the paper).
PUBLISHED_TAB2: tuple[tuple[str, str, str], ...] = (
    ("CNN [3]", "57.44", "—"),
    ("AffordanceNet [10]", "63.33", "—"),
    ("DRNAtt [14]", "69.50", "—"),
    ("DeepLabV3 [7]", "70.19", "79.36"),
    ("M2F-AFF [3] (previous best)", "75.86", "—"),
    ("Paper: ours (multi-task, w/ normals, 3 seeds)", "80.29 ± 0.29", "86.07 ± 0.21"),
    ("Paper: ours (multi-task, w/o normals, 1 seed)", "82.92", "87.79"),
)
#: Published per-class Jaccard x100 (Fig. 3 and Tab. 3), in label-id order.
PUBLISHED_PER_CLASS: dict[str, tuple[float, ...]] = {
    "M2F-AFF (published)": (68.73, 87.43, 56.52, 85.57, 66.72, 79.42, 86.66),
    "DeepLabV3 (paper)": (64.99, 77.69, 40.88, 71.51, 73.58, 77.61, 85.06),
    "Paper: ours w/ normals": (71.77, 87.00, 60.72, 86.89, 85.31, 83.26, 87.10),
    "Paper: ours w/o normals": (72.98, 88.44, 70.61, 88.47, 86.37, 86.14, 87.42),
}
M2F_AFF_MEAN = 75.86
#: Published Tab. 4: mean error (degrees) and % within 11.25/22.5/30 degrees.
PUBLISHED_TAB4 = ("Paper: ours", 21.65, 24.1, 62.7, 79.3)


def colorize_labels(labels: np.ndarray) -> np.ndarray:
    """Label map [H, W] (ids 0..7) -> RGB uint8 [H, W, 3] with :data:`PALETTE`."""
    return np.asarray(PALETTE, dtype=np.uint8)[np.asarray(labels, dtype=np.int64)]


def colorize_normals(normals_hw3: np.ndarray) -> np.ndarray:
    """Unit normals [H, W, 3] -> RGB uint8 with (n + 1) / 2; invalid (0) vectors are black."""
    n = np.asarray(normals_hw3, dtype=np.float32)
    rgb = np.clip((n + 1.0) * 0.5 * 255.0 + 0.5, 0, 255).astype(np.uint8)
    rgb[np.linalg.norm(n, axis=-1) < 1e-6] = 0
    return rgb


@dataclass
class ReportConfig:
    """What ``segment report`` was asked for."""

    runs: dict[str, list[str]]
    out_dir: str
    examples_from: str | None = None
    max_examples: int = 6


@dataclass
class RunGroup:
    """Evaluation summaries of one labelled model (one per seed)."""

    label: str
    summaries: list[dict[str, Any]]

    def stat(self, *keys: str) -> tuple[float, float]:
        """Mean and std (population, as numpy's default) of a nested summary value."""
        values = []
        for summary in self.summaries:
            node: Any = summary
            for key in keys:
                node = node.get(key) if isinstance(node, Mapping) else None
            values.append(math.nan if node is None else float(node))
        arr = np.array(values, dtype=np.float64)
        if np.isnan(arr).all():
            return math.nan, math.nan
        return float(np.nanmean(arr)), float(np.nanstd(arr))


def load_summary(eval_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Read ``summary.json`` of an evaluation folder, with a clear error."""
    path = Path(eval_dir) / "summary.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} not found: pass folders written by `segment eval --out DIR`"
        )
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"corrupt summary file {path}: {err}") from None


def load_groups(runs: Mapping[str, Sequence[str | os.PathLike[str]]]) -> list[RunGroup]:
    """``{"label": [eval_dir, ...]}`` -> groups in the given order."""
    if not runs:
        raise ValueError("no evaluation folders given")
    return [RunGroup(label, [load_summary(d) for d in dirs]) for label, dirs in runs.items()]


def _fmt(mean: float, std: float, n: int, digits: int = 2, unit: str = "") -> str:
    if math.isnan(mean):
        return "—"
    text = f"{mean:.{digits}f}{unit}"
    return f"{text} ± {std:.{digits}f}" if n > 1 else text


@dataclass
class Table:
    """A small table that renders as Markdown, CSV and LaTeX."""

    title: str
    header: list[str]
    rows: list[list[str]]

    def markdown(self) -> str:
        lines = [f"**{self.title}**", "", "| " + " | ".join(self.header) + " |"]
        lines.append("|" + "|".join(["---"] + ["---:"] * (len(self.header) - 1)) + "|")
        lines += ["| " + " | ".join(row) + " |" for row in self.rows]
        return "\n".join(lines) + "\n"

    def csv(self) -> str:
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(self.header)
        writer.writerows(self.rows)
        return buffer.getvalue()

    def latex(self) -> str:
        def esc(text: str) -> str:
            for a, b in (
                ("\\", r"\textbackslash{}"),
                ("&", r"\&"),
                ("%", r"\%"),
                ("_", r"\_"),
                ("#", r"\#"),
                ("±", r"$\pm$"),
                ("—", "--"),
                ("°", r"$^\circ$"),
            ):
                text = text.replace(a, b)
            return text

        spec = "l" + "r" * (len(self.header) - 1)
        lines = [
            r"\begin{table}[t]",
            r"\centering",
            rf"\caption{{{esc(self.title)}}}",
            rf"\begin{{tabular}}{{{spec}}}",
            r"\toprule",
            " & ".join(esc(h) for h in self.header) + r" \\",
            r"\midrule",
        ]
        lines += [" & ".join(esc(c) for c in row) + r" \\" for row in self.rows]
        lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
        return "\n".join(lines) + "\n"


def table_main(groups: Sequence[RunGroup]) -> Table:
    """Tab. 2: published rows, then each measured model (Jaccard, F^w_beta, x100)."""
    rows = [list(row) for row in PUBLISHED_TAB2]
    for g in groups:
        n = len(g.summaries)
        label = g.label + (f" ({n} runs)" if n > 1 else "")
        rows.append([label, _fmt(*g.stat("jaccard"), n), _fmt(*g.stat("fbeta"), n)])
    beta2 = {s.get("beta2") for g in groups for s in g.summaries}
    b = ", ".join(f"{x:g}" for x in sorted(v for v in beta2 if v is not None)) or "0.3"
    return Table(
        f"Tab. 2 style: aff-seg-eval protocol, Jaccard x100 and F^w_beta x100 (beta^2 = {b}); "
        "the first rows are published figures",
        ["Method", "Jaccard", "F^w_beta x100"],
        rows,
    )


def table_per_class(groups: Sequence[RunGroup], published: bool = True) -> Table:
    """Tab. 3: per-class Jaccard x100 of each measured model (and the published columns)."""
    header = ["Class"] + [g.label for g in groups]
    pub = list(PUBLISHED_PER_CLASS.items()) if published else []
    header += [name for name, _ in pub]
    rows = []
    for k, cls in enumerate(AFFORDANCES):
        row = [cls] + [_fmt(*g.stat("per_class", cls, "jaccard"), len(g.summaries)) for g in groups]
        row += [f"{values[k]:.2f}" for _, values in pub]
        rows.append(row)
    mean_row = ["Mean"] + [_fmt(*g.stat("jaccard"), len(g.summaries)) for g in groups]
    mean_row += [f"{np.mean(values):.2f}" for _, values in pub]
    rows.append(mean_row)
    return Table("Tab. 3 style: per-class Jaccard x100, test set", header, rows)


def table_normals(groups: Sequence[RunGroup]) -> Table:
    """Tab. 4: mean angular error and % of pixels within 11.25/22.5/30 degrees."""
    rows = []
    for g in groups:
        if all(s.get("normals") is None for s in g.summaries):
            continue
        n = len(g.summaries)
        for part, suffix in (("model", ""), ("constant_baseline", " (best constant normal)")):
            cells = [_fmt(*g.stat("normals", part, "mean"), n, unit="°")]
            cells += [
                _fmt(*g.stat("normals", part, f"within_{t}"), n, digits=1, unit="%")
                for t in ("11.25", "22.5", "30")
            ]
            rows.append([g.label + suffix] + cells)
    name, mean, *within = PUBLISHED_TAB4
    rows.append([name + " (published)", f"{mean:.2f}°"] + [f"{w:.1f}%" for w in within])
    return Table(
        "Tab. 4 style: surface-normal error over annotated pixels",
        ["Model", "Mean err.", "<= 11.25°", "<= 22.5°", "<= 30°"],
        rows,
    )


def _save_figure(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip("."), dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_per_class(groups: Sequence[RunGroup], path: str | os.PathLike[str]) -> Path:
    """Fig. 3: per-class Jaccard bars of each measured model beside published M2F-AFF."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = []
    for g in groups:
        stats = [g.stat("per_class", cls, "jaccard") for cls in AFFORDANCES]
        series.append((g.label, [m for m, _ in stats], [s for _, s in stats], len(g.summaries)))
    m2f = PUBLISHED_PER_CLASS["M2F-AFF (published)"]
    series.append((f"M2F-AFF (published, mean {M2F_AFF_MEAN:.2f})", list(m2f), [0.0] * 7, 1))
    fig, ax = plt.subplots(figsize=(9, 3.6))
    width = 0.8 / len(series)
    x = np.arange(len(AFFORDANCES))
    for i, (label, means, stds, n) in enumerate(series):
        ax.bar(
            x + (i - (len(series) - 1) / 2) * width,
            np.nan_to_num(means),
            width,
            yerr=stds if n > 1 else None,
            capsize=2,
            label=label,
            color=None if i < len(series) - 1 else "0.6",
        )
    ax.set_xticks(x, AFFORDANCES)
    ax.set_ylabel("Jaccard x100")
    ax.set_ylim(0, 100)
    ax.set_title("Per-class Jaccard (aff-seg-eval protocol)")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(axis="y", alpha=0.3)
    return _save_figure(fig, Path(path))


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
    examples_dir: str | os.PathLike[str], path: str | os.PathLike[str], max_examples: int = 6
) -> Path:
    """Fig. 4: one example per row: RGB, ground truth, prediction, predicted normals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    from PIL import Image

    folder = Path(examples_dir)
    names = example_names(folder)[:max_examples]
    columns = [
        ("rgb", "RGB"),
        ("gt", "Ground truth"),
        ("pred", "Prediction"),
        ("normals", "Predicted normals"),
    ]
    fig, axes = plt.subplots(len(names), 4, figsize=(10, 2.5 * len(names)), squeeze=False)
    for r, name in enumerate(names):
        for c, (suffix, title) in enumerate(columns):
            ax = axes[r, c]
            ax.axis("off")
            file = folder / f"{name}_{suffix}.png"
            if file.is_file():
                with Image.open(file) as image:
                    ax.imshow(np.asarray(image.convert("RGB")))
            else:
                ax.text(0.5, 0.5, "no normals", ha="center", va="center", transform=ax.transAxes)
            if r == 0:
                ax.set_title(title, fontsize=9)
        axes[r, 0].text(
            -0.05,
            0.5,
            name,
            rotation=90,
            ha="right",
            va="center",
            fontsize=7,
            transform=axes[r, 0].transAxes,
        )
    handles = [
        Patch(color=np.array(PALETTE[i]) / 255, label=a) for i, a in enumerate(AFFORDANCES, 1)
    ]
    fig.legend(handles=handles, loc="lower center", ncol=7, fontsize=8, frameon=False)
    fig.subplots_adjust(bottom=0.4 / fig.get_figheight(), wspace=0.02, hspace=0.05)
    return _save_figure(fig, Path(path))


def write_report(
    runs: Mapping[str, Sequence[str | os.PathLike[str]]],
    out_dir: str | os.PathLike[str],
    *,
    examples_from: str | os.PathLike[str] | None = None,
    max_examples: int = 6,
) -> dict[str, Path]:
    """Write the tables (``.md``, ``.csv``, ``.tex``) and figures; return the written paths.

    Args:
        runs: label -> evaluation folders (several folders = seeds, shown as mean +- std).
        out_dir: where to write.
        examples_from: an evaluation folder whose ``examples/`` feed Fig. 4 (default: the
            first folder that has examples).
        max_examples: rows of Fig. 4.
    """
    out = Path(out_dir)
    groups = load_groups(runs)
    written: dict[str, Path] = {}
    tables = {
        "tab2_main": table_main(groups),
        "tab3_per_class": table_per_class(groups),
        "tab4_normals": table_normals(groups),
    }
    for stem, table in tables.items():
        written[f"{stem}.md"] = write_text(out / f"{stem}.md", table.markdown())
        written[f"{stem}.csv"] = write_text(out / f"{stem}.csv", table.csv())
        written[f"{stem}.tex"] = write_text(out / f"{stem}.tex", table.latex())
    written["fig3_per_class.png"] = plot_per_class(groups, out / "fig3_per_class.png")
    if examples_from is None:
        candidates = [Path(d) for dirs in runs.values() for d in dirs]
        examples_from = next((d for d in candidates if (d / "examples").is_dir()), None)
    if examples_from is not None:
        written["fig4_examples.png"] = plot_examples(
            Path(examples_from) / "examples", out / "fig4_examples.png", max_examples
        )
    markdown = "\n".join(t.markdown() for t in tables.values())
    if "fig4_examples.png" in written:
        markdown += "\n![Fig. 4 style examples](fig4_examples.png)\n"
    markdown += "\n![Fig. 3 style per-class Jaccard](fig3_per_class.png)\n"
    written["report.md"] = write_text(out / "report.md", markdown)
    config = ReportConfig(
        {k: [str(d) for d in v] for k, v in runs.items()},
        str(out),
        None if examples_from is None else str(examples_from),
        max_examples,
    )
    written["run.json"] = write_run_info(out, config)
    return written
