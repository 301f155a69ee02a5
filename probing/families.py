"""Which Hugging Face checkpoints extraction runs, and how: the model kinds and their defaults.

A checkpoint's ``config.json`` decides its kind (:func:`model_kind`), from the ``model_type``
and transformers' own auto-class mappings:

* ``qwen3-vl``: ``qwen3_vl`` (Psi0, Qwen3-VL-2B, the tiny models), the prefix-cache fast path;
* ``vlm``: any other image-text-to-text model (``AutoModelForImageTextToText``: Qwen2-VL,
  Qwen2.5-VL, LLaVA, Idefics3/SmolVLM, PaliGemma, Gemma 3, ...), the generic path;
* ``encoder``: a text encoder with a masked-LM head (BERT, RoBERTa, MiniLM, ...), loaded with
  ``AutoModel``, text only;
* ``causal-lm``: a text-only decoder (``AutoModelForCausalLM``: GPT-2, Llama, Qwen2, ...).

A ``model_type`` outside those mappings runs only with ``trust_remote_code`` (an explicit
``--trust-remote-code``) and an ``auto_map`` naming one of the three auto classes.

Example:
    >>> model_kind({"model_type": "qwen2_vl"}), model_kind({"model_type": "bert"})
    ('vlm', 'encoder')
    >>> ENGINES["vlm"], default_conditions("encoder"), default_pool("encoder")
    ('generic', ('instruction_only',), 'mean')
    >>> model_kind({"model_type": "wav2vec2"})
    Traceback (most recent call last):
    ...
    ValueError: model_type 'wav2vec2' is not supported; extraction runs qwen3_vl (...), ...
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from probing.samples import CONDITIONS

#: The kinds of checkpoint extraction runs.
KINDS: tuple[str, ...] = ("qwen3-vl", "vlm", "causal-lm", "encoder")
#: Kinds whose inputs may show an image.
VISION_KINDS: tuple[str, ...] = ("qwen3-vl", "vlm")
#: The engine each kind runs on (the manifest's ``engine``).
ENGINES: dict[str, str] = {
    "qwen3-vl": "qwen3-vl-prefix-cache", "vlm": "generic", "causal-lm": "text", "encoder": "text",
}
#: The transformers auto class each kind loads with.
AUTO_CLASSES: dict[str, str] = {
    "qwen3-vl": "AutoModelForImageTextToText", "vlm": "AutoModelForImageTextToText",
    "causal-lm": "AutoModelForCausalLM", "encoder": "AutoModel",
}
SUPPORTED_TEXT = (
    "qwen3_vl (the prefix-cache fast path), image-text-to-text models "
    "(AutoModelForImageTextToText, e.g. qwen2_vl, qwen2_5_vl, llava, idefics3, smolvlm, "
    "paligemma, gemma3), causal LMs (AutoModelForCausalLM) and text encoders with a masked-LM "
    "head (AutoModel, e.g. bert)"
)


def _mappings() -> tuple[Any, Any, Any]:
    from transformers.models.auto.modeling_auto import (
        MODEL_FOR_CAUSAL_LM_MAPPING_NAMES,
        MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES,
        MODEL_FOR_MASKED_LM_MAPPING_NAMES,
    )

    return (MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES, MODEL_FOR_MASKED_LM_MAPPING_NAMES,
            MODEL_FOR_CAUSAL_LM_MAPPING_NAMES)


def model_kind(config: Mapping[str, Any], trust_remote_code: bool = False) -> str:
    """The kind of a checkpoint from its ``config.json`` (a dict); ``ValueError`` naming the
    model type and what is supported otherwise."""
    model_type = config.get("model_type")
    vlm, masked, causal = _mappings()
    if config.get("is_encoder_decoder"):
        pass  # an encoder-decoder has no single stack of hidden states to probe
    elif model_type == "qwen3_vl":
        return "qwen3-vl"
    elif model_type in vlm:
        return "vlm"
    elif model_type in masked and not config.get("is_decoder"):
        return "encoder"
    elif model_type in causal:
        return "causal-lm"
    else:
        auto_map = config.get("auto_map") or {}
        remote = [kind for kind in ("vlm", "causal-lm", "encoder")
                  if AUTO_CLASSES[kind] in auto_map]
        if remote and not trust_remote_code:
            raise ValueError(
                f"model_type {model_type!r} is not built into transformers: its config.json maps "
                f"{AUTO_CLASSES[remote[0]]} to code in the checkpoint folder "
                f"({auto_map[AUTO_CLASSES[remote[0]]]}); pass --trust-remote-code "
                "(trust_remote_code=True) to run that code, only for a checkpoint you trust"
            )
        if remote:
            return remote[0]
    raise ValueError(f"model_type {model_type!r} is not supported; extraction runs "
                     f"{SUPPORTED_TEXT}")


def default_conditions(kind: str) -> tuple[str, ...]:
    """The conditions extracted when none are given: the paper's three, or ``instruction_only``
    for a text-only model."""
    return CONDITIONS if kind in VISION_KINDS else ("instruction_only",)


def default_pool(kind: str) -> str:
    """The pooling used when none is given: the mean over the tokens for a text encoder (as
    sentence encoders are used), else the last token (the paper's)."""
    return "mean" if kind == "encoder" else "last"
