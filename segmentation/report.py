"""Tab. 2-4 style tables (Markdown, CSV, LaTeX) and the report folder of ``segment report``.

Inputs are evaluation folders written by :mod:`segmentation.evaluate` (``summary.json`` and,
for Fig. 4, ``examples/``) or the :class:`~segmentation.evaluate.EvalResult` objects returned
in memory. Runs sharing a label (e.g. three seeds of one model) are reported as mean +- std
(population std, numpy's default), as in the paper. Published figures
(:mod:`segmentation.published`) are printed beside the measured ones, marked as published.

Example:
    >>> written = write_report({"tiny": [seg_eval]}, seg_out / "report")
    >>> sorted(written)[:4]
    ['fig3_per_class.png', 'fig4_examples.png', 'report.md', 'run.json']
    >>> print((seg_out / "report" / "report.md").read_text()[:60])
    **Tab. 2 style: aff-seg-eval protocol, Jaccard x100 and F^w_
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from affprobe.io import read_json, write_text
from affprobe.runfolder import mark_folder
from affprobe.tables import Table
from affprobe.taxonomy import AFFORDANCES
from segmentation.config import ReportConfig, configure
from segmentation.outputs import REPORT, open_output
from segmentation.plots import plot_examples, plot_per_class
from segmentation.published import PUBLISHED_PER_CLASS, PUBLISHED_TAB2, PUBLISHED_TAB4

#: An evaluation folder, or an in-memory result with a ``summary`` (and an ``out_dir``).
EvalSource = Any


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


def load_summary(source: EvalSource) -> dict[str, Any]:
    """The summary of an evaluation: an in-memory result's, or a folder's ``summary.json``."""
    if hasattr(source, "summary"):
        return source.summary
    path = Path(source) / "summary.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} not found: pass folders written by `segment eval --out DIR`"
        )
    summary = read_json(path, fix="evaluate the run again with `segment eval`")
    if not isinstance(summary, dict):
        raise ValueError(f"{path}: expected a JSON object; evaluate the run again")
    return summary


def load_groups(runs: Mapping[str, Sequence[EvalSource]]) -> list[RunGroup]:
    """``{"label": [eval_dir or result, ...]}`` -> groups in the given order."""
    if not runs:
        raise ValueError("no evaluation folders given")
    return [RunGroup(label, [load_summary(d) for d in dirs]) for label, dirs in runs.items()]


def _fmt(mean: float, std: float, n: int, digits: int = 2, unit: str = "") -> str:
    if math.isnan(mean):
        return "—"
    text = f"{mean:.{digits}f}{unit}"
    return f"{text} ± {std:.{digits}f}" if n > 1 else text


def _numeric_table(header: list[str], rows: list[list[str]], caption: str) -> Table:
    """A table whose first column is text and the others right-aligned numbers."""
    return Table(header, rows, caption, align="l" + "r" * (len(header) - 1))


def table_main(groups: Sequence[RunGroup]) -> Table:
    """Tab. 2: published rows, then each measured model (Jaccard, F^w_beta, x100)."""
    rows = [list(row) for row in PUBLISHED_TAB2]
    for g in groups:
        n = len(g.summaries)
        label = g.label + (f" ({n} runs)" if n > 1 else "")
        rows.append([label, _fmt(*g.stat("jaccard"), n), _fmt(*g.stat("fbeta"), n)])
    beta2 = {s.get("beta2") for g in groups for s in g.summaries}
    b = ", ".join(f"{x:g}" for x in sorted(v for v in beta2 if v is not None)) or "0.3"
    caption = (f"Tab. 2 style: aff-seg-eval protocol, Jaccard x100 and F^w_beta x100 "
               f"(beta^2 = {b}); the first rows are published figures")
    return _numeric_table(["Method", "Jaccard", "F^w_beta x100"], rows, caption)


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
    return _numeric_table(header, rows, "Tab. 3 style: per-class Jaccard x100, test set")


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
    return _numeric_table(["Model", "Mean err.", "<= 11.25°", "<= 22.5°", "<= 30°"], rows,
                          "Tab. 4 style: surface-normal error over annotated pixels")


def write_report(
    runs: Mapping[str, Sequence[EvalSource]],
    out_dir: str | os.PathLike[str],
    *,
    examples_from: str | os.PathLike[str] | None = None,
    config: ReportConfig | None = None,
    **settings: Any,
) -> dict[str, Path]:
    """Write the tables (``.md``, ``.csv``, ``.tex``), the figures and ``report.md``.

    Args:
        runs: label -> evaluation folders or results (several = seeds, shown as mean +- std).
        out_dir: where to write.
        examples_from: an evaluation folder whose ``examples/`` feed Fig. 4 (default: the
            first one that has examples).
        config, settings: a :class:`ReportConfig` and/or its fields (``max_examples``).

    Returns the written paths by file name.
    """
    config = configure(ReportConfig, config, **settings)
    groups = load_groups(runs)
    tables = {
        "tab2_main": table_main(groups),
        "tab3_per_class": table_per_class(groups),
        "tab4_normals": table_normals(groups),
    }
    folders = [_folder(d) for dirs in runs.values() for d in dirs]
    if examples_from is None:
        examples_from = next((d for d in folders if d and (d / "examples").is_dir()), None)
    with open_output(out_dir, REPORT) as out:
        written: dict[str, Path] = {"run.json": mark_folder(
            out,
            REPORT,
            config,
            runs={label: [str(_folder(d) or "(in memory)") for d in dirs]
                  for label, dirs in runs.items()},
            examples_from=None if examples_from is None else str(examples_from),
        )}
        for stem, table in tables.items():
            for kind, path in table.write(out, stem).items():
                written[f"{stem}.{kind}"] = path
        plot_per_class(groups, path=out / "fig3_per_class.png")
        written["fig3_per_class.png"] = out / "fig3_per_class.png"
        if examples_from is not None:
            plot_examples(Path(examples_from) / "examples", config.max_examples,
                          path=out / "fig4_examples.png")
            written["fig4_examples.png"] = out / "fig4_examples.png"
        markdown = "\n".join(f"**{t.caption}**\n\n{t.markdown()}" for t in tables.values())
        if "fig4_examples.png" in written:
            markdown += "\n![Fig. 4 style examples](fig4_examples.png)\n"
        markdown += "\n![Fig. 3 style per-class Jaccard](fig3_per_class.png)\n"
        written["report.md"] = write_text(out / "report.md", markdown)
    return written


def _folder(source: EvalSource) -> Path | None:
    """The folder of an evaluation (an in-memory result's ``out_dir``, which may be None)."""
    if hasattr(source, "summary"):
        return getattr(source, "out_dir", None)
    return Path(source)
