"""Reports of one or more sweeps: Fig. 5 plots, Tab. 6, best layers, linear vs MLP, REPORT.md.

``report(results_dirs, out)`` reads the folders ``probing.sweep`` wrote (``results.csv``,
``summary.csv``, ``delta.csv``, ``run.json``), checks that they can share a report (same split,
seeds, prompt set and image set; no model twice) and writes into ``out``::

    REPORT.md                    opens with the plots, then the tables
    accuracy_by_layer.png        Fig. 5 left (linear probe); ..._mlp.png when the MLP ran
    delta_by_layer.png           Fig. 5 right (linear probe); ..._mlp.png when the MLP ran
    tables/table6.{md,csv,tex}   last layer: conditions x models, mean +- std, and the Delta row
    tables/best_layers.{md,csv,tex}    argmax of full accuracy and argmax of Delta per model
    tables/linear_vs_mlp.{md,csv,tex}  both probes at the last layer (when the MLP ran)
    run.json                     this report's inputs and versions

Markdown and LaTeX tables show percentages; the CSV tables hold the same numbers unformatted.

Example:
    >>> from probing.report import report
    >>> report(["runs/sweep"], "runs/report")  # doctest: +SKIP
    PosixPath('runs/report/REPORT.md')
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from affprobe.io import atomic_path, write_run_info, write_text
from probing.plots import plot_accuracy_by_layer, plot_delta_by_layer
from probing.store import CONDITIONS, OPTIONAL_CONDITIONS

DELTA_LABEL = "Delta (full - instruction_only)"


@dataclass
class SweepTables:
    """The tables of one or more sweep folders, concatenated."""

    results: pd.DataFrame
    summary: pd.DataFrame
    delta: pd.DataFrame
    runs: list[dict[str, Any]] = field(default_factory=list)

    @property
    def models(self) -> list[str]:
        return list(dict.fromkeys(self.summary["model"]))

    @property
    def probes(self) -> list[str]:
        return list(dict.fromkeys(self.summary["probe"]))


@dataclass
class ReportConfig:
    """What a report was made from; written to its ``run.json``."""

    results: list[str]
    probe: str = "linear"
    note: str | None = None


def load_sweeps(dirs: Sequence[str | os.PathLike[str]]) -> SweepTables:
    """Read and concatenate sweep folders; raise ``ValueError`` if they cannot share a report."""
    if not dirs:
        raise ValueError("no results folders given")
    parts: dict[str, list[pd.DataFrame]] = {"results": [], "summary": [], "delta": []}
    runs: list[dict[str, Any]] = []
    owner: dict[str, Path] = {}
    for d in map(Path, dirs):
        for name in (*parts, "run"):
            file = d / (f"{name}.json" if name == "run" else f"{name}.csv")
            if not file.exists():
                raise FileNotFoundError(f"{file} is missing: {d} is not a sweep output folder")
        frames = {name: pd.read_csv(d / f"{name}.csv") for name in parts}
        for model in frames["summary"]["model"].unique():
            if model in owner:
                raise ValueError(f"model {model!r} appears in both {owner[model]} and {d}")
            owner[model] = d
        run = json.loads((d / "run.json").read_text(encoding="utf-8"))
        run["_dir"] = str(d)
        runs.append(run)
        for name, frame in frames.items():
            parts[name].append(frame)
    first = runs[0]
    for run in runs[1:]:
        for key in ("split", "seeds"):
            if run["config"].get(key) != first["config"].get(key):
                raise ValueError(
                    f"{run['_dir']} and {first['_dir']} differ in {key} "
                    f"({run['config'].get(key)} vs {first['config'].get(key)})"
                )
        for key in ("prompt_set_hash", "image_set_hash"):
            mine = {s.get(key) for s in run.get("stores", [])}
            theirs = {s.get(key) for s in first.get("stores", [])}
            if mine != theirs:
                raise ValueError(f"{run['_dir']} and {first['_dir']} were swept on different {key}")
    return SweepTables(
        results=pd.concat(parts["results"], ignore_index=True),
        summary=pd.concat(parts["summary"], ignore_index=True),
        delta=pd.concat(parts["delta"], ignore_index=True),
        runs=runs,
    )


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


def table6(tables: SweepTables, probe: str = "linear") -> tuple[pd.DataFrame, pd.DataFrame]:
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


def best_layers(tables: SweepTables) -> tuple[pd.DataFrame, pd.DataFrame]:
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


def linear_vs_mlp(tables: SweepTables) -> tuple[pd.DataFrame, pd.DataFrame] | None:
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


def markdown_table(frame: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table of ``frame``'s cells as text."""
    cells = [[str(c) for c in frame.columns]] + [[str(v) for v in row] for row in frame.to_numpy()]
    lines = ["| " + " | ".join(row) + " |" for row in cells]
    lines.insert(1, "|" + "|".join(["---"] * len(frame.columns)) + "|")
    return "\n".join(lines) + "\n"


def _latex_escape(text: str) -> str:
    out = str(text)
    for char, repl in (
        ("\\", r"\textbackslash{}"),
        ("&", r"\&"),
        ("%", r"\%"),
        ("#", r"\#"),
        ("_", r"\_"),
        ("±", r"$\pm$"),
        ("–", "--"),
    ):
        out = out.replace(char, repl)
    return out


def latex_table(frame: pd.DataFrame, caption: str) -> str:
    """A ``booktabs`` LaTeX table of ``frame``'s cells."""
    spec = "l" * len(frame.columns)
    body = [" & ".join(_latex_escape(c) for c in frame.columns) + r" \\"]
    body += [" & ".join(_latex_escape(v) for v in row) + r" \\" for row in frame.to_numpy()]
    return "\n".join(
        [
            r"\begin{table}[t]",
            r"\centering",
            rf"\caption{{{_latex_escape(caption)}}}",
            rf"\begin{{tabular}}{{{spec}}}",
            r"\toprule",
            body[0],
            r"\midrule",
            *body[1:],
            r"\bottomrule",
            r"\end{tabular}",
            r"\end{table}",
            "",
        ]
    )


def _write_table(out: Path, name: str, display: pd.DataFrame, numbers: pd.DataFrame, caption: str):
    (out / "tables").mkdir(parents=True, exist_ok=True)
    write_text(out / "tables" / f"{name}.md", markdown_table(display))
    write_text(out / "tables" / f"{name}.tex", latex_table(display, caption))
    with atomic_path(out / "tables" / f"{name}.csv") as tmp:
        numbers.to_csv(tmp, index=False, float_format="%.8g", lineterminator="\n")


def _chance_text(tables: SweepTables, probe: str) -> str:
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


def _setup_lines(tables: SweepTables, out: Path) -> list[str]:
    lines = []
    for run in tables.runs:
        cfg = run["config"]
        seeds = ", ".join(str(s) for s in cfg.get("seeds", []))
        for store in run.get("stores", []):
            lines.append(
                f"- `{store['model']}`: store `{_shown(store['path'], out)}`, conditions "
                f"{', '.join(store.get('conditions', []))}"
            )
        lines.append(
            f"- sweep `{_shown(run['_dir'], out)}`: split `{cfg.get('split')}`, seeds {seeds}, "
            f"probes {', '.join(cfg.get('probes', []))}, layers `{cfg.get('layers')}`, "
            f"bootstrap {cfg.get('bootstrap')}, permutations {cfg.get('permutations')}"
        )
        sizes = run.get("split_sizes", {})
        if sizes:
            pairs = ", ".join(f"seed {k}: {v['train']}/{v['test']}" for k, v in sizes.items())
            lines.append(f"- train/test samples: {pairs}")
    return lines


def report(
    results: Sequence[str | os.PathLike[str]] | str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    probe: str = "linear",
    note: str | None = None,
    title: str = "Affordance probing report",
    **provenance: Any,
) -> Path:
    """Write plots, tables and ``REPORT.md`` for sweep folder(s) ``results`` into ``out``.

    Args:
        results: one or more folders written by ``probing.sweep.sweep``.
        out: the report folder (created).
        probe: the probe of Fig. 5 and Tab. 6 (the paper's: ``linear``).
        note: a paragraph shown under the plots (e.g. the demo's disclaimer).
        title: the first heading of REPORT.md.
        provenance: extra entries for the report's ``run.json``.

    Returns:
        The path of ``REPORT.md``.
    """
    dirs = [results] if isinstance(results, (str, os.PathLike)) else list(results)
    tables = load_sweeps(dirs)
    if probe not in tables.probes:
        raise ValueError(f"no {probe!r} probe in {', '.join(map(str, dirs))}: {tables.probes}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    models = tables.models
    figures = []
    for p in [probe] + [q for q in tables.probes if q != probe]:
        suffix = "" if p == probe else f"_{p}"
        plot_accuracy_by_layer(tables.summary, out / f"accuracy_by_layer{suffix}.png", p, models)
        figures.append((f"accuracy_by_layer{suffix}.png", f"Fig. 5 left: accuracy by layer ({p})"))
        if not tables.delta[tables.delta["probe"] == p].empty:
            plot_delta_by_layer(tables.delta, out / f"delta_by_layer{suffix}.png", p, models)
            figures.append((f"delta_by_layer{suffix}.png", f"Fig. 5 right: Delta by layer ({p})"))

    chance = _chance_text(tables, probe)
    t6, t6_numbers = table6(tables, probe)
    caption6 = f"Last-layer {probe}-probe accuracy (%, mean ± std over seeds). {chance}"
    _write_table(out, "table6", t6, t6_numbers, caption6)
    best, best_numbers = best_layers(tables)
    _write_table(out, "best_layers", best, best_numbers, "Best layers (accuracy %, Delta points)")
    versus = linear_vs_mlp(tables)
    if versus is not None:
        _write_table(out, "linear_vs_mlp", *versus, "Linear vs MLP probe at the last layer (%)")

    md = [f"# {title}", ""]
    md += [f"![{alt}]({name})" for name, alt in figures[:2]]
    md.append("")
    if note:
        md += [f"> {note}", ""]
    md += [
        "Left: test accuracy of the probe at every layer for each input condition (mean over "
        "seeds, band ±1 std; grey lines: chance). Right: the visual contribution Delta(l) = "
        "Acc_full - Acc_instruction_only (Eq. 5), band: paired bootstrap 95% interval over test "
        "items.",
        "",
        "## Table 6: last layer",
        "",
        markdown_table(t6),
        caption6,
        "",
        "## Best layers",
        "",
        markdown_table(best),
        "Delta in accuracy points with its 95% interval and paired permutation p-value.",
        "",
    ]
    if versus is not None:
        md += ["## Linear vs MLP", "", markdown_table(versus[0])]
    if len(figures) > 2:
        md += ["## More plots", ""] + [f"![{alt}]({name})" for name, alt in figures[2:]] + [""]
    md += ["## Setup", "", *_setup_lines(tables, out), ""]
    md += [
        "Tables as Markdown, CSV and LaTeX are in `tables/`; the sweep's own CSVs "
        "(`results.csv`, `summary.csv`, `delta.csv`) are in the folders listed above.",
        "",
    ]
    write_text(out / "REPORT.md", "\n".join(md))
    write_run_info(
        out, ReportConfig(results=[str(d) for d in dirs], probe=probe, note=note), **provenance
    )
    return out / "REPORT.md"
