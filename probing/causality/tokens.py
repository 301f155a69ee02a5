"""Which next-token distribution an intervention is read on: Psi0's FAST action tokens, or all.

Psi0's VLM predicts FAST action tokens: its training code (``FastActionTokenizer`` in
``src/psi/tokenizer/fast_action_tokenizer.py`` of physical-superintelligence-lab/Psi0) adds the
2048 tokens ``<|a_0|>`` ... ``<|a_2047|>`` to the base Qwen3-VL tokenizer (``add_tokens``, so
their ids follow the base tokenizer's last id in order), then ``<|action_start|>`` and
``<|action_end|>``, and resizes the embeddings (``pad_to_multiple_of=192``). In pretraining the
action tokens follow ``assistant\\n``, so the last prompt position predicts the first action
token. :func:`fast_action_ids` finds those ids: by name in the model's tokenizer when it knows
them; for a Psi0 registry folder whose tokenizer is the base model's (a folder without tokenizer
files), as the 2048 ids from the base tokenizer's length on, where ``add_tokens`` put them
(checked against the size of the model's output layer). The distribution read over them is
renormalised (conditional on an action token). Psi0's flow-matching action expert (which reads
the whole last-layer sequence) is not loaded: this readout is the VLM's own action-token head.

Example:
    >>> vocab, record = vocab_ids(tiny_loaded, "auto")
    >>> vocab is None, record["kind"]                    # the tiny model has no action tokens
    (True, 'all')
"""

from __future__ import annotations

from typing import Any

import torch

from probing.models import REGISTRY, LoadedModel

#: The number of FAST action bins (tokens ``<|a_0|>`` ... ``<|a_2047|>``).
FAST_BINS = 2048
#: The Hugging Face repository of the Psi0 registry models.
PSI0_SOURCE = "USC-PSI-Lab/psi-model"
ACTION_EXPERT_NOTE = (
    "Psi0's flow-matching action expert (which reads the whole last-layer sequence) is not "
    "loaded: the next-token readout is the VLM's own action-token head at the last prompt "
    "position")


def fast_token_names() -> list[str]:
    return [f"<|a_{i}|>" for i in range(FAST_BINS)]


def _output_rows(loaded: LoadedModel) -> int:
    return int(loaded.model.get_output_embeddings().weight.shape[0])


def fast_action_ids(loaded: LoadedModel) -> tuple[torch.Tensor, str] | None:
    """``(ids, how they were found)`` of the FAST action tokens of ``loaded``, or None."""
    tokenizer = loaded.tokenizer
    vocab = tokenizer.get_vocab()
    names = fast_token_names()
    if all(name in vocab for name in names):
        return torch.tensor([vocab[n] for n in names]), "by name in the model's tokenizer"
    spec = REGISTRY.get(loaded.name)
    if spec is None or spec.source != PSI0_SOURCE:
        return None
    start = len(tokenizer)
    if start + FAST_BINS > _output_rows(loaded):
        raise ValueError(
            f"{loaded.path}: its tokenizer ({loaded.processor_path}) does not name the FAST "
            f"action tokens, and the {FAST_BINS} ids after it ({start}..{start + FAST_BINS - 1}) "
            f"exceed the output layer's {_output_rows(loaded)} rows; give the checkpoint's own "
            "tokenizer files, or --vocab all")
    how = (f"inferred: the {FAST_BINS} ids from the base tokenizer's length ({start}) on, where "
           "Psi0's add_tokens put them (the folder's tokenizer does not name them)")
    return torch.arange(start, start + FAST_BINS), how


def vocab_ids(loaded: LoadedModel, choice: str) -> tuple[torch.Tensor | None, dict[str, Any]]:
    """The token ids read (None: the whole vocabulary) for ``--vocab`` ``choice`` (``auto``,
    ``all``, ``fast``), and what ``run.json`` records of them."""
    if choice == "all":
        return None, {"kind": "all", "size": _output_rows(loaded)}
    found = fast_action_ids(loaded)
    if found is None:
        if choice == "fast":
            raise ValueError(f"model {loaded.name!r} ({loaded.path}) has no FAST action tokens "
                             f"(its tokenizer does not name {fast_token_names()[0]} ...); use "
                             "--vocab all or auto")
        return None, {"kind": "all", "size": _output_rows(loaded)}
    ids, how = found
    return ids, {"kind": "fast", "size": len(ids), "first": int(ids[0]), "last": int(ids[-1]),
                 "found": how, "note": ACTION_EXPERT_NOTE}
