"""What ``probe causal`` writes, and reads back: ``causal.csv``, the figure, the report section.

``causal.csv`` (numbers as ``%.8g``) has one row per (model, condition, layer, seed, method,
readout, read_layer): ``layer`` is the ``hidden_states`` index intervened on (for the ``probe``
rows, the layer probed), ``read_layer`` the index the readout reads (a probe's layer; the last
index for the next-token readouts), ``value`` the readout under the intervention, and
``control_mean``, ``control_low``, ``control_high`` its control: for ``leace`` rows the mean and
the 2.5 and 97.5 percentiles over the random-subspace erasures; for ``patch`` rows the same
readout of the unpatched base run (``control_mean`` only); none for ``probe`` rows.

:func:`plot_causal` draws "decodable vs used" (one panel per model): the store's own linear
probe accuracy by layer (mean over seeds, +-1 sample std) with the majority-class chance, and on
a second axis the erasure's next-token KL at each layer intervened on, with the random-subspace
control's mean and band. :func:`report_section` is the Markdown a report shows: the figure,
the setup, one plain sentence per model and layer range, and a table per layer.

Example:
    >>> import textwrap
    >>> table = pd.DataFrame([
    ...     ("tiny", "full", 2, 41, "probe", "accuracy", 2, 0.9, None, None, None),
    ...     ("tiny", "full", 2, 41, "probe", "chance_majority", 2, 0.4, None, None, None),
    ...     ("tiny", "full", 2, 41, "leace", "kl", 4, 0.5, 0.01, 0.0, 0.02),
    ...     ("tiny", "full", 2, 41, "leace", "probe_accuracy", 2, 0.4, 0.9, 0.85, 0.95)],
    ...     columns=COLUMNS)
    >>> print(textwrap.fill(verdicts(table)[0], 95))
    tiny, layer 2: the affordance is linearly decodable (probe accuracy 0.900, chance 0.400), and
    erasing it (LEACE) changes the next-token distribution more than erasing random subspaces of
    the same rank (KL 0.5; control mean 0.01, 95% upper bound 0.02): used there.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from affprobe.errors import CorruptFileError
from affprobe.figures import figure_and_axes, save_figure
from affprobe.io import read_json, write_text
from affprobe.kinds import PROBE_CAUSAL
from affprobe.runfolder import folder_kind
from probing.store import file_record

COLUMNS: tuple[str, ...] = ("model", "condition", "layer", "seed", "method", "readout",
                            "read_layer", "value", "control_mean", "control_low", "control_high")
TABLE_FILE = "causal.csv"
FIGURE_FILE = "causal.png"
REPORT_FILE = "REPORT.md"
RUN_FILE = "run.json"
FLOAT_FORMAT = "%.8g"
_RERUN = "run the same `probe causal` again with --no-resume"


def frame(rows: Sequence[Sequence[Any]]) -> pd.DataFrame:
    """Rows as a table with :data:`COLUMNS`, typed (integers for layers and seeds)."""
    table = pd.DataFrame(list(rows), columns=list(COLUMNS))
    for column in ("layer", "seed", "read_layer"):
        table[column] = table[column].astype(np.int64)
    for column in ("value", "control_mean", "control_low", "control_high"):
        table[column] = table[column].astype(np.float64)
    return table


def table_text(table: pd.DataFrame) -> str:
    """The CSV text of a table (``%.8g``; empty cells for missing controls)."""
    return table.loc[:, list(COLUMNS)].to_csv(index=False, float_format=FLOAT_FORMAT,
                                              lineterminator="\n")


def write_table(table: pd.DataFrame, path: str | os.PathLike[str]) -> Path:
    """Write a table atomically."""
    return write_text(path, table_text(table))


def read_table(path: str | os.PathLike[str]) -> pd.DataFrame:
    """A ``causal.csv`` (or one chunk of it) read back; its columns must be :data:`COLUMNS`."""
    path = Path(path)
    try:
        table = pd.read_csv(path, keep_default_na=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
        raise CorruptFileError(f"{path}: not a readable CSV file ({err}); {_RERUN}") from None
    if list(table.columns) != list(COLUMNS):
        raise CorruptFileError(f"{path}: columns {list(table.columns)}; expected "
                               f"{list(COLUMNS)}; {_RERUN}")
    return frame(table.itertuples(index=False, name=None))


def load_table(folder: str | os.PathLike[str]) -> pd.DataFrame:
    """The ``causal.csv`` of a ``probe causal`` folder."""
    file = Path(folder) / TABLE_FILE
    if not file.is_file():
        raise FileNotFoundError(f"{file} is missing: {folder} is not a finished `probe causal` "
                                "folder; run probe causal --out FOLDER")
    return read_table(file)


def finished_record(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``run.json`` of a finished ``probe causal`` folder, its ``causal.csv`` checked against
    the size and SHA-256 recorded there. A folder another command made (or none), an unfinished
    run, or an altered table is refused in one line."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is not a folder; expected a `probe causal` output "
                                "folder (probe causal --out DIR)")
    kind = folder_kind(folder)
    if kind != PROBE_CAUSAL:
        made = "has no run.json" if kind is None else f"was made by `{kind}`"
        raise ValueError(f"{folder} {made}: not a `probe causal` output folder (expected the "
                         "--out folder of a finished probe causal run)")
    record = read_json(folder / RUN_FILE, fix=_RERUN)
    expected = (record.get("tables") or {}).get(TABLE_FILE)
    file = folder / TABLE_FILE
    if expected is None or not file.is_file():
        raise FileNotFoundError(f"{folder} holds an unfinished `probe causal` run (no finished "
                                f"{TABLE_FILE}); run the same probe causal again to finish it")
    if file_record(file) != expected:
        raise CorruptFileError(f"{file} differs from the size and SHA-256 its run.json "
                               f"records; {_RERUN}")
    return record


# --- Summaries -------------------------------------------------------------------------------


def _mean(table: pd.DataFrame, method: str, readout: str, column: str = "value",
          read_layer: str | None = None) -> pd.Series:
    """Mean over seeds of ``column`` per intervened layer (``read_layer``: ``"same"`` keeps the
    rows read at the intervened layer itself)."""
    rows = table[(table["method"] == method) & (table["readout"] == readout)]
    if read_layer == "same":
        rows = rows[rows["read_layer"] == rows["layer"]]
    return rows.groupby("layer")[column].mean()


def _used(table: pd.DataFrame) -> pd.Series:
    """Per intervened layer: the erasure's mean KL is above the control's mean 97.5th percentile."""
    kl = _mean(table, "leace", "kl")
    return kl > _mean(table, "leace", "kl", "control_high").reindex(kl.index)


def _decodable(table: pd.DataFrame, layers: Sequence[int]) -> pd.Series:
    """Per intervened layer: the store's probe beats the majority class (means over seeds)."""
    accuracy = _mean(table, "probe", "accuracy").reindex(layers)
    return accuracy > _mean(table, "probe", "chance_majority").reindex(layers)


def _ranges(layers: Sequence[int], flags: Sequence[Any]) -> list[tuple[list[int], Any]]:
    """Consecutive runs of intervened layers with the same verdict."""
    runs: list[tuple[list[int], Any]] = []
    for layer, flag in zip(layers, flags, strict=True):
        if runs and runs[-1][1] == flag:
            runs[-1][0].append(layer)
        else:
            runs.append(([layer], flag))
    return runs


def _span(values: pd.Series, layers: Sequence[int], spec: str = ".3f") -> str:
    """The value at ``layers`` (one number), or its range over them (``low to high``)."""
    picked = values.reindex(layers).dropna()
    if picked.empty:
        return "n/a"
    low, high = float(picked.min()), float(picked.max())
    if np.isclose(low, high, rtol=1e-9, atol=0.0):
        return f"{low:{spec}}"
    return f"{low:{spec}} to {high:{spec}}"


def _sentence(model: str, layers: list[int], decodable: bool, used: bool,
              stats: dict[str, pd.Series], concept: str) -> str:
    if len(layers) == 1:
        where = f"layer {layers[0]}"
    elif layers == list(range(layers[0], layers[-1] + 1)):
        where = f"layers {layers[0]}-{layers[-1]}"
    else:  # layers intervened on with others between them that were not
        where = f"layers {', '.join(map(str, layers))}"
    probe = (f"probe accuracy {_span(stats['accuracy'], layers)}, chance "
             f"{_span(stats['chance'], layers)}")
    known = (f"the {concept} is linearly decodable" if decodable else
             f"the {concept} is not linearly decodable beyond the majority class")
    effect = "more" if used else "no more"
    numbers = (f"KL {_span(stats['kl'], layers, '.3g')}; control mean "
               f"{_span(stats['control'], layers, '.3g')}, 95% upper bound "
               f"{_span(stats['high'], layers, '.3g')}")
    verdict = ("used there" if used and decodable else
               "the erased directions are used there" if used else
               "decodable, but not shown to be used there" if decodable else
               "neither decodable nor shown to be used there")
    return (f"{model}, {where}: {known} ({probe}), and erasing it (LEACE) changes the "
            f"next-token distribution {effect} than erasing random subspaces of the same rank "
            f"({numbers}): {verdict}.")


def verdicts(table: pd.DataFrame, concept: str = "affordance") -> list[str]:
    """One plain sentence per model and range of intervened layers with the same verdict: is the
    label (``concept``: the store's) decodable there (the store's probe beats the majority
    class), and does erasing it change the model's next-token distribution more than erasing
    random subspaces of the same rank (its mean KL above the control's 97.5th percentile)?"""
    sentences = []
    for model, rows in table.groupby("model", sort=False):
        used = _used(rows)
        layers = list(used.index)
        decodable = _decodable(rows, layers)
        stats = {"accuracy": _mean(rows, "probe", "accuracy"),
                 "chance": _mean(rows, "probe", "chance_majority"),
                 "kl": _mean(rows, "leace", "kl"),
                 "control": _mean(rows, "leace", "kl", "control_mean"),
                 "high": _mean(rows, "leace", "kl", "control_high")}
        flags = [(bool(decodable[layer]), bool(used[layer])) for layer in layers]
        for run, (known, flag) in _ranges(layers, flags):
            sentences.append(_sentence(str(model), run, known, flag, stats, concept))
    return sentences


def layer_table(table: pd.DataFrame) -> str:
    """A Markdown table per model and intervened layer (means over seeds)."""
    lines = ["| model | layer | probe accuracy | KL erased | KL control [95%] | top-1 change "
             "| probe accuracy after erasure (at the layer) | interchange accuracy (last layer) |",
             "|---|---|---|---|---|---|---|---|"]
    for model, rows in table.groupby("model", sort=False):
        last = int(rows["read_layer"].max())
        interchange = rows[(rows["method"] == "patch") & (rows["readout"] ==
                                                          "interchange_accuracy") &
                           (rows["read_layer"] == last)].groupby("layer")["value"].mean()
        columns = {
            "acc": _mean(rows, "probe", "accuracy"), "kl": _mean(rows, "leace", "kl"),
            "cm": _mean(rows, "leace", "kl", "control_mean"),
            "cl": _mean(rows, "leace", "kl", "control_low"),
            "ch": _mean(rows, "leace", "kl", "control_high"),
            "top1": _mean(rows, "leace", "top1_change"),
            "amnesic": _mean(rows, "leace", "probe_accuracy", read_layer="same"),
            "swap": interchange}
        intervened = sorted(set(rows.loc[rows["method"] != "probe", "layer"]))
        for layer in intervened:
            cell = {k: v.get(layer, np.nan) for k, v in columns.items()}
            lines.append(
                f"| {model} | {layer} | {cell['acc']:.3f} | {cell['kl']:.3g} | {cell['cm']:.3g} "
                f"[{cell['cl']:.3g}, {cell['ch']:.3g}] | {cell['top1']:.3f} | "
                f"{cell['amnesic']:.3f} | {cell['swap']:.3f} |")
    return "\n".join(lines).replace("nan", "–")


# --- The figure ------------------------------------------------------------------------------


def _panel(ax: Any, model: str, rows: pd.DataFrame) -> None:
    from matplotlib.ticker import MaxNLocator  # lazy: matplotlib only where a figure is drawn

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    probe = rows[(rows["method"] == "probe") & (rows["readout"] == "accuracy")]
    stats = probe.groupby("layer")["value"].agg(["mean", "std"]).fillna(0.0)
    ax.plot(stats.index, stats["mean"], color="#1f77b4", marker="o", ms=3,
            label="decodable: probe accuracy")
    ax.fill_between(stats.index, stats["mean"] - stats["std"], stats["mean"] + stats["std"],
                    color="#1f77b4", alpha=0.2, lw=0)
    chance = _mean(rows, "probe", "chance_majority")
    ax.plot(chance.index, chance.to_numpy(), color="#1f77b4", ls=":", lw=1,
            label="chance (majority)")
    ax.set_ylim(0, 1)
    ax.set_xlabel("layer (hidden_states index)")
    ax.set_ylabel("probe accuracy")
    ax.set_title(f"{model}: decodable vs used")
    kl = _mean(rows, "leace", "kl")
    if kl.empty:
        return
    right = ax.twinx()
    # Markers at the layers intervened on only: a line would suggest values between them.
    mean = _mean(rows, "leace", "kl", "control_mean").to_numpy()
    low, high = _mean(rows, "leace", "kl", "control_low"), _mean(rows, "leace", "kl",
                                                                  "control_high")
    x = kl.index.to_numpy(dtype=float)
    right.errorbar(x - 0.08, mean, yerr=[mean - low.to_numpy(), high.to_numpy() - mean],
                   fmt="_", ms=10, color="#7f7f7f", capsize=4, lw=1.5,
                   label="random-subspace control: mean, 95%")
    right.plot(x + 0.08, kl.to_numpy(), color="#d62728", marker="s", ms=6, ls="none",
               label="used: KL after LEACE")
    right.set_ylabel("next-token KL (nats)")
    right.set_ylim(bottom=0)
    handles = ax.get_legend_handles_labels()
    more = right.get_legend_handles_labels()
    ax.legend(handles[0] + more[0], handles[1] + more[1], fontsize=7, loc="upper left")


def plot_causal(source: Any, ax: Any = None, path: str | os.PathLike[str] | None = None) -> Any:
    """"Decodable vs used", one panel per model, from a table, a ``probe causal`` folder, or a
    list of either; draws into ``ax`` (one axes per model) when given; ``path`` also writes a
    PNG. Returns the matplotlib ``Figure``."""
    sources = source if isinstance(source, (list, tuple)) else [source]
    table = pd.concat([s if isinstance(s, pd.DataFrame) else load_table(s) for s in sources],
                      ignore_index=True)
    models = list(dict.fromkeys(table["model"]))
    fig, axes = figure_and_axes(ax, ncols=len(models), width=6.0)
    if len(axes) != len(models):
        raise ValueError(f"the plot has {len(models)} panel(s); got {len(axes)} axes")
    for axis, model in zip(axes, models, strict=True):
        _panel(axis, model, table[table["model"] == model])
    if path is not None:
        save_figure(fig, path)
    return fig


# --- The report section ----------------------------------------------------------------------


def _shown(path: str, root: Path | None) -> str:
    """``path`` relative to ``root`` when it lies inside it, else as recorded."""
    if root is None or path == "?":
        return path
    resolved, base = Path(path).resolve(), root.resolve()
    return str(resolved.relative_to(base)) if resolved.is_relative_to(base) else path


def _concept(record: dict[str, Any]) -> str:
    """The label a run erased, from its record (the store's concept; the paper's affordance)."""
    return str(record.get("concept", "affordance")).replace("_", " ")


def _setup(record: dict[str, Any], root: Path | None = None) -> str:
    config = record.get("config", {})
    vocab = record.get("vocab", {})
    store = _shown(str(record.get("store", {}).get("path", "?")), root)
    lines = [
        f"Model {record.get('model', {}).get('name', '?')} on the `{config.get('condition')}` "
        f"condition of the store {store}; the eraser of the "
        f"{_concept(record)} (LEACE, concept-erasure, shrinkage on) is fitted on each seed's "
        f"phrase-split training rows at the layer and applied inside the forward pass at "
        f"{'the last prompt token' if config.get('positions') == 'last' else 'every prompt token'}"
        f"; readouts on the test phrasings; seeds {', '.join(map(str, config.get('seeds', [])))};"
        f" control: {config.get('controls')} random-subspace erasures of the same rank per layer "
        "and seed (mean and 2.5-97.5 percentiles).",
        f"Next-token distribution read: {vocab.get('kind', '?')} ({vocab.get('size', '?')} "
        "token ids; fast: Psi0's FAST action tokens, renormalised over them). No action expert "
        "is loaded: the readout is the VLM's own next-token head at the last prompt position "
        "(for Psi0, its action-token head; its flow-matching action expert, which reads the "
        "whole last-layer sequence, is not run).",
    ]
    return "\n\n".join(lines)


def report_section(folder: str | os.PathLike[str], figure: str = FIGURE_FILE,
                   heading: str = "##", *, note: str | None = None,
                   root: str | os.PathLike[str] | None = None) -> str:
    """The Markdown section of a ``probe causal`` folder: the figure (``figure``: its path as the
    report links it), ``note`` as a quoted paragraph under it, the setup (the store's path
    relative to ``root``, the report's folder, when it lies inside it), one sentence per model
    and layer range, the per-layer table, and what the readouts do not cover."""
    folder = Path(folder)
    table = load_table(folder)
    record = read_json(folder / RUN_FILE, fix=_RERUN)
    parts = [
        f"{heading} Decodable versus used (probe causal)",
        f"![decodable vs used]({figure})",
        *([f"> {note}"] if note else []),
        _setup(record, None if root is None else Path(root)),
        *[f"- {sentence}" for sentence in verdicts(table, _concept(record))],
        layer_table(table),
        "A large effect says the model's next-token distribution depends on the linear "
        f"{_concept(record)} information at that layer beyond what removing any subspace of that "
        "size does; a null effect says the erased direction is not needed by the readout measured "
        "(it may be redundant, or read elsewhere). The readouts cover the VLM's next-token head "
        "and the probes; they do not cover an action expert reading the whole sequence, "
        "non-linear information, or positions other than those erased.",
    ]
    return "\n\n".join(parts) + "\n"
