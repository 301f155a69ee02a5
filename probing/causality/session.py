"""A ``probe causal`` session: the store's model loaded and run unedited, the store's probes.

:func:`store_probes` reads the store's states of the condition and fits the sweep's linear probe
on them at every layer and seed (no model needed); :func:`open_session` loads the model (the
store's own, checked by its config hash and weights fingerprint), the router if one is given
(checked against the model, the pooling and the image transform), the vocabulary read
(:mod:`probing.causality.tokens`), and runs the model unedited over every input
(:class:`~probing.causality.forward.Runner`), keeping its next-token log-probabilities: every
intervention is read against them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from affprobe.device import resolve_device
from affprobe.runfolder import read_run_record
from probing.causality.config import CausalConfig
from probing.causality.forward import Runner, RunOutput
from probing.causality.plan import Plan
from probing.causality.tokens import vocab_ids
from probing.extract.inputs import check_images
from probing.models import LoadedModel, load_model, resolve_model
from probing.probes.linear import LinearStack, fit_linear_stack
from probing.router import load_router
from probing.store import Store, memmap_states
from probing.transforms import canonical_name, parse_image_transform


@dataclass(frozen=True)
class _Text:
    text: str


@dataclass
class Session:
    """What every chunk shares once the model is loaded."""

    plan: Plan
    loaded: LoadedModel
    runner: Runner
    states: np.ndarray  # [N, L+1, d] the store's states of the condition
    original: RunOutput  # the unedited run over plan.keys (log-probs kept)
    stack: LinearStack  # the sweep's linear probe at every layer and seed, on the store
    router: Any | None
    vocab: dict[str, Any]
    tick: Callable[[int], None]
    out: Path

    @property
    def device(self) -> Any:
        return self.loaded.device

    def original_states(self, rows: np.ndarray) -> np.ndarray:
        """``[len(rows), L+1, d]``: the unedited run's states of ``rows``."""
        return self.original.states[self.plan.row_key[rows]]

    def rows_states(self, output: RunOutput, key_index: np.ndarray, rows: np.ndarray
                    ) -> np.ndarray:
        """``[N, L+1, d]`` states of ``rows`` from a run over ``plan.keys[key_index]`` (zero
        elsewhere)."""
        out = np.zeros_like(self.states, dtype=np.float32)
        where = {int(k): i for i, k in enumerate(key_index)}
        out[rows] = output.states[[where[int(k)] for k in self.plan.row_key[rows]]]
        return out


def _batch_size(store: Store, config: CausalConfig) -> int:
    if config.batch_size is not None:
        return config.batch_size
    record = read_run_record(store.path) or {}
    size = record.get("config", {}).get("batch_size") if isinstance(record, dict) else None
    return int(size) if isinstance(size, int) and size >= 1 else 8


def _load(plan: Plan) -> LoadedModel:
    """The store's model (``--model`` or its manifest's), checked against the store's
    fingerprints."""
    config, manifest = plan.config, plan.store.manifest
    name = config.model
    if name is None:
        recorded = manifest.get("model_path")
        name = recorded if recorded and Path(recorded).is_dir() else manifest["model"]
    resolved = resolve_model(name, config.checkpoint)
    loaded = load_model(resolved, dtype=config.dtype, device=config.device)
    ours = (manifest["config_hash"], manifest["weights_fingerprint"])
    if (loaded.config_hash, loaded.weights_fingerprint) != ours:
        raise ValueError(
            f"store {plan.store.path} was extracted from {manifest['model']!r} (config hash "
            f"{ours[0]}, weights fingerprint {ours[1]}), but {loaded.path} has config hash "
            f"{loaded.config_hash}, weights fingerprint {loaded.weights_fingerprint}; pass "
            "--model (or --checkpoint) naming the store's model")
    return loaded


def _router(plan: Plan, loaded: LoadedModel) -> Any | None:
    if plan.config.router is None:
        return None
    router = load_router(plan.config.router)
    router.check_model(loaded)
    transform = plan.store.manifest.get("image_transform", "native")
    name = canonical_name(transform["name"] if isinstance(transform, dict) else transform)
    if router.pooling != "last" or router.image_transform != name:
        raise ValueError(f"router {router.path} reads {router.pooling}-token states of images "
                         f"through {router.image_transform}; the store {plan.store.path} holds "
                         f"last-token states through {name}: fit the router on this store")
    return router


def _linear_probes(plan: Plan, states: np.ndarray, device: Any) -> LinearStack:
    X = torch.from_numpy(states).permute(1, 0, 2).to(device)
    y = torch.as_tensor(plan.y).to(device)
    train = torch.as_tensor(plan.train).to(device)
    return fit_linear_stack(X, y, train, plan.n_classes, plan.config.linear)


def predict(stack: LinearStack, layers: list[int], seed_index: int, X: torch.Tensor
             ) -> np.ndarray:
    """Labels ``[M, N]`` of the sweep's probes at ``layers`` (seed ``seed_index``) on ``X``
    ``[M, N, d]``."""
    pick = (slice(None), slice(seed_index, seed_index + 1))

    def part(t: torch.Tensor) -> torch.Tensor:
        return t[layers][pick]

    sliced = LinearStack(mean=part(stack.mean), scale=part(stack.scale), coef=part(stack.coef),
                         intercept=part(stack.intercept), n_iter=part(stack.n_iter),
                         converged=part(stack.converged))
    return sliced.predict(X.to(stack.coef.device))[:, 0].cpu().numpy()


def store_probes(plan: Plan) -> tuple[np.ndarray, LinearStack]:
    """The store's states of the condition ``[N, L+1, d]`` (float32) and the sweep's linear
    probe fitted on them at every layer and seed."""
    file = plan.store.states_file(plan.config.condition)
    states = np.array(memmap_states(file), dtype=np.float32)
    if not np.isfinite(states).all():
        raise ValueError(f"{file} has NaN or infinite states; re-extract this store")
    return states, _linear_probes(plan, states, resolve_device(plan.config.device))


def open_session(plan: Plan, states: np.ndarray, stack: LinearStack,
                 tick: Callable[[int], None], out: Path) -> Session:
    """Load the model and run it unedited over every input."""
    config, store = plan.config, plan.store
    check_images(sorted({key.image for key in plan.keys if key.image}))
    loaded = _load(plan)
    transform = store.manifest.get("image_transform", "native")
    transform = parse_image_transform(canonical_name(
        transform["name"] if isinstance(transform, dict) else transform))
    vocab, vocab_record = vocab_ids(loaded, config.vocab)
    texts = dict(zip(store.index["instruction_id"].astype(str),
                     (_Text(str(t)) for t in store.index["instruction"]), strict=True))
    runner = Runner(loaded, transform, texts, _batch_size(store, config), vocab)
    original = runner.run(plan.keys, keep_logprobs=True, tick=tick)
    return Session(plan, loaded, runner, states, original, stack, _router(plan, loaded),
                   vocab_record, tick, out)


