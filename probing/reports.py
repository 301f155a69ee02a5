"""Reports of one or more sweeps: Fig. 5 plots, Tab. 6, best layers, linear vs MLP, REPORT.md.

``report(source, out, config)`` takes a :class:`~probing.results.SweepResult` or the folders
``probing.layer_sweep`` wrote (checked to share a report: same split, seeds, prompt set and image
set; no model twice) and writes into ``out``::

    REPORT.md                    opens with the plots, then the tables
    accuracy_by_layer.png        Fig. 5 left (linear probe); ..._mlp.png when the MLP ran
    delta_by_layer.png           Fig. 5 right (linear probe); ..._mlp.png when the MLP ran
    tables/table6.{md,csv,tex}   last layer: conditions x models, mean +- std, and the Delta row
    tables/best_layers.{md,csv,tex}    argmax of full accuracy and argmax of Delta per model
    tables/linear_vs_mlp.{md,csv,tex}  both probes at the last layer (when the MLP ran)
    run.json                     ``kind: "probe report"``, this report's config, inputs, versions

Markdown and LaTeX tables show percentages; the CSV tables hold the same numbers unformatted.
The sweeps' CSVs are verified as they are read (:func:`~probing.results.load_sweep`) and checked
to hold every row the sweeps ran (:func:`~probing.results.check_complete`) before the report
folder is opened (:func:`affprobe.runfolder.output_folder`).

Example:
    >>> display, numbers = table6(sweep_result)
    >>> list(display.columns), list(numbers["row"])
    (['condition', 'planted (L4)'], ['full', 'instruction_only', 'image_only', 'delta'])
    >>> path = report(sweep_result, scratch / "report", ReportConfig(note="planted signal"))
    >>> path.name, sorted(p.name for p in (scratch / "report" / "tables").iterdir())[:3]
    ('REPORT.md', ['best_layers.csv', 'best_layers.md', 'best_layers.tex'])
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from affprobe.figures import save_figure
from affprobe.io import write_text
from affprobe.runfolder import mark_folder, output_folder, remove_temporaries
from affprobe.tables import Table, frame_table
from probing.config import ReportConfig
from probing.plots import plot_accuracy_by_layer, plot_delta_by_layer
from probing.results import SweepResult, check_complete, load_sweep
from probing.samples import CONDITIONS, OPTIONAL_CONDITIONS

DELTA_LABEL = "Delta (full - instruction_only)"
#: The ``run.json`` kind of a report folder: the command that makes it.
REPORT_KIND = "probe report"


def _pct(mean: float, std: float | None = None) -> str:
    return f"{100 * mean:.1f}" if std is None else f"{100 * mean:.1f} ± {100 * std:.1f}"


def _signed(value: float) -> str:
    return f"{100 * value:+.1f}"


def _conditions(summary: pd.DataFrame) -> list[str]:
    known = [c for c in CONDITIONS + OPTIONAL_CONDITIONS if c in set(summary["condition"])]
    return known + sorted(set(summary["condition"]) - set(known))


def _accuracy(summary: pd.DataFrame, model: str, probe: str) -> pd.DataFrame:
    rows = summary[
        (summary["model"] == model)
        & (summary["probe"] == probe)
        & (summary["metric"] == "accuracy")
    ]
    return rows


def table6(tables: SweepResult, probe: str = "linear") -> tuple[pd.DataFrame, pd.DataFrame]:
    """Tab. 6: accuracy at each model's last swept layer, conditions x models, and Delta.

    Returns ``(display, numbers)``: display cells like ``76.0 ± 1.4`` (percent), numbers in long
    form ``model, layer, row, mean, std`` (fractions).
    """
    display: dict[str, dict[str, str]] = {}
    numbers = []
    for model in tables.models:
        acc = _accuracy(tables.summary, model, probe)
        if acc.empty:
            continue
        last = int(acc["layer"].max())
        column = f"{model} (L{last})"
        display[column] = {}
        for condition in _conditions(acc):
            row = acc[(acc["condition"] == condition) & (acc["layer"] == last)]
            if not row.empty:
                mean, std = float(row["mean"].iloc[0]), float(row["std"].iloc[0])
                display[column][condition] = _pct(mean, std)
                numbers.append((model, last, condition, mean, std))
        d = tables.delta
        d = d[(d["model"] == model) & (d["probe"] == probe) & (d["layer"] == last)]
        if not d.empty:
            mean, std = float(d["mean"].iloc[0]), float(d["std"].iloc[0])
            display[column][DELTA_LABEL] = _signed(mean)
            numbers.append((model, last, "delta", mean, std))
    if not display:
        raise ValueError(f"no {probe!r} probe accuracies to tabulate")
    frame = pd.DataFrame(display).fillna("–")
    frame.index.name = "condition"
    order = [c for c in _conditions(tables.summary) if c in frame.index]
    order += [DELTA_LABEL] if DELTA_LABEL in frame.index else []
    numbers_frame = pd.DataFrame(numbers, columns=["model", "layer", "row", "mean", "std"])
    return frame.loc[order].reset_index(), numbers_frame


def best_layers(tables: SweepResult) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per model and probe: the layer of maximal full accuracy and of maximal Delta.

    Ties go to the lowest layer. Returns ``(display, numbers)``.
    """
    numbers = []
    for model in tables.models:
        for probe in tables.probes:
            acc = _accuracy(tables.summary, model, probe)
            full = acc[acc["condition"] == "full"].sort_values("layer")
            if full.empty:
                continue
            top = full.loc[full["mean"].idxmax()]
            d = tables.delta
            d = d[(d["model"] == model) & (d["probe"] == probe)].sort_values("layer")
            record = {
                "model": model,
                "probe": probe,
                "best_full_layer": int(top["layer"]),
                "full_mean": float(top["mean"]),
                "full_std": float(top["std"]),
                "best_delta_layer": np.nan,
                "delta_mean": np.nan,
                "delta_ci_low": np.nan,
                "delta_ci_high": np.nan,
                "delta_p_value": np.nan,
            }
            if not d.empty:
                best = d.loc[d["mean"].idxmax()]
                record.update(
                    best_delta_layer=int(best["layer"]),
                    delta_mean=float(best["mean"]),
                    delta_ci_low=float(best["ci_low"]),
                    delta_ci_high=float(best["ci_high"]),
                    delta_p_value=float(best["p_value"]),
                )
            numbers.append(record)
    numbers_frame = pd.DataFrame(numbers)
    display = pd.DataFrame(
        [
            {
                "model": r["model"],
                "probe": r["probe"],
                "argmax full acc": (
                    f"L{r['best_full_layer']}: {_pct(r['full_mean'], r['full_std'])}"
                ),
                "argmax Delta": (
                    "–"
                    if np.isnan(r["delta_mean"])
                    else f"L{int(r['best_delta_layer'])}: {_signed(r['delta_mean'])} "
                    f"[{_signed(r['delta_ci_low'])}, {_signed(r['delta_ci_high'])}], "
                    f"p = {r['delta_p_value']:.2g}"
                ),
            }
            for r in numbers
        ]
    )
    return display, numbers_frame


def linear_vs_mlp(tables: SweepResult) -> tuple[pd.DataFrame, pd.DataFrame] | None:
    """Both probes at the last layer they share, per model and condition; None without MLP."""
    if not {"linear", "mlp"} <= set(tables.probes):
        return None
    numbers = []
    for model in tables.models:
        lin, mlp = (_accuracy(tables.summary, model, p) for p in ("linear", "mlp"))
        shared = sorted(set(lin["layer"]) & set(mlp["layer"]))
        if not shared:
            continue
        layer = shared[-1]
        for condition in _conditions(lin):
            a = lin[(lin["condition"] == condition) & (lin["layer"] == layer)]
            b = mlp[(mlp["condition"] == condition) & (mlp["layer"] == layer)]
            if a.empty or b.empty:
                continue
            numbers.append(
                {
                    "model": model,
                    "layer": layer,
                    "condition": condition,
                    "linear_mean": float(a["mean"].iloc[0]),
                    "linear_std": float(a["std"].iloc[0]),
                    "mlp_mean": float(b["mean"].iloc[0]),
                    "mlp_std": float(b["std"].iloc[0]),
                }
            )
    if not numbers:
        return None
    numbers_frame = pd.DataFrame(numbers)
    display = pd.DataFrame(
        [
            {
                "model": f"{r['model']} (L{r['layer']})",
                "condition": r["condition"],
                "linear": _pct(r["linear_mean"], r["linear_std"]),
                "MLP (512)": _pct(r["mlp_mean"], r["mlp_std"]),
                "MLP - linear": _signed(r["mlp_mean"] - r["linear_mean"]),
            }
            for r in numbers
        ]
    )
    return display, numbers_frame


def _write_table(out: Path, name: str, table: Table, numbers: pd.DataFrame) -> None:
    csv_text = numbers.to_csv(index=False, float_format="%.8g", lineterminator="\n")
    table.write(out / "tables", name, csv_text=csv_text)


def _chance_text(tables: SweepResult, probe: str) -> str:
    s = tables.summary[tables.summary["probe"] == probe]
    uniform = s[s["metric"] == "chance_uniform"]["mean"]
    majority = s[s["metric"] == "chance_majority"]["mean"]
    if uniform.empty:
        return ""
    return (
        f"Chance: {_pct(float(uniform.mean()))}% (1/K), majority class "
        f"{_pct(float(majority.mean()))}% (mean over seeds)."
    )


def _shown(path: str, out: Path) -> str:
    """``path`` relative to the report folder when it lies inside it, else as given."""
    try:
        return os.path.relpath(Path(path).resolve(), out.resolve()) if path else path
    except ValueError:  # another drive (Windows)
        return path


def _setup_lines(tables: SweepResult, out: Path) -> list[str]:
    lines = []
    for run, folder in zip(tables.runs, tables.folders, strict=True):
        cfg = run["config"]
        seeds = ", ".join(str(s) for s in cfg.get("seeds", []))
        for store in run.get("stores", []):
            lines.append(
                f"- `{store['model']}`: store `{_shown(store['path'], out)}`, conditions "
                f"{', '.join(store.get('conditions', []))}"
            )
        where = "in memory" if folder is None else f"`{_shown(str(folder), out)}`"
        lines.append(
            f"- sweep {where}: split `{cfg.get('split')}`, seeds {seeds}, "
            f"probes {', '.join(cfg.get('probes', []))}, layers `{cfg.get('layers')}`, "
            f"bootstrap {cfg.get('bootstrap')}, permutations {cfg.get('permutations')}"
        )
        sizes = run.get("split_sizes", {})
        if sizes:
            pairs = ", ".join(f"seed {k}: {v['train']}/{v['test']}" for k, v in sizes.items())
            lines.append(f"- train/test samples: {pairs}")
    return lines


def report(
    source: SweepResult | str | os.PathLike[str] | Sequence[SweepResult | str | os.PathLike[str]],
    out: str | os.PathLike[str],
    config: ReportConfig | None = None,
    **provenance: Any,
) -> Path:
    """Write plots, tables and ``REPORT.md`` for the sweep(s) ``source`` into ``out``.

    Args:
        source: a :class:`~probing.results.SweepResult`, or one or more sweep folders (or
            results), combined with :func:`~probing.results.load_sweep`.
        out: the report folder (created).
        config: the probe of Fig. 5 and Tab. 6, a note under the plots, the title.
        provenance: extra entries for the report's ``run.json``.

    Returns:
        The path of ``REPORT.md``.
    """
    config = (config or ReportConfig()).validate()
    tables = load_sweep(source)
    check_report_source(tables, config)
    with output_folder(out, REPORT_KIND) as folder:
        folders = [None if f is None else str(f) for f in tables.folders]
        mark_folder(folder, REPORT_KIND, config, results=folders, **provenance)
        return write_report(tables, folder, config)


def check_report_source(tables: SweepResult, config: ReportConfig) -> None:
    """The sweeps can be reported: complete tables (:func:`~probing.results.check_complete`)
    holding the probe of Fig. 5 and Tab. 6."""
    check_complete(tables)
    if config.probe not in tables.probes:
        where = ", ".join("in memory" if f is None else str(f) for f in tables.folders)
        raise ValueError(f"no {config.probe!r} probe in {where}: {tables.probes}")


def write_report(tables: SweepResult, out: Path, config: ReportConfig) -> Path:
    """Write the plots, tables and ``REPORT.md`` into ``out``, a folder its command opened
    (:func:`report`, or ``probe run`` for its own folder). Returns the path of ``REPORT.md``."""
    for folder in (out, out / "tables"):
        if folder.is_dir():
            remove_temporaries(folder)
    probe = config.probe
    models = tables.models
    figures = []
    for p in [probe] + [q for q in tables.probes if q != probe]:
        suffix = "" if p == probe else f"_{p}"
        name = f"accuracy_by_layer{suffix}.png"
        save_figure(plot_accuracy_by_layer(tables.summary, p, models), out / name)
        figures.append((name, f"Fig. 5 left: accuracy by layer ({p})"))
        if not tables.delta[tables.delta["probe"] == p].empty:
            name = f"delta_by_layer{suffix}.png"
            save_figure(plot_delta_by_layer(tables.delta, p, models), out / name)
            figures.append((name, f"Fig. 5 right: Delta by layer ({p})"))

    chance = _chance_text(tables, probe)
    t6, t6_numbers = table6(tables, probe)
    caption6 = f"Last-layer {probe}-probe accuracy (%, mean ± std over seeds). {chance}"
    t6_table = frame_table(t6, caption6)
    _write_table(out, "table6", t6_table, t6_numbers)
    best, best_numbers = best_layers(tables)
    best_table = frame_table(best, "Best layers (accuracy %, Delta points)")
    _write_table(out, "best_layers", best_table, best_numbers)
    versus = linear_vs_mlp(tables)
    if versus is not None:
        versus_table = frame_table(versus[0], "Linear vs MLP probe at the last layer (%)")
        _write_table(out, "linear_vs_mlp", versus_table, versus[1])

    md = [f"# {config.title}", ""]
    md += [f"![{alt}]({name})" for name, alt in figures[:2]]
    md.append("")
    if config.note:
        md += [f"> {config.note}", ""]
    md += [
        "Left: test accuracy of the probe at every layer for each input condition (mean over "
        "seeds, band ±1 std; grey lines: chance). Right: the visual contribution Delta(l) = "
        "Acc_full - Acc_instruction_only (Eq. 5), band: paired bootstrap 95% interval over test "
        "items.",
        "",
        "## Table 6: last layer",
        "",
        t6_table.markdown(),
        caption6,
        "",
        "## Best layers",
        "",
        best_table.markdown(),
        "Delta in accuracy points with its 95% interval and paired permutation p-value.",
        "",
    ]
    if versus is not None:
        md += ["## Linear vs MLP", "", versus_table.markdown()]
    if len(figures) > 2:
        md += ["## More plots", ""] + [f"![{alt}]({name})" for name, alt in figures[2:]] + [""]
    md += ["## Setup", "", *_setup_lines(tables, out), ""]
    md += [
        "Tables as Markdown, CSV and LaTeX are in `tables/`; the sweep's own CSVs "
        "(`results.csv`, `summary.csv`, `delta.csv`) are in the folders listed above.",
        "",
    ]
    return write_text(out / "REPORT.md", "\n".join(md))
