"""Reports of sweeps: Fig. 5 plots, Tab. 6, the text-only baseline, best layers, linear vs MLP.

``report(source, out, config)`` takes a :class:`~probing.results.SweepResult` or the folders
``probing.layer_sweep`` wrote (checked to share a report: same split, seeds, prompt set and image
set; no model twice) and writes into ``out``::

    REPORT.md                    opens with the plots, then the tables
    accuracy_by_layer.png        Fig. 5 left (linear probe); ..._mlp.png when the MLP ran
    delta_by_layer.png           Fig. 5 right (linear probe); ..._mlp.png when the MLP ran
    tables/table6.{md,csv,tex}   last layer: conditions x models (the control first), mean +-
                                 std, and the Delta row
    tables/text_baseline.{md,csv,tex}  text-only models (a sentence encoder): best and last layer
                                 of instruction_only, beside the VLAs' (when one was swept)
    tables/best_layers.{md,csv,tex}    argmax of full accuracy and argmax of Delta per model
    tables/linear_vs_mlp.{md,csv,tex}  both probes at the last layer (when the MLP ran)
    tables/classes.{md,csv,tex}  the label's classes by name: rows, test rows per seed
    causal.png                   with ``causal`` folders (``probe causal``): "decodable vs used"
                                 (causal_2.png, ... for a second folder, ...)
    run.json                     ``kind: "probe report"``, this report's config, inputs (the
                                 causal folders' configs too), versions

Markdown and LaTeX tables show percentages; the CSV tables hold the same numbers unformatted.
Every table states its std convention (the sample std over seeds, ddof 1): a note line under the
Markdown table, the end of the LaTeX caption. Tab. 6 also states the image_only ceiling its split
allows (:func:`ceiling_text`). Stores extracted differently (:mod:`probing.comparability`) are
refused unless ``ReportConfig.allow_mixed``; then every table and figure carries the difference
(:func:`mixed_lines`). Models appear in the order of
:func:`model_order`: the control (``ReportConfig.control``) first, text-only models last.
The sweeps' CSVs are verified as they are read (:func:`~probing.results.load_sweep`) and checked
to hold every row the sweeps ran (:func:`~probing.results.check_complete`) before the report
folder is opened (:func:`affprobe.runfolder.output_folder`). Each ``probe causal`` folder given
(``causal``) adds the section "Decodable versus used" (:func:`probing.causality.report_section`:
its figure, one plain sentence per model and layer range, its table) before the setup; a folder
that is not a finished ``probe causal`` run is refused first, in one line.

Example:
    >>> display, numbers = table6(sweep_result)
    >>> list(display.columns), list(numbers["row"])
    (['condition', 'planted (L4)'], ['full', 'instruction_only', 'image_only', 'delta'])
    >>> std_note(sweep_result)
    'Mean ± sample std (ddof 1) over 1 seed.'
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

from affprobe.io import write_text
from affprobe.kinds import PROBE_REPORT
from affprobe.runfolder import mark_folder, output_folder, remove_temporaries
from affprobe.tables import Table, frame_table
from probing.causality.outputs import FIGURE_FILE as CAUSAL_FIGURE
from probing.causality.outputs import finished_record, plot_causal, report_section
from probing.comparability import check_extraction, differences, mixed_note, recorded_extraction
from probing.config import ReportConfig
from probing.plots import plot_accuracy_by_layer, plot_delta_by_layer
from probing.results import SweepResult, check_complete, load_sweep, text_only_models
from probing.samples import CONDITIONS, OPTIONAL_CONDITIONS
from probing.transforms import canonical_record

DELTA_LABEL = "Delta (full - instruction_only)"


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


def model_order(tables: SweepResult, control: str | None = None) -> list[str]:
    """The models in report order: ``control`` first (as the paper's Qwen3-VL-2B before Psi0),
    the others as swept, the text-only ones (:func:`~probing.results.text_only_models`) last."""
    text = text_only_models(tables.summary)
    models = [m for m in tables.models if m not in text]
    if control in models:
        models.remove(control)
        models.insert(0, control)
    return models + text


def std_note(tables: SweepResult) -> str:
    """The std convention of every probing table, with the number of seeds."""
    n = int(tables.summary["n_seeds"].max())
    return f"Mean ± sample std (ddof 1) over {n} seed{'' if n == 1 else 's'}."


def table6(
    tables: SweepResult, probe: str = "linear", models: Sequence[str] | None = None
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Tab. 6: accuracy at each model's last swept layer, conditions x models, and Delta.

    ``models``: the columns, in order (default: :func:`model_order` without the text-only
    models). Returns ``(display, numbers)``: display cells like ``76.0 ± 1.4`` (percent), numbers
    in long form ``model, layer, row, mean, std`` (fractions).
    """
    if models is None:
        text = text_only_models(tables.summary)
        models = [m for m in model_order(tables) if m not in text]
    display: dict[str, dict[str, str]] = {}
    numbers = []
    for model in models:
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


def text_baseline(
    tables: SweepResult, probe: str = "linear", models: Sequence[str] | None = None
) -> tuple[pd.DataFrame, pd.DataFrame] | None:
    """A text-only model's accuracy (a sentence encoder's, for example) beside the VLAs':
    the best layer (argmax of mean accuracy, ties to the lower layer) and the last layer of
    ``instruction_only``, text-only models first. None when no text-only model was swept.

    Returns ``(display, numbers)``.
    """
    text = text_only_models(tables.summary)
    if not text:
        return None
    order = [m for m in (models or model_order(tables)) if m not in text]
    numbers = []
    for model in [*text, *order]:
        acc = _accuracy(tables.summary, model, probe)
        part = acc[acc["condition"] == "instruction_only"].sort_values("layer")
        if part.empty:
            continue
        top, last = part.loc[part["mean"].idxmax()], part.iloc[-1]
        numbers.append({
            "model": model,
            "text_only": model in text,
            "best_layer": int(top["layer"]),
            "best_mean": float(top["mean"]),
            "best_std": float(top["std"]),
            "last_layer": int(last["layer"]),
            "last_mean": float(last["mean"]),
            "last_std": float(last["std"]),
        })
    numbers_frame = pd.DataFrame(numbers)
    display = pd.DataFrame(
        [
            {
                "model": r["model"],
                "input": "text only" if r["text_only"] else "VLA, instruction_only",
                "best layer": f"L{r['best_layer']}: {_pct(r['best_mean'], r['best_std'])}",
                "last layer": f"L{r['last_layer']}: {_pct(r['last_mean'], r['last_std'])}",
            }
            for r in numbers
        ]
    )
    return display, numbers_frame


def best_layers(
    tables: SweepResult, models: Sequence[str] | None = None
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per model (``models``, default :func:`model_order`) and probe: the layer of maximal full
    accuracy and of maximal Delta; models without ``full`` are left out.

    Ties go to the lowest layer. Returns ``(display, numbers)``.
    """
    numbers = []
    for model in models or model_order(tables):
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


def linear_vs_mlp(
    tables: SweepResult, models: Sequence[str] | None = None
) -> tuple[pd.DataFrame, pd.DataFrame] | None:
    """Both probes at the last layer they share, per model (``models``, default
    :func:`model_order`) and condition; None without MLP. A text-only model's row says so."""
    if not {"linear", "mlp"} <= set(tables.probes):
        return None
    text = text_only_models(tables.summary)
    numbers = []
    for model in models or model_order(tables):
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
                "model": f"{r['model']} (L{r['layer']}"
                f"{', text only' if r['model'] in text else ''})",
                "condition": r["condition"],
                "linear": _pct(r["linear_mean"], r["linear_std"]),
                "MLP (512)": _pct(r["mlp_mean"], r["mlp_std"]),
                "MLP - linear": _signed(r["mlp_mean"] - r["linear_mean"]),
            }
            for r in numbers
        ]
    )
    return display, numbers_frame


def _table(frame: pd.DataFrame, caption: str, *notes: str) -> Table:
    """A table whose LaTeX caption ends with ``notes`` (the std convention, and the note on
    stores extracted differently when there is one); in Markdown the caption and each note are
    lines under the table (:func:`_markdown`)."""
    notes = tuple(n for n in notes if n)
    return frame_table(frame, " ".join((caption, *notes)), notes=[caption, *notes])


def _markdown(table: Table) -> str:
    return table.markdown() + "".join(f"\n{note}\n" for note in table.notes)


def _write_table(out: Path, name: str, table: Table, numbers: pd.DataFrame) -> None:
    folder = out / "tables"
    write_text(folder / f"{name}.md", _markdown(table))
    write_text(folder / f"{name}.csv",
               numbers.to_csv(index=False, float_format="%.8g", lineterminator="\n"))
    write_text(folder / f"{name}.tex", table.latex())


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


def ceiling_text(tables: SweepResult) -> str:
    """The image_only ceiling the split allows (:func:`~probing.stats.image_only_ceiling`, as
    the sweep recorded it), for the note under Tab. 6; empty when no sweep recorded one."""
    record = next((r["image_only_ceiling"] for r in tables.runs if "image_only_ceiling" in r),
                  None)
    if not record or not record.get("by_seed"):
        return ""
    values = list(record["by_seed"].values())
    seeds = ", ".join(record["by_seed"])
    value = (f"{_pct(values[0])}%" if len(set(values)) == 1
             else f"{_pct(float(np.mean(values)))}% (seeds from {_pct(min(values))}% to "
             f"{_pct(max(values))}%)")
    split = tables.runs[0]["config"].get("split")
    return (f"Ceiling: image_only can reach at most {value} under this {split} split (seeds "
            f"{seeds}): {record['rule']}.")


def mixed_lines(tables: SweepResult) -> list[str]:
    """How the swept stores showing images differ in their extraction, one line per field
    (:func:`~probing.comparability.differences`, from the sweeps' run records)."""
    return differences([recorded_extraction(s) for r in tables.runs for s in r.get("stores", [])])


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
            line = (f"- `{store['model']}`: store `{_shown(store['path'], out)}`, conditions "
                    f"{', '.join(store.get('conditions', []))}")
            if store.get("pooling"):
                line += f", pooling `{store['pooling']}`"
            transform = canonical_record(store.get("image_transform"))
            if transform and set(store.get("conditions", [])) != {"instruction_only"}:
                ops = "; ".join(transform["ops"]) or "none: the processor's own sizing"
                line += f", image transform `{transform['name']}` ({ops})"
            lines.append(line)
        where = "in memory" if folder is None else f"`{_shown(str(folder), out)}`"
        lines.append(
            f"- sweep {where}: split `{cfg.get('split')}`, seeds {seeds}, "
            f"probes {', '.join(cfg.get('probes', []))}, layers `{cfg.get('layers')}`, "
            f"bootstrap {cfg.get('bootstrap')}, permutations {cfg.get('permutations')}"
        )
        if run.get("class_names"):
            names = run["class_names"]
            lines.append(f"- label `{run['concept']}`: {len(names)} classes "
                         f"({', '.join(names)})")
        sizes = run.get("split_sizes", {})
        if sizes:
            pairs = ", ".join(f"seed {k}: {v['train']}/{v['test']}" for k, v in sizes.items())
            lines.append(f"- train/test samples: {pairs}")
    return lines


def report(
    source: SweepResult | str | os.PathLike[str] | Sequence[SweepResult | str | os.PathLike[str]],
    out: str | os.PathLike[str],
    config: ReportConfig | None = None,
    *,
    overwrite: bool = False,
    causal: Sequence[str | os.PathLike[str]] = (),
    **provenance: Any,
) -> Path:
    """Write plots, tables and ``REPORT.md`` for the sweep(s) ``source`` into ``out``.

    Args:
        source: a :class:`~probing.results.SweepResult`, or one or more sweep folders (or
            results), combined with :func:`~probing.results.load_sweep`.
        out: the report folder (created).
        config: the probe of Fig. 5 and Tab. 6, a note under the plots, the title.
        overwrite: replace a finished report in ``out`` (without it, such a folder is
            refused: ``--overwrite``).
        causal: ``probe causal`` output folders, each a section "Decodable versus used".
        provenance: extra entries for the report's ``run.json``.

    Returns:
        The path of ``REPORT.md``.
    """
    config = (config or ReportConfig()).validate()
    tables = load_sweep(source)
    check_report_source(tables, config)
    readouts = causal_records(causal)
    with output_folder(out, PROBE_REPORT, overwrite=overwrite) as folder:
        folders = [None if f is None else str(f) for f in tables.folders]
        mark_folder(folder, PROBE_REPORT, config, results=folders,
                    causal=[causal_provenance(f, r) for f, r in readouts], **provenance)
        return write_report(tables, folder, config, causal=[f for f, _ in readouts])


def causal_records(folders: Sequence[str | os.PathLike[str]]
                   ) -> list[tuple[Path, dict[str, Any]]]:
    """Each ``probe causal`` folder with its ``run.json``, checked to be a finished run whose
    ``causal.csv`` is the one it recorded (:func:`probing.causality.outputs.finished_record`)."""
    if isinstance(folders, (str, os.PathLike)):
        folders = [folders]
    return [(Path(folder), finished_record(folder)) for folder in folders]


def causal_provenance(folder: Path, record: dict[str, Any]) -> dict[str, Any]:
    """What a report's ``run.json`` records of a ``probe causal`` folder it shows."""
    return {"path": str(folder), "config": record.get("config", {}),
            "store": record.get("store", {}), "model": record.get("model", {}),
            "tables": record.get("tables", {})}


def causal_sections(out: Path, folders: Sequence[Path], note: str | None = None) -> list[str]:
    """Draw each ``probe causal`` folder's figure into ``out`` (``causal.png``, then
    ``causal_2.png``, ...) and return its section of ``REPORT.md`` (``note`` under the figure)."""
    sections = []
    for k, folder in enumerate(folders):
        name = CAUSAL_FIGURE if k == 0 else f"{Path(CAUSAL_FIGURE).stem}_{k + 1}.png"
        plot_causal(folder, path=out / name)
        sections.append(report_section(folder, figure=name, heading="##", note=note, root=out))
    return sections


def check_report_source(tables: SweepResult, config: ReportConfig) -> None:
    """The sweeps can be reported: complete tables (:func:`~probing.results.check_complete`)
    holding the probe of Fig. 5 and Tab. 6 and the control model, if one is named."""
    check_complete(tables)
    where = ", ".join("in memory" if f is None else str(f) for f in tables.folders)
    stores = [recorded_extraction(s) for r in tables.runs for s in r.get("stores", [])]
    check_extraction(stores, config.allow_mixed, f"the stores swept in {where}")
    if config.probe not in tables.probes:
        raise ValueError(f"no {config.probe!r} probe in {where}: {tables.probes}")
    if config.control is not None and config.control not in tables.models:
        raise ValueError(f"the control model {config.control!r} is not in {where} "
                         f"(models: {', '.join(tables.models)})")


def _report_tables(
    tables: SweepResult, probe: str, models: list[str], mixed: str = ""
) -> list[tuple[str, str, Table, pd.DataFrame]]:
    """``(heading, file name, table, numbers)`` of every table of the report, in order;
    ``mixed``: the note on stores extracted differently, under every table."""
    note = std_note(tables)
    chance = _chance_text(tables, probe)
    text = text_only_models(tables.summary)
    vla = [m for m in models if m not in text]
    out = []
    t6, numbers = table6(tables, probe, vla)
    caption = f"Last-layer {probe}-probe accuracy (%). {chance}"
    ceiling = ceiling_text(tables) if "image_only" in set(t6["condition"]) else ""
    out.append(("Table 6: last layer", "table6", _table(t6, caption, ceiling, note, mixed),
                numbers))
    baseline = text_baseline(tables, probe, models)
    if baseline is not None:
        caption = (
            f"Text-only baseline: a text-only model's (a sentence encoder's) {probe}-probe "
            "accuracy (%) on the instructions alone, at its best layer (argmax of the mean, "
            f"ties to the lower layer) and its last, beside the VLAs' instruction_only. {chance}"
        )
        out.append(("Text-only baseline", "text_baseline",
                    _table(baseline[0], caption, note, mixed), baseline[1]))
    best, numbers = best_layers(tables, models)
    caption = ("Best layers (accuracy %, Delta in points with its 95% interval and paired "
               "permutation p-value).")
    out.append(("Best layers", "best_layers", _table(best, caption, note, mixed), numbers))
    versus = linear_vs_mlp(tables, models)
    if versus is not None:
        caption = "Linear vs MLP probe at the last layer (%)."
        out.append(("Linear vs MLP", "linear_vs_mlp", _table(versus[0], caption, note, mixed),
                    versus[1]))
    counts = class_table(tables)
    if counts is not None:
        record = tables.runs[0]
        caption = (f"The label `{record['concept']}`: {len(record['class_names'])} classes, rows "
                   "per class in the store and test rows per seed (% of the seed's test rows). "
                   "Uniform chance is 1/K; a probe that always answers the majority training "
                   "class scores that class's test share.")
        out.append(("Classes", "classes", _table(counts[0], caption), counts[1]))
    return out


def _decoded(tables: SweepResult) -> str | None:
    """What the sweeps decode, for the figures: ``"<concept>, K classes"`` (None when the
    first sweep records no classes)."""
    record = tables.runs[0] if tables.runs else {}
    names = record.get("class_names")
    return f"{record['concept']}, {len(names)} classes" if names else None


def class_table(tables: SweepResult) -> tuple[pd.DataFrame, pd.DataFrame] | None:
    """``(display, numbers)``: every class of the swept label with its rows and its test rows
    per seed, from the first sweep's ``run.json``; None when it records no classes."""
    record = tables.runs[0] if tables.runs else {}
    if "class_test_counts" not in record:
        return None
    names = record["class_names"]
    numbers = pd.DataFrame({"class": names,
                            "rows": [record["class_counts"][n] for n in names]})
    display = numbers.copy()
    for seed, counts in record["class_test_counts"].items():
        total = sum(counts.values())
        numbers[f"test_{seed}"] = [counts[n] for n in names]
        display[f"test (seed {seed})"] = [f"{counts[n]} ({_pct(counts[n] / total)})"
                                          for n in names]
    return display, numbers


def write_report(tables: SweepResult, out: Path, config: ReportConfig,
                 causal: Sequence[Path] = (), causal_note: str | None = None) -> Path:
    """Write the plots, tables and ``REPORT.md`` into ``out``, a folder its command opened
    (:func:`report`, or ``probe run`` for its own folder); ``causal``: finished ``probe causal``
    folders, each a section before the setup (:func:`causal_sections`). Returns the path of
    ``REPORT.md``."""
    for folder in (out, out / "tables"):
        if folder.is_dir():
            remove_temporaries(folder)
    probe = config.probe
    models = model_order(tables, config.control)
    mixed = mixed_note(mixed_lines(tables))
    figures = []
    for p in [probe] + [q for q in tables.probes if q != probe]:
        suffix = "" if p == probe else f"_{p}"
        name = f"accuracy_by_layer{suffix}.png"
        plot_accuracy_by_layer(tables.summary, p, models, path=out / name, note=mixed,
                               decoded=_decoded(tables))
        figures.append((name, f"Fig. 5 left: accuracy by layer ({p})"))
        if not tables.delta[tables.delta["probe"] == p].empty:
            name = f"delta_by_layer{suffix}.png"
            plot_delta_by_layer(tables.delta, p, models, path=out / name, note=mixed)
            figures.append((name, f"Fig. 5 right: Delta by layer ({p})"))
    under = ["", mixed] if mixed else []  # the figures' footnote, in REPORT.md too

    md = [f"# {config.title}", ""]
    md += [f"![{alt}]({name})" for name, alt in figures[:2]] + under
    md.append("")
    if config.note:
        md += [f"> {config.note}", ""]
    md += [
        "Left: test accuracy of the probe at every layer for each input condition (mean over "
        "seeds, band ±1 sample std; grey lines: chance). Right: the visual contribution "
        "Delta(l) = Acc_full - Acc_instruction_only (Eq. 5), band: paired bootstrap 95% "
        "interval over test items.",
        "",
    ]
    for heading, name, table, numbers in _report_tables(tables, probe, models, mixed):
        _write_table(out, name, table, numbers)
        md += [f"## {heading}", "", _markdown(table)]
    if len(figures) > 2:
        md += ["## More plots", ""] + [f"![{alt}]({name})" for name, alt in figures[2:]]
        md += [*under, ""]
    for section in causal_sections(out, causal, causal_note):
        md += [section.rstrip("\n"), ""]
    md += ["## Setup", "", *_setup_lines(tables, out), ""]
    md += [
        "Tables as Markdown, CSV and LaTeX are in `tables/`; the sweep's own CSVs "
        "(`results.csv`, `summary.csv`, `delta.csv`) are in the folders listed above.",
        "",
    ]
    return write_text(out / "REPORT.md", "\n".join(md))
