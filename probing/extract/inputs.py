"""Inputs: images, prompts rendered and tokenized the way the processor does, 3-D positions.

Every image goes through the run's image transform first (which the caller names:
:func:`probing.transforms.apply_image_transform`). Every input showing an image is split into the
image prefix (every token up to the last image token, shared by all inputs of that image) and
a text suffix, each with its M-RoPE positions sliced from the full sequence's. The token ids and
pixels are checked once per run against the processor's own.

Example:
    >>> from probing.samples import InputKey
    >>> image = str(tiny_images["bowl"][0])
    >>> open_rgb(image).size
    (640, 480)
    >>> from probing.transforms import PRESETS
    >>> inputs = Inputs(tiny_loaded, {i.id: i for i in tiny_instructions}, PRESETS["native"])
    >>> key = InputKey(image, tiny_instructions[0].id)                  # a bowl instruction
    >>> prepared = inputs.image_inputs(image, [key])
    >>> int((prepared.prefix_ids == inputs.image_token_id).sum())      # 640x480: 48 tokens
    48
    >>> ids, positions = prepared.suffix[key]
    >>> positions.shape == (3, len(ids)), len(ids) == inputs.suffix_lengths([key])[0]
    (True, True)
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from affprobe.images import open_rgb
from probing.models import LoadedModel
from probing.samples import InputKey, render_prompt
from probing.transforms import ImageTransform, apply_image_transform


@dataclass
class ImageInputs:
    """Token ids and 3-D positions of every input that shows one image."""

    pixel_values: Any
    grid_thw: Any
    prefix_ids: Any
    prefix_positions: Any
    suffix: dict[InputKey, tuple[Any, Any]] = field(default_factory=dict)


class Inputs:
    """Renders prompts and tokenizes them the way the processor does; images go through
    ``image_transform`` first."""

    def __init__(
        self,
        loaded: LoadedModel,
        instructions: Mapping[str, Any],
        image_transform: ImageTransform,
    ):
        self.image_transform = image_transform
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
        return render_prompt(self.processor, key.condition, text)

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

    def image_inputs(self, path: str, keys: Sequence[InputKey]) -> ImageInputs:
        """Process one image and split each of its inputs into the shared prefix and a suffix."""
        import torch

        image = apply_image_transform(open_rgb(path), self.image_transform)
        pixels = self.processor.image_processor(images=[image], return_tensors="pt")
        grid = pixels["image_grid_thw"]
        count = int(grid[0].prod()) // self.merge**2
        prompts = [self._prompt(k) for k in keys]
        expanded = [p.replace(self.image_token, self.image_token * count) for p in prompts]
        if not self._checked:
            self._check_against_processor(prompts[0], image, expanded[0], pixels)
        out = ImageInputs(pixels["pixel_values"], grid, None, None)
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


def check_images(paths: Sequence[str | os.PathLike[str]]) -> None:
    """Open every image once, so a missing or corrupt file fails before any model loads."""
    for path in paths:
        open_rgb(path)
