"""``probe causal``: is the affordance the store decodes used by the model where it is decodable?

:func:`causal` reads an activation store (last-token states), loads the model it was extracted
from, and for every chosen layer ``l`` and seed (the sweep's phrase splits):

1. **LEACE** (``leace``): fits the eraser of the affordance on the seed's training rows of the
   store at ``l`` (:mod:`probing.causality.erasure`) and applies it inside the forward pass at
   ``hidden_states[l]`` (:mod:`probing.causality.intervene`), then lets the model run on
   (:mod:`probing.causality.forward`); the same for ``controls`` random subspaces of the same rank.
   Readouts on the test rows: the next-token distribution at the last prompt position against
   the unedited run's (``kl``, ``tv``, ``top1_change``), the accuracy at every later layer of the
   sweep's linear probe fitted on the store's unerased training rows (``probe_accuracy``) and of
   a probe refitted on the erased run's training rows (``refit_accuracy``), with a router the
   rate at which its routed affordance changes (``router_change``); and on the training rows
   at ``l`` the cross-covariance left (``train_cross_cov``: 0 for LEACE), and the ``rank``.
2. **Interchange intervention** (``patch``): each test row (base) with a test row of the same
   image and another affordance (source, :mod:`probing.causality.patching`): the source's state at
   ``l`` (last prompt token) is put into the base run. Readouts: ``interchange_accuracy`` at
   every later layer (the probe predicts the source's label), ``kl_to_source``,
   ``kl_to_base``, ``moved_to_source`` (the patched distribution is nearer the source's), and
   ``pairs``; each with the unpatched base run's value as its control.

Plus the store's own linear probe at every layer (``probe`` rows: ``accuracy`` and
``chance_majority``), the "decodable" half of the figure. The outputs
(:mod:`probing.causality.outputs`): ``causal.csv``, ``causal.png``, ``REPORT.md``, ``run.json``,
and with ``save_states`` one store per erased run under ``states/``. Each (method, layer, seed)
is written to ``chunks/`` when it is done, atomically, so a killed run resumes where it stopped.
The steps live in :mod:`probing.causality.plan` (what to compute), :mod:`probing.causality.session`
(the model and its unedited run) and :mod:`probing.causality.effects` (one chunk).

Example:
    >>> config = CausalConfig(store=str(tiny_store.path), layers="2", seeds=(41,),
    ...                       controls=2, methods=("leace",), device="cpu")
    >>> result = causal(config, scratch / "causal", progress=False)
    >>> sorted(set(result.table["readout"]))[:4]
    ['accuracy', 'chance_majority', 'kl', 'probe_accuracy']
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from affprobe.device import default_threads, resolve_device, torch_threads
from affprobe.io import is_temporary, read_json, run_info, to_jsonable, write_json, write_text
from affprobe.kinds import PROBE_CAUSAL
from affprobe.runfolder import (
    is_within,
    mark_folder,
    output_folder,
    read_run_record,
    remove_temporaries,
    remove_within,
)
from probing.causality.config import CausalConfig
from probing.causality.effects import STATES, leace_rows, patch_rows, probe_rows
from probing.causality.outputs import (
    FIGURE_FILE,
    REPORT_FILE,
    TABLE_FILE,
    frame,
    plot_causal,
    read_table,
    report_section,
    table_text,
)
from probing.causality.plan import Plan, plan_run
from probing.causality.session import open_session, store_probes
from probing.layer_sweep import class_record
from probing.models import LoadedModel
from probing.store import file_record

CHUNKS = "chunks"


@dataclass
class CausalResult:
    """``table``: ``causal.csv`` as a DataFrame; ``run``: ``run.json``; ``folder``: where."""

    table: pd.DataFrame
    run: dict[str, Any]
    folder: Path


def chunk_path(folder: Path, chunk: tuple[str, int, int]) -> Path:
    method, layer, seed = chunk
    name = "probe" if method == "probe" else f"{method}-layer{layer:03d}-seed{seed}"
    return folder / CHUNKS / f"{name}.csv"


def _comparable(config: Any) -> Any:
    """A recorded config, as compared on resume: ``resume`` and ``threads`` aside, and the store
    compared by its digest (:func:`_same_store`), not by the path it was named by."""
    record = dict(to_jsonable(config)) if isinstance(config, dict) else to_jsonable(asdict(config))
    for key in ("resume", "threads", "store"):
        record.pop(key, None)
    return record


def _same_store(previous: dict[str, Any], plan: Plan) -> bool:
    """The folder's run was computed on this store: the same manifest digest (a store moved or
    named by another path is the same store; one extracted again in place is not); for stores
    without digests, the same path."""
    store = previous.get("store")
    digest = store.get("record_sha256") if isinstance(store, dict) else previous.get(
        "store_sha256")
    if digest is not None and plan.store.digest is not None:
        return bool(digest == plan.store.digest)
    return bool(previous.get("config", {}).get("store") == plan.config.store)


def _remove_leftovers(folder: Path) -> None:
    """Remove the temporaries a killed run left in ``chunks/``, ``states/`` and each erased
    store (``output_folder`` removes those in the folder itself); never through a link."""
    states = folder / STATES
    below = [folder / CHUNKS, states]
    if is_within(states, folder) and states.is_dir():
        below += sorted(p for p in states.iterdir() if p.is_dir() and not is_temporary(p))
    for sub in below:
        if is_within(sub, folder) and sub.is_dir():
            remove_temporaries(sub)


def _start(folder: Path, plan: Plan, replace_changed: bool = False) -> None:
    """Resume, or discard, what the folder holds (a run with other settings: refused, or with
    ``replace_changed`` discarded); then mark it as this run's."""
    _remove_leftovers(folder)
    config = plan.config
    previous = read_run_record(folder)
    partial = (folder / CHUNKS).is_dir() or (folder / STATES).is_dir()
    if previous is not None and partial:
        before, now = _comparable(previous.get("config", {})), _comparable(config)
        differs = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
        differs += [] if _same_store(previous, plan) else ["store"]
        if differs and config.resume and not replace_changed:
            raise ValueError(
                f"{folder} holds a `probe causal` run with other settings ({', '.join(differs)} "
                "differ); run it again with those settings to resume it, or pass --no-resume "
                "to discard it")
        if differs or not config.resume:
            for name in (CHUNKS, STATES):
                remove_within(folder / name, folder)
    mark_folder(folder, PROBE_CAUSAL, asdict(config), store=str(plan.store.path.resolve()),
                store_sha256=plan.store.digest, layers=plan.layers)


def _work(plan: Plan, chunk: tuple[str, int, int]) -> int:
    """Model inputs a chunk runs (for the progress bar)."""
    method, _, seed = chunk
    if method == "probe":
        return 0
    si = plan.config.seeds.index(seed)
    if method == "patch":
        return len(plan.pairs[si][0])
    rows = (np.arange(len(plan.y)) if plan.config.refit or plan.config.save_states
            else np.flatnonzero(plan.test[si]))
    return (1 + plan.config.controls) * len(np.unique(plan.row_key[rows]))


def _compute(plan: Plan, folder: Path, todo: list[tuple[str, int, int]], progress: bool) -> None:
    """Compute every chunk of ``todo``, each written to ``chunks/`` atomically when done."""
    from tqdm.auto import tqdm  # lazy: tqdm's import is not needed to plan or to read

    config = plan.config
    device = resolve_device(config.device)
    threads = config.threads or default_threads(
        device, int(plan.store.manifest.get("hidden_size", 0)) or None, few_cores=True)
    with torch_threads(threads):
        states, stack = store_probes(plan)
        models = [c for c in todo if c[0] != "probe"]
        total = sum(_work(plan, c) for c in models) + (len(plan.keys) if models else 0)
        bar = tqdm(total=total, desc="causal", unit="input", disable=not progress)
        session = None
        try:
            for chunk in todo:
                method, layer, seed = chunk
                bar.set_postfix_str("probes" if method == "probe"
                                    else f"{method} layer {layer} seed {seed}")
                if method == "probe":
                    rows = probe_rows(plan, stack)
                else:
                    if session is None:
                        session = open_session(plan, states, stack, bar.update, folder)
                        write_json(folder / CHUNKS / "session.json",
                                   {"model": _model_record(session.loaded),
                                    "vocab": session.vocab})
                    compute = leace_rows if method == "leace" else patch_rows
                    rows = compute(session, layer, seed)
                write_text(chunk_path(folder, chunk), table_text(frame(rows)))
        finally:
            bar.close()
            if session is not None:
                session.runner.close()


def _model_record(loaded: LoadedModel) -> dict[str, Any]:
    return {"name": loaded.name, "path": str(loaded.path), "kind": loaded.kind,
            "engine": loaded.engine, "dtype": str(loaded.dtype).removeprefix("torch."),
            "device": str(loaded.device), "config_hash": loaded.config_hash,
            "weights_fingerprint": loaded.weights_fingerprint}


def _finish(plan: Plan, folder: Path) -> CausalResult:
    """Assemble ``causal.csv`` from the chunks, draw the figure, write the report and the
    final ``run.json`` (with the size and SHA-256 of the table)."""
    table = pd.concat([read_table(chunk_path(folder, c)) for c in plan.chunks],
                      ignore_index=True)
    write_text(folder / TABLE_FILE, table_text(table))
    plot_causal(table, path=folder / FIGURE_FILE)
    session_file = folder / CHUNKS / "session.json"
    session = read_json(session_file) if session_file.is_file() else {}
    store = plan.store
    record = run_info(
        asdict(plan.config), kind=PROBE_CAUSAL,
        store={"path": str(store.path.resolve()), "model": store.model,
               "record_sha256": store.digest, "condition": plan.config.condition},
        model=session.get("model", {}), vocab=session.get("vocab", {}), layers=plan.layers,
        seeds=list(plan.config.seeds), classes=[int(c) for c in plan.classes],
        **class_record(store.index),
        split_sizes={str(seed): {"train": int(plan.train[i].sum()),
                                 "test": int(plan.test[i].sum())}
                     for i, seed in enumerate(plan.config.seeds)},
        tables={TABLE_FILE: file_record(folder / TABLE_FILE)})
    write_json(folder / "run.json", record)
    title = f"# Decodable versus used: {store.model}\n\n"
    write_text(folder / REPORT_FILE, title + report_section(folder, heading="##"))
    return CausalResult(table, record, folder)


def causal(config: CausalConfig, out: str | os.PathLike[str], *,
           progress: bool = True, replace_changed: bool = False) -> CausalResult:
    """Run ``probe causal`` (see the module) into the folder ``out``: new, empty, or one that
    ``probe causal`` made (a partial run with the same settings, on the same store, is resumed
    unless ``config.resume`` is False; one with other settings is refused, or discarded with
    ``replace_changed``: ``probe demo``, whose folder is its own). The store is checked whole
    (sizes and SHA-256) before any state is read; the config is checked before the folder
    opens."""
    plan = plan_run(config)
    with output_folder(out, PROBE_CAUSAL) as folder:
        _start(folder, plan, replace_changed)
        plan.store.verify([plan.config.condition])
        todo = [chunk for chunk in plan.chunks if not chunk_path(folder, chunk).is_file()]
        if todo:
            _compute(plan, folder, todo, progress)
        return _finish(plan, folder)
