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
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from affprobe.device import default_threads, torch_threads, uses_cuda
from affprobe.distributed import DistContext, env_world_size, init_distributed
from affprobe.io import read_json, write_json
from affprobe.kinds import PROBE_EXTRACT
from affprobe.runfolder import folder_kind, mark_folder, output_folder
from probing.extract.config import ExtractConfig
from probing.extract.engine import make_engine
from probing.extract.inputs import check_images
from probing.extract.plan import (
    PARTIAL_DIR,
    assemble,
    check_existing,
    chunk_path,
    plan_inputs,
    plan_record,
    prepare_partial,
    remove_leftovers,
    store_manifest,
)
from probing.extract.protocol import Engine, Unit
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
    Store,
    check_record,
    open_store,
    seal_manifest,
    write_index,
    write_states,
)
from probing.transforms import ImageTransform, resolve_image_transform
from prompts.concepts import (
    ConceptSet,
    as_concept_set,
    check_concepts,
    load_concepts,
    load_lexicon,
)


def concept_set(config: ExtractConfig, instructions: Any = None) -> ConceptSet:
    """The concept set an extraction runs: ``instructions`` as given, else ``config.concepts``'s
    file, else the paper's; a set read from a file (or given as one) is checked whole first
    (:func:`prompts.concepts.check_concepts` for ``config.split``, ``config.lexicon``), so every
    problem is one line naming its row before any model loads."""
    if instructions is not None and config.concepts:
        raise ValueError("give the instructions or a concept set file (--concepts), not both")
    given = load_concepts(config.concepts) if config.concepts else instructions
    concepts = as_concept_set(given)
    if config.lexicon and not isinstance(given, ConceptSet):
        raise ValueError("--lexicon checks a concept set: give one with --concepts FILE")
    if isinstance(given, ConceptSet):
        lexicon = load_lexicon(config.lexicon, concepts.classes) if config.lexicon else None
        check_concepts(concepts, split=config.split, held_out=config.held_out_groups,
                       lexicon=lexicon)
    own = [item.row for item in concepts.items if item.image is not None]
    if own and "mismatched" in (config.conditions or ()):
        raise ValueError(f"{concepts.source}:{own[0]}: the mismatched condition shows another "
                         "category's image, so it needs rows that name an object, not an image")
    return concepts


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
    :meth:`~probing.extract.config.ExtractConfig.for_kind`); the Qwen3-VL fast path or the generic
    engine runs it (:func:`~probing.extract.engine.make_engine`). The model's files, the
    settings and the images are checked first; then the store folder is
    opened (:func:`affprobe.runfolder.output_folder`: it must be new, empty or a ``probe
    extract`` folder, and writable) and locked for the whole run, by rank 0 under ``torchrun``,
    and its ``run.json`` marks it as a store from the start; only then does the model load.

    Args:
        config: what to extract, from which model, into which store folder (``config.out``; a
            compatible partial run in it is resumed unless ``config.resume`` is False).
        instructions: a concept set, or instructions of the prompt set, instead of
            ``config.concepts`` (default: the paper's 340-instruction set,
            :func:`concept_set`).
        images: a ready ``{category: [paths]}`` mapping instead of ``config.images``.
        resolved: ``config.model`` already resolved (:func:`probing.models.resolve_model`).
        progress: show progress bars (also over building the tiny model or rendering the
            synthetic image set, the first time either is needed; that they start is said
            in one line on stderr either way).

    Returns:
        The store, opened for reading.
    """
    config.validate()
    concepts = concept_set(config, instructions)
    out = Path(config.out).expanduser().resolve()
    if resolved is None:  # fail fast, before anything is written or rendered
        resolved = resolve_model(config.model, config.checkpoint, config.allow_download,
                                 progress=progress)
    check_checkpoint(resolved.path, config.allow_pickle, config.trust_remote_code)
    config = config.for_kind(checkpoint_kind(resolved.path, config.trust_remote_code))
    transform = resolve_image_transform(config.image_transform, resolved.spec)
    picked = {}
    if any(item.image is None for item in concepts.items):
        picked = pick_image_set(config.images if images is None else images,
                                config.per_category, progress=progress)
    protocol = build_protocol(concepts, picked, config.conditions)
    check_images(protocol.image_paths)
    use_cuda = uses_cuda(config.device)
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
                folder.enter_context(output_folder(out, PROBE_EXTRACT))
                if folder_kind(out) is None:  # a new store is recognisable from the start
                    mark_folder(out, PROBE_EXTRACT, record, world_size=ctx.world_size)

            ctx.on_main(open_folder, f"opening {out}")
            return _extract(config, record, out, ctx, protocol, resolved, transform, progress)
    finally:
        ctx.close()


@dataclass
class _Run:
    """What the steps of one extraction share: its settings, folder, ranks, model, engine and
    image transform, then what :func:`_plan` finds and decides."""

    config: ExtractConfig
    record: ExtractConfig
    out: Path
    ctx: DistContext
    protocol: SampleProtocol
    loaded: LoadedModel
    engine: Engine
    transform: ImageTransform
    manifest: dict[str, Any] = field(default_factory=dict)
    existing: list[str] = field(default_factory=list)  # complete condition files in the folder
    todo: list[str] = field(default_factory=list)  # the conditions this run computes
    units: list[Unit] = field(default_factory=list)

    @property
    def partial(self) -> Path:
        return self.out / PARTIAL_DIR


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
    """Load the model and its engine, then run the steps (the engine released at the end)."""
    loaded = load_model(
        resolved,
        dtype=config.dtype,
        device=config.device,
        allow_download=config.allow_download,
        allow_pickle=config.allow_pickle,
        local_rank=ctx.local_rank,
        trust_remote_code=config.trust_remote_code,
        progress=progress and ctx.is_main,
    )
    engine = make_engine(loaded, config.pool, protocol.by_id, transform)
    try:
        run = _Run(config, record, out, ctx, protocol, loaded, engine, transform)
        return _extract_with(run, progress)
    finally:
        engine.close()


def _extract_with(run: _Run, progress: bool) -> Store:
    """Plan, prepare the folder, compute every rank's share, assemble: the steps in order."""
    _plan(run)
    run.ctx.barrier()  # every rank has read the folder's records before rank 0 changes them
    run.ctx.on_main(lambda: _prepare(run), "preparing the store folder")
    if run.todo:
        _compute(run, progress)
        run.ctx.on_main(lambda: _finish(run), "assembling the store")
    return open_store(run.out)


def _plan(run: _Run) -> None:
    """The manifest, the conditions already stored, those to compute and their units."""
    config = run.config
    run.manifest = store_manifest(run.loaded, run.protocol, config.pool, run.transform,
                                  engine=run.engine)
    run.existing = check_existing(run.out, run.manifest)
    run.todo = [c for c in run.protocol.conditions if c not in run.existing or not config.resume]
    if run.todo:
        run.units = plan_inputs(run.engine, run.protocol.inputs(run.todo), config.batch_size)


def _prepare(run: _Run) -> None:
    """Rank 0: remove what a killed run left, and write (or check) the partial run's plan."""
    remove_leftovers(run.out, run.existing)
    if run.todo:
        plan = plan_record(run.manifest, run.todo, run.config.batch_size, run.units)
        prepare_partial(run.partial, plan, run.config.resume)


def _compute(run: _Run, progress: bool) -> None:
    """Every rank computes its share of the units (every ``world_size``-th) into chunk files."""
    ctx, loaded = run.ctx, run.loaded
    mine = [u for i, u in enumerate(run.units) if i % ctx.world_size == ctx.rank]
    threads = run.config.threads
    if threads is None:
        threads = default_threads(loaded.device, loaded.hidden_size)
    with torch_threads(threads):
        show = progress and ctx.is_main
        ok = _run_units(loaded.name, run.engine, mine, run.partial, run.manifest["dtype"], show)
    if not ctx.all_ok(ok):
        raise RuntimeError("extraction failed on another rank; see its error")


def _finish(run: _Run) -> None:
    """Rank 0: the condition files from the chunks (every rank's), the index, ``run.json``, and
    the manifest last: the store is complete once it is written."""
    out, manifest, existing, todo = run.out, run.manifest, run.existing, run.todo
    shape = (run.loaded.num_layers, run.loaded.hidden_size)
    files = _kept_records(out, [c for c in existing if c not in todo])
    files.update(assemble(out, run.partial, run.units, run.protocol.samples, todo, shape,
                          manifest["dtype"]))
    files[INDEX_FILE] = write_index(out / INDEX_FILE, index_frame(run.protocol.samples,
                                                                   run.protocol.concepts.name))
    mark_folder(out, PROBE_EXTRACT, run.record, world_size=run.ctx.world_size)
    manifest["conditions"] = ordered_conditions([*existing, *todo])
    manifest["templates"] = run.engine.templates(manifest["conditions"])
    manifest[FILES_KEY] = {name: files[name] for name in sorted(files)}
    manifest["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    write_json(out / MANIFEST_FILE, seal_manifest(manifest))  # the store is complete from here on
    shutil.rmtree(run.partial)


def _kept_records(out: Path, conditions: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The manifest entries of the condition files a run keeps, as the store's manifest records
    them (:func:`~probing.extract.plan.check_existing` checked it whole: sealed, an entry for
    each file); each file must still have its recorded size."""
    if not conditions:
        return {}
    manifest_file = out / MANIFEST_FILE
    recorded = read_json(manifest_file)[FILES_KEY]
    kept = {}
    for name in (f"{c}.safetensors" for c in conditions):
        size = {"bytes": (out / name).stat().st_size}
        check_record(out / name, size, recorded[name], manifest_file, "delete it and run the "
                     "same `probe extract` again: it recomputes that condition alone")
        kept[name] = recorded[name]
    return kept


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
        if env_world_size() <= 1:  # alone: raise; else print, and all_ok stops every rank
            raise
        import traceback

        traceback.print_exc()
        return False
    finally:
        bar.close()
    return True
