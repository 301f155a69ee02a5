"""Decodable versus used: concept erasure and interchange interventions at every layer.

A linear probe shows that the affordance can be read from a layer, not that the model reads it
there. ``probe causal`` erases the affordance (LEACE) inside the forward pass at a layer, or
patches another instruction's state in, and reads what changes downstream, against erasing
random subspaces of the same rank. Modules by job:

* :mod:`~probing.causality.config`: :class:`CausalConfig`, the settings and flags;
* :mod:`~probing.causality.erasure`: the LEACE eraser (``concept-erasure``) and its random controls;
* :mod:`~probing.causality.intervene`: hooks that replace ``hidden_states[l]`` inside the forward;
* :mod:`~probing.causality.forward`: the store's model run with or without an edit, on its
  extraction path (the Qwen3-VL fast path or the generic one);
* :mod:`~probing.causality.tokens`: which next-token distribution is read (Psi0's FAST tokens);
* :mod:`~probing.causality.patching`: the pairs of the interchange intervention;
* :mod:`~probing.causality.readouts`: KL, total variation, top-1 change, intervals;
* :mod:`~probing.causality.plan`: what a run computes, from the config and the store alone;
* :mod:`~probing.causality.session`: the model loaded and run unedited, the store's probes;
* :mod:`~probing.causality.effects`: the chunks (LEACE, patching, the probe at a layer and seed);
* :mod:`~probing.causality.run`: :func:`~probing.causality.run.causal`, the whole run, resumable;
* :mod:`~probing.causality.outputs`: ``causal.csv``, the figure, the report section.

The whole run is ``probing.causal(config, out)`` (:func:`probing.causality.run.causal`).

Example:
    >>> import probing
    >>> config = probing.CausalConfig(store=str(tiny_store.path), layers="2", seeds=(41,),
    ...                               controls=2, methods=("patch",), device="cpu")
    >>> result = probing.causal(config, scratch / "patched", progress=False)
    >>> sorted(set(result.table["method"]))
    ['patch', 'probe']
"""

from __future__ import annotations

from affprobe.lazy import lazy_exports

#: Public name -> the module that defines it (imported on first use: ``probe --help`` and the
#: config stay light).
_EXPORTS: dict[str, str] = {
    "CausalConfig": "probing.causality.config",
    "CausalResult": "probing.causality.run",
    "plan_run": "probing.causality.plan",
    "causal": "probing.causality.run",
    "load_table": "probing.causality.outputs",
    "plot_causal": "probing.causality.outputs",
    "report_section": "probing.causality.outputs",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
