"""The plan of an extraction: units of work, their chunk files, resume, and what a folder may hold.

Unique inputs are grouped into units (:func:`plan_units`): one per image (its text suffixes in
length-sorted batches) and length-sorted batches of text-only inputs. The plan does not depend on
the number of ``torchrun`` ranks, which split the units between them. Each unit is written to its
own chunk file in ``OUT/.partial/`` as soon as it is done, so memory does not grow with the number
of samples and a killed run resumes where it stopped; :func:`assemble` then streams the final
``<condition>.safetensors`` files from the chunks. :func:`check_existing` and
:func:`prepare_partial` refuse a folder holding a store or a partial run that differs from this
one (:data:`COMPATIBILITY_KEYS`); :func:`remove_leftovers` deletes what a killed run left that
can never be resumed (temporaries, the ``.partial/`` of a run that had finished).

Example:
    >>> from probing.samples import InputKey
    >>> mug = "mug.grasp.0"
    >>> keys = [InputKey("a.png", mug), InputKey("a.png", ""), InputKey("", mug)]
    >>> lengths = {keys[0]: 12, keys[1]: 3, keys[2]: 10}
    >>> for unit in plan_units(keys, lengths, batch_size=8):
    ...     print(unit.uid, unit.image, [[k.instruction for k in b] for b in unit.batches])
    image-00000 a.png [['', 'mug.grasp.0']]
    text-00000 None [['mug.grasp.0']]
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from affprobe.io import library_versions, read_json, sha256_json, write_json
from affprobe.runfolder import remove_temporaries
from affprobe.umd import image_set_hash
from probing.extract.protocol import Engine, Unit
from probing.models import LoadedModel
from probing.record_checks import SEAL_KEY, check_types
from probing.samples import (
    InputKey,
    Sample,
    SampleProtocol,
    input_key,
    mismatch_map,
)
from probing.store import (
    MANIFEST_FILE,
    check_manifest,
    memmap_states,
    read_metadata,
    write_states,
)
from probing.transforms import ImageTransform, canonical_record
from prompts.concepts import concept_set_hash

LAYER_CONVENTION = (
    "hidden_states: 0 = token embeddings (image features scattered in), "
    "i = output of decoder layer i (1-based), L = final norm of the last layer's output"
)
ENCODER_LAYER_CONVENTION = (
    "hidden_states: 0 = token embeddings, i = output of encoder layer i (1-based), L = the last "
    "layer's output"
)
MISMATCH_RULE = (
    "each category is shown the image in the same slot of the category it maps to: the "
    "derangement sharing the fewest affordances (probing.samples.mismatch_map)"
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
    "image_transform",
)


def _chunked(keys: Sequence[InputKey], size: int) -> tuple[tuple[InputKey, ...], ...]:
    return tuple(tuple(keys[i : i + size]) for i in range(0, len(keys), size))


def plan_units(
    keys: Sequence[InputKey], lengths: Mapping[InputKey, int], batch_size: int
) -> list[Unit]:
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
        units.append(Unit(f"image-{i:05d}", image, _chunked(group, batch_size)))
    texts = sorted((k for k in keys if not k.image), key=lambda k: (lengths[k], order[k]))
    for j, batch in enumerate(_chunked(texts, batch_size)):
        units.append(Unit(f"text-{j:05d}", None, (batch,)))
    return units


def plan_inputs(engine: Engine, keys: Sequence[InputKey], batch_size: int) -> list[Unit]:
    """The units computing every input of ``keys`` once, batched by the token lengths the
    engine (:func:`probing.extract.engine.make_engine`) gives them."""
    return plan_units(keys, dict(zip(keys, engine.lengths(keys), strict=True)), batch_size)


def store_dtype(model_dtype: Any) -> str:
    """Float32, or float16 for a float16 model: never a silent downcast (numpy lacks bfloat16)."""
    import torch

    return "float16" if model_dtype == torch.float16 else "float32"


def store_manifest(
    loaded: LoadedModel,
    protocol: SampleProtocol,
    pool: str,
    image_transform: ImageTransform,
    *,
    engine: Engine,
) -> dict[str, Any]:
    """The store's manifest (``files`` and ``created`` are filled when the store is complete);
    ``engine`` (:func:`probing.extract.engine.make_engine`) gives the path taken, the prompt
    format and the templates."""
    categories = sorted({s.instruction.object for s in protocol.samples})
    return {
        "model": loaded.name,
        "model_path": str(loaded.path),
        "processor_path": str(loaded.processor_path),
        "config_hash": loaded.config_hash,
        "weights_fingerprint": loaded.weights_fingerprint,
        "versions": library_versions(),
        "prompt_set_hash": concept_set_hash(protocol.concepts),
        "image_set_hash": image_set_hash(protocol.image_paths),
        "conditions": list(protocol.conditions),
        "pooling": pool,
        "layer_convention": ENCODER_LAYER_CONVENTION if loaded.kind == "encoder"
        else LAYER_CONVENTION,
        "num_layers": loaded.num_layers,
        "hidden_size": loaded.hidden_size,
        "dtype": store_dtype(loaded.dtype),
        "model_dtype": str(loaded.dtype).removeprefix("torch."),
        "num_samples": len(protocol.samples),
        "instruction_transform": "lower-cased",
        "image_transform": image_transform.record(),
        "mismatch": {
            "rule": MISMATCH_RULE,
            "categories": mismatch_map(categories) if len(categories) > 1 else {},
        },
        "engine": engine.name,
        "prompt_format": engine.prompt_format,
        "templates": engine.templates(protocol.conditions),
        "files": {},
        "created": "",
    }


def plan_record(
    manifest: Mapping[str, Any], conditions: Sequence[str], batch_size: int, units: Sequence[Unit]
) -> dict[str, Any]:
    """What ``OUT/.partial/plan.json`` records: a resumed run must match it exactly."""
    return {
        "manifest": {k: manifest[k] for k in ("model", *COMPATIBILITY_KEYS, "templates")},
        "conditions": list(conditions),
        "batch_size": batch_size,
        "versions": {k: manifest["versions"].get(k) for k in ("torch", "transformers")},
        "plan_hash": sha256_json([(u.uid, u.image, u.batches) for u in units]),
    }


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


def _read_record(path: Path) -> dict[str, Any]:
    record = read_json(path, fix="delete the folder, or choose another --out")
    if not isinstance(record, dict):
        raise ValueError(f"{path}: expected a JSON object; delete the folder, or choose another "
                         "--out")
    return record


#: The JSON type of each entry of ``.partial/plan.json`` (:func:`plan_record`).
PLAN_TYPES: dict[str, type] = {"manifest": dict, "conditions": list, "batch_size": int,
                               "versions": dict, "plan_hash": str}


def _read_plan(path: Path) -> dict[str, Any]:
    """A partial run's plan, every entry of its JSON type (a malformed one is named)."""
    fix = "delete the folder, or choose another --out"
    plan = _read_record(path)
    check_types(plan, PLAN_TYPES, path, fix=fix, required=tuple(PLAN_TYPES))
    check_types(plan, {"templates": dict}, path, fix=fix, at=("manifest",))
    return plan


def _check_store_manifest(record: dict[str, Any], file: Path) -> None:
    """A store's manifest is added to or resumed only when whole and sealed: what its files are
    is read from it (:func:`probing.store.check_manifest`)."""
    check_manifest(record, file)
    if SEAL_KEY not in record:
        raise ValueError(f"{file}: a store written without digests ({SEAL_KEY}); `probe extract` "
                         "adds to or resumes only a store it wrote: choose another --out, or "
                         "delete the folder")


def check_existing(out: Path, manifest: Mapping[str, Any]) -> list[str]:
    """Conditions already complete in ``out``; raises if ``out`` holds a store or a partial run
    that differs from this one (``out`` is a ``probe extract`` folder: see
    :func:`affprobe.runfolder.output_folder`)."""
    manifest_file = out / MANIFEST_FILE
    plan_file = out / PARTIAL_DIR / PLAN_FILE
    for file in (manifest_file, plan_file):
        if not file.exists():
            continue
        if file == manifest_file:
            record = _read_record(file)
            _check_store_manifest(record, file)
        else:
            record = _read_plan(file)["manifest"]
        # a store recording a renamed preset (psi0-post) holds the states of its current name
        record = {**record, "image_transform": canonical_record(record.get("image_transform"))}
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
    existing = _read_record(manifest_file)
    return [c for c in existing.get("conditions", []) if (out / f"{c}.safetensors").exists()]


def remove_leftovers(out: Path, existing: Sequence[str]) -> None:
    """Delete what a killed run left in ``out`` that cannot be resumed: temporary files of
    unfinished writes, and a ``.partial/`` whose conditions are all complete in the store (a run
    killed while cleaning up) or that has no plan. Call it holding the folder's lock."""
    partial = out / PARTIAL_DIR
    remove_temporaries(out)
    if not partial.is_dir():
        return
    plan_file = partial / PLAN_FILE
    planned = _read_plan(plan_file)["conditions"] if plan_file.exists() else None
    if not isinstance(planned, list) or set(planned) <= set(existing):
        shutil.rmtree(partial)
    else:
        remove_temporaries(partial)


def prepare_partial(partial: Path, plan: Mapping[str, Any], resume: bool) -> None:
    """Make ``partial`` hold chunks of exactly this ``plan`` (keeping them when resuming)."""
    plan_file = partial / PLAN_FILE
    if plan_file.exists() and resume:
        old = _read_plan(plan_file)
        diffs = _differences(old, plan, ("conditions", "batch_size", "plan_hash", "versions"))
        if diffs:
            raise ValueError(
                f"{partial.parent} holds a partial run with other settings: "
                + "; ".join(diffs)
                + ". Rerun with the same settings to resume it, or pass --no-resume to discard it."
            )
        return
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    write_json(plan_file, plan)


def chunk_path(partial: Path, unit: Unit) -> Path:
    """The chunk file of ``unit`` in the partial folder."""
    return partial / f"{unit.uid}.safetensors"


def assemble(
    out: Path,
    partial: Path,
    units: Sequence[Unit],
    samples: Sequence[Sample],
    conditions: Sequence[str],
    shape: tuple[int, int],
    dtype: str,
) -> dict[str, dict[str, Any]]:
    """Stream each condition's ``[N, L+1, d]`` file together from the chunks, in index order.
    Returns the manifest entries (size, SHA-256) of the files written."""
    arrays: dict[str, np.ndarray] = {}
    where: dict[InputKey, tuple[str, int]] = {}
    for unit in units:
        path = chunk_path(partial, unit)
        arrays[unit.uid] = memmap_states(path)
        for row, key in enumerate(json.loads(read_metadata(path)["keys"])):
            where[InputKey(*key)] = (unit.uid, row)
    records = {}
    for condition in conditions:

        def rows(condition: str = condition) -> Iterator[np.ndarray]:
            for sample in samples:
                uid, row = where[input_key(sample, condition)]
                yield arrays[uid][row : row + 1]

        name = f"{condition}.safetensors"
        records[name] = write_states(out / name, rows(), (len(samples), *shape), dtype)
    return records
