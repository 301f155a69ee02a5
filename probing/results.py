"""The result of a sweep: its three tables and run records, in memory or in its folder.

A sweep folder holds:

``results.csv``  long format ``model, condition, layer, probe, seed, metric, value``; metrics
                 ``accuracy, macro_f1, n_train, n_test, chance_uniform, chance_majority`` (and
                 ``control_accuracy, selectivity`` with the control task). Accuracies are
                 fractions in [0, 1].
``summary.csv``  ``model, condition, layer, probe, metric, mean, std, n_seeds, seed_<s>...``
                 (std: sample std over seeds, ddof = 1).
``delta.csv``    ``model, probe, layer, mean, std, ci_low, ci_high, p_value, n_bootstrap,
                 n_permutations, seed_<s>...``: Delta = acc(full) - acc(instruction_only) per
                 seed, a paired bootstrap 95% interval over test items and a paired permutation
                 p-value (:mod:`probing.stats`).
``run.json``     the config, the stores (model, path, hashes), class ids, split sizes and the
                 iterations each fit ran (L-BFGS steps or MLP epochs, mean and max).

Numbers are written as ``%.8g``, so the same stores, config and seeds give byte-identical CSVs.
A :class:`SweepResult` holds the tables exactly as written (and as :func:`load_sweep` reads
them back), so a report made from the one equals a report made from the other.

Example:
    >>> again = load_sweep(sweep_result.out)
    >>> again.results.equals(sweep_result.results), again.models, again.probes
    (True, ['planted'], ['linear'])
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from affprobe.io import write_json, write_text
from probing.stats import mean_std, paired_bootstrap_ci, paired_permutation_pvalue
from probing.store import SAMPLE_SET_KEYS

RESULT_COLUMNS: tuple[str, ...] = (
    "model", "condition", "layer", "probe", "seed", "metric", "value"
)
DELTA_CONDITIONS: tuple[str, str] = ("full", "instruction_only")
TABLES: tuple[str, ...] = ("results", "summary", "delta")


@dataclass
class SweepResult:
    """The tables of one or more sweeps, as written to their CSVs, and their run records.

    Attributes:
        results, summary, delta: the three tables (see the module's description).
        runs: each sweep's run record (what its ``run.json`` holds).
        folders: the folder each sweep was written to (None: kept in memory only).
    """

    results: pd.DataFrame
    summary: pd.DataFrame
    delta: pd.DataFrame
    runs: list[dict[str, Any]] = field(default_factory=list)
    folders: list[Path | None] = field(default_factory=list)

    @property
    def out(self) -> Path | None:
        """The folder of a single written sweep (None otherwise)."""
        return self.folders[0] if len(self.folders) == 1 else None

    @property
    def models(self) -> list[str]:
        return list(dict.fromkeys(self.summary["model"]))

    @property
    def probes(self) -> list[str]:
        return list(dict.fromkeys(self.summary["probe"]))


def summarise(results: pd.DataFrame, seeds: Sequence[int]) -> pd.DataFrame:
    """``summary.csv`` of ``results.csv``: mean, sample std and every seed's value."""
    keys = ["model", "condition", "layer", "probe", "metric"]
    wide = results.pivot_table(index=keys, columns="seed", values="value", sort=False)
    rows = []
    for key, values in wide.iterrows():
        mean, std = mean_std(values.to_numpy())
        rows.append((*key, mean, std, len(values), *[values[s] for s in seeds]))
    columns = [*keys, "mean", "std", "n_seeds", *[f"seed_{s}" for s in seeds]]
    return pd.DataFrame(rows, columns=columns)


def delta_rows(
    model: str,
    probe: str,
    layers: Sequence[int],
    correct: dict[str, np.ndarray],
    test: np.ndarray,
    seeds: Sequence[int],
    bootstrap: int,
    permutations: int,
) -> list[tuple]:
    """Rows of ``delta.csv`` for one model and probe; ``correct[cond]`` is ``[L, S, N]`` bool,
    ``test`` the ``[S, N]`` test masks."""
    full, text = (correct[c].astype(np.float64) for c in DELTA_CONDITIONS)
    diffs = [(full[:, si] - text[:, si])[:, test[si]] for si in range(len(seeds))]
    per_seed = np.stack([d.mean(1) for d in diffs], 1)  # [L, S]
    rng = np.random.default_rng([*seeds, 5])
    nan = np.full(len(layers), np.nan)
    low, high = paired_bootstrap_ci(diffs, bootstrap, rng) if bootstrap else (nan, nan)
    pvalue = paired_permutation_pvalue(diffs, permutations, rng) if permutations else nan
    rows = []
    for li, layer in enumerate(layers):
        mean, std = mean_std(per_seed[li])
        rows.append((model, probe, layer, mean, std, low[li], high[li], pvalue[li], bootstrap,
                     permutations, *per_seed[li]))
    return rows


def delta_frame(rows: Sequence[tuple], seeds: Sequence[int]) -> pd.DataFrame:
    """``delta.csv`` from :func:`delta_rows`' rows."""
    columns = ["model", "probe", "layer", "mean", "std", "ci_low", "ci_high", "p_value",
               "n_bootstrap", "n_permutations", *[f"seed_{s}" for s in seeds]]
    return pd.DataFrame(list(rows), columns=columns)


def csv_text(frame: pd.DataFrame) -> str:
    """A table as CSV, numbers as ``%.8g`` (ints stay ints, NaN is empty)."""

    def fmt(v: Any) -> Any:
        if isinstance(v, (float, np.floating)):
            return "" if np.isnan(v) else format(float(v), ".8g")
        return v

    buffer = io.StringIO()
    frame.map(fmt).to_csv(buffer, index=False, lineterminator="\n")
    return buffer.getvalue()


def as_written(
    tables: dict[str, pd.DataFrame], run: dict[str, Any], out: str | os.PathLike[str] | None
) -> SweepResult:
    """The result of a sweep's tables as their CSVs hold them, written into ``out`` if given."""
    texts = {name: csv_text(tables[name]) for name in TABLES}
    folder = None
    if out is not None:
        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        for name, text in texts.items():
            write_text(folder / f"{name}.csv", text)
        write_json(folder / "run.json", run)
    frames = {name: pd.read_csv(io.StringIO(text)) for name, text in texts.items()}
    return SweepResult(**frames, runs=[run], folders=[folder])


def _read_folder(folder: Path) -> SweepResult:
    for name in (*TABLES, "run"):
        file = folder / (f"{name}.json" if name == "run" else f"{name}.csv")
        if not file.exists():
            raise FileNotFoundError(f"{file} is missing: {folder} is not a sweep output folder")
    frames = {name: pd.read_csv(folder / f"{name}.csv") for name in TABLES}
    run = json.loads((folder / "run.json").read_text(encoding="utf-8"))
    return SweepResult(**frames, runs=[run], folders=[folder])


def _where(folder: Path | None) -> str:
    return "an in-memory sweep" if folder is None else str(folder)


def combine(parts: Sequence[SweepResult]) -> SweepResult:
    """One result of several sweeps; raises ``ValueError`` if they cannot share a report (a
    model twice, other splits or seeds, other prompt or image sets)."""
    if not parts:
        raise ValueError("no sweep results given")
    if len(parts) == 1:
        return parts[0]
    runs = [run for part in parts for run in part.runs]
    folders = [folder for part in parts for folder in part.folders]
    owner: dict[str, Path | None] = {}
    for part in parts:
        for model in part.models:
            if model in owner:
                raise ValueError(f"model {model!r} appears in both {_where(owner[model])} and "
                                 f"{_where(part.folders[0])}")
            owner[model] = part.folders[0]
    first, first_folder = runs[0], _where(folders[0])
    for run, folder in zip(runs[1:], folders[1:], strict=True):
        for key in ("split", "seeds"):
            if run["config"].get(key) != first["config"].get(key):
                raise ValueError(
                    f"{_where(folder)} and {first_folder} differ in {key} "
                    f"({run['config'].get(key)} vs {first['config'].get(key)})"
                )
        for key in SAMPLE_SET_KEYS:
            mine = {s.get(key) for s in run.get("stores", [])}
            theirs = {s.get(key) for s in first.get("stores", [])}
            if mine != theirs:
                raise ValueError(
                    f"{_where(folder)} and {first_folder} were swept on different {key}"
                )
    return SweepResult(
        *(pd.concat([getattr(p, name) for p in parts], ignore_index=True) for name in TABLES),
        runs=runs,
        folders=folders,
    )


def load_sweep(
    source: SweepResult | str | os.PathLike[str] | Sequence[SweepResult | str | os.PathLike[str]],
) -> SweepResult:
    """The result of one or more sweep folders (or results already in memory), combined."""
    if isinstance(source, SweepResult):
        return source
    items = [source] if isinstance(source, (str, os.PathLike)) else list(source)
    if not items:
        raise ValueError("no sweep results given")
    return combine([i if isinstance(i, SweepResult) else _read_folder(Path(i)) for i in items])
