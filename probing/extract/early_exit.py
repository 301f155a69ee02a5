"""The early exit: run a model's forward only up to one ``hidden_states`` entry, then stop.

:func:`decoder_stack` finds the language model's layer list (and its final norm) in any
supported Hugging Face model; :func:`run_to_layer` runs a forward with a hook at the place where
``hidden_states[layer]`` is computed (``hidden_states`` convention: 0 = the input of the first
layer, i = the output of layer i, the last = after the final norm where the model has one). The
hook keeps that tensor and raises a private exception, so the later layers, the final norm and
the language-model head never run; the vision tower, which runs before the decoder, runs whole.

Example:
    >>> import torch
    >>> stack = decoder_stack(tiny_loaded.model)
    >>> len(stack.layers), type(stack.norm).__name__
    (4, 'Qwen3VLTextRMSNorm')
    >>> ids = torch.tensor([[1, 2, 3]])
    >>> hidden = run_to_layer(stack, 2, lambda: tiny_loaded.model(input_ids=ids))
    >>> hidden.shape                                  # [batch, tokens, d]
    torch.Size([1, 3, 64])
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

#: Names of a decoder's final norm, next to its layer list (Llama/Qwen, GPT-2, Phi, Falcon...).
NORM_NAMES: tuple[str, ...] = ("norm", "ln_f", "final_layernorm", "final_layer_norm", "norm_f")


class _EarlyExit(Exception):
    """Raised by the hook once the wanted state is kept: it unwinds the rest of the forward."""


@dataclass
class DecoderStack:
    """A model's language-model layers and the norm after them (None: no final norm, as in
    BERT, where the last ``hidden_states`` entry is the last layer's output).

    ``num_states`` is ``len(layers) + 1``: the ``hidden_states`` entries the stack computes.
    """

    layers: Any
    norm: Any | None
    name: str

    @property
    def num_states(self) -> int:
        return len(self.layers) + 1


def decoder_stack(model: Any) -> DecoderStack:
    """The language model's layer list of ``model`` and its final norm.

    The layer list is the ``ModuleList`` of ``num_hidden_layers`` modules nearest to the input
    embeddings (``get_input_embeddings()``): searched below the embeddings' parent, then its
    parent, and so on, so a vision tower's blocks are never taken for the decoder's.
    """
    import torch

    n_layers = int(model.config.get_text_config().num_hidden_layers)
    names = {id(module): name for name, module in model.named_modules()}
    embeddings = names.get(id(model.get_input_embeddings()))
    lists = [(name, m) for name, m in model.named_modules()
             if isinstance(m, torch.nn.ModuleList) and len(m) == n_layers]
    if embeddings is not None and lists:
        parts = embeddings.split(".")[:-1]
        for depth in range(len(parts), -1, -1):
            root = ".".join(parts[:depth])
            found = [(name, m) for name, m in lists
                     if not root or name.startswith(root + ".")]
            if found:
                shallowest = min(name.count(".") for name, _ in found)
                found = [(name, m) for name, m in found if name.count(".") == shallowest]
                if len(found) == 1:
                    name, layers = found[0]
                    parent = model.get_submodule(name.rpartition(".")[0]) if "." in name else model
                    norm = next((getattr(parent, n) for n in NORM_NAMES
                                 if isinstance(getattr(parent, n, None), torch.nn.Module)), None)
                    return DecoderStack(layers=layers, norm=norm, name=name)
                break
    raise ValueError(
        f"{type(model).__name__}: cannot find its language model's {n_layers} layers (a "
        f"ModuleList next to the input embeddings); the early exit does not support this model"
    )


def _hidden(value: Any) -> Any:
    return value[0] if isinstance(value, tuple) else value


def run_to_layer(stack: DecoderStack, layer: int, forward: Callable[[], Any]) -> Any:
    """``hidden_states[layer]`` (``[batch, tokens, d]``) of the forward that ``forward()`` runs,
    stopped right after it is computed.

    ``layer`` 0 is the first layer's input (caught before that layer runs); ``i`` the output of
    layer ``i``; the last (``stack.num_states - 1``) the final norm's output, or the last layer's
    where the model has no final norm.
    """
    if not 0 <= layer < stack.num_states:
        raise ValueError(f"layer {layer} is out of range: the model has hidden states "
                         f"0..{stack.num_states - 1}")
    kept: list[Any] = []

    def keep(hidden: Any) -> None:
        kept.append(hidden)
        raise _EarlyExit

    if layer == 0:
        handle = stack.layers[0].register_forward_pre_hook(
            lambda module, args, kwargs: keep(args[0] if args else kwargs["hidden_states"]),
            with_kwargs=True,
        )
    else:
        last = layer == stack.num_states - 1 and stack.norm is not None
        module = stack.norm if last else stack.layers[layer - 1]
        handle = module.register_forward_hook(lambda module, args, output: keep(_hidden(output)))
    try:
        forward()
    except _EarlyExit:
        pass
    finally:
        handle.remove()
    if not kept:
        raise RuntimeError(f"the forward finished without computing hidden state {layer} "
                           f"of {stack.name}")
    return kept[0]
