"""The generic engine: pooled states of every layer for any supported Hugging Face model.

Each unique input is computed once (the sample protocol dedupes them, so ``image_only`` runs
once per image and ``instruction_only`` once per instruction), with ``output_hidden_states=True``
(the Hugging Face ``hidden_states`` convention: 0 = the token embeddings, i = output of decoder
layer i, the last after the final norm where the model has one) and the language-model head on
the last position only. Each input is written in the model's prompt format
(:mod:`probing.extract.formats`) and encoded by its processor (or tokenizer) alone, batch 1 and
unpadded, exactly as a per-sample forward would see it.

Where the model's prompt prefix attends causally (:func:`probing.extract.prefix.shares_prefix`),
the inputs of a unit share the tokens they start with (:meth:`GenericEngine.shared`): the image's
vision tower and prompt prefix run once, their suffixes in batches on its cache
(:class:`probing.extract.prefix.PrefixSharing`). Every other input, of every other model, runs
whole: the inputs of one image (or a batch of text-only inputs) as one batch, one forward pass
assembled here:

* sequence fields (``input_ids``, ``attention_mask``, ``token_type_ids``, ``mm_token_type_ids``)
  are padded on the left for a decoder (so the last prompt token is the last column) and on the
  right for an encoder (whose absolute positions start at 0 for every row); every other field
  (pixels, grids, tile masks) is concatenated along its first axis, as the processor batches it;
* positions: a decoder's ``position_ids`` count the row's own tokens from the model's first
  position (0; PaliGemma's 1), so padding shifts nothing; an M-RoPE model (Qwen2-VL,
  Qwen2.5-VL: ``get_rope_index``) computes its 3-D positions from the attention mask itself
  when an image is shown;
* pooling reads the attention mask: the last non-pad token, or the mean over the non-pad
  tokens (every prompt token, image tokens included, as on the Qwen3-VL path).

Example:
    >>> from probing.samples import InputKey
    >>> from probing.transforms import PRESETS
    >>> engine = GenericEngine(tiny_loaded, "last", {i.id: i for i in tiny_instructions},
    ...                        PRESETS["native"])
    >>> keys = [InputKey("", i.id) for i in tiny_instructions[:3]]
    >>> engine.states(keys).shape                     # [batch, L+1, d], float32
    torch.Size([3, 5, 64])
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from affprobe.images import open_rgb
from probing.extract.formats import prompt_format
from probing.extract.prefix import (
    SEQUENCE_FIELDS,
    PrefixSharing,
    SharedPrefix,
    image_token_id,
    remembered_image,
    shared_length,
    shares_prefix,
)
from probing.extract.protocol import EngineBase, Unit
from probing.models import LoadedModel
from probing.samples import INSTRUCTION_PLACEHOLDER, InputKey
from probing.transforms import ImageTransform, apply_image_transform

#: The first position id of model types that do not count from 0.
FIRST_POSITION: dict[str, int] = {"paligemma": 1}
_DROPPED = ("labels",)


class GenericEngine(EngineBase):
    """Pooled states ``[B, L+1, d]`` (float32) of batches of inputs of a loaded model (any
    supported kind); arguments as :class:`~probing.extract.protocol.EngineBase`'s."""

    def __init__(
        self,
        loaded: LoadedModel,
        pool: str,
        instructions: Mapping[str, Any],
        image_transform: ImageTransform,
    ):
        super().__init__(loaded, pool, instructions, image_transform)
        self.format = prompt_format(loaded)
        self.prompt_format = self.format.name
        model = loaded.model
        model_type = getattr(model.config, "model_type", None)
        self.left = loaded.kind != "encoder"
        self.first_position = FIRST_POSITION.get(model_type, 0)
        self.mrope = hasattr(getattr(model, "model", None), "get_rope_index")
        self.accepts = set(inspect.signature(model.forward).parameters)
        tokenizer = loaded.tokenizer
        pad = tokenizer.pad_token_id
        self.pad_id = int(pad if pad is not None else tokenizer.eos_token_id or 0)
        self._image: tuple[str, Any] = ("", None)
        self.sharing = (PrefixSharing(loaded, pool, self.accepts, self.first_position, self.pad_id)
                        if shares_prefix(loaded, self.accepts) else None)
        self.image_token = image_token_id(model.config)
        self._text_prefixes: dict[int, SharedPrefix] = {}

    def prompt(self, key: InputKey) -> str:
        text = self.instructions[key.instruction].text if key.instruction else None
        return self.format.render(self.loaded, key.condition, text)

    def templates(self, conditions: Sequence[str]) -> dict[str, str]:
        """The manifest's ``templates``: each condition's text in the model's prompt format."""
        return self.format.templates(self.loaded, conditions)

    def lengths(self, keys: Sequence[InputKey]) -> list[int]:
        """Token counts of the inputs' texts (before image tokens are expanded), for batching."""
        texts = [self.prompt(k) for k in keys]
        return [len(ids) for ids in self.loaded.tokenizer(texts)["input_ids"]] if texts else []

    def _load(self, path: str) -> Any:
        if self._image[0] != path:
            image = apply_image_transform(open_rgb(path), self.image_transform)
            self._image = (path, image)
        return self._image[1]

    def encode(self, key: InputKey) -> dict[str, Any]:
        """One input's model inputs as the processor gives them: batch 1, unpadded."""
        image = self._load(key.image) if key.image else None
        inputs = self.format.encode(self.loaded, self.prompt(key), image)
        return {k: v for k, v in inputs.items() if k not in _DROPPED}

    def collate(self, items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        """One batch of :meth:`encode` outputs: sequence fields padded (left for a decoder),
        the rest concatenated; with the decoder's ``position_ids``."""
        import torch

        width = max(item["input_ids"].shape[1] for item in items)
        batch: dict[str, Any] = {}
        for name in items[0]:
            values = [item[name] for item in items]
            if name not in SEQUENCE_FIELDS:
                batch[name] = torch.cat(values)
                continue
            fill = self.pad_id if name == "input_ids" else 0
            padded = torch.full((len(values), width), fill, dtype=values[0].dtype)
            for row, value in enumerate(values):
                n = value.shape[1]
                if self.left:
                    padded[row, width - n :] = value[0]
                else:
                    padded[row, :n] = value[0]
            batch[name] = padded
        mask = batch["attention_mask"]
        images = any(name not in SEQUENCE_FIELDS for name in batch)
        if self.left and "position_ids" in self.accepts and not (self.mrope and images):
            batch["position_ids"] = (mask.cumsum(1) - 1).clamp(min=0) + self.first_position
        return batch

    def _pool(self, mask: Any) -> Callable[[Any], Any]:
        import torch

        if self.pool == "last":
            width = mask.shape[1]
            last = width - 1 - mask.flip(1).argmax(1)  # the last non-pad column of each row
            rows = torch.arange(mask.shape[0], device=mask.device)
            return lambda h: h[rows, last].float()
        weights = mask.float()[..., None]
        return lambda h: (h.float() * weights).sum(1) / weights.sum(1)

    def states(self, keys: Sequence[InputKey]) -> Any:
        """States ``[B, L+1, d]`` (float32) of one batch of inputs, in one forward pass."""
        import torch

        batch = self.collate([self.encode(k) for k in keys])
        device = self.loaded.device
        batch = {k: v.to(device) for k, v in batch.items() if k in self.accepts}
        for name, value in (("use_cache", False), ("logits_to_keep", 1)):
            if name in self.accepts:
                batch[name] = value
        with torch.inference_mode():
            out = self.loaded.model(**batch, output_hidden_states=True, return_dict=True)
        hidden = out.hidden_states
        if len(hidden) != self.loaded.num_layers:
            raise RuntimeError(
                f"{self.loaded.path}: the model returned {len(hidden)} hidden states, its config "
                f"describes {self.loaded.num_layers}"
            )
        reduce = self._pool(batch["attention_mask"])
        return torch.stack([reduce(h) for h in hidden], dim=1)

    def head(self, image: str | None) -> str:
        """The text every input of a unit starts with: the ``full`` template's (with an image)
        or the ``instruction_only`` template's text before the instruction."""
        condition = "full" if image else "instruction_only"
        template = self.format.render(self.loaded, condition, INSTRUCTION_PLACEHOLDER)
        return template.split(INSTRUCTION_PLACEHOLDER)[0]

    def shared(self, unit: Unit) -> tuple[SharedPrefix, dict[InputKey, Any]] | None:
        """The prefix the inputs of ``unit`` share and each sharing input's token ids after it
        (:mod:`probing.extract.prefix`); None when no input shares one."""
        if self.sharing is None:
            return None
        text = self.head(unit.image)
        if not text:
            return None
        image = self._load(unit.image) if unit.image else None
        found = {}
        with remembered_image(self.loaded.processor, image):
            head = {k: v for k, v in self.format.encode(self.loaded, text, image).items()
                    if k not in _DROPPED}
            for key in (k for batch in unit.batches for k in batch):
                ids = self.encode(key)
                length = shared_length(head, ids, self.image_token)
                if length:
                    found[key] = (length, ids["input_ids"][0])
        if not found:
            return None
        length = min(n for n, _ in found.values())
        prefix = self._text_prefixes.get(length) if image is None else None
        if prefix is None:
            prefix = self.sharing.prefix(head, length)
            if prefix is None:
                return None
            if image is None:
                self._text_prefixes[length] = prefix
        return prefix, {key: ids[length:] for key, (_, ids) in found.items()}

    def _on_prefix(self, batch: Sequence[InputKey], prefix: SharedPrefix,
                   suffixes: Mapping[InputKey, Any]) -> Any:
        """States ``[B, L+1, d]`` of one batch: its inputs sharing the prefix on it, the others
        in the plain batched forward."""
        import torch

        rows: dict[InputKey, Any] = {}
        on = [k for k in batch if k in suffixes]
        off = [k for k in batch if k not in suffixes]
        if on:
            rows.update(zip(on, self.sharing.suffixes(prefix, [suffixes[k] for k in on]),
                            strict=True))
        if off:
            rows.update(zip(off, self.states(off), strict=True))
        return torch.stack([rows[k] for k in batch])

    def compute(self, unit: Unit, dtype: str, tick: Callable[[int], None]
                ) -> tuple[list[InputKey], np.ndarray]:
        """The states of one unit of work, batch by batch, as ``(keys, [n, L+1, d] array)``:
        on the unit's shared prefix where the model allows one, else whole."""
        import torch

        shared = self.shared(unit)
        keys: list[InputKey] = []
        blocks = []
        for batch in unit.batches:
            blocks.append(self.states(batch) if shared is None else self._on_prefix(batch, *shared))
            keys += batch
            tick(len(batch))
        return keys, torch.cat(blocks).cpu().numpy().astype(dtype, copy=False)
