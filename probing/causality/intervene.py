"""Interventions inside the forward pass: replace ``hidden_states[layer]`` and let the model run on.

:func:`edited` puts a hook at the place where ``hidden_states[layer]`` is computed in a model's
decoder stack (:func:`probing.extract.early_exit.decoder_stack`; the ``hidden_states``
convention: 0 = the first layer's input, ``i`` = the output of layer ``i``, the last = the final
norm's output where there is one) and replaces that tensor with ``edit(tensor)``; every later
layer, the final norm and the language-model head read the edited tensor. The hook runs before
any other hook there (``prepend``), so what the extraction hooks and transformers'
``output_hidden_states`` record at that index is the edited state. On Qwen3-VL the DeepStack
visual features are added after decoder layers 0-2 return, at image positions only: an edit of
``hidden_states[1..3]`` at image positions (``--positions prompt``) is followed by that addition,
as the stored states are.

An :class:`Edit` says what to do to one batch: :class:`Erase` applies an eraser at the last
prompt position (the last column: batches are left-padded) or at every position; :class:`Patch`
puts given states at the last prompt position, one source row per batch row.

Example:
    >>> import torch
    >>> from probing.extract.early_exit import DecoderStack
    >>> layers = torch.nn.ModuleList([torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)])
    >>> stack = DecoderStack(layers=layers, norm=None, name="toy")
    >>> def forward(x):
    ...     return layers[1](layers[0](x))
    >>> x = torch.ones(1, 3, 2)
    >>> with edited(stack, 1, lambda h: torch.zeros_like(h)):      # layer 0's output zeroed
    ...     y = forward(x)
    >>> torch.equal(y, layers[1](torch.zeros(1, 3, 2)))
    True
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from probing.causality.erasure import erase
from probing.extract.early_exit import DecoderStack

Tensor = torch.Tensor
EditFn = Callable[[Tensor], Tensor]


@contextlib.contextmanager
def edited(stack: DecoderStack, layer: int, edit: EditFn) -> Iterator[None]:
    """Within the block, every forward through ``stack`` has ``hidden_states[layer]`` (``[batch,
    tokens, d]``) replaced by ``edit(hidden_states[layer])``."""
    if not 0 <= layer < stack.num_states:
        raise ValueError(f"layer {layer} is out of range: the model has hidden states "
                         f"0..{stack.num_states - 1}")
    if layer == 0:
        def before(module: Any, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
            if args:
                return (edit(args[0]), *args[1:]), kwargs
            return args, {**kwargs, "hidden_states": edit(kwargs["hidden_states"])}

        handle = stack.layers[0].register_forward_pre_hook(before, with_kwargs=True,
                                                           prepend=True)
    else:
        def after(module: Any, args: tuple, output: Any) -> Any:
            if isinstance(output, tuple):
                return (edit(output[0]), *output[1:])
            return edit(output)

        last = layer == stack.num_states - 1 and stack.norm is not None
        module = stack.norm if last else stack.layers[layer - 1]
        handle = module.register_forward_hook(after, prepend=True)
    try:
        yield
    finally:
        handle.remove()


class Edit(Protocol):
    """An intervention at one ``hidden_states`` index; ``batch(rows)`` is the edit of one
    forward whose batch holds the run's items ``rows`` (their indices, in batch order)."""

    layer: int
    positions: str  # "last" or "prompt"

    def batch(self, rows: np.ndarray) -> EditFn:
        ...


def _at_last(hidden: Tensor, values: Tensor) -> Tensor:
    out = hidden.clone()
    out[:, -1] = values.to(out.dtype)
    return out


@dataclass
class Erase:
    """Apply ``eraser`` (a ``LeaceEraser`` on the model's device) at ``layer``: to the last
    prompt token (``positions="last"``) or to every token (``"prompt"``)."""

    layer: int
    eraser: Any
    positions: str = "last"

    def batch(self, rows: np.ndarray) -> EditFn:
        if self.positions == "prompt":
            return lambda hidden: erase(self.eraser, hidden)
        return lambda hidden: _at_last(hidden, erase(self.eraser, hidden[:, -1]))


@dataclass
class Patch:
    """Put ``sources[i]`` (``[items, d]``, on the model's device) at the last prompt token of
    item ``i`` at ``layer``: the interchange intervention."""

    layer: int
    sources: Tensor
    positions: str = "last"

    def batch(self, rows: np.ndarray) -> EditFn:
        values = self.sources[torch.as_tensor(rows, device=self.sources.device)]
        return lambda hidden: _at_last(hidden, values)
