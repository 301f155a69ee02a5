"""Probing half: extract layer-wise states from a VLA, train probes, sweep layers, report.

The main verbs, for a notebook (imported on first use, so ``import probing`` stays light)::

    import probing
    store = probing.extract_store(probing.ExtractConfig(model="tiny", out="runs/tiny"))
    result = probing.sweep([store], "runs/sweep", probing.SweepConfig(probes=("linear",)))
    fig = probing.plot_accuracy_by_layer(result)        # a matplotlib Figure
    probing.report(result, "runs/report")               # REPORT.md, plots, tables

Example:
    >>> import probing
    >>> probing.open_store(tiny_store.path).states("full").shape       # [samples, L+1, d]
    (6, 5, 64)
    >>> result = probing.sweep([planted_store], None, probing.SweepConfig(
    ...     layers="1", seeds=(41,), bootstrap=0, permutations=0), progress=False)
    >>> full = result.summary.query("metric == 'accuracy' and condition == 'full'")
    >>> type(result).__name__, float(full["mean"].iloc[0])         # planted at layer 1
    ('SweepResult', 1.0)
"""

from __future__ import annotations

from affprobe.lazy import lazy_exports

#: Public name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    "open_store": "probing.store",
    "save_store": "probing.store",
    "Store": "probing.store",
    "extract_store": "probing.extract",
    "ExtractConfig": "probing.extract.config",
    "SweepConfig": "probing.config",
    "LinearSettings": "probing.probes.settings",
    "MLPSettings": "probing.probes.settings",
    "ReportConfig": "probing.config",
    "RunConfig": "probing.config",
    "RouterConfig": "probing.config",
    "sweep": "probing.layer_sweep",
    "SweepResult": "probing.results",
    "load_sweep": "probing.results",
    "report": "probing.reports",
    "run": "probing.pipeline",
    "demo": "probing.pipeline",
    "demo_config": "probing.pipeline",
    "plot_accuracy_by_layer": "probing.plots",
    "plot_delta_by_layer": "probing.plots",
    "Router": "probing.router",
    "fit_router": "probing.router",
    "load_router": "probing.router",
    "query_states": "probing.router",
    "causal": "probing.causality.run",
    "CausalConfig": "probing.causality.config",
    "LinearProbe": "probing.probes",
    "MLPProbe": "probing.probes",
    "load_model": "probing.models",
    "resolve_model": "probing.models",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
