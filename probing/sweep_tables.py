"""The values of a sweep's tables, checked as they are read back (``probe report``).

A sweep folder's CSVs are first checked against the sizes and digests its ``run.json`` records
(:func:`probing.results.load_sweep`); :func:`check_tables` then checks what they hold, so a
table edited by hand (its digests updated or not) never reaches a report:

- the columns are those a sweep writes, every key cell is filled and layers, seeds and counts
  are whole numbers;
- every number a report reads is a finite number in its range: accuracies, macro-F1 and chance
  levels in [0, 1], selectivity and Delta in [-1, 1], a p-value in (0, 1], counts >= 0; an
  interval or p-value is empty exactly when its resamples were 0;
- the keys (model, condition, layer, probe, seed, metric) of ``results.csv``, (model,
  condition, layer, probe, metric) of ``summary.csv`` and (model, probe, layer) of
  ``delta.csv`` are unique;
- ``summary.csv`` is ``results.csv`` summarised (each seed's value, the mean over seeds, the
  number of seeds), and each seed's Delta is that seed's full accuracy minus its
  instruction_only accuracy.

Each failure is one line naming the file, the line (the header is line 1), the value and what
to do. Which rows must be there is :func:`probing.results.check_complete`'s job.

Example:
    >>> import pandas as pd
    >>> results = pd.DataFrame([("A", "full", 3, "linear", 41, "accuracy", 7.5)],
    ...                        columns=RESULT_COLUMNS)
    >>> check_results(results, "s/results.csv", "run probe sweep again")
    Traceback (most recent call last):
    ...
    affprobe.errors.CorruptFileError: s/results.csv line 2: accuracy 7.5 is outside [0, 1]; run probe sweep again
"""  # noqa: E501

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from affprobe.errors import CorruptFileError

RESULT_COLUMNS: tuple[str, ...] = (
    "model", "condition", "layer", "probe", "seed", "metric", "value"
)
#: The metrics a sweep writes for every (model, condition, layer, probe, seed).
METRICS: tuple[str, ...] = ("accuracy", "macro_f1", "n_train", "n_test", "chance_uniform",
                            "chance_majority")
#: The metrics it adds with the control task.
CONTROL_METRICS: tuple[str, ...] = ("control_accuracy", "selectivity")
#: The range of each metric's values (counts are also whole numbers).
METRIC_RANGES: dict[str, tuple[float, float]] = {
    "accuracy": (0.0, 1.0), "macro_f1": (0.0, 1.0), "chance_uniform": (0.0, 1.0),
    "chance_majority": (0.0, 1.0), "control_accuracy": (0.0, 1.0), "selectivity": (-1.0, 1.0),
    "n_train": (0.0, np.inf), "n_test": (0.0, np.inf),
}
COUNT_METRICS = frozenset({"n_train", "n_test"})
SUMMARY_KEYS: tuple[str, ...] = ("model", "condition", "layer", "probe", "metric")
DELTA_KEYS: tuple[str, ...] = ("model", "probe", "layer")
#: How close a value must be to what it is derived from (the CSVs hold 8 significant digits).
_RTOL, _ATOL = 1e-6, 1e-7


class _Table:
    """A table as read from ``file``, for checks whose errors name the file and the line."""

    def __init__(self, frame: pd.DataFrame, file: str | os.PathLike[str], fix: str):
        self.frame, self.file, self.fix = frame, file, fix

    def fail(self, row: int, text: str) -> CorruptFileError:
        """The error for the table's ``row`` (0-based; line ``row + 2`` of the file)."""
        return CorruptFileError(f"{self.file} line {row + 2}: {text}; {self.fix}")

    def columns(self, expected: Sequence[str]) -> None:
        if list(self.frame.columns) != list(expected):
            raise CorruptFileError(f"{self.file}: its columns are {list(self.frame.columns)}; "
                                   f"expected {list(expected)}; {self.fix}")

    def text(self, column: str) -> None:
        """Every cell of ``column`` filled."""
        values = self.frame[column]
        empty = np.flatnonzero(values.isna().to_numpy() | (values.astype(str) == "").to_numpy())
        if len(empty):
            raise self.fail(int(empty[0]), f"no {column}")

    def numbers(self, column: str, empty_ok: np.ndarray | None = None) -> np.ndarray:
        """``column`` as floats: each cell a finite number (or empty where ``empty_ok``)."""
        raw = self.frame[column]
        values = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=np.float64)
        allowed = np.zeros(len(values), bool) if empty_ok is None else empty_ok
        bad = ~np.isfinite(values) & ~(allowed & raw.isna().to_numpy())
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            cell = raw.iloc[row]
            shown = "empty" if pd.isna(cell) else repr(cell)
            raise self.fail(row, f"{column} is {shown}; expected a finite number")
        return values

    def empty(self, column: str, values: np.ndarray, setting: str) -> None:
        """``column`` empty on every row (what a sweep that ran no ``setting`` writes)."""
        given = np.isfinite(values)
        if given.any():
            row = int(np.flatnonzero(given)[0])
            raise self.fail(row, f"{column} is {values[row]:.8g}, but the sweep ran no "
                                 f"{setting} (its {column} is empty)")

    def whole(self, column: str, low: float = -np.inf) -> np.ndarray:
        """``column`` as whole numbers >= ``low``."""
        values = self.numbers(column)
        bad = (values != np.round(values)) | (values < low)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            at_least = f" >= {low:g}" if np.isfinite(low) else ""
            raise self.fail(row, f"{column} is {self.frame[column].iloc[row]!r}; expected a "
                                 f"whole number{at_least}")
        return values

    def within(self, name: str, values: np.ndarray, low: np.ndarray | float,
               high: np.ndarray | float, what: Sequence[str] = (), span: str = "") -> None:
        """``values`` inside ``[low, high]`` (``span`` shows the range; NaN passes:
        :meth:`numbers` decided on it); ``what`` prefixes each row's name (its metric)."""
        bad = (values < low) | (values > high)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            low_row = low[row] if isinstance(low, np.ndarray) else low
            high_row = high[row] if isinstance(high, np.ndarray) else high
            label = " ".join(p for p in (what[row] if len(what) else "", name) if p)
            shown = span or f"[{low_row:.8g}, {high_row:.8g}]"
            raise self.fail(row, f"{label} {values[row]:.8g} is outside {shown}")

    def mean_of_seeds(self, mean: np.ndarray, per_seed: np.ndarray) -> None:
        """Each row's ``mean`` is the mean of its per-seed values ``[rows, seeds]``."""
        off = ~np.isclose(mean, per_seed.mean(1), rtol=_RTOL, atol=_ATOL)
        if off.any():
            row = int(np.flatnonzero(off)[0])
            raise self.fail(row, f"mean {mean[row]:.8g} is not the mean of its seeds' values")

    def unique(self, keys: Sequence[str]) -> None:
        """No two rows share ``keys``."""
        repeated = self.frame.duplicated(list(keys), keep="first").to_numpy()
        if repeated.any():
            row = int(np.flatnonzero(repeated)[0])
            key = tuple(self.frame.iloc[row][list(keys)])
            same = np.ones(len(self.frame), bool)
            for column, value in zip(keys, key, strict=True):
                same &= (self.frame[column] == value).to_numpy()
            first = int(np.flatnonzero(same)[0])
            raise self.fail(row, f"repeats the row of line {first + 2} "
                                 f"({', '.join(map(str, key))}: {', '.join(keys)})")


def _metric_ranges(table: _Table) -> tuple[np.ndarray, np.ndarray]:
    """The low and high end of each row's metric; an unknown metric is an error."""
    metrics = table.frame["metric"].astype(str).to_numpy()
    unknown = np.flatnonzero(~np.isin(metrics, list(METRIC_RANGES)))
    if len(unknown):
        raise table.fail(int(unknown[0]), f"metric {metrics[unknown[0]]!r} is none a sweep "
                                          f"writes ({', '.join(METRIC_RANGES)})")
    low = np.array([METRIC_RANGES[m][0] for m in metrics])
    high = np.array([METRIC_RANGES[m][1] for m in metrics])
    return low, high


def _check_keys(table: _Table, texts: Sequence[str], wholes: Sequence[str]) -> None:
    for column in texts:
        table.text(column)
    for column in wholes:
        table.whole(column, low=0)


def check_results(frame: pd.DataFrame, file: str | os.PathLike[str], fix: str) -> None:
    """``results.csv``: its columns, keys and each metric's value in its range."""
    table = _Table(frame, file, fix)
    table.columns(RESULT_COLUMNS)
    _check_keys(table, ("model", "condition", "probe", "metric"), ("layer", "seed"))
    low, high = _metric_ranges(table)
    values = table.numbers("value")
    metrics = frame["metric"].astype(str).to_numpy()
    table.within("", values, low, high, metrics)
    counts = np.isin(metrics, list(COUNT_METRICS))
    fractional = counts & (values != np.round(values))
    if fractional.any():
        row = int(np.flatnonzero(fractional)[0])
        raise table.fail(row, f"{metrics[row]} {values[row]:.8g} is not a whole number")
    table.unique(("model", "condition", "layer", "probe", "seed", "metric"))


def _seed_columns(seeds: Sequence[int]) -> list[str]:
    return [f"seed_{s}" for s in seeds]


def check_summary(frame: pd.DataFrame, file: str | os.PathLike[str], fix: str,
                  seeds: Sequence[int], results: pd.DataFrame) -> None:
    """``summary.csv``: its columns and keys, values in range, and ``results`` summarised."""
    table = _Table(frame, file, fix)
    columns = _seed_columns(seeds)
    table.columns([*SUMMARY_KEYS, "mean", "std", "n_seeds", *columns])
    _check_keys(table, ("model", "condition", "probe", "metric"), ("layer",))
    low, high = _metric_ranges(table)
    metrics = list(frame["metric"].astype(str))
    per_seed = np.stack([table.numbers(c) for c in columns], 1)
    for i, column in enumerate(columns):
        table.within(column, per_seed[:, i], low, high, metrics)
    mean = table.numbers("mean")
    table.within("mean", mean, low, high, metrics)
    table.within("std", table.numbers("std"), 0.0, np.inf, span=">= 0")
    n_seeds = table.whole("n_seeds")
    if (n_seeds != len(seeds)).any():
        row = int(np.flatnonzero(n_seeds != len(seeds))[0])
        raise table.fail(row, f"n_seeds is {n_seeds[row]:g}; the sweep ran {len(seeds)} seeds")
    table.unique(SUMMARY_KEYS)
    table.mean_of_seeds(mean, per_seed)
    _against_results(table, per_seed, seeds, results)


def _results_values(results: pd.DataFrame) -> dict[tuple, float]:
    keys = results.loc[:, ["model", "condition", "layer", "probe", "metric", "seed"]]
    rows = keys.astype(str).itertuples(index=False, name=None)
    return dict(zip(rows, results["value"].to_numpy(dtype=np.float64), strict=True))


def _against_results(table: _Table, per_seed: np.ndarray, seeds: Sequence[int],
                     results: pd.DataFrame) -> None:
    """Each seed's value in ``summary.csv`` is that seed's row of ``results.csv``."""
    values = _results_values(results)
    keys = table.frame.loc[:, list(SUMMARY_KEYS)].astype(str).itertuples(index=False, name=None)
    for row, key in enumerate(keys):
        for i, seed in enumerate(seeds):
            value = values.get((*key, str(seed)))
            if value is not None and not np.isclose(per_seed[row, i], value, rtol=_RTOL,
                                                    atol=_ATOL):
                raise table.fail(row, f"seed_{seed} {per_seed[row, i]:.8g} differs from "
                                      f"results.csv's value {value:.8g}")


def check_delta(frame: pd.DataFrame, file: str | os.PathLike[str], fix: str,
                config: Mapping[str, Any], results: pd.DataFrame) -> None:
    """``delta.csv``: its columns and keys, Delta and its interval in [-1, 1], the p-value in
    (0, 1] (empty exactly when no resamples ran), and each seed's Delta from ``results``."""
    seeds = config["seeds"]
    table = _Table(frame, file, fix)
    columns = _seed_columns(seeds)
    table.columns([*DELTA_KEYS, "mean", "std", "ci_low", "ci_high", "p_value", "n_bootstrap",
                   "n_permutations", *columns])
    _check_keys(table, ("model", "probe"), ("layer",))
    for column, setting in (("n_bootstrap", "bootstrap"), ("n_permutations", "permutations")):
        counts = table.whole(column, low=0)
        if (counts != config[setting]).any():
            row = int(np.flatnonzero(counts != config[setting])[0])
            raise table.fail(row, f"{column} is {counts[row]:g}; the sweep ran "
                                  f"{config[setting]} ({setting})")
    per_seed = np.stack([table.numbers(c) for c in columns], 1)
    for i, column in enumerate(columns):
        table.within(column, per_seed[:, i], -1.0, 1.0)
    mean = table.numbers("mean")
    table.within("mean", mean, -1.0, 1.0)
    table.within("std", table.numbers("std"), 0.0, np.inf, span=">= 0")
    no_boot = np.full(len(frame), config["bootstrap"] == 0)
    low, high = table.numbers("ci_low", no_boot), table.numbers("ci_high", no_boot)
    if config["bootstrap"] == 0:
        table.empty("ci_low", low, "bootstrap")
        table.empty("ci_high", high, "bootstrap")
    table.within("ci_low", low, -1.0, high)
    table.within("ci_high", high, low, 1.0)
    p_value = table.numbers("p_value", np.full(len(frame), config["permutations"] == 0))
    if config["permutations"] == 0:
        table.empty("p_value", p_value, "permutations")
    table.within("p_value", p_value, np.nextafter(0.0, 1.0), 1.0, span="(0, 1]")
    table.unique(DELTA_KEYS)
    table.mean_of_seeds(mean, per_seed)
    _delta_against_results(table, per_seed, seeds, results)


def _delta_against_results(table: _Table, per_seed: np.ndarray, seeds: Sequence[int],
                           results: pd.DataFrame) -> None:
    """Each seed's Delta is its full accuracy minus its instruction_only accuracy."""
    values = _results_values(results)
    keys = table.frame.loc[:, list(DELTA_KEYS)].astype(str).itertuples(index=False, name=None)
    for row, (model, probe, layer) in enumerate(keys):
        for i, seed in enumerate(seeds):
            full = values.get((model, "full", layer, probe, "accuracy", str(seed)))
            text = values.get((model, "instruction_only", layer, probe, "accuracy", str(seed)))
            if full is not None and text is not None and not np.isclose(
                    per_seed[row, i], full - text, rtol=_RTOL, atol=_ATOL):
                raise table.fail(row, f"seed_{seed} {per_seed[row, i]:.8g} is not full minus "
                                      f"instruction_only accuracy in results.csv "
                                      f"({full - text:.8g})")


def check_tables(frames: Mapping[str, pd.DataFrame], run: Mapping[str, Any],
                 folder: str | os.PathLike[str], fix: str) -> None:
    """The three tables of the sweep folder ``folder`` whose record is ``run``."""
    results = frames["results"]
    check_results(results, f"{folder}/results.csv", fix)
    check_summary(frames["summary"], f"{folder}/summary.csv", fix, run["config"]["seeds"],
                  results)
    check_delta(frames["delta"], f"{folder}/delta.csv", fix, run["config"], results)
