"""Decodable versus used: concept erasure and interchange interventions at every layer.

A linear probe shows that the affordance can be read from a layer, not that the model reads it
there. ``probe causal`` erases the affordance (LEACE) inside the forward pass at a layer, or
patches another instruction's state in, and reads what changes downstream, against erasing
random subspaces of the same rank. Modules by job:

* :mod:`~probing.causal.config`: :class:`CausalConfig`, the settings and flags;
* :mod:`~probing.causal.erasure`: the LEACE eraser (``concept-erasure``) and its random controls;
* :mod:`~probing.causal.intervene`: hooks that replace ``hidden_states[l]`` inside the forward;
* :mod:`~probing.causal.forward`: the store's model run with or without an edit, on its
  extraction path (the Qwen3-VL fast path or the generic one);
* :mod:`~probing.causal.tokens`: which next-token distribution is read (Psi0's FAST tokens);
* :mod:`~probing.causal.patching`: the pairs of the interchange intervention;
* :mod:`~probing.causal.readouts`: KL, total variation, top-1 change, intervals;
* :mod:`~probing.causal.plan`: what a run computes, from the config and the store alone;
* :mod:`~probing.causal.session`: the model loaded and run unedited, the store's probes;
* :mod:`~probing.causal.effects`: the chunks (LEACE, patching, the probe at a layer and seed);
* :mod:`~probing.causal.run`: :func:`~probing.causal.run.causal`, the whole run, resumable;
* :mod:`~probing.causal.outputs`: ``causal.csv``, the figure, the report section.

The package is also its main function: ``probing.causal(config, out)`` runs
:func:`probing.causal.run.causal`.

Example:
    >>> import probing
    >>> config = probing.CausalConfig(store=str(tiny_store.path), layers="2", seeds=(41,),
    ...                               controls=2, methods=("patch",), device="cpu")
    >>> result = probing.causal(config, scratch / "patched", progress=False)
    >>> sorted(set(result.table["method"]))
    ['patch', 'probe']
"""

from __future__ import annotations

import os
import sys
import types
from typing import Any

from affprobe.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first use: ``probe --help`` and the
#: config stay light).
_EXPORTS: dict[str, str] = {
    "CausalConfig": "probing.causal.config",
    "CausalResult": "probing.causal.run",
    "plan_run": "probing.causal.plan",
    "run_causal": "probing.causal.run",
    "load_table": "probing.causal.outputs",
    "plot_causal": "probing.causal.outputs",
    "report_section": "probing.causal.outputs",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


class _CallablePackage(types.ModuleType):
    """This package, callable: ``probing.causal(config, out, progress=True)``."""

    def __call__(self, config: Any, out: str | os.PathLike[str], *,
                 progress: bool = True) -> Any:
        return self.run_causal(config, out, progress=progress)


sys.modules[__name__].__class__ = _CallablePackage
#: The package itself, so that ``probing``'s lazy export of ``causal`` is this callable package
#: (the name the import system binds to ``probing.causal`` anyway).
causal = sys.modules[__name__]
