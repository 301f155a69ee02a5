"""The report of ``segment report`` and ``segment run``: Tab. 1-5 (Markdown, CSV, LaTeX), Fig. 2-4
and ``REPORT.md``.

Inputs are evaluation folders written by :mod:`segmentation.evaluate` (``summary.json`` and, for
Fig. 4, ``examples/``) or the :class:`~segmentation.evaluate.EvalResult` objects returned in
memory, grouped by label; the training runs behind them (Tab. 1, Fig. 2) are the folders given,
or else the ``checkpoint`` each evaluation names, where it still exists. Runs sharing a label
(seeds) are reported as mean ± sample std (ddof 1, as the probing half), which a note under
every table states. Published figures (:mod:`segmentation.published`) are printed beside the
measured ones, marked as published, with their sources under the table. A DeepLabV3 control
trained from random weights is labelled ``random init`` in every table and figure.

Example:
    >>> written = write_report({"tiny": [seg_eval]}, seg_out / "report")
    >>> sorted(written)[:4]
    ['REPORT.md', 'fig2_curves.png', 'fig3_per_class.png', 'fig4_examples.png']
    >>> print((seg_out / "report" / "REPORT.md").read_text()[:56])
    # Segmentation report
    <BLANKLINE>
    **Tab. 1 style: training settings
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
from affprobe.kinds import SEGMENT_REPORT, SEGMENT_TRAIN
from affprobe.runfolder import folder_kind, mark_folder, output_folder
from affprobe.tables import Table
from affprobe.taxonomy import AFFORDANCES
from segmentation.config import ReportConfig, configure
from segmentation.plots import plot_curves, plot_examples, plot_per_class
from segmentation.published import (
    M2F_AFF,
    PUBLISHED_PER_CLASS,
    PUBLISHED_TAB2,
    PUBLISHED_TAB4,
    PUBLISHED_TAB4_SOURCE,
    PUBLISHED_TAB5,
)
from segmentation.settings_table import read_trainings, table_settings

#: An evaluation folder, or an in-memory result with a ``summary`` (and an ``out_dir``).
EvalSource = Any

RANDOM_INIT = "random init"
#: Every file a report may write (but run.json and REPORT.md).
OUTPUTS = tuple(f"{stem}.{kind}" for stem in ("tab1_settings", "tab2_main", "tab3_per_class",
                                              "tab4_normals", "tab5_isolation")
                for kind in ("md", "csv", "tex")) + (
    "fig2_curves.png", "fig3_per_class.png", "fig4_examples.png")
STD_NOTE = ("± is the sample standard deviation (ddof 1) over the runs (seeds) of a row, the "
            "convention of both halves; a row of one run shows its value alone")
RANDOM_INIT_NOTE = ("random init: a DeepLabV3 control trained from random weights (no "
                    "--deeplab-weights); the paper's control is fine-tuned from pretrained "
                    "weights, so its published row is not comparable")


@dataclass
class RunGroup:
    """Evaluation summaries of one labelled model (one per seed)."""

    label: str
    summaries: list[dict[str, Any]]

    def stat(self, *keys: str) -> tuple[float, float]:
        """Mean and sample std (ddof 1; NaN with fewer than two values) of a nested value."""
        values = []
        for summary in self.summaries:
            node: Any = summary
            for key in keys:
                node = node.get(key) if isinstance(node, Mapping) else None
            values.append(math.nan if node is None else float(node))
        arr = np.array(values, dtype=np.float64)
        arr = arr[~np.isnan(arr)]
        if not arr.size:
            return math.nan, math.nan
        return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else math.nan

    @property
    def random_init(self) -> bool:
        """A DeepLabV3 control whose evaluations do not record pretrained weights."""
        return any(s.get("arch") == "deeplabv3" and s.get("init") != "pretrained"
                   for s in self.summaries)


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
    """``{"label": [eval_dir or result, ...]}`` -> groups in the given order; a DeepLabV3
    control from random weights gets ``(random init)`` in its label."""
    if not runs:
        raise ValueError("no evaluation folders given")
    groups = []
    for label, sources in runs.items():
        group = RunGroup(label, [load_summary(d) for d in sources])
        if group.random_init and RANDOM_INIT not in label:
            group.label = f"{label} ({RANDOM_INIT})"
        groups.append(group)
    return groups


def _fmt(mean: float, std: float, n: int, digits: int = 2, unit: str = "") -> str:
    if math.isnan(mean):
        return "—"
    text = f"{mean:.{digits}f}{unit}"
    return f"{text} ± {std:.{digits}f}" if n > 1 and not math.isnan(std) else text


def _numeric_table(header: list[str], rows: list[list[str]], caption: str,
                   notes: Sequence[str] = ()) -> Table:
    """A table whose first column is text and the others right-aligned numbers."""
    return Table(header, rows, caption, align="l" + "r" * (len(header) - 1), notes=list(notes))


def _init_notes(groups: Sequence[RunGroup]) -> list[str]:
    return [RANDOM_INIT_NOTE] if any(g.random_init for g in groups) else []


def table_main(groups: Sequence[RunGroup]) -> Table:
    """Tab. 2: published rows, then each measured model (Jaccard, F^w_beta, x100)."""
    rows = [[row.method, row.jaccard, row.fbeta] for row in PUBLISHED_TAB2]
    for g in groups:
        n = len(g.summaries)
        label = g.label + (f" ({n} runs)" if n > 1 else "")
        rows.append([label, _fmt(*g.stat("jaccard"), n), _fmt(*g.stat("fbeta"), n)])
    beta2 = {s.get("beta2") for g in groups for s in g.summaries}
    b = ", ".join(f"{x:g}" for x in sorted(v for v in beta2 if v is not None)) or "0.3"
    caption = (f"Tab. 2 style: aff-seg-eval protocol, Jaccard x100 and F^w_beta x100 "
               f"(beta^2 = {b}); the first rows are published figures")
    notes = [STD_NOTE, *_init_notes(groups)]
    notes += [f"{row.method}: {row.source}" for row in PUBLISHED_TAB2]
    return _numeric_table(["Method", "Jaccard", "F^w_beta x100"], rows, caption, notes)


def table_per_class(groups: Sequence[RunGroup], published: bool = True) -> Table:
    """Tab. 3: per-class Jaccard x100 of each measured model (and the published columns)."""
    pub = PUBLISHED_PER_CLASS if published else ()
    header = ["Class"] + [g.label for g in groups] + [column.name for column in pub]
    rows = []
    for k, cls in enumerate(AFFORDANCES):
        row = [cls] + [_fmt(*g.stat("per_class", cls, "jaccard"), len(g.summaries)) for g in groups]
        row += [f"{column.values[k]:.2f}" for column in pub]
        rows.append(row)
    mean_row = ["Mean"] + [_fmt(*g.stat("jaccard"), len(g.summaries)) for g in groups]
    mean_row += [f"{np.mean(column.values):.2f}" for column in pub]
    rows.append(mean_row)
    notes = [STD_NOTE, *_init_notes(groups)]
    notes += [f"{column.name}: {column.source}" for column in pub]
    return _numeric_table(header, rows, "Tab. 3 style: per-class Jaccard x100, test set", notes)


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
    notes = [STD_NOTE, "best constant normal: the best single normal per image (its spherical "
             "median), scored the same way", f"{name} (published): {PUBLISHED_TAB4_SOURCE}"]
    return _numeric_table(["Model", "Mean err.", "<= 11.25°", "<= 22.5°", "<= 30°"], rows,
                          "Tab. 4 style: surface-normal error over annotated pixels", notes)


def table_isolation(headline: RunGroup, isolation: Mapping[str, EvalSource]) -> Table:
    """Tab. 5: the raw-image headline, then one row per isolation regime (seed 42), beside the
    paper's figures."""
    rows = []
    for regime, group in [(None, headline)] + [
            (regime, RunGroup(regime, [load_summary(source)]))
            for regime, source in isolation.items()]:
        published = PUBLISHED_TAB5.get(regime)
        label = published.method if published else f"SAM, {regime}"
        n = len(group.summaries)
        rows.append([label, _fmt(*group.stat("jaccard"), n), _fmt(*group.stat("fbeta"), n),
                     published.jaccard if published else "—",
                     published.fbeta if published else "—"])
    notes = [STD_NOTE, f"the raw-image row is {headline.label}; every isolation row is one run",
             *(f"{row.method} (paper columns): {row.source}" for row in PUBLISHED_TAB5.values())]
    return _numeric_table(["Localization regime", "Jaccard", "F^w_beta x100", "Paper: Jaccard",
                           "Paper: F^w_beta"], rows,
                          "Tab. 5 style: object isolation, test set, Jaccard and F^w_beta x100",
                          notes)


def training_runs(runs: Mapping[str, Sequence[EvalSource]]) -> dict[str, list[Path]]:
    """The training run folder behind each evaluation (its ``checkpoint``), where it exists."""
    found: dict[str, list[Path]] = {}
    for label, sources in runs.items():
        for source in sources:
            checkpoint = load_summary(source).get("checkpoint")
            made = folder_kind(checkpoint) if checkpoint and Path(checkpoint).is_dir() else None
            if made == SEGMENT_TRAIN:
                found.setdefault(label, []).append(Path(checkpoint))
    return found


def _markdown(title: str, note: str | None, tables: Mapping[str, Table],
              figures: Mapping[str, tuple[str, str]]) -> str:
    """REPORT.md: each table under its caption with its notes, each figure after its table."""
    parts = [f"# {title}\n"]
    if note:
        parts.append(f"{note}\n")
    for stem, table in tables.items():
        parts.append(f"**{table.caption}**\n\n{table.markdown()}")
        if table.notes:
            parts.append("\n".join(f"- {line}" for line in table.notes) + "\n")
        for file, (after, caption) in figures.items():
            if after == stem:
                parts.append(f"![{caption}]({file})\n")
                if note:
                    parts.append(f"*{note}*\n")
    return "\n".join(parts)


def write_report(
    runs: Mapping[str, Sequence[EvalSource]],
    out_dir: str | os.PathLike[str],
    *,
    trainings: Mapping[str, Sequence[str | os.PathLike[str]]] | None = None,
    isolation: Mapping[str, EvalSource] | None = None,
    examples_from: str | os.PathLike[str] | None = None,
    config: ReportConfig | None = None,
    **settings: Any,
) -> dict[str, Path]:
    """Write the tables (``.md``, ``.csv``, ``.tex``), the figures and ``REPORT.md``.

    Args:
        runs: label -> evaluation folders or results (several = seeds, shown as mean ± std);
            the first label is the headline of Tab. 5.
        out_dir: where to write.
        trainings: label -> training run folders for Tab. 1 and Fig. 2 (default: the runs the
            evaluations name, where they exist).
        isolation: regime (``oracle``, ``gdino-name``, ``gdino-generic``) -> the evaluation
            of the isolated images, for Tab. 5.
        examples_from: an evaluation folder whose ``examples/`` feed Fig. 4 (default: the
            first one that has examples).
        config, settings: a :class:`ReportConfig` and/or its fields.

    Returns the written paths by file name.
    """
    config = configure(ReportConfig, config, **settings)
    groups = load_groups(runs)
    labels = {label: g.label for label, g in zip(runs, groups, strict=True)}
    trained = read_trainings({labels.get(k, k): v for k, v in (
        training_runs(runs) if trainings is None else trainings).items()})
    tables: dict[str, Table] = {}
    if trained:
        tables["tab1_settings"] = table_settings(trained)
    tables |= {"tab2_main": table_main(groups), "tab3_per_class": table_per_class(groups),
               "tab4_normals": table_normals(groups)}
    if isolation:
        tables["tab5_isolation"] = table_isolation(groups[0], isolation)
    folders = [_folder(d) for dirs in runs.values() for d in dirs]
    if examples_from is None:
        examples_from = next((d for d in folders if d and (d / "examples").is_dir()), None)
    with output_folder(out_dir, SEGMENT_REPORT) as out:
        written: dict[str, Path] = {"run.json": mark_folder(
            out, SEGMENT_REPORT, config,
            runs={label: [str(_folder(d) or "(in memory)") for d in dirs]
                  for label, dirs in runs.items()},
            trainings={run.name: str(run.folder) for run in trained},
            isolation={k: str(_folder(v) or "(in memory)") for k, v in (isolation or {}).items()},
            examples_from=None if examples_from is None else str(examples_from),
        )}
        for stem, table in tables.items():
            for kind, path in table.write(out, stem).items():
                written[f"{stem}.{kind}"] = path
        figures: dict[str, tuple[str, str]] = {}
        curves = [run for run in trained if (run.folder / "metrics.csv").is_file()]
        if curves:
            plot_curves([run.folder / "metrics.csv" for run in curves],
                        [run.name for run in curves], path=out / "fig2_curves.png")
            figures["fig2_curves.png"] = ("tab1_settings", "Fig. 2 style validation curves")
        plot_per_class(groups, path=out / "fig3_per_class.png")
        figures["fig3_per_class.png"] = ("tab3_per_class", "Fig. 3 style per-class Jaccard "
                                         f"(M2F-AFF: {M2F_AFF.source})")
        if examples_from is not None:
            plot_examples(Path(examples_from) / "examples", config.max_examples,
                          path=out / "fig4_examples.png")
            figures["fig4_examples.png"] = ("tab4_normals", "Fig. 4 style held-out examples")
        written |= {name: out / name for name in figures}
        written["REPORT.md"] = write_text(out / "REPORT.md",
                                          _markdown(config.title, config.note, tables, figures))
        for stale in set(OUTPUTS) - set(written):  # of an earlier report into the same folder
            (out / stale).unlink(missing_ok=True)
    return written


def _folder(source: EvalSource) -> Path | None:
    """The folder of an evaluation (an in-memory result's ``out_dir``, which may be None)."""
    if hasattr(source, "summary"):
        return getattr(source, "out_dir", None)
    return Path(source)
