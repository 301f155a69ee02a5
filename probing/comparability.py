"""Whether stores can share a table: the extraction settings that change the states must agree.

Two stores of the same prompts and images still hold states that differ for reasons other than
the model when they were extracted differently: another image transform (Psi0's 240x320 resize
gives about 80 visual tokens where Qwen3-VL-2B's native sizing gives about 300), pooling, stored
or model dtype, prompt format or templates, layer convention, instruction transform. Those are
the manifest entries of :data:`STATE_KEYS`. ``probe sweep`` and ``probe report`` compare them
across the stores that show images (:func:`check_extraction`) and refuse a difference in one
line naming the stores, the entry and the values, unless ``--allow-mixed``; then every table and
figure of the report carries the difference (:func:`mixed_note`).

Not compared: the model itself (config hash, weights, layers, width), the engine (the
prefix-cache and generic paths give the same states within 1e-5), the library versions, and
text-only stores (``instruction_only`` alone: the text-only baseline, a different kind of model
with its own pooling and format by design, whose settings the report lists under Setup).

Example:
    >>> a = StoreExtraction("a (psi0)", True, {"pooling": "last",
    ...     "image_transform": {"name": "psi0-he", "ops": ["v2.Resize(size=(240, 320))"]}})
    >>> b = StoreExtraction("b (qwen)", True, {"pooling": "last",
    ...     "image_transform": {"name": "native", "ops": []}})
    >>> print(*differences([a, b]))
    image_transform: psi0-he (v2.Resize(size=(240, 320))) in a (psi0); native (no ops) in b (qwen)
    >>> text_only = StoreExtraction("c (minilm)", False, {"pooling": "mean"})
    >>> check_extraction([a, text_only], allow_mixed=False)  # a text-only store is not compared
    []
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from probing.samples import condition_has_image
from probing.store import Store
from probing.transforms import canonical_record

#: Manifest entries that change a store's states beside the model: what stores compared in one
#: sweep or report must agree on.
STATE_KEYS: tuple[str, ...] = (
    "image_transform",
    "pooling",
    "dtype",
    "model_dtype",
    "prompt_format",
    "templates",
    "layer_convention",
    "instruction_transform",
)
#: The transform of a store that records none (extracted before transforms existed).
NATIVE = {"name": "native", "ops": []}
ALLOW_HINT = (
    "extract them with the same settings (e.g. the same --image-transform for every model), or "
    "pass --allow-mixed to compare them anyway, the difference noted under every table and figure"
)


@dataclass(frozen=True)
class StoreExtraction:
    """How one store was extracted, as far as its states are concerned.

    Attributes:
        label: how messages name it, e.g. ``runs/psi0 (psi0)``.
        shows_images: whether any of its conditions shows an image (text-only stores are not
            compared).
        settings: the :data:`STATE_KEYS` entries of its manifest (absent: not recorded).
    """

    label: str
    shows_images: bool
    settings: Mapping[str, Any] = field(default_factory=dict)


def extraction_settings(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """The :data:`STATE_KEYS` entries of a manifest (None where it records none; the image
    transform under its current name, ``native`` where none is recorded)."""
    settings = {key: manifest.get(key) for key in STATE_KEYS}
    settings["image_transform"] = canonical_record(manifest.get("image_transform") or NATIVE)
    return settings


def store_extraction(store: Store) -> StoreExtraction:
    """The extraction of an opened store."""
    return StoreExtraction(f"{store.path} ({store.model})",
                           any(condition_has_image(c) for c in store.conditions),
                           extraction_settings(store.manifest))


def recorded_extraction(entry: Mapping[str, Any]) -> StoreExtraction:
    """The extraction of a store as a sweep's ``run.json`` records it (``stores[i]``): its
    ``extraction`` entry, or, in a record without one, its ``pooling`` and
    ``image_transform``."""
    recorded = entry.get("extraction")
    if not isinstance(recorded, Mapping):
        recorded = {k: entry[k] for k in ("pooling", "image_transform") if k in entry}
    return StoreExtraction(f"{entry.get('path')} ({entry.get('model')})",
                           any(condition_has_image(c) for c in entry.get("conditions", [])),
                           extraction_settings(recorded))


def _text(key: str, value: Any) -> str:
    if value is None:
        return "not recorded"
    if key == "image_transform" and isinstance(value, Mapping):
        return f"{value.get('name')} ({'; '.join(value.get('ops') or []) or 'no ops'})"
    return value if isinstance(value, str) else json.dumps(value)


def _same(key: str, value: Any) -> str:
    """What must be equal: the ops of a transform (``240x320`` is ``psi0-he``), else the value."""
    if key == "image_transform" and isinstance(value, Mapping):
        value = value.get("ops")
    return json.dumps(value, sort_keys=True)


_NO_CONDITION = object()  # a store's templates lack the condition: nothing to compare


def _fields(stores: Sequence[StoreExtraction]) -> list[tuple[str, list[Any]]]:
    """``(field, each store's value)``; templates per condition, among the stores that have the
    condition (a store recording no templates at all has them "not recorded")."""
    fields = []
    for key in STATE_KEYS:
        if key != "templates":
            fields.append((key, [s.settings.get(key) for s in stores]))
            continue
        templates = [s.settings.get(key) for s in stores]
        conditions = dict.fromkeys(c for t in templates if t for c in t)
        for condition in conditions:
            values = [None if t is None else t.get(condition, _NO_CONDITION) for t in templates]
            fields.append((f"templates[{condition}]", values))
    return fields


def differences(stores: Sequence[StoreExtraction]) -> list[str]:
    """One line per field on which the stores showing images differ: the field, then each value
    with the stores holding it, e.g. ``pooling: last in A (a); mean in B (b)``."""
    compared = [s for s in stores if s.shows_images]
    lines = []
    for name, values in _fields(compared):
        key = name.split("[")[0]
        pairs = [(s, v) for s, v in zip(compared, values, strict=True) if v is not _NO_CONDITION]
        groups: dict[str, list[tuple[StoreExtraction, Any]]] = {}
        for store, value in pairs:
            groups.setdefault(_same(key, value), []).append((store, value))
        if len(groups) > 1:
            parts = [f"{_text(key, members[0][1])} in {', '.join(s.label for s, _ in members)}"
                     for members in groups.values()]
            lines.append(f"{name}: {'; '.join(parts)}")
    return lines


def check_extraction(stores: Sequence[StoreExtraction], allow_mixed: bool,
                     what: str = "the stores") -> list[str]:
    """The differences between the stores' extractions (:func:`differences`); ``ValueError``
    naming the first (and how many more) unless ``allow_mixed``."""
    lines = differences(stores)
    if lines and not allow_mixed:
        more = f" (and {len(lines) - 1} more: {', '.join(x.split(':')[0] for x in lines[1:])})"
        raise ValueError(f"{what} were extracted differently, which changes their states: "
                         f"{lines[0]}{more if len(lines) > 1 else ''}; {ALLOW_HINT}")
    return lines


def mixed_note(lines: Sequence[str]) -> str:
    """The note every table and figure carries when stores extracted differently are compared
    (``--allow-mixed``); empty when they agree."""
    if not lines:
        return ""
    return ("Mixed extraction (--allow-mixed): the models' states differ in more than the model: "
            + " | ".join(lines) + ".")
