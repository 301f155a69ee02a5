"""Benchmark: the batched sweep against a loop of scikit-learn fits on the same splits.

A synthetic store the size of the paper's (n = 1360 samples, 29 hidden states, d = 2048,
3 conditions) with planted signal: affordance class means whose strength rises and falls over
the layers, object (image) means in ``full`` and ``image_only``, a low-rank anisotropic
background, large per-feature offsets and a few "massive" dimensions, as in real LLM states.

For every condition, layer and seed (41, 42, 43; phrase split, 952 / 408):
* linear: ``probe sweep --probes linear`` (one batched L-BFGS per condition) against
  ``StandardScaler`` + ``LogisticRegression(C=1)`` fitted one after another;
* mlp: ``--probes mlp`` (Adam, all layers and seeds of a condition in one batch) against
  ``MLPClassifier(hidden_layer_sizes=(512,))``.
It prints the accuracy agreement, both times and the ratios, and records them in
``docs/benchmarks.md`` (section ``sweep``).

Run (a few minutes for the linear part; the MLP loop takes long on 2 cores, see --sklearn-mlp):

    .venv/bin/python tests/benchmarks/bench_sweep.py [--skip-mlp] [--sklearn-mlp-layers 0,14,28]
        [--threads 1,2] [--sklearn-threads 1]

``--threads`` may list several thread counts for our sweep (each is timed and compared with
the one scikit-learn loop, run with ``--sklearn-threads``: by default the first of them).
``--repeat N`` times every linear run N times and reports the fastest (all times are printed):
on a shared machine memory bandwidth varies from run to run.

``--sklearn-mlp-layers`` fits the ``MLPClassifier`` loop on those layers only and scales its
time to all 29 (stated in the output); accuracy is compared on those layers.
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
    store, kind: str, layers: list[int], splits, threads: int
) -> tuple[float, np.ndarray]:
    """Seconds and accuracies ``[conditions, layers, seeds]`` of one fit after another."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.linear_model import LogisticRegression
    from sklearn.neural_network import MLPClassifier
    from sklearn.preprocessing import StandardScaler
    from threadpoolctl import threadpool_limits

    y = store.index["affordance_id"].to_numpy()
    acc = np.zeros((len(CONDITIONS), len(layers), len(splits)))
    elapsed = 0.0
    for ci, condition in enumerate(CONDITIONS):
        states = store.states(condition)
        start = time.perf_counter()
        for li, layer in enumerate(layers):
            for si, (train, test) in enumerate(splits):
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
    return elapsed, acc


def ours(store, kind: str, out: Path, threads: int) -> tuple[float, np.ndarray, dict]:
    import json

    from probing.config import SweepConfig
    from probing.layer_sweep import sweep

    start = time.perf_counter()
    config = SweepConfig(probes=(kind,), threads=threads)
    result = sweep([store], out, config, progress=False)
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


def agreement(a: np.ndarray, b: np.ndarray) -> str:
    mean, worst = gaps(a, b)
    return f"mean |gap| {mean:.2f} pts, max {worst:.2f} pts (per-layer seed means)"


def main() -> None:
    import torch
    from record import record

    import probing.probes  # noqa: F401  (imports scikit-learn: kept out of both timings)
    from probing.store import open_store, save_store
    from prompts.splits import split_samples

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-mlp", action="store_true")
    parser.add_argument("--skip-linear", action="store_true")
    parser.add_argument("--sklearn-mlp-layers", default="all", metavar="LIST")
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
        type=int,
        default=None,
        metavar="N",
        help="BLAS threads for the scikit-learn loop; default: the first of --threads",
    )
    args = parser.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench_sweep_"))
    cpus = os.cpu_count() or 1
    default = 1 if cpus <= 2 else torch.get_num_threads()
    counts = [int(t) for t in args.threads.split(",")] if args.threads else [default]
    sk_threads = args.sklearn_threads or counts[0]
    print(
        f"threads: ours {counts}, scikit-learn {sk_threads}; cpus {cpus}, "
        f"load {os.getloadavg()}, workdir {work}"
    )

    index = make_index()
    start = time.perf_counter()
    if (work / "store" / "manifest.json").exists():  # same generator and seeds: reuse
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
    splits = [split_samples(index, seed, "phrase") for seed in seeds()]
    layers = list(range(N_STATES))

    parts, rows = [], []
    if not args.skip_linear:
        timed = []
        for threads in counts:
            runs = [ours(store, "linear", work / "linear", threads) for _ in range(args.repeat)]
            t_ours, acc_ours, iters = min(runs, key=lambda run: run[0])
            print(
                f"linear, ours ({threads} threads): {t_ours:.1f} s "
                f"(runs {[round(run[0], 1) for run in runs]}); L-BFGS iterations {iters}"
            )
            timed.append((threads, t_ours, acc_ours))
        runs = [
            sklearn_loop(store, "linear", layers, splits, sk_threads) for _ in range(args.repeat)
        ]
        t_sk, acc_sk = min(runs, key=lambda run: run[0])
        fits = len(CONDITIONS) * N_STATES * len(splits)
        print(
            f"linear, sklearn loop ({fits} fits, {sk_threads} threads): {t_sk:.1f} s "
            f"(runs {[round(run[0], 1) for run in runs]})"
        )
        for threads, t_ours, acc_ours in timed:
            print(f"linear accuracy agreement ({threads} threads): {agreement(acc_ours, acc_sk)}")
            parts.append(
                f"linear: ours {t_ours:.1f} s ({threads} thr.) vs sklearn {t_sk:.1f} s "
                f"({sk_threads} thr.) ({t_sk / t_ours:.1f}x)"
            )
            rows.append((f"linear, ours on {threads} thread(s), scikit-learn on {sk_threads}",
                         t_ours, t_sk, gaps(acc_ours, acc_sk)))

    if not args.skip_mlp:
        threads = counts[0]
        m_ours, macc_ours, miters = ours(store, "mlp", work / "mlp", threads)
        print(f"mlp, ours: {m_ours:.1f} s; epochs {miters}")
        sk_layers = (
            layers
            if args.sklearn_mlp_layers == "all"
            else [int(x) for x in args.sklearn_mlp_layers.split(",")]
        )
        m_sk, macc_sk = sklearn_loop(store, "mlp", sk_layers, splits, sk_threads)
        scale = N_STATES / len(sk_layers)
        note = "" if scale == 1 else f" (measured on layers {sk_layers}, x{scale:.2f} for all)"
        m_sk *= scale
        print(f"mlp, sklearn loop: {m_sk:.1f} s{note}")
        print(f"mlp accuracy agreement: {agreement(macc_ours[:, sk_layers], macc_sk)}")
        parts.append(f"mlp: ours {m_ours:.1f} s vs sklearn {m_sk:.1f} s ({m_sk / m_ours:.1f}x)")
        label = f"MLP, {threads} thread(s) each" + note
        rows.append((label, m_ours, m_sk, gaps(macc_ours[:, sk_layers], macc_sk)))
    print(f"load at the end {os.getloadavg()}")
    print(" | ".join(parts))
    if rows:
        record("sweep", "Sweep vs a loop of scikit-learn fits", report_body(rows, args.repeat))


def report_body(rows, repeat: int) -> str:
    """The markdown of the recorded section: one row per timed comparison."""
    lines = [
        f"Synthetic store of the paper's size: {IMAGES * 340} samples x {N_STATES} hidden states "
        f"x d {D} x {len(CONDITIONS)} conditions, seeds {', '.join(map(str, seeds()))} (phrase "
        f"split), every layer; imports outside the timings"
        + (f"; the fastest of {repeat} runs." if repeat > 1 else "."),
        "",
        "| run | ours | scikit-learn loop | ratio | accuracy gap (mean, max) |",
        "|---|---:|---:|---:|---|",
    ]
    for label, ours_s, sklearn_s, (mean, worst) in rows:
        lines.append(f"| {label} | {ours_s:.1f} s | {sklearn_s:.1f} s | "
                     f"**{sklearn_s / ours_s:.1f}x** | {mean:.2f}, {worst:.2f} pts |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
