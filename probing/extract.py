"""Extraction: the last-token (or mean) state of every layer for every sample and condition.

One forward pass per *unique* input gives all layers (``hidden_states`` convention: 0 = the
token embeddings, i = output of decoder layer i, L = after the final norm). Hooks keep only the
pooled slice of each layer, and the language-model head never runs. Work is organised per image:
the vision encoder runs once per image, the KV cache of the image prefix (everything up to the
last image token) is computed once and reused, batched, for every text suffix that follows that
image (``image_only``, ``full``, ``mismatched``), with 3-D M-RoPE positions sliced from the full
sequence's. ``instruction_only`` inputs are left-padded, length-sorted batches of text.

Each unit of work (one image with all its suffixes, or one text batch) is written to its own chunk
file as soon as it is done, so memory does not grow with the number of samples, a killed run
resumes where it stopped, and ``torchrun`` ranks can split the units; the final files are then
streamed together from the chunks.

Example:
    >>> from probing.extract import extract_store
    >>> store = extract_store("tiny", "runs/tiny")  # doctest: +SKIP
    >>> store.states("full").shape  # doctest: +SKIP
    (1360, 5, 64)
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from affprobe.io import library_versions, sha256_json, write_json, write_run_info
from probing.distributed import init_distributed
from probing.models import LoadedModel, load_model, resolve_model
from probing.samples import (
    InputKey,
    Sample,
    build_samples,
    index_frame,
    input_key,
    mismatch_map,
    ordered_conditions,
    render_prompt,
    render_templates,
    unique_inputs,
)
from probing.store import (
    CONDITIONS,
    Store,
    memmap_states,
    open_store,
    read_metadata,
    write_index,
    write_states,
)

POOLS: tuple[str, ...] = ("last", "mean")
LAYER_CONVENTION = (
    "hidden_states: 0 = token embeddings (image features scattered in), "
    "i = output of decoder layer i (1-based), L = final norm of the last layer's output"
)
PARTIAL_DIR = ".partial"
PLAN_FILE = "plan.json"
#: Manifest entries that must agree for a run to add to, or resume into, an existing store.
COMPATIBILITY_KEYS: tuple[str, ...] = (
    "config_hash",
    "weights_fingerprint",
    "prompt_set_hash",
    "image_set_hash",
    "pooling",
    "dtype",
    "num_layers",
    "hidden_size",
    "layer_convention",
)


@dataclass
class ExtractConfig:
    """What ``probe extract`` was asked to do (written to ``run.json``)."""

    model: str = "tiny"
    out: str = ""
    conditions: tuple[str, ...] = CONDITIONS
    images: str | None = None
    per_category: int = 4
    checkpoint: str | None = None
    dtype: str = "auto"
    device: str = "auto"
    batch_size: int = 8
    pool: str = "last"
    resume: bool = True
    allow_download: bool = False
    allow_pickle: bool = False
    threads: int | None = None


#: Below this hidden size a CPU forward pass is faster on one thread: OpenMP synchronisation
#: costs more than the small matrix products (measured 10x slower with 2 threads on 2 busy cores).
SMALL_MODEL_HIDDEN_SIZE = 512


@contextlib.contextmanager
def cpu_threads(device: Any, hidden_size: int, threads: int | None) -> Iterator[int]:
    """Set torch's intra-op threads for the extraction, restoring them afterwards.

    ``threads=None``: one thread for small models on CPU, torch's default otherwise.
    """
    import torch

    before = torch.get_num_threads()
    if threads is None:
        small = device.type == "cpu" and hidden_size < SMALL_MODEL_HIDDEN_SIZE
        threads = 1 if small else before
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)
    try:
        yield threads
    finally:
        torch.set_num_threads(before)


# --- The engine: pooled per-layer states of Qwen3-VL inputs --------------------------------


class _LayerTap:
    """Forward hooks that keep one pooled ``[B, d]`` slice per ``hidden_states`` entry."""

    def __init__(self, language_model: Any):
        self._reduce: Callable[[Any], Any] | None = None
        self._out: list[Any] = []
        layers = language_model.layers
        self._handles = [layers[0].register_forward_pre_hook(self._pre, with_kwargs=True)]
        self._handles += [layer.register_forward_hook(self._post) for layer in layers[:-1]]
        self._handles.append(language_model.norm.register_forward_hook(self._post))

    def _pre(self, module: Any, args: tuple, kwargs: dict) -> None:
        self._keep(args[0] if args else kwargs["hidden_states"])

    def _post(self, module: Any, args: tuple, output: Any) -> None:
        self._keep(output[0] if isinstance(output, tuple) else output)

    def _keep(self, hidden: Any) -> None:
        if self._reduce is not None:
            self._out.append(self._reduce(hidden))

    @contextlib.contextmanager
    def capture(self, reduce: Callable[[Any], Any] | None) -> Iterator[list[Any]]:
        self._reduce, self._out = reduce, []
        try:
            yield self._out
        finally:
            self._reduce = None

    def close(self) -> None:
        for handle in self._handles:
            handle.remove()


@dataclass
class _Prefix:
    kv: list[tuple[Any, Any]]
    length: int
    sums: Any | None  # [L+1, d] sums over the prefix tokens (mean pooling only)


class StateEngine:
    """Pooled states of every layer for batches of Qwen3-VL inputs.

    Args:
        loaded: a model from :func:`probing.models.load_model`.
        pool: ``"last"`` (last prompt token) or ``"mean"`` (mean over the prompt's tokens).
    """

    def __init__(self, loaded: LoadedModel, pool: str = "last"):
        if pool not in POOLS:
            raise ValueError(f"unknown pool {pool!r}; expected one of {', '.join(POOLS)}")
        self.loaded = loaded
        self.pool = pool
        self.inner = loaded.model.model
        self.lm = self.inner.language_model
        self.device = loaded.device
        self.image_token_id = int(loaded.model.config.image_token_id)
        tokenizer = loaded.processor.tokenizer
        self.pad_id = int(tokenizer.pad_token_id if tokenizer.pad_token_id is not None else 0)
        self._tap = _LayerTap(self.lm)

    def close(self) -> None:
        self._tap.close()

    def encode_image(self, pixel_values: Any, grid_thw: Any) -> tuple[Any, list[Any]]:
        """Run the vision encoder once: ``(embeds [K, d], deepstack features [K, d] each)``."""
        import torch

        out = self.inner.get_image_features(
            pixel_values.to(self.device), grid_thw.to(self.device), return_dict=True
        )
        embeds = torch.cat(list(out.pooler_output), dim=0)
        return embeds, [torch.cat(list(f), dim=0) for f in out.deepstack_features]

    def _run(self, reduce: Callable[[Any], Any] | None, **inputs: Any) -> Any:
        import torch

        with self._tap.capture(reduce) as out:
            self.lm(use_cache=True, **inputs)
        return torch.stack(out, dim=1) if out else None

    def prefix(self, ids: Any, positions: Any, image: tuple[Any, list[Any]]) -> _Prefix:
        """The KV cache (and, for mean pooling, the state sums) of one image prefix.

        ``ids``: ``[P]`` token ids ending with the last image token; ``positions``: ``[3, P]``.
        """
        import torch
        from transformers import DynamicCache

        ids = ids[None].to(self.device)
        embeds = self.inner.get_input_embeddings()(ids)
        visual = ids == self.image_token_id
        features, deepstack = image
        embeds = embeds.masked_scatter(visual[..., None], features.to(embeds.dtype))
        cache = DynamicCache(config=self.lm.config)
        sums = self._run(
            None if self.pool == "last" else (lambda h: h.float().sum(1)),
            inputs_embeds=embeds,
            position_ids=positions[:, None].to(self.device),
            attention_mask=torch.ones_like(ids),
            cache=cache,
            visual_pos_masks=visual,
            deepstack_visual_embeds=deepstack,
        )
        kv = [(layer.keys, layer.values) for layer in cache.layers]
        return _Prefix(kv=kv, length=ids.shape[1], sums=None if sums is None else sums[0])

    def _pack(self, items: Sequence[tuple[Any, Any]], prefix_len: int) -> tuple[Any, Any, Any]:
        """Left-pad ``(ids [n], positions [3, n])`` items into ids, positions, attention mask."""
        import torch

        width = max(len(ids) for ids, _ in items)
        batch = len(items)
        ids = torch.full((batch, width), self.pad_id, dtype=torch.long)
        positions = torch.zeros((3, batch, width), dtype=torch.long)
        mask = torch.zeros((batch, prefix_len + width), dtype=torch.long)
        mask[:, :prefix_len] = 1
        for b, (row_ids, row_pos) in enumerate(items):
            n = len(row_ids)
            ids[b, width - n :] = row_ids
            positions[:, b, width - n :] = row_pos
            positions[:, b, : width - n] = row_pos[:, :1]
            mask[b, prefix_len + width - n :] = 1
        return ids.to(self.device), positions.to(self.device), mask.to(self.device)

    def _pooled(self, ids: Any, positions: Any, mask: Any, prefix: _Prefix | None) -> Any:
        from transformers import DynamicCache

        batch, width = ids.shape
        if self.pool == "last":
            reduce = lambda h: h[:, -1].float()  # noqa: E731 - left padding: last column
        else:
            weights = mask[:, -width:].float()[..., None]
            reduce = lambda h: (h.float() * weights).sum(1)  # noqa: E731
        cache = DynamicCache(config=self.lm.config)
        if prefix is not None:
            cache = DynamicCache(
                ddp_cache_data=[
                    (k.expand(batch, -1, -1, -1), v.expand(batch, -1, -1, -1)) for k, v in prefix.kv
                ],
                config=self.lm.config,
            )
        states = self._run(
            reduce,
            inputs_embeds=self.inner.get_input_embeddings()(ids),
            position_ids=positions,
            attention_mask=mask,
            cache=cache,
        )
        if self.pool == "mean":
            counts = mask.sum(1).to(states.dtype)[:, None, None]
            if prefix is not None:
                states = states + prefix.sums[None]
            states = states / counts
        return states

    def suffixes(self, prefix: _Prefix, items: Sequence[tuple[Any, Any]]) -> Any:
        """States ``[B, L+1, d]`` (float32) of text suffixes continuing one image prefix."""
        ids, positions, mask = self._pack(items, prefix.length)
        return self._pooled(ids, positions, mask, prefix)

    def texts(self, sequences: Sequence[Any]) -> Any:
        """States ``[B, L+1, d]`` (float32) of text-only inputs (``[n]`` token ids each)."""
        import torch

        items = [(s, torch.arange(len(s)).expand(3, -1)) for s in sequences]
        ids, positions, mask = self._pack(items, 0)
        return self._pooled(ids, positions, mask, None)


# --- Inputs: images, token ids, positions -------------------------------------------------


def load_image(path: str | os.PathLike[str]) -> Any:
    """Open an image as RGB, with an error naming the file when it is missing or unreadable."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image file {path} not found")
    try:
        with Image.open(path) as image:
            image.load()
            return image.convert("RGB")
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise ValueError(f"image file {path} is corrupt or not an image ({err})") from None


@dataclass
class _ImageInputs:
    """Token ids and 3-D positions of every input that shows one image."""

    pixel_values: Any
    grid_thw: Any
    prefix_ids: Any
    prefix_positions: Any
    suffix: dict[InputKey, tuple[Any, Any]] = field(default_factory=dict)


class _Inputs:
    """Renders prompts and tokenizes them the way the processor does."""

    def __init__(self, loaded: LoadedModel, instructions: Mapping[str, Any]):
        self.processor = loaded.processor
        self.tokenizer = loaded.processor.tokenizer
        self.inner = loaded.model.model
        self.instructions = instructions
        self.image_token = self.processor.image_token
        self.image_token_id = int(loaded.model.config.image_token_id)
        self.merge = int(self.processor.image_processor.merge_size)
        self._checked = False

    def _prompt(self, key: InputKey) -> str:
        text = self.instructions[key.instruction].text if key.instruction else None
        if not key.image:
            return render_prompt(self.processor, "instruction_only", text)
        return render_prompt(self.processor, "full" if text is not None else "image_only", text)

    def _ids(self, texts: list[str]) -> list[list[int]]:
        return self.tokenizer(texts)["input_ids"] if texts else []

    def text_ids(self, keys: Sequence[InputKey]) -> list[Any]:
        import torch

        return [torch.tensor(ids) for ids in self._ids([self._prompt(k) for k in keys])]

    def suffix_lengths(self, keys: Sequence[InputKey]) -> list[int]:
        """Tokens after the last image token (independent of the number of image tokens)."""
        lengths = []
        for ids in self._ids([self._prompt(k) for k in keys]):
            last = max(i for i, t in enumerate(ids) if t == self.image_token_id)
            lengths.append(len(ids) - last - 1)
        return lengths

    def image_inputs(self, path: str, keys: Sequence[InputKey]) -> _ImageInputs:
        """Process one image and split each of its inputs into the shared prefix and a suffix."""
        import torch

        image = load_image(path)
        pixels = self.processor.image_processor(images=[image], return_tensors="pt")
        grid = pixels["image_grid_thw"]
        count = int(grid[0].prod()) // self.merge**2
        prompts = [self._prompt(k) for k in keys]
        expanded = [p.replace(self.image_token, self.image_token * count) for p in prompts]
        if not self._checked:
            self._check_against_processor(prompts[0], image, expanded[0], pixels)
        out = _ImageInputs(pixels["pixel_values"], grid, None, None)
        for key, ids in zip(keys, self._ids(expanded), strict=True):
            ids = torch.tensor(ids)
            kinds = (ids == self.image_token_id).long()
            positions, _ = self.inner.get_rope_index(ids[None], kinds[None], image_grid_thw=grid)
            positions = positions[:, 0]
            cut = int(kinds.nonzero().max()) + 1
            if out.prefix_ids is None:
                out.prefix_ids, out.prefix_positions = ids[:cut], positions[:, :cut]
            elif not (
                torch.equal(out.prefix_ids, ids[:cut])
                and torch.equal(out.prefix_positions, positions[:, :cut])
            ):
                raise RuntimeError(f"inputs showing {path} do not share their image prefix")
            if cut == len(ids):
                raise RuntimeError("the chat template puts nothing after the image tokens")
            out.suffix[key] = (ids[cut:], positions[:, cut:])
        return out

    def _check_against_processor(
        self, prompt: str, image: Any, expanded: str, pixels: Mapping[str, Any]
    ) -> None:
        """Our token ids and pixels must be the processor's (checked once per run)."""
        import torch

        reference = self.processor(text=[prompt], images=[image], return_tensors="pt")
        same = reference["input_ids"][0].tolist() == self._ids([expanded])[0] and all(
            torch.equal(reference[k], pixels[k]) for k in ("pixel_values", "image_grid_thw")
        )
        if not same:
            raise RuntimeError("inputs differ from the processor's (tokens or pixels); unsupported")
        self._checked = True


# --- Planning: units of work, chunks, resume ---------------------------------------------


@dataclass(frozen=True)
class _Unit:
    uid: str
    image: str | None
    batches: tuple[tuple[InputKey, ...], ...]

    @property
    def size(self) -> int:
        return sum(len(b) for b in self.batches)


def _chunked(keys: Sequence[InputKey], size: int) -> tuple[tuple[InputKey, ...], ...]:
    return tuple(tuple(keys[i : i + size]) for i in range(0, len(keys), size))


def plan_units(
    keys: Sequence[InputKey], lengths: Mapping[InputKey, int], batch_size: int
) -> list[_Unit]:
    """Group unique inputs into units: one per image (its suffixes in length-sorted batches),
    and length-sorted batches of text-only inputs. Independent of the number of ranks."""
    order = {k: i for i, k in enumerate(keys)}
    by_image: dict[str, list[InputKey]] = {}
    for k in keys:
        if k.image:
            by_image.setdefault(k.image, []).append(k)
    units = []
    for i, (image, group) in enumerate(by_image.items()):
        group = sorted(group, key=lambda k: (lengths[k], order[k]))
        units.append(_Unit(f"image-{i:05d}", image, _chunked(group, batch_size)))
    texts = sorted((k for k in keys if not k.image), key=lambda k: (lengths[k], order[k]))
    for j, batch in enumerate(_chunked(texts, batch_size)):
        units.append(_Unit(f"text-{j:05d}", None, (batch,)))
    return units


def _store_dtype(model_dtype: Any) -> str:
    """Float32, or float16 for a float16 model: never a silent downcast (numpy lacks bfloat16)."""
    import torch

    return "float16" if model_dtype == torch.float16 else "float32"


def _differences(old: Mapping[str, Any], new: Mapping[str, Any], keys: Sequence[str]) -> list[str]:
    out = []
    for key in keys:
        if old.get(key) != new.get(key):
            out.append(f"{key}: {old.get(key)!r} there, {new.get(key)!r} in this run")
    old_t, new_t = old.get("templates", {}), new.get("templates", {})
    for c in sorted(set(old_t) & set(new_t)):
        if old_t[c] != new_t[c]:
            out.append(f"templates[{c}]: {old_t[c]!r} there, {new_t[c]!r} in this run")
    return out


def _check_existing(out: Path, manifest: Mapping[str, Any]) -> list[str]:
    """Conditions already complete in ``out``; raises if ``out`` holds something incompatible."""
    if not out.exists():
        return []
    if not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder")
    manifest_file = out / "manifest.json"
    plan_file = out / PARTIAL_DIR / PLAN_FILE
    if not manifest_file.exists() and not plan_file.exists():
        if any(out.iterdir()):
            raise FileExistsError(
                f"{out} is not empty and holds no activation store; choose a new or empty --out"
            )
        return []
    for file in (manifest_file, plan_file):
        if not file.exists():
            continue
        record = json.loads(file.read_text(encoding="utf-8"))
        record = record.get("manifest", record)
        diffs = _differences(record, manifest, COMPATIBILITY_KEYS)
        if diffs:
            what = "a store" if file == manifest_file else "a partial run"
            model = record.get("model")
            raise ValueError(
                f"{out} holds {what} of model {model!r} that differs from this run "
                f"(model {manifest['model']!r}): "
                + "; ".join(diffs)
                + ". Choose another --out, or delete the folder."
            )
    if not manifest_file.exists():
        return []
    existing = json.loads(manifest_file.read_text(encoding="utf-8"))
    return [c for c in existing.get("conditions", []) if (out / f"{c}.safetensors").exists()]


def _prepare_partial(partial: Path, plan: Mapping[str, Any], resume: bool) -> None:
    """Make ``partial`` hold chunks of exactly this ``plan`` (keeping them when resuming)."""
    plan_file = partial / PLAN_FILE
    if plan_file.exists() and resume:
        old = json.loads(plan_file.read_text(encoding="utf-8"))
        diffs = _differences(old, plan, ("conditions", "batch_size", "plan_hash", "versions"))
        if diffs:
            raise ValueError(
                f"{partial.parent} holds a partial run with other settings: "
                + "; ".join(diffs)
                + ". Rerun with the same settings to resume it, or pass --no-resume to discard it."
            )
        for stale in [*partial.glob(".*.tmp"), *partial.parent.glob(".*.tmp")]:
            stale.unlink()  # temporary files of a killed run (atomic writes never finished)
        return
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    write_json(plan_file, plan)


def _chunk_path(partial: Path, unit: _Unit) -> Path:
    return partial / f"{unit.uid}.safetensors"


def _compute_unit(
    engine: StateEngine, inputs: _Inputs, unit: _Unit, dtype: str, tick: Callable[[int], None]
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


def _assemble(
    out: Path,
    partial: Path,
    units: Sequence[_Unit],
    samples: Sequence[Sample],
    conditions: Sequence[str],
    shape: tuple[int, int],
    dtype: str,
) -> None:
    """Stream each condition's ``[N, L+1, d]`` file together from the chunks, in index order."""
    arrays: dict[str, np.ndarray] = {}
    where: dict[InputKey, tuple[str, int]] = {}
    for unit in units:
        path = _chunk_path(partial, unit)
        arrays[unit.uid] = memmap_states(path)
        for row, key in enumerate(json.loads(read_metadata(path)["keys"])):
            where[InputKey(*key)] = (unit.uid, row)
    for condition in conditions:

        def rows(condition: str = condition) -> Iterator[np.ndarray]:
            for sample in samples:
                uid, row = where[input_key(sample, condition)]
                yield arrays[uid][row : row + 1]

        write_states(out / f"{condition}.safetensors", rows(), (len(samples), *shape), dtype)


# --- The public entry point --------------------------------------------------------------


def _default_instructions() -> list[Any]:
    from prompts import load_instructions

    return load_instructions()


def _pick_images(
    images: str | os.PathLike[str] | Mapping[str, Sequence[Any]] | None, per_category: int
) -> dict[str, list[Path]]:
    from affprobe.umd import pick_images

    if isinstance(images, Mapping):
        return {c: [Path(p) for p in paths] for c, paths in images.items()}
    if images is None:
        from affprobe.synth import default_image_root

        return pick_images(default_image_root(), per_category=per_category, seed=0)
    root = Path(images).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"image folder {root} not found")
    return pick_images(root, per_category=per_category, seed=0)


def extract_store(
    model: str,
    out: str | os.PathLike[str],
    *,
    conditions: Sequence[str] = CONDITIONS,
    images: str | os.PathLike[str] | Mapping[str, Sequence[Any]] | None = None,
    per_category: int = 4,
    instructions: Sequence[Any] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    dtype: str = "auto",
    device: str = "auto",
    batch_size: int = 8,
    pool: str = "last",
    resume: bool = True,
    allow_download: bool = False,
    allow_pickle: bool = False,
    threads: int | None = None,
    progress: bool = True,
) -> Store:
    """Extract the states of every layer for every sample under ``conditions`` into ``out``.

    Args:
        model: a registry name, a checkpoint folder, or a Hugging Face id (see ``probing.models``).
        out: the store folder (created; a compatible partial run in it is resumed).
        conditions: any of ``full``, ``instruction_only``, ``image_only``, ``mismatched``.
        images: a UMD-layout folder (4 images per category are picked), a ready
            ``{category: [paths]}`` mapping, or None for the embedded synthetic set.
        per_category: images picked per category from a folder (the paper uses 4).
        instructions: the instructions (default: the packaged 340-instruction prompt set).
        checkpoint: a local folder to read ``model`` from instead of its usual place.
        dtype, device: see :func:`probing.models.load_model`.
        batch_size: inputs per forward pass.
        pool: ``last`` (last prompt token, the paper's choice) or ``mean`` (over prompt tokens).
        resume: continue a compatible partial run in ``out``; False recomputes from scratch.
        allow_download, allow_pickle: see :func:`probing.models.load_model`.
        threads: torch CPU threads during extraction (default: 1 for small models on CPU,
            where more threads only add synchronisation, else torch's default).
        progress: show a progress bar.

    Returns:
        The store, opened for reading. Under ``torchrun`` every rank computes a disjoint share
        of the units; rank 0 writes the final files, identical to a one-process run's.
    """
    conditions = ordered_conditions(conditions)
    if not conditions:
        raise ValueError("no conditions given")
    if pool not in POOLS:
        raise ValueError(f"unknown pool {pool!r}; expected one of {', '.join(POOLS)}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    out = Path(out).expanduser().resolve()
    config = ExtractConfig(
        model=str(model),
        out=str(out),
        conditions=tuple(conditions),
        images=None if images is None or isinstance(images, Mapping) else str(images),
        per_category=per_category,
        checkpoint=None if checkpoint is None else str(checkpoint),
        dtype=dtype,
        device=device,
        batch_size=batch_size,
        pool=pool,
        resume=resume,
        allow_download=allow_download,
        allow_pickle=allow_pickle,
        threads=threads,
    )

    resolve_model(model, checkpoint, allow_download)  # fail fast, before images are rendered
    instructions = list(_default_instructions() if instructions is None else instructions)
    picked = _pick_images(images, per_category)
    samples = build_samples(instructions, picked)
    by_category = sorted(samples, key=lambda s: s.instruction.object)
    image_paths = list(dict.fromkeys(s.image for s in by_category))
    for path in image_paths:
        load_image(path)
    by_id = {str(ins.id): ins for ins in instructions}

    use_cuda = device.startswith("cuda") or (device == "auto" and _cuda_available())
    ctx = init_distributed(use_cuda)
    try:
        loaded = load_model(
            model, checkpoint, dtype, device, allow_download, allow_pickle, ctx.local_rank
        )
        manifest = _manifest(loaded, samples, instructions, image_paths, conditions, pool)
        existing = _check_existing(out, manifest)
        todo = [c for c in conditions if c not in existing or not resume]
        if not todo:
            return open_store(out)

        inputs = _Inputs(loaded, by_id)
        units = _plan(inputs, samples, todo, batch_size)
        plan = {
            "manifest": {k: manifest[k] for k in ("model", *COMPATIBILITY_KEYS, "templates")},
            "conditions": todo,
            "batch_size": batch_size,
            "versions": {k: manifest["versions"].get(k) for k in ("torch", "transformers")},
            "plan_hash": sha256_json([(u.uid, u.image, u.batches) for u in units]),
        }
        partial = out / PARTIAL_DIR
        ctx.barrier()
        if ctx.is_main:
            _prepare_partial(partial, plan, resume)
        ctx.barrier()

        mine = [u for i, u in enumerate(units) if i % ctx.world_size == ctx.rank]
        with cpu_threads(loaded.device, loaded.hidden_size, threads):
            show = progress and ctx.is_main
            ok = _run_units(loaded, pool, inputs, mine, partial, manifest["dtype"], show)
        if not ctx.all_ok(ok):
            raise RuntimeError("extraction failed on another rank; see its error")
        if ctx.is_main:
            shape = (loaded.num_layers, loaded.hidden_size)
            _assemble(out, partial, units, samples, todo, shape, manifest["dtype"])
            write_index(out / "index.csv", index_frame(samples))
            write_run_info(out, config, world_size=ctx.world_size)
            manifest["conditions"] = ordered_conditions([*existing, *todo])
            manifest["templates"] = render_templates(loaded.processor, manifest["conditions"])
            manifest["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
            write_json(out / "manifest.json", manifest)
            shutil.rmtree(partial)
        ctx.barrier()
        return open_store(out)
    finally:
        ctx.close()


MISMATCH_RULE = (
    "each category is shown the image in the same slot of the category it maps to: the "
    "derangement sharing the fewest affordances (probing.samples.mismatch_map)"
)


def _manifest(
    loaded: LoadedModel,
    samples: Sequence[Sample],
    instructions: Sequence[Any],
    image_paths: Sequence[Path],
    conditions: Sequence[str],
    pool: str,
) -> dict[str, Any]:
    """The store's manifest (``created`` is filled when the store is complete)."""
    categories = sorted({s.instruction.object for s in samples})
    from affprobe.umd import image_set_hash
    from prompts import prompt_set_hash

    return {
        "model": loaded.name,
        "model_path": str(loaded.path),
        "processor_path": str(loaded.processor_path),
        "config_hash": loaded.config_hash,
        "weights_fingerprint": loaded.weights_fingerprint,
        "versions": library_versions(),
        "prompt_set_hash": prompt_set_hash(instructions),
        "image_set_hash": image_set_hash(image_paths),
        "conditions": list(conditions),
        "pooling": pool,
        "layer_convention": LAYER_CONVENTION,
        "num_layers": loaded.num_layers,
        "hidden_size": loaded.hidden_size,
        "dtype": _store_dtype(loaded.dtype),
        "model_dtype": str(loaded.dtype).removeprefix("torch."),
        "num_samples": len(samples),
        "instruction_transform": "lower-cased",
        "mismatch": {
            "rule": MISMATCH_RULE,
            "categories": mismatch_map(categories) if len(categories) > 1 else {},
        },
        "templates": render_templates(loaded.processor, conditions),
        "created": "",
    }


def _plan(
    inputs: _Inputs, samples: Sequence[Sample], conditions: Sequence[str], batch_size: int
) -> list[_Unit]:
    """The units computing every unique input of ``conditions`` once."""
    keys = unique_inputs(samples, conditions)
    text_keys = [k for k in keys if not k.image]
    image_keys = [k for k in keys if k.image]
    text_lengths = [len(ids) for ids in inputs.text_ids(text_keys)]
    lengths = dict(zip(text_keys, text_lengths, strict=True))
    lengths.update(zip(image_keys, inputs.suffix_lengths(image_keys), strict=True))
    return plan_units(keys, lengths, batch_size)


def _cuda_available() -> bool:
    import torch

    return torch.cuda.is_available()


def _run_units(
    loaded: LoadedModel,
    pool: str,
    inputs: _Inputs,
    units: Sequence[_Unit],
    partial: Path,
    dtype: str,
    progress: bool,
) -> bool:
    """Compute the units not yet on disk; False (after printing the error) if one failed."""
    from tqdm.auto import tqdm

    todo = [u for u in units if not _chunk_path(partial, u).exists()]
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
            write_states(_chunk_path(partial, unit), [states], states.shape, dtype, metadata)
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
