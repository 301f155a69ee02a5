"""Extraction's entry point: the pooled state of every layer for every sample and condition.

:func:`extract_store` assembles the sample protocol (:mod:`probing.samples`), resolves the model
once and loads it, plans the units of work (:mod:`probing.extract.plan`), computes each with the
engine (:mod:`probing.extract.inputs`, :mod:`probing.extract.engine`) into a chunk file, and
assembles the store (:mod:`probing.store`) from the chunks. Under ``torchrun`` every rank computes
a disjoint share of the units and rank 0 writes the final files, identical to a one-process run's.

Example:
    >>> config = ExtractConfig(model=str(tiny_model_dir), out=str(scratch / "store"),
    ...                        conditions=("full", "image_only"))
    >>> store = extract_store(config, instructions=tiny_instructions, images=tiny_images,
    ...                       progress=False)
    >>> store.conditions, store.states("full").shape     # [samples, L+1, d]
    (['full', 'image_only'], (6, 5, 64))
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from affprobe.device import default_threads, torch_threads
from affprobe.distributed import init_distributed
from affprobe.io import write_json, write_run_info
from probing.config import ExtractConfig
from probing.extract.engine import StateEngine
from probing.extract.inputs import Inputs, check_images
from probing.extract.plan import (
    PARTIAL_DIR,
    Unit,
    assemble,
    check_existing,
    chunk_path,
    plan_inputs,
    plan_record,
    prepare_partial,
    store_manifest,
)
from probing.models import LoadedModel, ResolvedModel, load_model, resolve_model
from probing.samples import (
    InputKey,
    build_protocol,
    index_frame,
    ordered_conditions,
    pick_image_set,
    render_templates,
)
from probing.store import Store, open_store, write_index, write_states


def extract_store(
    config: ExtractConfig,
    *,
    instructions: Sequence[Any] | None = None,
    images: Mapping[str, Sequence[Any]] | None = None,
    resolved: ResolvedModel | None = None,
    progress: bool = True,
) -> Store:
    """Extract the states of every layer for every sample under ``config.conditions``.

    Args:
        config: what to extract, from which model, into which store folder (``config.out``; a
            compatible partial run in it is resumed unless ``config.resume`` is False).
        instructions: the instructions (default: the packaged 340-instruction prompt set).
        images: a ready ``{category: [paths]}`` mapping instead of ``config.images``.
        resolved: ``config.model`` already resolved (:func:`probing.models.resolve_model`).
        progress: show a progress bar.

    Returns:
        The store, opened for reading.
    """
    config.validate()
    out = Path(config.out).expanduser().resolve()
    if resolved is None:  # fail fast, before images are rendered
        resolved = resolve_model(config.model, config.checkpoint, config.allow_download)
    picked = pick_image_set(config.images if images is None else images, config.per_category)
    protocol = build_protocol(instructions, picked, config.conditions)
    check_images(protocol.image_paths)

    use_cuda = config.device.startswith("cuda") or (config.device == "auto" and _cuda_available())
    ctx = init_distributed(use_cuda)
    try:
        loaded = load_model(
            resolved,
            dtype=config.dtype,
            device=config.device,
            allow_download=config.allow_download,
            allow_pickle=config.allow_pickle,
            local_rank=ctx.local_rank,
        )
        manifest = store_manifest(loaded, protocol, config.pool)
        existing = check_existing(out, manifest)
        todo = [c for c in protocol.conditions if c not in existing or not config.resume]
        if not todo:
            return open_store(out)

        inputs = Inputs(loaded, protocol.by_id)
        units = plan_inputs(inputs, protocol.inputs(todo), config.batch_size)
        partial = out / PARTIAL_DIR
        ctx.barrier()
        if ctx.is_main:
            prepare_partial(partial, plan_record(manifest, todo, config.batch_size, units),
                            config.resume)
        ctx.barrier()

        mine = [u for i, u in enumerate(units) if i % ctx.world_size == ctx.rank]
        threads = config.threads
        if threads is None:
            threads = default_threads(loaded.device, loaded.hidden_size)
        with torch_threads(threads):
            show = progress and ctx.is_main
            ok = _run_units(loaded, config.pool, inputs, mine, partial, manifest["dtype"], show)
        if not ctx.all_ok(ok):
            raise RuntimeError("extraction failed on another rank; see its error")
        if ctx.is_main:
            shape = (loaded.num_layers, loaded.hidden_size)
            assemble(out, partial, units, protocol.samples, todo, shape, manifest["dtype"])
            write_index(out / "index.csv", index_frame(protocol.samples))
            record = dataclasses.replace(
                config,
                out=str(out),
                conditions=tuple(protocol.conditions),
                images=None if images is not None else config.images,
            )
            write_run_info(out, record, world_size=ctx.world_size)
            manifest["conditions"] = ordered_conditions([*existing, *todo])
            manifest["templates"] = render_templates(loaded.processor, manifest["conditions"])
            manifest["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
            write_json(out / "manifest.json", manifest)
            shutil.rmtree(partial)
        ctx.barrier()
        return open_store(out)
    finally:
        ctx.close()


def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


def _compute_unit(
    engine: StateEngine, inputs: Inputs, unit: Unit, dtype: str, tick: Callable[[int], None]
) -> tuple[list[InputKey], np.ndarray]:
    import torch

    keys: list[InputKey] = [k for batch in unit.batches for k in batch]
    blocks = []
    with torch.inference_mode():
        if unit.image is not None:
            prepared = inputs.image_inputs(unit.image, keys)
            image = engine.encode_image(prepared.pixel_values, prepared.grid_thw)
            prefix = engine.prefix(prepared.prefix_ids, prepared.prefix_positions, image)
            for batch in unit.batches:
                blocks.append(engine.suffixes(prefix, [prepared.suffix[k] for k in batch]))
                tick(len(batch))
        else:
            blocks.append(engine.texts(inputs.text_ids(keys)))
            tick(len(keys))
        states = torch.cat(blocks).cpu().numpy().astype(dtype, copy=False)
    return keys, states


def _run_units(
    loaded: LoadedModel,
    pool: str,
    inputs: Inputs,
    units: Sequence[Unit],
    partial: Path,
    dtype: str,
    progress: bool,
) -> bool:
    """Compute the units not yet on disk; False (after printing the error) if one failed."""
    from tqdm.auto import tqdm

    todo = [u for u in units if not chunk_path(partial, u).exists()]
    bar = tqdm(
        total=sum(u.size for u in units),
        initial=sum(u.size for u in units if u not in todo),
        desc=f"extract {loaded.name}",
        unit="input",
        disable=not progress,
    )
    engine = StateEngine(loaded, pool)
    try:
        for unit in todo:
            keys, states = _compute_unit(engine, inputs, unit, dtype, bar.update)
            metadata = {"keys": json.dumps([list(k) for k in keys])}
            write_states(chunk_path(partial, unit), [states], states.shape, dtype, metadata)
    except Exception:
        if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
            raise
        import traceback

        traceback.print_exc()
        return False
    finally:
        engine.close()
        bar.close()
    return True
