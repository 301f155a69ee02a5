"""Shared prefixes for the generic engine: the tokens every input of a unit starts with, run once.

The inputs of one image start alike: the chat template's head, then the image tokens, up to
where the instruction begins (the ``full`` template's text before ``{instruction}``); text-only
inputs start with the ``instruction_only`` template's head. :class:`PrefixSharing` runs such a
prefix once (the vision tower included) and keeps its key-value cache (a transformers
``DynamicCache``) and, for mean pooling, the sum of its states at every layer; the rest of each
input (its suffix) then runs in batches on that cache, the cache expanded over the batch
without a copy. A causal decoder's states of the prefix tokens do not depend on what follows
them, so each suffix token's state is the one a whole-prompt forward gives it:

* pooling: ``last`` is the suffix's last token; ``mean`` adds the prefix's sums to the suffix's
  and divides by the whole prompt's length;
* suffixes are padded on the right, after the prefix, with no attention mask: the padding
  follows every real token, so none attends to it, and the cache index of every real token is
  its position in the prompt (a sliding-window layer's window counts cache indices);
* positions continue the prefix's: its length plus the model's first position, or, for M-RoPE
  (Qwen2-VL, Qwen2.5-VL), one past the largest of the prefix's 3-D positions
  (``get_rope_index``), the rule by which text after an image is numbered;
* the prefix is token-exact (:func:`shared_length`): the head is tokenized with the image by the
  processor, and an input shares the leading tokens its own encoding has in common with it,
  every image token (and every token of a non-text type) among them, with the same pixels and
  grids. The unit's prefix is the shortest such run over its inputs; an input sharing none runs
  whole in the plain batched forward, never on a prefix that is not its own. Each input is still
  encoded by the processor, the image's processing done once per unit
  (:func:`remembered_image`).

Models whose prefix is not causal run without one (:func:`shares_prefix`): an encoder (BERT
attends both ways) and PaliGemma, whose prefix-LM attends bidirectionally over the image and the
instruction together. Gemma 3 attends bidirectionally only inside an image's tokens, which the
prefix holds whole.

Example:
    >>> import torch
    >>> head = {"input_ids": torch.tensor([[5, 6, 7]])}
    >>> shared_length(head, {"input_ids": torch.tensor([[5, 6, 8, 9]])}, image_token=None)
    2
    >>> shared_length(head, {"input_ids": torch.tensor([[5, 6, 4, 9]])}, image_token=4)
    0

    The first input's third token is not the head's (a merge across the boundary): it shares
    two tokens; the second has an image token after those two, so it shares none.
"""

from __future__ import annotations

import contextlib
import copy
import inspect
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from probing.models import LoadedModel

#: Model types whose prompt prefix attends to the instruction: PaliGemma's prefix-LM attends
#: bidirectionally over the image tokens and the instruction.
BIDIRECTIONAL_PREFIX: tuple[str, ...] = ("paligemma",)
#: Sequence fields that mark a token's modality (0: text).
TYPE_FIELDS: tuple[str, ...] = ("token_type_ids", "mm_token_type_ids")
#: Fields padded along the sequence; every other processor output (pixels, grids, tile masks)
#: belongs to the image and is concatenated.
SEQUENCE_FIELDS: tuple[str, ...] = ("input_ids", "attention_mask", *TYPE_FIELDS)
#: What ``get_rope_index`` must take for the prefix's 3-D positions.
_ROPE_ARGUMENTS = {"input_ids", "mm_token_type_ids", "image_grid_thw", "attention_mask"}


def cache_argument(accepts: Collection[str]) -> str | None:
    """The name a model's ``forward`` takes its key-value cache by, or None."""
    return next((name for name in ("cache", "past_key_values") if name in accepts), None)


def shares_prefix(loaded: LoadedModel, accepts: Collection[str]) -> bool:
    """Whether the inputs of ``loaded`` may run on a shared prefix: a decoder with a cache
    whose prefix attends causally (not an encoder, not :data:`BIDIRECTIONAL_PREFIX`), and whose
    3-D positions, if any, ``get_rope_index`` gives from the processor's fields."""
    model = loaded.model
    if loaded.kind == "encoder" or cache_argument(accepts) is None:
        return False
    if getattr(model.config, "model_type", None) in BIDIRECTIONAL_PREFIX:
        return False
    rope = getattr(getattr(model, "model", None), "get_rope_index", None)
    return rope is None or _ROPE_ARGUMENTS <= set(inspect.signature(rope).parameters)


def image_token_id(config: Any) -> int | None:
    """The id of the token a model scatters image features into, if it has one."""
    for name in ("image_token_id", "image_token_index"):
        value = getattr(config, name, None)
        if isinstance(value, int):
            return value
    return None


def shared_length(head: Mapping[str, Any], item: Mapping[str, Any], image_token: int | None
                  ) -> int:
    """How many leading tokens of one input (``item``: its processor encoding, batch 1) a
    prefix made from ``head`` (the head's encoding) gives exactly; 0 for none.

    The tokens in common, leaving the input at least one of its own; none when a token after
    them is an image token or of another type than text, or when the input's pixels, grids or
    other per-image fields differ from the head's.
    """
    import torch

    ids, start = item["input_ids"][0], head["input_ids"][0]
    n = min(len(ids) - 1, len(start))
    length = int((ids[:n] == start[:n]).int().cumprod(0).sum()) if n > 0 else 0
    if length == 0:
        return 0
    if image_token is not None and bool((ids[length:] == image_token).any()):
        return 0
    if any(bool(item[name][0, length:].any()) for name in TYPE_FIELDS if name in item):
        return 0
    extra = {name for name in head if name not in SEQUENCE_FIELDS}
    if extra != {name for name in item if name not in SEQUENCE_FIELDS}:
        return 0
    return length if all(torch.equal(head[name], item[name]) for name in extra) else 0


class _Remembered:
    """An image processor answering repeated calls on one image (the same object, the same
    arguments) with a deep copy of its first answer (a processor may pop fields from it)."""

    def __init__(self, real: Any, image: Any):
        self._real, self._image = real, image
        self._memo: tuple[dict[str, Any], Any] | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._real, name)

    def __call__(self, images: Any, *args: Any, **kwargs: Any) -> Any:
        flat = images
        while isinstance(flat, (list, tuple)) and len(flat) == 1:
            flat = flat[0]
        if args or flat is not self._image:
            return self._real(images, *args, **kwargs)
        if self._memo is None or not _same(self._memo[0], kwargs):
            self._memo = (dict(kwargs), self._real(images, **kwargs))
        return copy.deepcopy(self._memo[1])


def _same(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    try:
        return bool(a == b)
    except (TypeError, ValueError, RuntimeError):  # values without a plain equality
        return False


@contextlib.contextmanager
def remembered_image(processor: Any, image: Any) -> Iterator[None]:
    """Within the block, the processor's image processor runs once on ``image`` (a PIL image)
    however many texts show it: what it gives depends on the image alone, and the processor
    then expands and tokenizes each text as it always does."""
    real = getattr(processor, "image_processor", None)
    if image is None or real is None:
        yield
        return
    processor.image_processor = _Remembered(real, image)
    try:
        yield
    finally:
        processor.image_processor = real


@dataclass
class SharedPrefix:
    """One prefix, run: its cache, its length, the first position of a suffix token and (mean
    pooling) the sums of its states ``[L+1, d]``."""

    cache: Any
    length: int
    next_position: int
    sums: Any | None


def _expand(cache: Any, batch: int) -> Any:
    """A cache of ``batch`` rows viewing the one-row ``cache`` (a suffix's forward appends to
    the copy's layers by concatenation, leaving the prefix's tensors as they are)."""
    twin = copy.copy(cache)
    twin.layers = [copy.copy(layer) for layer in cache.layers]
    for layer in twin.layers:
        if layer.is_initialized:
            layer.keys = layer.keys.expand(batch, -1, -1, -1)
            layer.values = layer.values.expand(batch, -1, -1, -1)
    return twin


class PrefixSharing:
    """Runs prefixes (:meth:`prefix`) and the suffixes that continue them (:meth:`suffixes`).

    Args:
        loaded: the model (:func:`shares_prefix` true of it).
        pool: ``"last"`` or ``"mean"``.
        accepts: the parameters of the model's ``forward``.
        first_position: the position of a prompt's first token (0; PaliGemma's 1).
        pad_id: the id padding a suffix on the right.
    """

    def __init__(self, loaded: LoadedModel, pool: str, accepts: Collection[str],
                 first_position: int, pad_id: int):
        self.loaded = loaded
        self.pool = pool
        self.accepts = set(accepts)
        self.first_position = first_position
        self.pad_id = pad_id
        self.cache_name = cache_argument(accepts)
        self.rope = getattr(getattr(loaded.model, "model", None), "get_rope_index", None)

    def _forward(self, inputs: dict[str, Any]) -> Any:
        import torch

        device = self.loaded.device
        inputs = {k: v.to(device) if k != self.cache_name else v
                  for k, v in inputs.items() if k in self.accepts}
        if "logits_to_keep" in self.accepts:
            inputs["logits_to_keep"] = 1
        with torch.inference_mode():
            out = self.loaded.model(**inputs, use_cache=True, output_hidden_states=True,
                                    return_dict=True)
        if len(out.hidden_states) != self.loaded.num_layers:
            raise RuntimeError(
                f"{self.loaded.path}: the model returned {len(out.hidden_states)} hidden states, "
                f"its config describes {self.loaded.num_layers}"
            )
        return out

    def _positions(self, inputs: Mapping[str, Any], length: int) -> tuple[Any, int]:
        """The prefix's ``position_ids`` and the position of the first token after it."""
        import torch

        if self.rope is not None and "image_grid_thw" in inputs:
            positions, _ = self.rope(
                input_ids=inputs["input_ids"], mm_token_type_ids=inputs["mm_token_type_ids"],
                image_grid_thw=inputs["image_grid_thw"], attention_mask=inputs["attention_mask"],
            )
            return positions, int(positions.max()) + 1
        first = self.first_position
        return torch.arange(first, first + length)[None], first + length

    def prefix(self, head: Mapping[str, Any], length: int) -> SharedPrefix | None:
        """Run the first ``length`` tokens of ``head`` (a processor encoding, batch 1) with its
        image; None when the model's cache is not one a batch can share (not a
        ``DynamicCache`` of dynamic layers)."""
        import torch
        from transformers import DynamicCache
        from transformers.cache_utils import DynamicLayer

        inputs = {name: value[:, :length] if name in SEQUENCE_FIELDS else value
                  for name, value in head.items()}
        positions, after = self._positions(inputs, length)
        if "position_ids" in self.accepts:
            inputs["position_ids"] = positions
        out = self._forward(inputs)
        cache = getattr(out, self.cache_name, None)
        if not isinstance(cache, DynamicCache) or not all(
            isinstance(layer, DynamicLayer) for layer in cache.layers
        ):
            return None
        sums = None
        if self.pool == "mean":
            sums = torch.stack([h[0].float().sum(0) for h in out.hidden_states])
        return SharedPrefix(cache, length, after, sums)

    def suffixes(self, prefix: SharedPrefix, items: Sequence[Any]) -> Any:
        """States ``[B, L+1, d]`` (float32) of inputs continuing ``prefix``: ``items`` are their
        token ids after it (``[n]`` each, n >= 1)."""
        import torch

        batch, width, start = len(items), max(len(s) for s in items), prefix.length
        ids = torch.full((batch, width), self.pad_id, dtype=torch.long)
        for row, suffix in enumerate(items):
            ids[row, : len(suffix)] = suffix
        # no attention mask: the padding follows every real token, which attends causally
        inputs: dict[str, Any] = {"input_ids": ids}
        if "position_ids" in self.accepts:
            inputs["position_ids"] = (prefix.next_position + torch.arange(width)).expand(batch, -1)
        inputs[self.cache_name] = _expand(prefix.cache, batch)
        hidden = self._forward(inputs).hidden_states
        device = hidden[0].device
        counts = torch.tensor([len(s) for s in items], device=device)
        if self.pool == "last":
            rows = torch.arange(batch, device=device)
            return torch.stack([h[rows, counts - 1].float() for h in hidden], dim=1)
        weights = (torch.arange(width, device=device) < counts[:, None]).float()[..., None]
        sums = torch.stack([(h.float() * weights).sum(1) for h in hidden], dim=1)
        return (sums + prefix.sums[None]) / (counts + start).float()[:, None, None]
