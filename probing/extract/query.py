"""Single queries: the pooled state at one layer of (image, instruction) inputs, with an early
exit after that layer.

A query is ``(image, instruction)``: ``image`` a path or a PIL image, ``instruction`` the text as
written; ``None`` for the image gives the ``instruction_only`` input, ``None`` for the
instruction the ``image_only`` one. Each is written and encoded exactly as a store's input
(:mod:`probing.extract.formats`: the model's chat template, the instruction lower-cased, the
image transform first), and batches are assembled as the generic engine assembles them
(:meth:`probing.extract.generic.GenericEngine.collate`: left padding for a decoder, positions
counted per row). The forward stops once ``hidden_states[layer]`` is computed
(:func:`probing.extract.early_exit.run_to_layer`), for every model kind: the later layers, the
final norm and the language-model head never run. For a Qwen3-VL model this is one plain
forward per batch rather than the store's prefix-cache path (which pays off only when many
instructions share an image); the states agree with the store's rows to float rounding.

Example:
    >>> image = tiny_images["mug"][0]
    >>> states = query_states(tiny_loaded, [(image, "Bring me a hot drink."),
    ...                                     (None, "Bring me a hot drink.")], layer=2,
    ...                       image_transform="native")
    >>> states.shape, states.dtype                    # [queries, d]
    ((2, 64), dtype('float32'))
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from affprobe.images import open_rgb, to_rgb
from probing.extract.early_exit import decoder_stack, run_to_layer
from probing.extract.formats import prompt_format
from probing.extract.generic import GenericEngine
from probing.families import VISION_KINDS
from probing.models import LoadedModel
from probing.samples import input_condition
from probing.transforms import ImageTransform, apply_image_transform, parse_image_transform
from probing.vocab import check_pool

#: A query: an image (a path, a PIL image, or None) and an instruction (or None).
Query = tuple[Any, str | None]
_DROPPED = ("labels",)


def _image(image: Any, transform: ImageTransform) -> Any:
    if isinstance(image, (str, os.PathLike)):
        image = open_rgb(image)
    elif hasattr(image, "convert"):
        image = to_rgb(image)
    else:
        raise TypeError(f"a query's image must be a path or a PIL image, got {type(image)}")
    return apply_image_transform(image, transform)


def query_states(
    loaded: LoadedModel,
    queries: Sequence[Query],
    layer: int,
    pool: str = "last",
    *,
    image_transform: str | ImageTransform,
    batch_size: int = 8,
) -> np.ndarray:
    """The pooled state ``hidden_states[layer]`` of each query, ``[N, d]`` float32, in order.

    Args:
        loaded: a model from :func:`probing.models.load_model`.
        queries: ``(image, instruction)`` pairs (see the module's description).
        layer: the ``hidden_states`` index to stop at (0 = embeddings).
        pool: ``"last"`` (the last prompt token) or ``"mean"`` (the mean over its tokens).
        image_transform: what every image goes through first, as the store's (a name or an
            :class:`~probing.transforms.ImageTransform`; required, as a router records it).
        batch_size: queries per forward pass (queries with and without an image go in
            separate batches).
    """
    import torch

    check_pool(pool)
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not 0 <= layer < loaded.num_layers:
        raise ValueError(f"layer {layer} is out of range: {loaded.name} has hidden states "
                         f"0..{loaded.num_layers - 1}")
    if isinstance(image_transform, str):
        image_transform = parse_image_transform(image_transform)
    # None, not falsiness, marks a missing part: an empty instruction is still text
    conditions = [input_condition(image is not None, text is not None) for image, text in queries]
    if loaded.kind not in VISION_KINDS and any(c != "instruction_only" for c in conditions):
        raise ValueError(f"model {loaded.name!r} is text-only ({loaded.kind}): its queries take "
                         "no image")
    engine = GenericEngine(loaded, pool, {}, image_transform)
    fmt, stack = prompt_format(loaded), decoder_stack(loaded.model)
    out = np.empty((len(queries), loaded.hidden_size), dtype=np.float32)
    groups = [[i for i, q in enumerate(queries) if (q[0] is None) == text_only]
              for text_only in (True, False)]
    for group in groups:
        for start in range(0, len(group), batch_size):
            rows = group[start : start + batch_size]
            items = []
            for i in rows:
                image, text = queries[i]
                prompt = fmt.render(loaded, conditions[i], text)
                picture = None if image is None else _image(image, image_transform)
                inputs = fmt.encode(loaded, prompt, picture)
                items.append({k: v for k, v in inputs.items() if k not in _DROPPED})
            batch = engine.collate(items)
            batch = {k: v.to(loaded.device) for k, v in batch.items() if k in engine.accepts}
            if "use_cache" in engine.accepts:
                batch["use_cache"] = False
            with torch.inference_mode():
                hidden = run_to_layer(stack, layer, lambda b=batch: loaded.model(**b))
                out[rows] = _pooled(hidden, batch["attention_mask"], pool).cpu().numpy()
    return out


def _pooled(hidden: Any, mask: Any, pool: str) -> Any:
    """``[B, d]`` float32: the last non-pad token of each row, or the mean over its tokens."""
    import torch

    if pool == "last":
        last = mask.shape[1] - 1 - mask.flip(1).argmax(1)
        return hidden[torch.arange(len(mask), device=mask.device), last].float()
    weights = mask.float()[..., None]
    return (hidden.float() * weights).sum(1) / weights.sum(1)
