"""The chunks of a ``probe causal`` run: LEACE, patching and the probe at one layer and seed.

Each function returns the rows of ``causal.csv`` for one chunk (:data:`probing.causality.outputs.
COLUMNS`): :func:`leace_rows` (the eraser and its random-subspace controls, each erased run
read the same way, :func:`erased_readouts`), :func:`patch_rows` (the interchange intervention)
and :func:`probe_rows` (the store's own probe, the decodability baseline). What each readout
means is in :mod:`probing.causality.run`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from affprobe.device import resolve_device
from probing.causality.erasure import (
    control_seed,
    erase,
    eraser_rank,
    fit_eraser,
    random_erasers,
    to_device,
)
from probing.causality.intervene import Erase, Patch
from probing.causality.plan import Plan
from probing.causality.readouts import accuracy, cross_covariance_ratio, interval, next_token_shift
from probing.causality.session import Session, predict
from probing.probes.linear import LinearStack, fit_linear_stack
from probing.stats import majority_chance
from probing.store import save_store

STATES = "states"
#: Manifest entries a saved store does not copy from the store it was run on.
_NOT_COPIED = ("files", "record_sha256", "conditions", "created")


def _row(plan: Plan, method: str, layer: int, seed: int, readout: str, read_layer: int,
         value: float, control: Any = None) -> tuple:
    """One table row; ``control``: the draws (mean and 95% interval), one number, or None."""
    if control is None:
        stats = (np.nan, np.nan, np.nan)
    elif np.ndim(control) == 0:
        stats = (float(control), np.nan, np.nan)
    else:
        stats = interval(control)
    return (plan.store.model, plan.config.condition, layer, seed, method, readout, read_layer,
            float(value), *stats)


def erased_readouts(session: Session, eraser: Any, layer: int, si: int
                    ) -> tuple[dict[tuple[str, int], float], np.ndarray]:
    """``({(readout, read_layer): value}, states [N, L+1, d])`` of one erased run under the
    split of seed index ``si``: the eraser applied to the store's states at ``layer`` for the
    training-row readout, inside the forward for the others (the states: the run's, zero for
    rows it did not run)."""
    plan, config = session.plan, session.plan.config
    train, test, y = plan.train[si], plan.test[si], plan.y
    rows = np.arange(len(y)) if (config.refit or config.save_states) else np.flatnonzero(test)
    key_index = np.unique(plan.row_key[rows])
    references = {"original": session.original.logprobs[torch.as_tensor(key_index)]}
    edit = Erase(layer, to_device(eraser, session.device), config.positions)
    output = session.runner.run([plan.keys[k] for k in key_index], edit, references=references,
                                tick=session.tick)
    states = session.rows_states(output, key_index, rows)
    where = {int(k): i for i, k in enumerate(key_index)}
    test_runs = [where[int(k)] for k in plan.row_key[test]]
    last = plan.num_states - 1
    values = {(name, last): float(output.shifts["original"][name][test_runs].mean())
              for name in ("kl", "tv", "top1_change")}
    before = session.states[train, layer]
    after = erase(eraser, torch.from_numpy(before)).numpy()
    values[("train_cross_cov", layer)] = cross_covariance_ratio(before, after, y[train],
                                                                plan.n_classes)
    later = list(range(layer, plan.num_states))
    X = torch.from_numpy(states[:, later]).permute(1, 0, 2)
    predicted = predict(session.stack, later, si, X)
    for j, m in enumerate(later):
        values[("probe_accuracy", m)] = accuracy(predicted[j, test], y[test])
    if config.refit:
        device = resolve_device(config.device)
        refit = fit_linear_stack(X.to(device), torch.as_tensor(y).to(device),
                                 torch.as_tensor(train[None]).to(device), plan.n_classes,
                                 config.linear)
        labels = refit.logits.argmax(-1)[:, 0].cpu().numpy()
        for j, m in enumerate(later):
            values[("refit_accuracy", m)] = accuracy(labels[j, test], y[test])
    if session.router is not None:
        router, read = session.router, session.router.layer
        original = session.original_states(np.flatnonzero(test))[:, read]
        changed = router.predict(states[test, read]) != router.predict(original)
        values[("router_change", read)] = float(np.mean(changed))
    return values, states


def leace_rows(session: Session, layer: int, seed: int) -> list[tuple]:
    """The rows of LEACE at ``layer`` under ``seed``: each readout with its control."""
    plan, config = session.plan, session.plan.config
    si = config.seeds.index(seed)
    train = plan.train[si]
    fitter = fit_eraser(session.states[train, layer], plan.y[train], plan.n_classes,
                        constrain_trace=config.constrain_trace)
    eraser = fitter.eraser
    rank = eraser_rank(eraser)
    values, states = erased_readouts(session, eraser, layer, si)
    if config.save_states:
        save_erased_store(session, states, layer, seed, rank)
    del states
    draws: dict[tuple[str, int], list[float]] = {key: [] for key in values}
    for control in random_erasers(fitter, rank, config.controls, control_seed(seed, layer)):
        found, _ = erased_readouts(session, control, layer, si)
        for key, value in found.items():
            draws[key].append(value)
    rows = [_row(plan, "leace", layer, seed, name, read, value, draws[(name, read)])
            for (name, read), value in values.items()]
    rows.append(_row(plan, "leace", layer, seed, "rank", layer, rank))
    return rows


def save_erased_store(session: Session, states: np.ndarray, layer: int, seed: int,
                      rank: int) -> Path:
    """The erased run's states of every layer as a store (``states/leace-layer<l>-seed<s>``)."""
    plan, config = session.plan, session.plan.config
    manifest = {k: v for k, v in plan.store.manifest.items() if k not in _NOT_COPIED}
    manifest.update(
        model=f"{plan.store.model}+leace-l{layer}-s{seed}", dtype="float32",
        intervention={"method": "leace", "layer": layer, "seed": seed, "rank": rank,
                      "positions": config.positions, "condition": config.condition,
                      "source_store": str(plan.store.path.resolve()),
                      "source_record_sha256": plan.store.digest})
    folder = session.out / STATES / f"leace-layer{layer}-seed{seed}"
    save_store(folder, manifest, plan.store.index, {config.condition: states})
    return folder


# --- One chunk: patching at one layer and seed -----------------------------------------------


def patch_rows(session: Session, layer: int, seed: int) -> list[tuple]:
    """The rows of the interchange intervention at ``layer`` under ``seed``."""
    plan = session.plan
    si = plan.config.seeds.index(seed)
    base, source = plan.pairs[si]
    if len(base) == 0:
        return [_row(plan, "patch", layer, seed, "pairs", layer, 0)]
    original = session.original
    base_keys, source_keys = plan.row_key[base], plan.row_key[source]
    sources = torch.from_numpy(session.original_states(source)[:, layer])
    references = {"base": original.logprobs[torch.as_tensor(base_keys)],
                  "source": original.logprobs[torch.as_tensor(source_keys)]}
    output = session.runner.run([plan.keys[k] for k in base_keys],
                                Patch(layer, sources.to(session.device)),
                                references=references, tick=session.tick)
    unpatched = next_token_shift(references["source"], references["base"])["kl"]
    to_source, to_base = output.shifts["source"]["kl"], output.shifts["base"]["kl"]
    last = plan.num_states - 1
    rows = [
        _row(plan, "patch", layer, seed, "kl_to_source", last, to_source.mean(),
             unpatched.mean()),
        _row(plan, "patch", layer, seed, "kl_to_base", last, to_base.mean(), 0.0),
        _row(plan, "patch", layer, seed, "moved_to_source", last,
             np.mean(to_source < to_base), np.mean(unpatched < 0.0)),
        _row(plan, "patch", layer, seed, "pairs", layer, len(base)),
    ]
    later = list(range(layer, plan.num_states))
    patched = torch.from_numpy(output.states[:, later]).permute(1, 0, 2)
    before = torch.from_numpy(session.original_states(base)[:, later]).permute(1, 0, 2)
    follows = predict(session.stack, later, si, patched) == plan.y[source]
    by_chance = predict(session.stack, later, si, before) == plan.y[source]
    for j, m in enumerate(later):
        rows.append(_row(plan, "patch", layer, seed, "interchange_accuracy", m,
                         follows[j].mean(), by_chance[j].mean()))
    return rows


def probe_rows(plan: Plan, stack: LinearStack) -> list[tuple]:
    """The store's own linear probe at every layer and seed: ``accuracy``, ``chance_majority``."""
    predicted = stack.logits.argmax(-1).cpu().numpy()  # [L+1, S, N]
    rows = []
    for si, seed in enumerate(plan.config.seeds):
        train, test = plan.train[si], plan.test[si]
        chance = majority_chance(plan.y[train], plan.y[test])
        for m in range(plan.num_states):
            rows.append(_row(plan, "probe", m, seed, "accuracy", m,
                             accuracy(predicted[m, si, test], plan.y[test])))
            rows.append(_row(plan, "probe", m, seed, "chance_majority", m, chance))
    return rows


