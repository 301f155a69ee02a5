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
``run.json``     ``kind: "probe sweep"``, the config, the stores (model, path, hashes, the
                 manifest's digest ``record_sha256``), what was swept (``swept``: model,
                 condition, probe and layers), class ids, split sizes, the iterations each fit
                 ran (L-BFGS steps or MLP epochs, mean and max), the size and SHA-256 of each
                 CSV (``tables``), written last, and its digest of itself (``record_sha256``,
                 :mod:`probing.record_checks`).

Numbers are written as ``%.8g``, so the same stores, config and seeds give byte-identical CSVs.
A :class:`SweepResult` holds the tables exactly as written (and as :func:`load_sweep` reads
them back), so a report made from the one equals a report made from the other.
:func:`load_sweep` refuses a folder whose CSVs differ from the sizes and digests its ``run.json``
records (truncated, damaged, altered, or from an unfinished sweep), whose tables hold values no
sweep writes (:mod:`probing.sweep_tables`: NaN, out of range, repeated rows, a summary that is
not its results'), or whose ``run.json`` was edited (its seal); :func:`check_complete` refuses a
result missing rows of anything its run record says was swept, or holding rows of anything it
does not.

Example:
    >>> again = load_sweep(sweep_result.out)
    >>> again.results.equals(sweep_result.results), again.models, again.probes
    (True, ['planted'], ['linear'])
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from affprobe.errors import CorruptFileError
from affprobe.io import atomic_path, read_json, write_json
from affprobe.kinds import PROBE_SWEEP
from affprobe.records import require
from affprobe.runfolder import RUN_FILE
from probing.record_checks import check_seal, check_types, seal
from probing.stats import mean_std, paired_bootstrap_ci, paired_permutation_pvalue
from probing.store import SAMPLE_SET_KEYS, check_record, data_record
from probing.sweep_tables import CONTROL_METRICS, METRICS, check_tables
from probing.vocab import missing_input

DELTA_CONDITIONS: tuple[str, str] = ("full", "instruction_only")
TABLES: tuple[str, ...] = ("results", "summary", "delta")
#: What a sweep's run record must hold for a report: key -> type.
_RECORD = {"config": dict, "stores": list, "swept": list, "tables": dict}
#: The JSON types of the entries a report reads, in the config, each store and each swept item.
_CONFIG_TYPES = {"split": str, "seeds": list, "probes": list, "bootstrap": int,
                 "permutations": int, "layers": str, "control_task": bool}
_STORE_TYPES = {"model": str, "path": str, "conditions": list, "pooling": (str, type(None))}
_SWEPT_TYPES = {"model": str, "condition": str, "probe": str, "layers": list}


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


def text_only_models(summary: pd.DataFrame) -> list[str]:
    """The models swept on ``instruction_only`` alone (a sentence encoder, a text-only LM)."""
    conditions = summary.groupby("model", sort=False)["condition"].agg(set)
    return [m for m, c in conditions.items() if c == {"instruction_only"}]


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
    """The result of a sweep's tables as their CSVs hold them, written into ``out`` if given
    (the CSVs, then ``run.json`` with their sizes and digests)."""
    data = {f"{name}.csv": csv_text(tables[name]).encode("utf-8") for name in TABLES}
    run = seal({**run, "tables": {file: data_record(payload) for file, payload in data.items()}})
    folder = None
    if out is not None:
        folder = Path(out)
        for file, payload in data.items():
            with atomic_path(folder / file) as tmp:
                tmp.write_bytes(payload)
        write_json(folder / RUN_FILE, run)
    frames = {name: read_table(data[f"{name}.csv"]) for name in TABLES}
    return SweepResult(**frames, runs=[run], folders=[folder])


def read_table(data: bytes) -> pd.DataFrame:
    """A table from its CSV bytes: an empty cell is a missing number, any other text (a model
    named ``nan`` or ``NA``) is kept as written."""
    return pd.read_csv(io.BytesIO(data), keep_default_na=False, na_values=[""])


def _rerun(folder: Path) -> str:
    return f"run `probe sweep` again with --out {folder} --overwrite"


def _check_run_record(run: Any, file: Path) -> None:
    """A sweep's run record has what a report reads, or one error names what it lacks."""
    folder = file.parent
    if not isinstance(run, dict) or run.get("kind") != PROBE_SWEEP:
        owner = run.get("kind") if isinstance(run, dict) else None
        made = f"was made by `{owner}`" if owner else "was not made by `probe sweep`"
        raise ValueError(f"{folder} is not a sweep folder: its {RUN_FILE} {made}; pass a folder "
                         "that `probe sweep` wrote")
    if "tables" not in run:
        raise CorruptFileError(f"{file} records no finished tables: the sweep writing {folder} "
                               f"did not finish; {_rerun(folder)}")
    for key, kind in _RECORD.items():
        if not isinstance(run.get(key), kind):
            raise CorruptFileError(f"{file}: {key!r} is missing or not a JSON {kind.__name__}; "
                                   f"{_rerun(folder)}")
    needs = {"config": ("split", "seeds", "probes", "bootstrap", "permutations"),
             "stores": ("model", "path"),
             "swept": ("model", "condition", "probe", "layers")}
    types = {"config": _CONFIG_TYPES, "stores": _STORE_TYPES, "swept": _SWEPT_TYPES}
    for key, fields in needs.items():
        items = [run[key]] if key == "config" else run[key]
        for i, item in enumerate(items):
            lacking = [f for f in fields if not isinstance(item, dict) or f not in item]
            where = key if key == "config" else f"{key}[{i}]"
            if lacking:
                raise CorruptFileError(f"{file}: {where} lacks {', '.join(map(repr, lacking))}; "
                                       f"{_rerun(folder)}")
            at = (key,) if key == "config" else (key, i)
            check_types(run, types[key], file, fix=_rerun(folder), at=at)
    _check_numbers(run, file, _rerun(folder))


def _check_numbers(run: dict[str, Any], file: Path, fix: str) -> None:
    """The seeds, layers and resample counts of a run record are whole numbers >= 0."""
    fields: list[tuple] = [("config", "seeds")]
    fields += [("swept", i, "layers") for i in range(len(run["swept"]))]
    for key in fields:
        require(run, key, list, file, fix=fix, each=int, interval="[0, inf)")
    for key in ("bootstrap", "permutations"):
        require(run, ("config", key), int, file, fix=fix, interval="[0, inf)")
    if not run["config"]["seeds"]:
        raise CorruptFileError(f"{file}: field config.seeds is empty; expected the seeds the "
                               f"sweep ran; {fix}")


def _read_folder(folder: Path) -> SweepResult:
    """A sweep folder's tables, each checked against the size and digest ``run.json`` records."""
    run_file = folder / RUN_FILE
    if not folder.exists():
        raise FileNotFoundError(missing_input(folder, "sweep folder",
                                              "probe sweep --store STORE --out"))
    if not run_file.exists():
        raise FileNotFoundError(f"{run_file} is missing: {folder} is not a sweep output folder")
    run = read_json(run_file, fix=_rerun(folder))
    _check_run_record(run, run_file)
    frames = {}
    for name in TABLES:
        file = folder / f"{name}.csv"
        if not file.exists():
            raise FileNotFoundError(f"{file} is missing; {_rerun(folder)}")
        data = file.read_bytes()
        expected = run["tables"].get(file.name)
        if not isinstance(expected, dict):
            raise CorruptFileError(f"{run_file}: 'tables' has no size and SHA-256 of "
                                   f"{file.name}; {_rerun(folder)}")
        check_record(file, data_record(data), expected, run_file, _rerun(folder))
        frames[name] = read_table(data)
    check_tables(frames, run, folder, _rerun(folder))
    result = SweepResult(**frames, runs=[run], folders=[folder])
    check_complete(result)
    # last: a specific fault found above names its file and line, the seal whatever is left
    check_seal(run, run_file, fix=_rerun(folder))
    return result


def check_complete(result: SweepResult) -> None:
    """Refuse a result whose rows are not exactly what its run records say was swept: every
    (model, condition, probe, layer) needs each seed's accuracy in ``results``, its ``summary``
    row, and (when ``full`` and ``instruction_only`` were both swept) its ``delta`` row; every
    metric a sweep writes (:data:`~probing.sweep_tables.METRICS`, and the control task's) for
    each; and no table may hold a row of anything that was not swept."""

    def keys(frame: pd.DataFrame, columns: Sequence[str], accuracy: bool = True) -> set[tuple]:
        if accuracy:
            frame = frame[frame["metric"] == "accuracy"]
        rows = frame.loc[:, list(columns)].itertuples(index=False)
        return {tuple(str(v) for v in row) for row in rows}

    have = {
        "results": keys(result.results, ("model", "condition", "probe", "layer", "seed")),
        "summary": keys(result.summary, ("model", "condition", "probe", "layer")),
        "delta": keys(result.delta, ("model", "probe", "layer"), accuracy=False),
    }
    wanted: dict[str, set[tuple]] = {name: set() for name in TABLES}
    runs = [(run, folder) for run, folder in zip(result.runs, result.folders, strict=True)
            if run.get("swept") is not None]
    for run, folder in runs:
        want = _wanted_rows(run)
        for name in TABLES:
            wanted[name] |= want[name]
            missing = sorted(want[name] - have[name])
            if missing:
                raise CorruptFileError(
                    f"{_table_where(folder, name)} lacks {len(missing)} of the rows its sweep "
                    f"ran (first: {', '.join(missing[0])}); {_fix_for(folder)}"
                )
    if len(runs) < len(result.runs):
        return
    every = {  # not only the accuracies
        "results": keys(result.results, ("model", "condition", "probe", "layer", "seed"), False),
        "summary": keys(result.summary, ("model", "condition", "probe", "layer"), False),
        "delta": have["delta"],
    }
    for name in TABLES:
        extra = sorted(every[name] - wanted[name])
        if extra:
            raise CorruptFileError(
                f"{_table_where(result.out, name)} holds {len(extra)} row(s) of what its sweep "
                f"did not run (first: {', '.join(extra[0])}); {_fix_for(result.out)}"
            )
    for run, folder in runs:
        _check_metrics(result, run, folder)


def _wanted_rows(run: dict[str, Any]) -> dict[str, set[tuple]]:
    """The rows a sweep's run record says it ran: ``(model, condition, probe, layer, seed)`` of
    ``results``' accuracies, ``(model, condition, probe, layer)`` of ``summary``, ``(model,
    probe, layer)`` of ``delta``."""
    seeds = run["config"]["seeds"]
    want: dict[str, set[tuple]] = {name: set() for name in TABLES}
    conditions: dict[tuple[str, str], set[str]] = {}
    for entry in run["swept"]:
        model, condition, probe = (str(entry[k]) for k in ("model", "condition", "probe"))
        conditions.setdefault((model, probe), set()).add(condition)
        for layer in map(str, entry["layers"]):
            want["summary"].add((model, condition, probe, layer))
            want["results"] |= {(model, condition, probe, layer, str(s)) for s in seeds}
    for entry in run["swept"]:
        model, probe = str(entry["model"]), str(entry["probe"])
        if set(DELTA_CONDITIONS) <= conditions[(model, probe)]:
            want["delta"] |= {(model, probe, str(layer)) for layer in entry["layers"]}
    return want


def _check_metrics(result: SweepResult, run: dict[str, Any], folder: Path | None) -> None:
    """Every metric of every swept (model, condition, probe, layer, seed) is in ``results``,
    and its summary in ``summary``."""
    metrics = METRICS + (CONTROL_METRICS if run["config"].get("control_task") else ())
    swept = {str(entry["model"]) for entry in run["swept"]}
    for name, columns in (("results", ("model", "condition", "probe", "layer", "seed")),
                          ("summary", ("model", "condition", "probe", "layer"))):
        frame = getattr(result, name)
        frame = frame[frame["model"].astype(str).isin(swept)]
        rows = frame.loc[:, [*columns, "metric"]].astype(str).itertuples(index=False, name=None)
        found: dict[tuple, set[str]] = {}
        for *key, metric in rows:
            found.setdefault(tuple(key), set()).add(metric)
        for key, present in found.items():
            lacking = [m for m in metrics if m not in present]
            if lacking:
                raise CorruptFileError(
                    f"{_table_where(folder, name)} has no {lacking[0]} row for "
                    f"{', '.join(key)}; {_fix_for(folder)}")


def _table_where(folder: Path | None, name: str) -> str:
    return f"{_where(folder)}/{name}.csv" if folder else f"the {name} table"


def _fix_for(folder: Path | None) -> str:
    return _rerun(folder) if folder else "run the sweep again"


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
