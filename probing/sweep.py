"""The layer sweep: probes for every (model, condition, layer, probe, seed), and Delta (Eq. 5).

``sweep(stores, out, config)`` reads activation stores (one per model, all built from the same
prompt set and image set), splits the samples once per seed (``prompts.splits``; the seed also
seeds the MLP), trains all layers and seeds of a condition as one batched computation
(``probing.probes``), and writes into ``out``:

``results.csv``  long format ``model, condition, layer, probe, seed, metric, value``; metrics
                 ``accuracy, macro_f1, n_train, n_test, chance_uniform, chance_majority`` (and
                 ``control_accuracy, selectivity`` with the control task). Accuracies are
                 fractions in [0, 1].
``summary.csv``  ``model, condition, layer, probe, metric, mean, std, n_seeds, seed_<s>...``
                 (std: sample std over seeds, ddof = 1).
``delta.csv``    ``model, probe, layer, mean, std, ci_low, ci_high, p_value, n_bootstrap,
                 n_permutations, seed_<s>...``: Delta = acc(full) - acc(instruction_only) per
                 seed, a paired bootstrap 95% interval over test items and a paired permutation
                 p-value (``probing.stats``).
``run.json``     the config, the stores (model, path, hashes), class ids, split sizes and the
                 iterations each fit ran (L-BFGS steps or MLP epochs, mean and max).

The same stores, config and seeds give byte-identical CSVs.

Example:
    >>> from probing.sweep import SweepConfig, sweep
    >>> result = sweep(["runs/psi0"], "runs/sweep", SweepConfig(layers="all"))  # doctest: +SKIP
    >>> result.summary.query("metric == 'accuracy'").head()  # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from affprobe.io import atomic_path, write_run_info
from probing.stats import (
    control_labels,
    macro_f1,
    majority_chance,
    mean_std,
    paired_bootstrap_ci,
    paired_permutation_pvalue,
)
from probing.store import (
    COMPATIBILITY_KEYS,
    CONDITIONS,
    OPTIONAL_CONDITIONS,
    Store,
    memmap_states,
    open_store,
)

PROBES: tuple[str, ...] = ("linear", "mlp")
SPLITS: tuple[str, ...] = ("phrase", "instance")
RESULT_COLUMNS: tuple[str, ...] = (
    "model",
    "condition",
    "layer",
    "probe",
    "seed",
    "metric",
    "value",
)
DELTA_CONDITIONS: tuple[str, str] = ("full", "instruction_only")


@dataclass
class LinearSettings:
    """The linear probe's fixed hyper-parameters (``LogisticRegression``'s meaning of C).

    ``bf16_warmup``: solve first with bfloat16 products, then polish in float32 (same optimum);
    None = where bfloat16 is fast (``probing.probes.bf16_is_fast``).
    """

    C: float = 1.0
    tol: float = 1e-4
    max_iter: int = 1000
    bf16_warmup: bool | None = None


@dataclass
class MLPSettings:
    """The MLP probe's fixed hyper-parameters (``MLPClassifier``'s defaults)."""

    hidden: int = 512
    alpha: float = 1e-4
    lr: float = 1e-3
    batch_size: int = 200
    max_epochs: int = 200
    tol: float = 1e-4
    n_iter_no_change: int = 10


@dataclass
class SweepConfig:
    """What a sweep runs; written to ``run.json`` next to its results.

    Attributes:
        layers: ``all``, ``last``, a list ``0,15,28`` or an inclusive range ``10:20``.
        probes: any of ``linear``, ``mlp``.
        seeds: one split (and MLP initialisation) per seed.
        split: ``phrase`` (held-out phrasings, the paper's protocol) or ``instance`` (held-out
            images; leaks identical instruction strings, kept to show the leak).
        mlp_layers: layers for the MLP (same syntax), None = ``layers``.
        permutations, bootstrap: resamples for Delta's p-value and interval (0 = skip).
        control_task: also fit the control task and report selectivity.
        device: ``cpu``, ``cuda``, ``auto``.
        threads: torch CPU threads while fitting; None = 1 on CPU for hidden size < 512 or on
            machines with 2 cores or fewer (where thread synchronisation costs more than it
            gains; measured: as fast on an idle 2-core machine, several times faster on a busy
            one), else torch's default.
    """

    layers: str = "all"
    probes: tuple[str, ...] = ("linear",)
    seeds: tuple[int, ...] = (41, 42, 43)
    split: str = "phrase"
    mlp_layers: str | None = None
    permutations: int = 1000
    bootstrap: int = 1000
    control_task: bool = False
    device: str = "cpu"
    threads: int | None = None
    linear: LinearSettings = field(default_factory=LinearSettings)
    mlp: MLPSettings = field(default_factory=MLPSettings)


@dataclass
class SweepResult:
    """The three tables of a sweep (as written to CSV) and the folder they were written to."""

    results: pd.DataFrame
    summary: pd.DataFrame
    delta: pd.DataFrame
    out: Path | None


def parse_layers(spec: str, num_states: int, what: str = "the store") -> list[int]:
    """Hidden-state indices from ``all`` | ``last`` | ``0,15,28`` | ``10:20`` (inclusive).

    ``num_states`` is ``L + 1`` (indices ``0..L``). Raises ``ValueError`` for anything out of range.
    """
    spec = spec.strip()
    last = num_states - 1
    if spec == "all":
        return list(range(num_states))
    if spec == "last":
        return [last]
    try:
        if ":" in spec:
            start, stop = (int(x) for x in spec.split(":"))
            layers = list(range(start, stop + 1))
            if not layers:
                raise ValueError(f"empty layer range {spec!r} (ranges are inclusive: 10:20)")
        else:
            layers = [int(x) for x in spec.split(",") if x.strip()]
    except ValueError as err:
        if "empty layer range" in str(err):
            raise
        raise ValueError(
            f"bad layer spec {spec!r}; expected all, last, a list (0,15,28) or a range (10:20)"
        ) from None
    bad = [layer for layer in layers if not 0 <= layer <= last]
    if bad:
        raise ValueError(
            f"layer {bad[0]} is out of range: {what} has hidden states 0..{last} "
            f"(0 = embeddings, {last} = last layer)"
        )
    if not layers:
        raise ValueError(f"no layers in {spec!r}")
    return sorted(set(layers))


def load_stores(paths: Sequence[str | os.PathLike[str] | Store]) -> list[Store]:
    """Open stores and check that they can be swept together.

    One store per model; all must come from the same prompt set and image set (manifest
    ``prompt_set_hash``, ``image_set_hash``) and list the same samples in the same order.
    """
    if not paths:
        raise ValueError("no stores given")
    stores = [p if isinstance(p, Store) else open_store(p) for p in paths]
    first = stores[0]
    seen: dict[str, Path] = {}
    for store in stores:
        if store.model in seen:
            raise ValueError(
                f"stores {seen[store.model]} and {store.path} are both of model {store.model!r}; "
                "a sweep takes one store per model"
            )
        seen[store.model] = store.path
        for key in COMPATIBILITY_KEYS:
            if store.manifest.get(key) != first.manifest.get(key):
                what = key.removesuffix("_hash").replace("_", " ")
                raise ValueError(
                    f"stores {first.path} and {store.path} were built from different {what}s "
                    f"({key} {first.manifest.get(key)!r} vs {store.manifest.get(key)!r}); "
                    "extract both with the same prompts and images"
                )
        for column in ("sample_id", "affordance_id"):
            if not np.array_equal(store.index[column].to_numpy(), first.index[column].to_numpy()):
                raise ValueError(
                    f"stores {first.path} and {store.path} list different samples "
                    f"(index column {column!r} differs)"
                )
        if not store.conditions:
            raise ValueError(f"store {store.path} has no condition files")
    return stores


def _condition_order(conditions: Sequence[str]) -> list[str]:
    known = CONDITIONS + OPTIONAL_CONDITIONS
    return sorted(conditions, key=known.index)


def _layer_spec(config: SweepConfig, probe: str) -> str:
    return config.mlp_layers if probe == "mlp" and config.mlp_layers else config.layers


def _states_file(store: Store, condition: str) -> Path:
    return store.path / f"{condition}.safetensors"


def _num_states(store: Store, condition: str) -> int:
    """``L + 1`` from the states file's header (no data read)."""
    return int(memmap_states(_states_file(store, condition)).shape[1])


def _load_layers(store: Store, condition: str, layers: Sequence[int]):
    """``[L, N, d]`` torch tensor of the chosen layers: a memory-mapped view of the states file
    (consecutive layers: nothing is read before the fits need it) or a copy of the chosen ones.

    NaN and inf are refused by the fits (``probing.probes.NonFiniteStates``, turned into a
    message naming the file, layer and sample by ``_bad_states``), in the pass they make anyway.
    """
    import torch

    states = memmap_states(_states_file(store, condition), mode="c")
    if states.shape[0] != len(store.index):
        raise ValueError(
            f"{store.path}/{condition}.safetensors has {states.shape[0]} rows; "
            f"the index has {len(store.index)}"
        )
    X = torch.from_numpy(states).permute(1, 0, 2)  # [L + 1, N, d], a view
    if list(layers) == list(range(layers[0], layers[-1] + 1)):
        return X[layers[0] : layers[-1] + 1]
    return X[list(layers)]


def _bad_states(store: Store, condition: str, layer: int) -> ValueError:
    """The error for a layer whose states a fit refused: where the first NaN or inf is."""
    column = memmap_states(_states_file(store, condition))[:, layer]
    where = f"{store.path}/{condition}.safetensors"
    bad = np.flatnonzero(~np.isfinite(column).all(1))
    if len(bad) == 0:
        return ValueError(f"{where} has states too large to standardise at layer {layer}")
    return ValueError(
        f"{where} has NaN or infinite states (first at layer {layer}, "
        f"sample {store.index['sample_id'].iloc[bad[0]]!r}); re-extract this store"
    )


@contextlib.contextmanager
def _refusing_bad_states(store: Store, condition: str, layers: Sequence[int]) -> Iterator[None]:
    """Turn a fit's ``NonFiniteStates`` into ``_bad_states``'s error (``layers``: the layer
    ids of the states being fitted)."""
    from probing.probes import NonFiniteStates

    try:
        yield
    except NonFiniteStates as error:
        raise _bad_states(store, condition, layers[error.layer]) from None


def make_splits(
    index: pd.DataFrame, seeds: Sequence[int], kind: str, classes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``train, test`` masks ``[S, N]`` from ``prompts.splits.split_samples``, one row per seed.

    Raises ``ValueError`` if a seed's split leaves a class without training or any test samples.
    """
    from prompts.splits import split_samples

    if kind not in SPLITS:
        raise ValueError(f"unknown split {kind!r}; expected one of {', '.join(SPLITS)}")
    labels = index["affordance_id"].to_numpy()
    trains, tests = [], []
    for seed in seeds:
        train, test = split_samples(index, seed, kind)
        train, test = np.asarray(train, dtype=bool), np.asarray(test, dtype=bool)
        missing = sorted(set(classes) - set(labels[train]))
        if missing:
            raise ValueError(
                f"the {kind!r} split with seed {seed} leaves class id(s) {missing} "
                "without training samples"
            )
        if not test.any():
            raise ValueError(f"the {kind!r} split with seed {seed} has no test samples")
        trains.append(train)
        tests.append(test)
    return np.stack(trains), np.stack(tests)


SMALL_HIDDEN_SIZE = 512


@contextlib.contextmanager
def _threads(config: SweepConfig, hidden_size: int) -> Iterator[None]:
    import torch

    from probing.probes import resolve_device

    before = torch.get_num_threads()
    threads = config.threads
    if threads is None:
        cpu = resolve_device(config.device).type == "cpu"
        few_cores = (os.cpu_count() or 1) <= 2
        threads = 1 if cpu and (hidden_size < SMALL_HIDDEN_SIZE or few_cores) else before
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass
class _Task:
    """Labels and splits shared by every store of a sweep."""

    classes: np.ndarray  # affordance ids, sorted; label k means classes[k]
    y: np.ndarray  # [N] labels 0..K-1
    train: np.ndarray  # [S, N] bool
    test: np.ndarray  # [S, N] bool
    controls: np.ndarray | None  # [S, N] control-task labels

    @classmethod
    def build(cls, index: pd.DataFrame, config: SweepConfig) -> _Task:
        ids = index["affordance_id"].to_numpy()
        classes = np.unique(ids)
        y = np.searchsorted(classes, ids)
        train, test = make_splits(index, config.seeds, config.split, classes)
        controls = None
        if config.control_task:
            controls = np.stack([control_labels(index, y, seed) for seed in config.seeds])
        return cls(classes, y, train, test, controls)


def _fit_predict(probe: str, X, y, task: _Task, layers, config: SweepConfig, on_epoch=None):
    """Predictions ``[L, S, N]`` (numpy) of one probe kind for all layers and seeds, and the
    iterations (L-BFGS steps or epochs) each problem ran, ``[L, S]``."""
    import torch

    from probing.probes import fit_linear_stack, fit_mlp_stack, resolve_device

    device = resolve_device(config.device)
    X = X.to(device)
    y = torch.as_tensor(y).to(device)
    train = torch.as_tensor(task.train).to(device)
    n_classes = len(task.classes)
    if probe == "linear":
        s = config.linear
        stack = fit_linear_stack(
            X, y, train, n_classes, C=s.C, tol=s.tol, max_iter=s.max_iter, bf16_warmup=s.bf16_warmup
        )
    else:
        m = config.mlp
        stack = fit_mlp_stack(
            X,
            y,
            train,
            n_classes,
            seeds=config.seeds,
            layer_ids=layers,
            hidden=m.hidden,
            alpha=m.alpha,
            lr=m.lr,
            batch_size=m.batch_size,
            max_epochs=m.max_epochs,
            tol=m.tol,
            n_iter_no_change=m.n_iter_no_change,
            on_epoch=on_epoch,
        )
    logits = stack.logits if probe == "linear" else stack.decision_function(X)
    return logits.argmax(-1).cpu().numpy(), stack.n_iter.cpu().numpy()


def _metric_rows(model, condition, probe, layers, config: SweepConfig, task: _Task, pred, control):
    rows = []
    y = task.y
    for li, layer in enumerate(layers):
        for si, seed in enumerate(config.seeds):
            tr, te = task.train[si], task.test[si]
            p = pred[li, si, te]
            metrics = {
                "accuracy": float(np.mean(p == y[te])),
                "macro_f1": macro_f1(y[te], p),
                "n_train": int(tr.sum()),
                "n_test": int(te.sum()),
                "chance_uniform": 1.0 / len(task.classes),
                "chance_majority": majority_chance(y[tr], y[te]),
            }
            if control is not None:
                c_pred, c_y = control
                metrics["control_accuracy"] = float(np.mean(c_pred[li, si, te] == c_y[si, te]))
                metrics["selectivity"] = metrics["accuracy"] - metrics["control_accuracy"]
            rows += [(model, condition, layer, probe, seed, k, v) for k, v in metrics.items()]
    return rows


def _summarise(results: pd.DataFrame, seeds: Sequence[int]) -> pd.DataFrame:
    keys = ["model", "condition", "layer", "probe", "metric"]
    wide = results.pivot_table(index=keys, columns="seed", values="value", sort=False)
    rows = []
    for key, values in wide.iterrows():
        mean, std = mean_std(values.to_numpy())
        rows.append((*key, mean, std, len(values), *[values[s] for s in seeds]))
    columns = [*keys, "mean", "std", "n_seeds", *[f"seed_{s}" for s in seeds]]
    return pd.DataFrame(rows, columns=columns)


def _delta_rows(model, probe, layers, correct, test, config: SweepConfig):
    """Rows of delta.csv for one model and probe; ``correct[cond]`` is ``[L, S, N]`` bool."""
    full, text = (correct[c].astype(np.float64) for c in DELTA_CONDITIONS)
    diffs = [(full[:, si] - text[:, si])[:, test[si]] for si in range(len(config.seeds))]
    per_seed = np.stack([d.mean(1) for d in diffs], 1)  # [L, S]
    rng = np.random.default_rng([*config.seeds, 5])
    nan = np.full(len(layers), np.nan)
    low, high = (
        paired_bootstrap_ci(diffs, config.bootstrap, rng) if config.bootstrap else (nan, nan)
    )
    pvalue = (
        paired_permutation_pvalue(diffs, config.permutations, rng) if config.permutations else nan
    )
    rows = []
    for li, layer in enumerate(layers):
        mean, std = mean_std(per_seed[li])
        rows.append(
            (
                model,
                probe,
                layer,
                mean,
                std,
                low[li],
                high[li],
                pvalue[li],
                config.bootstrap,
                config.permutations,
                *per_seed[li],
            )
        )
    return rows


def _write_csv(df: pd.DataFrame, path: Path) -> None:
    """CSV with numbers written as ``%.8g`` (ints stay ints), so reruns are byte-identical."""

    def fmt(v):
        if isinstance(v, (float, np.floating)):
            return "" if np.isnan(v) else format(float(v), ".8g")
        return v

    with atomic_path(path) as tmp:
        df.map(fmt).to_csv(tmp, index=False, lineterminator="\n")


def check_config(config: SweepConfig) -> None:
    """Raise ``ValueError`` for a config that cannot run (before any data is read)."""
    bad = [p for p in config.probes if p not in PROBES]
    if bad or not config.probes:
        raise ValueError(f"unknown probe(s) {bad}; expected any of {', '.join(PROBES)}")
    if config.split not in SPLITS:
        raise ValueError(f"unknown split {config.split!r}; expected one of {', '.join(SPLITS)}")
    if not config.seeds or len(set(config.seeds)) != len(config.seeds):
        raise ValueError(f"seeds must be distinct and at least one, got {list(config.seeds)}")
    if config.permutations < 0 or config.bootstrap < 0:
        raise ValueError("permutations and bootstrap must be >= 0")
    if config.threads is not None and config.threads < 1:
        raise ValueError(f"threads must be >= 1, got {config.threads}")


def sweep(
    stores: Sequence[str | os.PathLike[str] | Store],
    out: str | os.PathLike[str] | None,
    config: SweepConfig | None = None,
    *,
    progress: bool = True,
) -> SweepResult:
    """Run the probes over every store, condition, layer and seed; write the tables to ``out``.

    Args:
        stores: store folders (or opened stores), one per model.
        out: output folder (created), or None to only return the tables.
        config: what to run (default ``SweepConfig()``: linear probe, all layers, 3 seeds).
        progress: show a progress bar.
    """
    from tqdm.auto import tqdm

    config = config or SweepConfig()
    config.probes, config.seeds = tuple(config.probes), tuple(int(s) for s in config.seeds)
    check_config(config)
    stores = load_stores(stores)
    task = _Task.build(stores[0].index, config)
    plan = []
    for store in stores:
        conditions = _condition_order(store.conditions)
        n_states = _num_states(store, conditions[0])
        what = f"store {store.path} (model {store.model})"
        layer_sets = {
            probe: parse_layers(_layer_spec(config, probe), n_states, what)
            for probe in config.probes
        }
        plan += [(store, condition, layer_sets) for condition in conditions]

    rows, delta_rows = [], []
    correct: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    swept_layers: dict[tuple[str, str], list[int]] = {}
    iterations: dict[str, dict[str, float]] = {}
    bar = tqdm(plan, desc="sweep", unit="condition", disable=not progress)
    for store, condition, layer_sets in bar:
        wanted = sorted({layer for layers in layer_sets.values() for layer in layers})
        X = _load_layers(store, condition, wanted)
        with _threads(config, X.shape[-1]):
            for probe, layers in layer_sets.items():
                where = f"{store.model}/{condition}/{probe}"
                bar.set_postfix_str(where)

                def on_epoch(epoch: int, where: str = where) -> None:
                    bar.set_postfix_str(f"{where} epoch {epoch}", refresh=False)

                Xs = X if layers == wanted else X[[wanted.index(layer) for layer in layers]]
                with _refusing_bad_states(store, condition, layers):
                    pred, n_iter = _fit_predict(probe, Xs, task.y, task, layers, config, on_epoch)
                iterations[f"{store.model}/{condition}/{probe}"] = {
                    "mean": round(float(n_iter.mean()), 2),
                    "max": int(n_iter.max()),
                }
                control = None
                if task.controls is not None:
                    c_pred, _ = _fit_predict(
                        probe, Xs, task.controls, task, layers, config, on_epoch
                    )
                    control = (c_pred, task.controls)
                rows += _metric_rows(
                    store.model, condition, probe, layers, config, task, pred, control
                )
                correct.setdefault((store.model, probe), {})[condition] = pred == task.y
                swept_layers[(store.model, probe)] = layers
        del X
    bar.close()

    for (model, probe), by_condition in correct.items():
        if all(c in by_condition for c in DELTA_CONDITIONS):
            layers = swept_layers[(model, probe)]
            delta_rows += _delta_rows(model, probe, layers, by_condition, task.test, config)

    results = pd.DataFrame(rows, columns=list(RESULT_COLUMNS))
    summary = _summarise(results, config.seeds)
    delta = pd.DataFrame(
        delta_rows,
        columns=[
            "model",
            "probe",
            "layer",
            "mean",
            "std",
            "ci_low",
            "ci_high",
            "p_value",
            "n_bootstrap",
            "n_permutations",
            *[f"seed_{s}" for s in config.seeds],
        ],
    )
    out_path = None
    if out is not None:
        out_path = Path(out)
        out_path.mkdir(parents=True, exist_ok=True)
        _write_csv(results, out_path / "results.csv")
        _write_csv(summary, out_path / "summary.csv")
        _write_csv(delta, out_path / "delta.csv")
        write_run_info(
            out_path,
            asdict(config),
            stores=[
                {
                    "model": s.model,
                    "path": str(s.path),
                    "conditions": s.conditions,
                    **{k: s.manifest.get(k) for k in (*COMPATIBILITY_KEYS, "num_layers")},
                }
                for s in stores
            ],
            classes=[int(c) for c in task.classes],
            iterations=iterations,
            split_sizes={
                str(seed): {"train": int(task.train[i].sum()), "test": int(task.test[i].sum())}
                for i, seed in enumerate(config.seeds)
            },
        )
    return SweepResult(results=results, summary=summary, delta=delta, out=out_path)
