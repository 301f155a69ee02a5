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

import contextlib
import dataclasses
import json
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from affprobe.device import default_threads, torch_threads
from affprobe.distributed import DistContext, init_distributed
from affprobe.errors import AffprobeError
from affprobe.io import read_json, write_json
from affprobe.runfolder import folder_kind, mark_folder, output_folder
from probing.config import ExtractConfig
from probing.extract.engine import Engine, make_engine
from probing.extract.inputs import check_images
from probing.extract.plan import (
    PARTIAL_DIR,
    Unit,
    assemble,
    check_existing,
    chunk_path,
    plan_inputs,
    plan_record,
    prepare_partial,
    remove_leftovers,
    store_manifest,
)
from probing.models import (
    LoadedModel,
    ResolvedModel,
    check_checkpoint,
    checkpoint_kind,
    load_model,
    resolve_model,
)
from probing.samples import (
    SampleProtocol,
    build_protocol,
    index_frame,
    ordered_conditions,
    pick_image_set,
)
from probing.store import (
    FILES_KEY,
    INDEX_FILE,
    MANIFEST_FILE,
    STORE_KIND,
    Store,
    file_record,
    open_store,
    write_index,
    write_states,
)
from probing.transforms import ImageTransform, resolve_image_transform


def extract_store(
    config: ExtractConfig,
    *,
    instructions: Sequence[Any] | None = None,
    images: Mapping[str, Sequence[Any]] | None = None,
    resolved: ResolvedModel | None = None,
    progress: bool = True,
) -> Store:
    """Extract the states of every layer for every sample under ``config.conditions``.

    A model's defaults fill the settings left unset (``conditions``, ``pool``:
    :meth:`~probing.config.ExtractConfig.for_kind`); the Qwen3-VL fast path or the generic
    engine runs it (:func:`~probing.extract.engine.make_engine`). The model's files, the
    settings and the images are checked first; then the store folder is
    opened (:func:`affprobe.runfolder.output_folder`: it must be new, empty or a ``probe
    extract`` folder, and writable) and locked for the whole run, by rank 0 under ``torchrun``,
    and its ``run.json`` marks it as a store from the start; only then does the model load.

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
    if resolved is None:  # fail fast, before anything is written or rendered
        resolved = resolve_model(config.model, config.checkpoint, config.allow_download)
    check_checkpoint(resolved.path, config.allow_pickle, config.trust_remote_code)
    config = config.for_kind(checkpoint_kind(resolved.path, config.trust_remote_code))
    transform = resolve_image_transform(config.image_transform, resolved.spec)
    picked = pick_image_set(config.images if images is None else images, config.per_category)
    protocol = build_protocol(instructions, picked, config.conditions)
    check_images(protocol.image_paths)
    use_cuda = config.device.startswith("cuda") or (config.device == "auto" and _cuda_available())
    ctx = init_distributed(use_cuda)
    record = dataclasses.replace(
        config,
        out=str(out),
        conditions=tuple(ordered_conditions(config.conditions)),
        images=None if images is not None else config.images,
        image_transform=transform.name,
    )
    try:
        with contextlib.ExitStack() as folder:

            def open_folder() -> None:
                folder.enter_context(output_folder(out, STORE_KIND))
                if folder_kind(out) is None:  # a new store is recognisable from the start
                    mark_folder(out, STORE_KIND, record, world_size=ctx.world_size)

            _on_main(ctx, open_folder, f"opening {out}")
            return _extract(config, record, out, ctx, protocol, resolved, transform, progress)
    finally:
        ctx.close()


def _on_main(ctx: DistContext, step: Callable[[], None], what: str) -> None:
    """Run ``step`` on rank 0 alone; then every rank raises if it failed (rank 0 its error)."""
    failure = None
    if ctx.is_main:
        try:
            step()
        except Exception as err:  # shared with the other ranks, then raised unchanged
            failure = err
    if not ctx.all_ok(failure is None):
        if failure is not None:
            raise failure
        raise AffprobeError(f"{what} failed on rank 0; see its error")


def _extract(
    config: ExtractConfig,
    record: ExtractConfig,
    out: Path,
    ctx: DistContext,
    protocol: SampleProtocol,
    resolved: ResolvedModel,
    transform: ImageTransform,
    progress: bool,
) -> Store:
    loaded = load_model(
        resolved,
        dtype=config.dtype,
        device=config.device,
        allow_download=config.allow_download,
        allow_pickle=config.allow_pickle,
        local_rank=ctx.local_rank,
        trust_remote_code=config.trust_remote_code,
    )
    engine = make_engine(loaded, config.pool, protocol.by_id, transform)
    try:
        return _extract_with(config, record, out, ctx, protocol, loaded, engine, transform,
                             progress)
    finally:
        engine.close()


def _extract_with(
    config: ExtractConfig,
    record: ExtractConfig,
    out: Path,
    ctx: DistContext,
    protocol: SampleProtocol,
    loaded: LoadedModel,
    engine: Engine,
    transform: ImageTransform,
    progress: bool,
) -> Store:
    manifest = store_manifest(loaded, protocol, config.pool, transform, engine=engine)
    existing = check_existing(out, manifest)
    todo = [c for c in protocol.conditions if c not in existing or not config.resume]
    units = plan_inputs(engine, protocol.inputs(todo), config.batch_size) if todo else []
    partial = out / PARTIAL_DIR
    ctx.barrier()  # every rank has read the folder's records

    def prepare() -> None:
        remove_leftovers(out, existing)
        if todo:
            plan = plan_record(manifest, todo, config.batch_size, units)
            prepare_partial(partial, plan, config.resume)

    _on_main(ctx, prepare, "preparing the store folder")
    if not todo:
        return open_store(out)

    mine = [u for i, u in enumerate(units) if i % ctx.world_size == ctx.rank]
    threads = config.threads
    if threads is None:
        threads = default_threads(loaded.device, loaded.hidden_size)
    with torch_threads(threads):
        show = progress and ctx.is_main
        ok = _run_units(loaded.name, engine, mine, partial, manifest["dtype"], show)
    if not ctx.all_ok(ok):
        raise RuntimeError("extraction failed on another rank; see its error")

    def finish() -> None:
        shape = (loaded.num_layers, loaded.hidden_size)
        files = _kept_records(out, [c for c in existing if c not in todo])
        files.update(assemble(out, partial, units, protocol.samples, todo, shape,
                              manifest["dtype"]))
        files[INDEX_FILE] = write_index(out / INDEX_FILE, index_frame(protocol.samples))
        mark_folder(out, STORE_KIND, record, world_size=ctx.world_size)
        manifest["conditions"] = ordered_conditions([*existing, *todo])
        manifest["templates"] = engine.templates(manifest["conditions"])
        manifest[FILES_KEY] = {name: files[name] for name in sorted(files)}
        manifest["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
        write_json(out / MANIFEST_FILE, manifest)  # the store is complete from here on
        shutil.rmtree(partial)

    _on_main(ctx, finish, "assembling the store")
    return open_store(out)


def _kept_records(out: Path, conditions: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The manifest entries of condition files a run keeps (computed if the manifest has none)."""
    if not conditions:
        return {}
    recorded = read_json(out / MANIFEST_FILE).get(FILES_KEY) or {}
    names = [f"{c}.safetensors" for c in conditions]
    return {name: recorded.get(name) or file_record(out / name) for name in names}


def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


def _run_units(
    name: str,
    engine: Engine,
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
        desc=f"extract {name}",
        unit="input",
        disable=not progress,
    )
    try:
        for unit in todo:
            keys, states = engine.compute(unit, dtype, bar.update)
            metadata = {"keys": json.dumps([list(k) for k in keys])}
            write_states(chunk_path(partial, unit), [states], states.shape, dtype, metadata)
    except Exception:
        if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
            raise
        import traceback

        traceback.print_exc()
        return False
    finally:
        bar.close()
    return True
