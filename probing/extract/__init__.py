"""Extraction: the pooled state of every layer for every sample and condition, into a store.

The data flow, one module each:

* :mod:`probing.samples` assembles the protocol (instructions x images x conditions) and the
  unique model inputs it needs: one per image for ``image_only``, one per instruction for
  ``instruction_only``, one per sample for ``full`` and ``mismatched``;
* :mod:`~probing.extract.inputs` renders and tokenizes those inputs as the processor does, split
  into the image prefix and a text suffix with their 3-D (M-RoPE) positions;
* :mod:`~probing.extract.plan` groups them into units of work (one image with all its suffixes,
  or one batch of text), each written to a chunk file, and checks what the store folder already
  holds (resume, compatibility);
* :mod:`~probing.extract.engine` runs the model: for Qwen3-VL, vision once per image, the KV
  cache of its prefix once, the suffixes batched on it, hooks keeping one pooled slice per
  layer; :mod:`~probing.extract.generic` runs any other image-text or text-only checkpoint on
  left-padded batches of whole inputs, with the prompt formats of
  :mod:`~probing.extract.formats`;
* :mod:`~probing.extract.orchestrator` (:func:`extract_store`) ties them together, under
  ``torchrun`` too, and assembles the store (:mod:`probing.store`) from the chunks, as
  :mod:`~probing.extract.config`'s :class:`~probing.extract.config.ExtractConfig` says.

The engines' contract is :mod:`~probing.extract.protocol`: the ``Engine`` protocol both
engines implement, their shared constructor, and the ``Unit`` of work they compute.

Single queries (the router's input, :mod:`probing.router`) go through
:mod:`~probing.extract.query`, which builds prompts exactly as the store does and stops the
forward after one layer (:mod:`~probing.extract.early_exit`).
"""

from probing.extract.orchestrator import extract_store

__all__ = ["extract_store"]
