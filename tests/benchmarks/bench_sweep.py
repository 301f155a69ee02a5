"""Benchmark: the batched sweep against a loop of scikit-learn fits on the same splits.

A synthetic store the size of the paper's (n = 1360 samples, 29 hidden states, d = 2048,
3 conditions) with planted signal: affordance class means whose strength rises and falls over
the layers, object (image) means in ``full`` and ``image_only``, a low-rank anisotropic
background, large per-feature offsets and a few "massive" dimensions, as in real LLM states.

For every condition, layer and seed (41, 42, 43; phrase split, 952 / 408):
* linear: ``probe sweep --probes linear`` (one batched L-BFGS per condition) against
  ``StandardScaler`` + ``LogisticRegression(C=1)`` (its defaults) fitted one after another;
  both are scored against a converged fit (``LogisticRegression(tol=1e-10)`` in float64, started
  from the default fit, untimed), since scikit-learn's default tolerance stops short of the
  optimum on these problems;
* mlp: ``--probes mlp`` (Adam, all layers and seeds of a condition in one batch) against
  ``MLPClassifier(hidden_layer_sizes=(512,))``;
* the store check: the separate SHA-256 pass (``Store.verify``) and a plain read of the states
  against the sweep's read that hashes in the same pass (``Store.read_states``).
It prints the times, the ratios and the accuracy agreement per condition, and records them in
``docs/benchmarks.md`` (sections ``sweep``: linear and the store check, ``sweep-mlp``).

Run (minutes for the linear part, mostly the converged reference; the MLP loop takes long on
2 cores, see --sklearn-mlp-layers):

    .venv/bin/python tests/benchmarks/bench_sweep.py [--skip-mlp] [--sklearn-mlp-layers 0,14,28]
        [--threads 1,2] [--sklearn-threads 1,2] [--reference-layers all]

``--threads`` may list several thread counts for our sweep and ``--sklearn-threads`` for the
scikit-learn loop (default: the first of ``--threads``); each is timed, and ratios compare with
the fastest scikit-learn run. On a machine shared with other work, OpenBLAS's threads in the
scikit-learn loop wait for a busy core: its 2-thread runs can take several times its 1-thread
runs, so compare at 1 thread each there (the load averages are printed and recorded).
``--repeat N`` times every linear run N times and reports the fastest (all times are printed).

``--sklearn-mlp-layers`` fits the ``MLPClassifier`` loop on those layers only and scales its
time to all 29 (stated in the output); accuracy is compared on those layers.
``--reference-layers`` limits the converged linear fits to those layers.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

N_STATES, D, IMAGES = 29, 2048, 4
CONDITIONS = ("full", "instruction_only", "image_only")


def seeds() -> tuple[int, ...]:
    """The sweep's default seeds (one split per seed)."""
    from probing.config import SweepConfig

    return SweepConfig().seeds


def make_index():
    from affprobe.taxonomy import AFFORDANCE_IDS, PAIRS

    rows = []
    for obj, aff in PAIRS:
        for k in range(10):
            for im in range(IMAGES):
                rows.append(
                    dict(
                        sample_id=f"{obj}/{aff}/{k}/{im}",
                        instruction_id=f"{obj}/{aff}/{k}",
                        phrasing=k,
                        object=obj,
                        affordance=aff,
                        affordance_id=AFFORDANCE_IDS[aff],
                        image_path=f"images/{obj}_{im}.png",
                        instruction=f"instruction {k} for {obj} ({aff})",
                    )
                )
    return pd.DataFrame(rows)


def make_states(index: pd.DataFrame, condition: str, seed: int) -> np.ndarray:
    """``[N, 29, 2048]`` float32 states with a planted, layer-dependent signal."""
    rng = np.random.default_rng(seed)
    n = len(index)
    y = index["affordance_id"].to_numpy() - 1
    obj = pd.factorize(index["object"])[0]
    phrase = pd.factorize(index["instruction_id"])[0]
    text_gain = {"full": 1.0, "instruction_only": 1.0, "image_only": 0.0}[condition]
    image_gain = {"full": 1.0, "instruction_only": 0.0, "image_only": 1.0}[condition]
    rank = 64
    basis = rng.normal(size=(rank, D)).astype(np.float32) / np.sqrt(rank)
    spectrum = (3.0 / np.arange(1, rank + 1) ** 0.5).astype(np.float32)
    offsets = rng.normal(scale=5.0, size=D).astype(np.float32)
    offsets[:4] = 300.0  # massive activations
    states = np.empty((n, N_STATES, D), np.float32)
    for layer in range(N_STATES):
        depth = layer / (N_STATES - 1)
        strength = 0.25 * np.exp(-((depth - 0.5) ** 2) / 0.08)  # peaks mid-stack
        background = (rng.normal(size=(n, rank)).astype(np.float32) * spectrum) @ basis
        x = background + rng.normal(size=(n, D)).astype(np.float32) + offsets
        x += text_gain * strength * rng.normal(size=(7, D)).astype(np.float32)[y]
        x += text_gain * 0.5 * rng.normal(size=(phrase.max() + 1, D)).astype(np.float32)[phrase]
        x += image_gain * 0.6 * strength * rng.normal(size=(17, D)).astype(np.float32)[obj]
        states[:, layer] = x
    return states


def sklearn_loop(
    store, kind: str, layers: list[int], splits, threads: int, reference: list[int] = ()
) -> tuple[float, np.ndarray, np.ndarray | None]:
    """Seconds and accuracies ``[conditions, layers, seeds]`` of one fit after another, and
    with ``reference`` (linear only) the accuracies ``[conditions, reference, seeds]`` of the
    converged fit on those layers (untimed): the same model refitted with ``tol=1e-10`` in
    float64 from the timed fit's solution, on one thread."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.linear_model import LogisticRegression
    from sklearn.neural_network import MLPClassifier
    from sklearn.preprocessing import StandardScaler
    from threadpoolctl import threadpool_limits

    y = store.index["affordance_id"].to_numpy()
    acc = np.zeros((len(CONDITIONS), len(layers), len(splits)))
    ref = np.zeros((len(CONDITIONS), len(reference), len(splits))) if reference else None
    elapsed = 0.0
    for ci, condition in enumerate(CONDITIONS):
        states = store.states(condition)
        for li, layer in enumerate(layers):
            for si, (train, test) in enumerate(splits):
                start = time.perf_counter()
                scaler = StandardScaler().fit(states[train, layer])
                Xtr, Xte = (
                    scaler.transform(states[train, layer]),
                    scaler.transform(states[test, layer]),
                )
                if kind == "linear":
                    model = LogisticRegression(C=1.0, max_iter=1000)
                else:
                    model = MLPClassifier(hidden_layer_sizes=(512,), random_state=seeds()[si])
                with warnings.catch_warnings(), threadpool_limits(threads):
                    warnings.simplefilter("ignore", ConvergenceWarning)
                    model.fit(Xtr, y[train])
                acc[ci, li, si] = model.score(Xte, y[test])
                elapsed += time.perf_counter() - start
                if ref is not None and layer in reference:
                    model.set_params(tol=1e-10, max_iter=20000, warm_start=True)
                    with threadpool_limits(1):
                        model.fit(Xtr.astype(np.float64), y[train])
                    ref[ci, reference.index(layer), si] = model.score(Xte.astype(np.float64),
                                                                       y[test])
    return elapsed, acc, ref


def ours(store, kind: str, out: Path, threads: int) -> tuple[float, np.ndarray, dict]:
    import json

    from probing.config import SweepConfig
    from probing.layer_sweep import sweep

    start = time.perf_counter()
    config = SweepConfig(probes=(kind,), threads=threads)
    result = sweep([store], out, config, progress=False, overwrite=True)
    elapsed = time.perf_counter() - start
    acc = result.results[result.results.metric == "accuracy"]
    table = acc.pivot_table(index=["condition", "layer"], columns="seed", values="value")
    values = np.stack([table.loc[c].to_numpy() for c in CONDITIONS])  # [conditions, layers, seeds]
    iterations = json.loads((out / "run.json").read_text())["iterations"]
    return elapsed, values, iterations


def gaps(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Mean and max |accuracy gap| in points, over conditions and layers (seed means)."""
    gap = 100 * np.abs(a.mean(-1) - b.mean(-1))
    return float(gap.mean()), float(gap.max())


def by_condition(a: np.ndarray, b: np.ndarray) -> list[tuple[float, float]]:
    """:func:`gaps` of each condition, then of all of them."""
    return [gaps(a[ci : ci + 1], b[ci : ci + 1]) for ci in range(len(CONDITIONS))] + [gaps(a, b)]


def agreement(a: np.ndarray, b: np.ndarray) -> str:
    mean, worst = gaps(a, b)
    return f"mean |gap| {mean:.2f} pts, max {worst:.2f} pts (per-layer seed means)"


def layer_list(text: str) -> list[int]:
    return list(range(N_STATES)) if text == "all" else [int(x) for x in text.split(",")]


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-mlp", action="store_true")
    parser.add_argument("--skip-linear", action="store_true")
    parser.add_argument("--sklearn-mlp-layers", default="all", metavar="LIST")
    parser.add_argument("--reference-layers", default="all", metavar="LIST",
                        help="layers of the converged linear reference (default: all)")
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--repeat", type=int, default=1, metavar="N")
    parser.add_argument(
        "--threads",
        default=None,
        metavar="N[,N...]",
        help="torch threads for our sweep, one timing each; default: 1 on machines with 2 cores "
        "or fewer (the sweep's own default), else all",
    )
    parser.add_argument(
        "--sklearn-threads",
        default=None,
        metavar="N[,N...]",
        help="BLAS threads for the scikit-learn loop, one timing each; default: the first of "
        "--threads",
    )
    return parser.parse_args()


def bench_store(work: Path):
    """The synthetic store in ``work`` (made once: same generator and seeds), and its splits."""
    from probing.store import open_store, save_store
    from prompts.splits import split_samples

    index = make_index()
    start = time.perf_counter()
    if (work / "store" / "manifest.json").exists():
        store = open_store(work / "store")
    else:
        states = {c: make_states(index, c, seed=i) for i, c in enumerate(CONDITIONS)}
        manifest = dict(model="synthetic", prompt_set_hash="bench", image_set_hash="bench")
        store = save_store(work / "store", {**manifest, "num_layers": N_STATES}, index, states)
        del states
    print(
        f"store: {len(index)} x {N_STATES} x {D} x {len(CONDITIONS)} conditions, "
        f"ready in {time.perf_counter() - start:.0f} s"
    )
    return store, [split_samples(index, seed, "phrase") for seed in seeds()]


def store_check(store) -> dict[str, float]:
    """Seconds (the faster of 2 runs) of the separate SHA-256 pass over every file
    (``Store.verify``), of a plain read of every states file into memory, and of the sweep's
    read, which hashes in the same pass (``Store.read_states``, plus the index's check)."""
    from probing.store import memmap_states

    def plain() -> None:
        for condition in CONDITIONS:
            np.array(memmap_states(store.states_file(condition)))

    def checked() -> None:
        store.verify([])
        for condition in CONDITIONS:
            store.read_states(condition)

    times = {}
    for name, run in (("verify", store.verify), ("read", plain), ("read_states", checked)):
        spent = []
        for _ in range(2):
            start = time.perf_counter()
            run()
            spent.append(time.perf_counter() - start)
        times[name] = min(spent)
    print(f"store check: separate pass {times['verify']:.2f} s + plain read {times['read']:.2f} s"
          f"; read hashing in the same pass {times['read_states']:.2f} s")
    return times


def main() -> None:
    import torch
    from record import record

    import probing.probes  # noqa: F401  (imports scikit-learn: kept out of both timings)

    args = parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    cpus = os.cpu_count() or 1
    default = 1 if cpus <= 2 else torch.get_num_threads()
    counts = [int(t) for t in args.threads.split(",")] if args.threads else [default]
    sk_counts = ([int(t) for t in args.sklearn_threads.split(",")] if args.sklearn_threads
                 else counts[:1])
    load = [os.getloadavg()]
    print(f"threads: ours {counts}, scikit-learn {sk_counts}; cpus {cpus}, load {load[0]}, "
          f"workdir {work}")
    store, splits = bench_store(work)
    if not args.skip_linear:
        check = store_check(store)
        body = linear_part(store, work, counts, sk_counts, splits, args)
        load.append(os.getloadavg())
        print(f"load at the end of the linear part {load[-1]}")
        record("sweep", "Sweep (linear probe) vs a loop of scikit-learn fits",
               body + store_check_body(check) + load_line(load[-2], load[-1]))
    if not args.skip_mlp:
        body = mlp_part(store, work, counts[0], sk_counts, splits, args)
        load.append(os.getloadavg())
        print(f"load at the end of the MLP part {load[-1]}")
        record("sweep-mlp", "Sweep (MLP probe) vs a loop of MLPClassifier fits",
               body + load_line(load[-2], load[-1]))


def load_line(start: tuple[float, ...], end: tuple[float, ...]) -> str:
    return (f"\n\nLoad average (1, 5, 15 min) at the start {start[0]:.2f}, {start[1]:.2f}, "
            f"{start[2]:.2f}; at the end {end[0]:.2f}, {end[1]:.2f}, {end[2]:.2f}.")


def linear_part(store, work: Path, counts, sk_counts, splits, args) -> str:
    """Time ours at each thread count and the scikit-learn loop at each of its own; the
    recorded section's markdown."""
    timed = []
    for threads in counts:
        runs = [ours(store, "linear", work / "linear", threads) for _ in range(args.repeat)]
        t_ours, acc_ours, iters = min(runs, key=lambda run: run[0])
        print(f"linear, ours ({threads} threads): {t_ours:.1f} s "
              f"(runs {[round(run[0], 1) for run in runs]}); L-BFGS iterations {iters}")
        timed.append((threads, t_ours, acc_ours))
    layers, reference = list(range(N_STATES)), layer_list(args.reference_layers)
    sk, acc_sk, acc_ref = {}, None, None
    for threads in sk_counts:
        runs = []
        for _ in range(args.repeat):
            elapsed, acc, ref = sklearn_loop(store, "linear", layers, splits, threads,
                                             reference if acc_ref is None else [])
            acc_sk, acc_ref = acc, acc_ref if ref is None else ref
            runs.append(elapsed)
        sk[threads] = min(runs)
        print(f"linear, sklearn loop ({len(CONDITIONS) * N_STATES * len(splits)} fits, "
              f"{threads} threads): {sk[threads]:.1f} s (runs {[round(r, 1) for r in runs]})")
    best = min(sk.values())
    rows = []
    for threads, t_ours, acc_ours in timed:
        print(f"linear, ours ({threads} threads) vs sklearn: {agreement(acc_ours, acc_sk)}; "
              f"vs converged: {agreement(acc_ours[:, reference], acc_ref)}")
        print(f"linear: ours {t_ours:.1f} s ({threads} thr.) vs sklearn {best:.1f} s "
              f"({best / t_ours:.1f}x)")
        rows.append((f"ours on {threads} thread(s)", t_ours, best))
    print(f"linear, sklearn vs converged: {agreement(acc_sk[:, reference], acc_ref)}")
    accuracy = [
        by_condition(timed[0][2][:, reference], acc_ref),
        by_condition(acc_sk[:, reference], acc_ref),
        by_condition(timed[0][2], acc_sk),
    ]
    return linear_body(rows, sk, accuracy, reference, args.repeat, timed[0][0])


def mlp_part(store, work: Path, threads: int, sk_counts, splits, args) -> str:
    m_ours, macc_ours, miters = ours(store, "mlp", work / "mlp", threads)
    print(f"mlp, ours: {m_ours:.1f} s; epochs {miters}")
    sk_layers = layer_list(args.sklearn_mlp_layers)
    scale = N_STATES / len(sk_layers)
    note = "" if scale == 1 else f" (measured on layers {sk_layers}, x{scale:.2f} for all)"
    sk = {}
    for sk_threads in sk_counts:
        elapsed, macc_sk, _ = sklearn_loop(store, "mlp", sk_layers, splits, sk_threads)
        sk[sk_threads] = elapsed * scale
        print(f"mlp, sklearn loop ({sk_threads} threads): {sk[sk_threads]:.1f} s{note}")
    best = min(sk.values())
    print(f"mlp accuracy agreement: {agreement(macc_ours[:, sk_layers], macc_sk)}")
    print(f"mlp: ours {m_ours:.1f} s vs sklearn {best:.1f} s ({best / m_ours:.1f}x)")
    lines = [
        f"{SETUP}; the MLPClassifier loop{note or ' on every layer'}.",
        "",
        "| run | ours | MLPClassifier loop | ratio to its fastest |",
        "|---|---:|---:|---:|",
        f"| ours on {threads} thread(s) | {m_ours:.1f} s | {sklearn_times(sk)} | "
        f"**{best / m_ours:.1f}x** |",
        "",
        "Test accuracy, |gap| between ours and MLPClassifier in points (per-layer seed means; "
        "mean, max; ours draws MLPClassifier's initial weights and batch order from "
        "`RandomState(seed)`, so the two differ by rounding only):",
        "",
        "| " + " | ".join(CONDITIONS) + " | all |",
        "|" + "---|" * (len(CONDITIONS) + 1),
        "| " + " | ".join(f"{m:.2f}, {w:.2f}" for m, w in
                         by_condition(macc_ours[:, sk_layers], macc_sk)) + " |",
    ]
    return "\n".join(lines)


SETUP = (f"Synthetic store of the paper's size: {IMAGES * 340} samples x {N_STATES} hidden states "
         f"x d {D} x {len(CONDITIONS)} conditions, seeds 41, 42, 43 (phrase split), every layer; "
         "imports outside the timings")


def sklearn_times(sk: dict[int, float]) -> str:
    return ", ".join(f"{t:.1f} s ({n} thread{'s' if n > 1 else ''})" for n, t in sk.items())


def linear_body(rows, sk, accuracy, reference, repeat: int, threads: int) -> str:
    """The markdown of the linear section: times, ratios against the fastest scikit-learn run,
    and the accuracy agreement per condition."""
    where = "every layer" if len(reference) == N_STATES else f"layers {reference}"
    lines = [
        SETUP + (f"; the fastest of {repeat} runs." if repeat > 1 else "."),
        "",
        "| run | ours | scikit-learn loop | ratio to its fastest |",
        "|---|---:|---:|---:|",
    ]
    for label, ours_s, best in rows:
        lines.append(f"| {label} | {ours_s:.1f} s | {sklearn_times(sk)} | "
                     f"**{best / ours_s:.1f}x** |")
    names = ("ours vs converged", "scikit-learn (defaults) vs converged", "ours vs scikit-learn")
    lines += [
        "",
        f"Test accuracy, |gap| in points (per-layer seed means; mean, max; ours on {threads} "
        f"thread(s)). Converged: `LogisticRegression(tol=1e-10)` in float64 on {where}, started "
        "from the default fit; scikit-learn's default tolerance (1e-4) stops short of it.",
        "",
        "| | " + " | ".join(CONDITIONS) + " | all |",
        "|---|" + "---|" * (len(CONDITIONS) + 1),
    ]
    for name, values in zip(names, accuracy, strict=True):
        lines.append(f"| {name} | " + " | ".join(f"{m:.2f}, {w:.2f}" for m, w in values) + " |")
    return "\n".join(lines)


def store_check_body(times: dict[str, float]) -> str:
    return (
        "\n\nStore check, all files of the store above (warm page cache, the faster of 2 runs): "
        f"a separate SHA-256 pass (`Store.verify`) {times['verify']:.2f} s, then reading the "
        f"states {times['read']:.2f} s; the sweep's read, which hashes in the same pass "
        f"(`Store.read_states`), {times['read_states']:.2f} s."
    )


if __name__ == "__main__":
    main()
