"""The engines: the Qwen3-VL fast path, and :func:`make_engine` choosing a model's engine.

:class:`StateEngine` computes pooled states of every layer for batches of Qwen3-VL inputs, in one
pass each.
One forward pass gives all layers (``hidden_states`` convention: 0 = the token embeddings, i =
output of decoder layer i, L = after the final norm). Forward hooks keep only the pooled slice of
each layer, and the language-model head never runs. The vision encoder runs once per image
(:meth:`StateEngine.encode_image`), the KV cache of the image prefix (everything up to the last
image token) once (:meth:`StateEngine.prefix`), and every text suffix that follows that image is
batched on it (:meth:`StateEngine.suffixes`); text-only inputs are left-padded batches
(:meth:`StateEngine.texts`). :class:`PrefixCacheEngine` runs it on units of work; every other
model runs on :class:`probing.extract.generic.GenericEngine`. Both implement
:class:`probing.extract.protocol.Engine` (``name``, ``prompt_format``, ``lengths(keys)``,
``templates(conditions)``, ``compute(unit, dtype, tick)``, ``close()``) and share its constructor
(:class:`~probing.extract.protocol.EngineBase`).

Example:
    >>> import torch
    >>> from probing.samples import render_prompt
    >>> engine = StateEngine(tiny_loaded)
    >>> prompt = render_prompt(tiny_loaded.processor, "instruction_only", "Prepare the tomato.")
    >>> ids = torch.tensor(tiny_loaded.processor.tokenizer(prompt)["input_ids"])
    >>> with torch.inference_mode():
    ...     states = engine.texts([ids])
    >>> states.shape                 # [batch, L+1, d], float32
    torch.Size([1, 5, 64])
    >>> engine.close()
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from probing.extract.generic import GenericEngine
from probing.extract.inputs import Inputs
from probing.extract.protocol import Engine, EngineBase, Unit
from probing.models import LoadedModel
from probing.samples import InputKey, render_templates
from probing.transforms import ImageTransform
from probing.vocab import check_pool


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
class Prefix:
    """The KV cache of one image prefix, its length and (mean pooling) its state sums."""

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
        self.loaded = loaded
        self.pool = check_pool(pool)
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

    def prefix(self, ids: Any, positions: Any, image: tuple[Any, list[Any]]) -> Prefix:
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
        return Prefix(kv=kv, length=ids.shape[1], sums=None if sums is None else sums[0])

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

    def _pooled(self, ids: Any, positions: Any, mask: Any, prefix: Prefix | None) -> Any:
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

    def suffixes(self, prefix: Prefix, items: Sequence[tuple[Any, Any]]) -> Any:
        """States ``[B, L+1, d]`` (float32) of text suffixes continuing one image prefix."""
        ids, positions, mask = self._pack(items, prefix.length)
        return self._pooled(ids, positions, mask, prefix)

    def texts(self, sequences: Sequence[Any]) -> Any:
        """States ``[B, L+1, d]`` (float32) of text-only inputs (``[n]`` token ids each)."""
        import torch

        items = [(s, torch.arange(len(s)).expand(3, -1)) for s in sequences]
        ids, positions, mask = self._pack(items, 0)
        return self._pooled(ids, positions, mask, None)


class PrefixCacheEngine(EngineBase):
    """The Qwen3-VL fast path on units of work: per image, the vision encoder and the prefix's
    KV cache once, its suffixes batched on them; text-only inputs in left-padded batches.
    Arguments as :class:`~probing.extract.protocol.EngineBase`'s."""

    prompt_format = "chat-template"

    def __init__(
        self,
        loaded: LoadedModel,
        pool: str,
        instructions: Mapping[str, Any],
        image_transform: ImageTransform,
    ):
        super().__init__(loaded, pool, instructions, image_transform)
        self.inputs = Inputs(loaded, instructions, image_transform)
        self.engine = StateEngine(loaded, pool)

    def close(self) -> None:
        self.engine.close()

    def lengths(self, keys: Sequence[InputKey]) -> list[int]:
        """Token counts for batching: a text input's, or an image input's suffix."""
        text = [k for k in keys if not k.image]
        image = [k for k in keys if k.image]
        lengths = dict(zip(text, [len(ids) for ids in self.inputs.text_ids(text)], strict=True))
        lengths.update(zip(image, self.inputs.suffix_lengths(image), strict=True))
        return [lengths[k] for k in keys]

    def templates(self, conditions: Sequence[str]) -> dict[str, str]:
        return render_templates(self.loaded.processor, conditions)

    def compute(self, unit: Unit, dtype: str, tick: Callable[[int], None]
                ) -> tuple[list[InputKey], np.ndarray]:
        """The states of one unit of work as ``(keys, [n, L+1, d] array)``."""
        import torch

        keys: list[InputKey] = [k for batch in unit.batches for k in batch]
        blocks = []
        engine = self.engine
        with torch.inference_mode():
            if unit.image is not None:
                prepared = self.inputs.image_inputs(unit.image, keys)
                image = engine.encode_image(prepared.pixel_values, prepared.grid_thw)
                prefix = engine.prefix(prepared.prefix_ids, prepared.prefix_positions, image)
                for batch in unit.batches:
                    blocks.append(engine.suffixes(prefix, [prepared.suffix[k] for k in batch]))
                    tick(len(batch))
            else:
                blocks.append(engine.texts(self.inputs.text_ids(keys)))
                tick(len(keys))
            states = torch.cat(blocks).cpu().numpy().astype(dtype, copy=False)
        return keys, states


def make_engine(
    loaded: LoadedModel,
    pool: str,
    instructions: Mapping[str, Any],
    image_transform: ImageTransform,
) -> Engine:
    """The engine of a loaded model: the prefix-cache fast path for Qwen3-VL, else the generic
    one (:attr:`probing.models.LoadedModel.engine`)."""
    if loaded.kind == "qwen3-vl":
        return PrefixCacheEngine(loaded, pool, instructions, image_transform)
    return GenericEngine(loaded, pool, instructions, image_transform)
