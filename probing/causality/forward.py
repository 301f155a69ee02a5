"""Forward passes of a store's model, with or without an intervention: states and next tokens.

:class:`Runner` runs a loaded model (:func:`probing.models.load_model`) over model inputs
(:class:`probing.samples.InputKey`, written and encoded as the store's) on the store's own
extraction path, with an optional :class:`~probing.causality.intervene.Edit` in place:

* Qwen3-VL (the fast path, :class:`probing.extract.engine.PrefixCacheEngine`): per image, the
  vision encoder and the image prefix's KV cache once, the text suffixes batched on it; the
  prefix is edited only with ``positions="prompt"`` (the last prompt token is in the suffix);
  the next-token logits are the language-model head applied to ``hidden_states[L]`` at the last
  token, as the model computes them;
* every other decoder (the generic path, :class:`probing.extract.generic.GenericEngine`): the
  inputs of one image, or a batch of text inputs, left-padded in one forward pass with
  ``output_hidden_states=True``; the logits are the model's own at the last position.

Items are batched as the extraction batches them (grouped by image, sorted by token length,
``batch_size`` per pass). Each run gives the last-token state of every layer ``[n, L+1, d]``,
and, against reference log-probabilities (e.g. the unedited run's), the per-item next-token
shifts (:func:`probing.causality.readouts.next_token_shift`); the log-probabilities themselves are
kept on request.

Example:
    >>> from probing.samples import InputKey
    >>> from probing.transforms import PRESETS
    >>> texts = {i.id: i for i in tiny_instructions}
    >>> runner = Runner(tiny_loaded, PRESETS["native"], texts, batch_size=4)
    >>> keys = [InputKey(str(tiny_images["bowl"][0]), tiny_instructions[0].id)]
    >>> plain = runner.run(keys, keep_logprobs=True)
    >>> plain.states.shape, plain.logprobs.shape[0]                # [n, L+1, d], [n, V]
    ((1, 5, 64), 1)
    >>> again = runner.run(keys, references={"plain": plain.logprobs})
    >>> float(again.shifts["plain"]["kl"][0])
    0.0
    >>> runner.close()
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from probing.causality.intervene import Edit, edited
from probing.causality.readouts import SHIFTS, log_probs, next_token_shift
from probing.extract.early_exit import decoder_stack
from probing.extract.engine import PrefixCacheEngine
from probing.extract.generic import GenericEngine
from probing.models import LoadedModel
from probing.samples import InputKey
from probing.transforms import ImageTransform

Tensor = torch.Tensor


@dataclass
class RunOutput:
    """One run over ``n`` items: ``states`` ``[n, L+1, d]`` float32 (the last prompt token of
    every ``hidden_states`` entry), ``logprobs`` ``[n, V']`` (when kept), and ``shifts[name]``:
    the per-item :data:`~probing.causality.readouts.SHIFTS` against each reference."""

    states: np.ndarray
    logprobs: Tensor | None = None
    shifts: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


class Runner:
    """Runs a loaded model on items, with or without an edit (see the module).

    Args:
        loaded: the model; a text encoder has no next-token distribution and is refused.
        transform: the store's image transform.
        instructions: instruction id -> an object with ``.text``.
        batch_size: inputs per forward pass.
        vocab: the token ids whose distribution is read (None: the whole vocabulary).
    """

    def __init__(self, loaded: LoadedModel, transform: ImageTransform,
                 instructions: Mapping[str, Any], batch_size: int,
                 vocab: Tensor | None = None):
        if loaded.kind == "encoder":
            raise ValueError(f"model {loaded.name!r} is a text encoder ({loaded.kind}): it has no "
                             "next-token distribution to intervene on; probe causal runs "
                             "decoders (Qwen3-VL, other vision-language models, causal LMs)")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.loaded, self.batch_size, self.vocab = loaded, batch_size, vocab
        self.stack = decoder_stack(loaded.model)
        self.fast = loaded.kind == "qwen3-vl"
        engine_class = PrefixCacheEngine if self.fast else GenericEngine
        self.engine = engine_class(loaded, "last", instructions, transform)

    def close(self) -> None:
        self.engine.close()

    def batches(self, keys: Sequence[InputKey]) -> list[tuple[str, list[np.ndarray]]]:
        """``(image, [item indices per batch])``: items grouped by image ("" for text-only
        inputs), sorted by token length, ``batch_size`` per batch."""
        unique = list(dict.fromkeys(keys))
        lengths = dict(zip(unique, self.engine.lengths(unique), strict=True))
        groups: dict[str, list[int]] = {}
        for i, key in enumerate(keys):
            groups.setdefault(key.image, []).append(i)
        out = []
        for image, items in groups.items():
            items = sorted(items, key=lambda i: (lengths[keys[i]], i))
            size = self.batch_size
            out.append((image, [np.array(items[j:j + size]) for j in range(0, len(items), size)]))
        return out

    def run(self, keys: Sequence[InputKey], edit: Edit | None = None, *,
            references: Mapping[str, Tensor] | None = None, keep_logprobs: bool = False,
            tick: Callable[[int], None] | None = None) -> RunOutput:
        """One pass over ``keys`` (repeats allowed) with ``edit`` in place.

        ``references`` maps a name to log-probabilities ``[n, V']`` aligned with ``keys``; the
        output's ``shifts[name]`` compares each item's next-token distribution with its row.
        """
        n = len(keys)
        states = np.zeros((n, self.loaded.num_layers, self.loaded.hidden_size), np.float32)
        kept: Tensor | None = None
        shifts = {name: {s: np.zeros(n) for s in SHIFTS} for name in references or {}}
        with torch.inference_mode():
            for image, batches in self.batches(keys):
                for rows, batch_states, logits in self._image(image, keys, batches, edit):
                    states[rows] = batch_states.cpu().numpy()
                    logp = log_probs(logits, self.vocab).cpu()
                    if keep_logprobs:
                        if kept is None:
                            kept = torch.zeros(n, logp.shape[1])
                        kept[torch.as_tensor(rows)] = logp
                    for name, reference in (references or {}).items():
                        found = next_token_shift(reference[torch.as_tensor(rows)], logp)
                        for s in SHIFTS:
                            shifts[name][s][rows] = found[s]
                    if tick is not None:
                        tick(len(rows))
        return RunOutput(states, kept, shifts)

    @contextlib.contextmanager
    def _editing(self, edit: Edit | None, rows: np.ndarray | None) -> Iterator[None]:
        """``edit`` of the batch ``rows`` in place (None rows: a shared image prefix, edited
        only when the edit covers every prompt position)."""
        if edit is None or (rows is None and edit.positions != "prompt"):
            yield
            return
        every = np.zeros(0, dtype=np.int64) if rows is None else rows
        with edited(self.stack, edit.layer, edit.batch(every)):
            yield

    def _image(self, image: str, keys: Sequence[InputKey], batches: list[np.ndarray],
               edit: Edit | None) -> Iterator[tuple[np.ndarray, Tensor, Tensor]]:
        """``(rows, states [b, L+1, d], logits [b, V])`` of each batch showing ``image``."""
        if not self.fast:
            for rows in batches:
                yield rows, *self._generic(keys, rows, edit)
            return
        engine, inputs = self.engine.engine, self.engine.inputs
        head = self.loaded.model.get_output_embeddings()
        prefix = None
        if image:
            unique = list(dict.fromkeys(keys[i] for rows in batches for i in rows))
            prepared = inputs.image_inputs(image, unique)
            features = engine.encode_image(prepared.pixel_values, prepared.grid_thw)
            with self._editing(edit, None):
                prefix = engine.prefix(prepared.prefix_ids, prepared.prefix_positions, features)
        for rows in batches:
            with self._editing(edit, rows):
                if prefix is None:
                    states = engine.texts(inputs.text_ids([keys[i] for i in rows]))
                else:
                    states = engine.suffixes(prefix, [prepared.suffix[keys[i]] for i in rows])
            # the model's own logits: its head on the final norm's output at the last token
            logits = head(states[:, -1].to(head.weight.dtype))
            yield rows, states.float(), logits

    def _generic(self, keys: Sequence[InputKey], rows: np.ndarray,
                 edit: Edit | None) -> tuple[Tensor, Tensor]:
        engine = self.engine
        batch = engine.collate([engine.encode(keys[i]) for i in rows])
        device = self.loaded.device
        batch = {k: v.to(device) for k, v in batch.items() if k in engine.accepts}
        for name, value in (("use_cache", False), ("logits_to_keep", 1)):
            if name in engine.accepts:
                batch[name] = value
        with self._editing(edit, rows):
            out = self.loaded.model(**batch, output_hidden_states=True, return_dict=True)
        # left padding: the last prompt token is the last column of every row
        states = torch.stack([h[:, -1] for h in out.hidden_states], dim=1).float()
        return states, out.logits[:, -1]
