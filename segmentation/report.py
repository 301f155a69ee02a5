"""The report of ``segment report`` and ``segment run``: Tab. 1-5, the backbone ablation and the
normals audit (Markdown, CSV, LaTeX), Fig. 2-4 and ``REPORT.md``.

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

from affprobe.io import existing_file, read_json, write_text
from affprobe.kinds import SEGMENT_REPORT, SEGMENT_TRAIN
from affprobe.runfolder import folder_kind, mark_folder, output_folder
from affprobe.tables import Table
from affprobe.taxonomy import AFFORDANCES
from segmentation.config import ReportConfig, configure
from segmentation.eval_records import check_summary
from segmentation.plots import plot_curves, plot_examples, plot_per_class
from segmentation.published import (
    M2F_AFF,
    PUBLISHED_AUDIT,
    PUBLISHED_AUDIT_SOURCE,
    PUBLISHED_BACKBONE,
    PUBLISHED_PARAMETERS,
    PUBLISHED_PER_CLASS,
    PUBLISHED_TAB2,
    PUBLISHED_TAB4,
    PUBLISHED_TAB4_SOURCE,
    PUBLISHED_TAB5,
)
from segmentation.run_config import read_run_config
from segmentation.settings_table import read_trainings, table_settings

#: An evaluation folder, or an in-memory result with a ``summary`` (and an ``out_dir``).
EvalSource = Any

RANDOM_INIT = "random init"
#: Every file a report may write (but run.json and REPORT.md).
OUTPUTS = tuple(f"{stem}.{kind}" for stem in ("tab1_settings", "tab2_main", "tab3_per_class",
                                              "tab4_normals", "tab5_isolation",
                                              "backbone_ablation", "normals_audit")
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
    """The summary of an evaluation: an in-memory result's, or a folder's ``summary.json``
    (checked whole: :func:`segmentation.eval_records.check_summary`)."""
    if hasattr(source, "summary"):
        return source.summary
    path = existing_file(Path(source) / "summary.json",
                         f"{Path(source) / 'summary.json'} not found: pass folders written by "
                         "`segment eval --out DIR`", "an evaluation's summary, a JSON file")
    summary = read_json(path, fix="evaluate the run again with `segment eval`")
    return check_summary(summary, path)  # every value a table prints, in its range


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


FALLBACK_NOTES = {
    "raw": "raw: a frame whose isolation fell back is scored on its raw image (the whole image "
           "taken as the object), so fallbacks pull a regime's row toward the raw-image score",
    "skip": "skip: a frame whose isolation fell back is left out of that regime's scores; "
            "'Frames scored' says how many remain, so such rows score fewer frames than the "
            "raw-image row",
}


def _fallback_cells(summary: Mapping[str, Any] | None) -> list[str]:
    """Frames scored, no box, empty mask of one evaluation (``—`` for the raw image, ``?``
    where the summary predates the counts)."""
    if summary is None:
        return ["—", "—"]
    counts = summary.get("isolation_frames")
    if not counts:
        return ["?", "?"]
    return [str(counts["no_box"]), str(counts["empty_mask"])]


def _scored_cell(group: RunGroup, isolated: bool) -> str:
    counts = [s.get("isolation_frames") for s in group.summaries]
    if isolated and all(counts):
        return f"{counts[0]['scored']} of {counts[0]['frames']}"
    return "/".join(sorted({str(s.get("images", "?")) for s in group.summaries}))


def _fallback_rule_note(summaries: Mapping[str, Mapping[str, Any]]) -> str:
    rules = {regime: (s.get("isolation_frames") or {}).get("fallback", "raw")
             for regime, s in summaries.items()}
    used = sorted(set(rules.values()))
    per_regime = "" if len(used) == 1 else " (" + ", ".join(
        f"{regime}: {rule}" for regime, rule in rules.items()) + ")"
    return ("fallback: isolation falls back where it finds no box (no Grounding DINO box above "
            "the box threshold, or a ground truth without labelled pixels; 'No box') or SAM "
            "returns an empty mask for the box ('Empty mask'); fallback rule"
            f"{per_regime}, " + "; ".join(FALLBACK_NOTES[rule] for rule in used))


def table_isolation(headline: RunGroup, isolation: Mapping[str, EvalSource]) -> Table:
    """Tab. 5: the raw-image headline, then one row per isolation regime (seed 42), beside the
    paper's figures, with the frames scored and the fallbacks (no box, empty mask) per row and
    the fallback rule under the table."""
    summaries = {regime: load_summary(source) for regime, source in isolation.items()}
    rows = []
    for regime, group in [(None, headline)] + [
            (regime, RunGroup(regime, [summary])) for regime, summary in summaries.items()]:
        published = PUBLISHED_TAB5.get(regime)
        label = published.method if published else f"SAM, {regime}"
        n = len(group.summaries)
        rows.append([label, _fmt(*group.stat("jaccard"), n), _fmt(*group.stat("fbeta"), n),
                     _scored_cell(group, regime is not None),
                     *_fallback_cells(None if regime is None else group.summaries[0]),
                     published.jaccard if published else "—",
                     published.fbeta if published else "—"])
    notes = [STD_NOTE, f"the raw-image row is {headline.label}; every isolation row is one run",
             _fallback_rule_note(summaries),
             *(f"{row.method} (paper columns): {row.source}" for row in PUBLISHED_TAB5.values())]
    return _numeric_table(["Localization regime", "Jaccard", "F^w_beta x100", "Frames scored",
                           "No box", "Empty mask", "Paper: Jaccard", "Paper: F^w_beta"], rows,
                          "Tab. 5 style: object isolation, test set, Jaccard and F^w_beta x100",
                          notes)


#: The roles of the backbone ablation (Sec. 6.3) and their row labels.
BACKBONE_ROLES = {"vit-b": "ViT-B (the main model's backbone", "vit-s": "ViT-S (the ablation"}


def _trained_by(summary: Mapping[str, Any]) -> tuple[str, int | None]:
    """The backbone and trained-parameter count of the run an evaluation scored (``?`` and
    None where its folder is gone)."""
    checkpoint = summary.get("checkpoint")
    if not checkpoint or folder_kind(checkpoint) != SEGMENT_TRAIN:
        return "?", None
    config, info = read_run_config(checkpoint)
    return config.backbone, info.get("trained_parameters")


def table_backbone(ablation: Mapping[str, EvalSource]) -> Table:
    """The backbone ablation of Sec. 6.3: the main model's seed-42 run (``vit-b``) and the same
    training on the ViT-S backbone (``vit-s``), their difference, beside the paper's figures."""
    unknown = sorted(set(ablation) - set(BACKBONE_ROLES))
    if unknown:
        raise ValueError(f"unknown backbone ablation role {', '.join(unknown)}; expected "
                         f"{' and '.join(BACKBONE_ROLES)}")
    keys = (("jaccard",), ("fbeta",), ("per_class", "scoop", "jaccard"),
            ("per_class", "support", "jaccard"), ("normals", "model", "mean"))
    rows, measured = [], {}
    for role, source in ablation.items():
        group = RunGroup(role, [load_summary(source)])
        backbone, trained = _trained_by(group.summaries[0])
        measured[role] = [group.stat(*key)[0] for key in keys]
        cells = [_fmt(v, math.nan, 1, unit="°" if k[0] == "normals" else "")
                 for v, k in zip(measured[role], keys, strict=True)]
        rows.append([f"{BACKBONE_ROLES[role]}: {backbone})", *cells,
                     "?" if trained is None else f"{trained:,}",
                     PUBLISHED_BACKBONE[role].jaccard, PUBLISHED_PARAMETERS[role]])
    if set(measured) == set(BACKBONE_ROLES):
        diff = [b - s for b, s in zip(measured["vit-b"], measured["vit-s"], strict=True)]
        paper = float(PUBLISHED_BACKBONE["vit-b"].jaccard) - float(
            PUBLISHED_BACKBONE["vit-s"].jaccard)
        rows.append(["ViT-B minus ViT-S",
                     *("—" if math.isnan(v) else f"{v:+.2f}" + ("°" if k[0] == "normals" else "")
                       for v, k in zip(diff, keys, strict=True)),
                     "", f"{paper:+.2f}", ""])
    notes = ["both runs: the decoder with normals at the ablation seed (42), every setting the "
             "same but the backbone; one run each",
             "scoop, support: per-class Jaccard x100; the paper says ViT-B's gain is "
             "concentrated in these two classes but prints no per-class figures; normals: mean "
             "angular error over the annotated pixels",
             *(f"{row.method}: {row.source}" for row in PUBLISHED_BACKBONE.values())]
    return _numeric_table(["Backbone", "Jaccard", "F^w_beta x100", "scoop", "support",
                           "Normals err.", "Trained parameters", "Paper: Jaccard",
                           "Paper: parameters"], rows,
                          "Sec. 6.3 style: backbone ablation, seed 42, test set", notes)


def table_audit(audit: Mapping[str, Any]) -> Table:
    """The normals audit of Sec. 4.3 (:func:`segmentation.normals.audit_dataset`'s figures)
    beside the paper's 19.2 / 15.5 degrees."""
    median = audit.get("median", "?")
    names = {
        "consistency_raw_deg": "Raw normals (no filter): neighbour consistency",
        "consistency_filtered_deg": f"Filtered normals ({median} px median): neighbour "
                                    "consistency",
        "raw_vs_filtered_deg": "Raw vs filtered normals: mean angle between the two fields",
        "error_raw_deg": "Raw normals vs the exact normals (synthetic)",
        "error_filtered_deg": "Filtered normals vs the exact normals (synthetic)",
    }
    rows = []
    for key, name in names.items():
        if key not in audit:
            continue
        paper = PUBLISHED_AUDIT.get(key)
        rows.append([name, _fmt(float(audit[key]), math.nan, 1, unit="°"),
                     "—" if paper is None else f"{paper:.1f}°"])
    region = "the annotated pixels" if audit.get("annotated_only", True) else "every valid pixel"
    notes = [f"{audit.get('frames', '?')} frames of split {audit.get('split') or 'all'} of "
             f"{Path(audit.get('root', '?')).name}, {audit.get('pixels', '?')} pixels ({region}); "
             "pixel-weighted means over the frames",
             "the paper does not define its raw-filtered consistency discrepancy further; the "
             "toolkit's reading is the mean angle between neighbouring normals of each field (a "
             "plane scores 0), and the mean angle between the two fields is shown beside it",
             f"Paper column: {PUBLISHED_AUDIT_SOURCE}"]
    if audit.get("normals_source") == "file":
        notes.append("the runs of this report trained on the exact normal files "
                     "(--normals-source file), not on these depth-derived normals")
    if "error_raw_deg" in audit:
        notes.append("synthetic scenes: depth is stored in whole millimetres, so the raw field's "
                     "noise is that quantisation, not Kinect speckle; run the audit on real UMD "
                     "to compare with the paper")
    return _numeric_table(["Measure", "Measured", "Paper"], rows,
                          "Sec. 4.3 style: audit of the depth-derived normal supervision "
                          "(degrees)", notes)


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
    backbones: Mapping[str, EvalSource] | None = None,
    normals_audit: Mapping[str, Any] | None = None,
    examples_from: str | os.PathLike[str] | None = None,
    config: ReportConfig | None = None,
    overwrite: bool = False,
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
        backbones: ``vit-b`` (the main model's seed-42 run) and/or ``vit-s`` (the same on the
            ViT-S backbone) -> its evaluation, for the backbone ablation (Sec. 6.3).
        normals_audit: the figures of :func:`segmentation.normals.audit_dataset` (or the
            ``result`` of a ``segment normals-audit --out`` file), for the audit (Sec. 4.3).
        examples_from: an evaluation folder whose ``examples/`` feed Fig. 4 (default: the
            first one that has examples).
        config, settings: a :class:`ReportConfig` and/or its fields.
        overwrite: replace the outputs of an earlier report in ``out_dir`` (else such a folder
            is refused).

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
    if backbones:
        tables["backbone_ablation"] = table_backbone(backbones)
    if normals_audit:
        tables["normals_audit"] = table_audit(normals_audit)
    folders = [_folder(d) for dirs in runs.values() for d in dirs]
    if examples_from is None:
        examples_from = next((d for d in folders if d and (d / "examples").is_dir()), None)
    with output_folder(out_dir, SEGMENT_REPORT, overwrite=overwrite) as out:
        written: dict[str, Path] = {"run.json": mark_folder(
            out, SEGMENT_REPORT, config,
            runs={label: [str(_folder(d) or "(in memory)") for d in dirs]
                  for label, dirs in runs.items()},
            trainings={run.name: str(run.folder) for run in trained},
            isolation={k: str(_folder(v) or "(in memory)") for k, v in (isolation or {}).items()},
            backbones={k: str(_folder(v) or "(in memory)") for k, v in (backbones or {}).items()},
            normals_audit=normals_audit,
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
