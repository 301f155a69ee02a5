"""Prompt formats: how one input's text is written and tokenized for a model of any family.

Every format writes the messages of :func:`probing.samples.messages` (no system message; the
user turn holds the image, then the lower-cased instruction) the way its model expects them:

* ``chat-template``: the processor's (or, for a text-only model, the tokenizer's) own chat
  template with the generation prompt, tokenized without adding special tokens again (the
  template holds them), as ``apply_chat_template(tokenize=True)`` does;
* ``paligemma``: PaliGemma has no chat template; its processor takes ``"<image>" + text``,
  expands the image tokens and adds ``<bos>`` after them and ``"\\n"`` at the end. Without an
  image the same prefix is ``<bos>{instruction}\\n``, attended bidirectionally like PaliGemma's
  prompt prefix (``token_type_ids`` 0);
* ``plain``: a text-only model without a chat template sees the instruction alone, with its
  tokenizer's special tokens (BERT's ``[CLS] ... [SEP]``).

:func:`prompt_format` picks a model's: a format registered for its ``model_type``
(:data:`FORMAT_HOOKS`), else its chat template, else ``plain`` for a text-only model; a
vision-language model with neither is refused with one error.

Example:
    >>> fmt = prompt_format(tiny_loaded)
    >>> fmt.name, fmt.render(tiny_loaded, "instruction_only", "Prepare the tomato.")
    ('chat-template', '<|im_start|>user\\nprepare the tomato.<|im_end|>\\n<|im_start|>assistant\\n')
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from probing.families import VISION_KINDS
from probing.models import LoadedModel
from probing.samples import (
    INSTRUCTION_PLACEHOLDER,
    condition_has_image,
    condition_has_text,
    model_text,
    render_prompt,
)


@dataclass(frozen=True)
class PromptFormat:
    """How a model's inputs are written (:meth:`render`) and tokenized (:meth:`encode`).

    Attributes:
        name: what the manifest records (``prompt_format``).
        write: ``(loaded, condition, instruction or None) -> text`` for the processor.
        special_tokens: whether the tokenizer adds its special tokens to that text.
        text_encoder: ``(loaded, text) -> inputs`` for an input without an image, where the
            processor does not take one (PaliGemma's); None: the processor or tokenizer.
    """

    name: str
    write: Callable[[LoadedModel, str, str | None], str]
    special_tokens: bool
    text_encoder: Callable[[LoadedModel, str], Any] | None = None

    def render(self, loaded: LoadedModel, condition: str, text: str | None = None) -> str:
        """The text of one input under ``condition`` (``text``: the instruction as written)."""
        return self.write(loaded, condition, text)

    def templates(self, loaded: LoadedModel, conditions: Sequence[str]) -> dict[str, str]:
        """Each condition's text, ``{instruction}`` standing for the instruction."""
        return {c: self.render(loaded, c, INSTRUCTION_PLACEHOLDER) for c in conditions}

    def encode(self, loaded: LoadedModel, text: str, image: Any | None) -> Any:
        """The model inputs of one text (and image): batch 1, unpadded, as tensors."""
        if image is None and self.text_encoder is not None:
            return self.text_encoder(loaded, text)
        kwargs: dict[str, Any] = {"return_tensors": "pt", "add_special_tokens": self.special_tokens}
        if loaded.kind not in VISION_KINDS:
            return loaded.tokenizer([text], **kwargs)
        if image is not None:
            kwargs["images"] = [image]
        return loaded.processor(text=[text], **kwargs)


def _words(condition: str, text: str | None) -> str:
    """The instruction as the model sees it, or "" for a condition without one."""
    if not condition_has_text(condition):
        return ""
    if text is None:
        raise ValueError(f"condition {condition!r} needs an instruction")
    return model_text(text)


def _text_only(condition: str, text: str | None) -> str:
    if condition_has_image(condition):
        raise ValueError(f"condition {condition!r} shows an image; this model is text-only")
    return _words(condition, text)


def _chat(loaded: LoadedModel, condition: str, text: str | None) -> str:
    if loaded.kind in VISION_KINDS:
        return render_prompt(loaded.processor, condition, text)
    chat = [{"role": "user", "content": _text_only(condition, text)}]
    return loaded.tokenizer.apply_chat_template(chat, tokenize=False, add_generation_prompt=True)


def _plain(loaded: LoadedModel, condition: str, text: str | None) -> str:
    return _text_only(condition, text)


def _paligemma(loaded: LoadedModel, condition: str, text: str | None) -> str:
    words = _words(condition, text)
    if condition_has_image(condition):
        return loaded.processor.image_token + words
    return f"{loaded.tokenizer.bos_token}{words}\n"


def _paligemma_text(loaded: LoadedModel, text: str) -> Any:
    return loaded.tokenizer([text], add_special_tokens=False, return_token_type_ids=True,
                            return_tensors="pt")


CHAT_TEMPLATE = PromptFormat("chat-template", _chat, special_tokens=False)
PLAIN = PromptFormat("plain", _plain, special_tokens=True)
PALIGEMMA = PromptFormat("paligemma", _paligemma, special_tokens=True, text_encoder=_paligemma_text)
#: Formats for model types whose processor has no chat template.
FORMAT_HOOKS: dict[str, PromptFormat] = {"paligemma": PALIGEMMA}


def prompt_format(loaded: LoadedModel) -> PromptFormat:
    """The prompt format of a loaded model; ``ValueError`` for a vision-language model whose
    processor has no chat template and whose type has no registered format."""
    model_type = getattr(loaded.model.config, "model_type", None)
    if model_type in FORMAT_HOOKS:
        return FORMAT_HOOKS[model_type]
    if getattr(loaded.processor, "chat_template", None):
        return CHAT_TEMPLATE
    if loaded.kind not in VISION_KINDS:
        return PLAIN
    raise ValueError(
        f"{loaded.path}: the processor of model_type {model_type!r} has no chat template and no "
        f"prompt format is registered for it ({', '.join(FORMAT_HOOKS)}); save a chat template "
        "with its processor (chat_template.jinja)"
    )
