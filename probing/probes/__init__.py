"""Linear (Eq. 4) and MLP probes, trained for many layers and seeds in one batched computation.

Two levels:

* ``fit_linear_stack`` / ``fit_mlp_stack`` train one independent probe per (layer, seed) at once.
  The states ``X`` are ``[L, N, d]`` (layers x samples x features), shared by the seeds; each seed
  has its own training rows (``train``: ``[S, N]`` bool) and, for the control task, its own labels
  (``y``: ``[N]`` or ``[S, N]``, integers ``0..K-1``); the hyper-parameters come as one settings
  object (``LinearSettings`` / ``MLPSettings``). They return a stack whose ``predict(X)`` gives
  ``[L, S, N]`` labels.
* ``LinearProbe`` / ``MLPProbe`` are scikit-learn estimators over the same code for one 2-D
  problem, so a probe drops into ``cross_val_score``, ``Pipeline``, ``clone``, ...

Modules by job: :mod:`~probing.probes.settings` (the hyper-parameters, no torch),
:mod:`~probing.probes.standardize` (per-seed training statistics),
:mod:`~probing.probes.batching` (problems leaving the batch once stopped),
:mod:`~probing.probes.lbfgs` (the batched solver), :mod:`~probing.probes.linear`,
:mod:`~probing.probes.mlp` and :mod:`~probing.probes.estimators`. The names below are imported on
first use, so the stage configs can nest the settings without loading torch or scikit-learn.

Example:
    >>> import numpy as np
    >>> from probing.probes import MLPProbe
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(200, 16)); y = (X[:, 0] > 0).astype(int)
    >>> probe = MLPProbe(hidden=16, max_epochs=20, random_state=0).fit(X[:150], y[:150])
    >>> probe.predict_proba(X[150:]).shape
    (50, 2)
"""

from __future__ import annotations

from affprobe.lazy import lazy_exports

#: Public name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    "LinearProbe": "probing.probes.estimators",
    "MLPProbe": "probing.probes.estimators",
    "LinearSettings": "probing.probes.settings",
    "MLPSettings": "probing.probes.settings",
    "LinearStack": "probing.probes.linear",
    "bf16_is_fast": "probing.probes.linear",
    "fit_linear_stack": "probing.probes.linear",
    "MLPStack": "probing.probes.mlp",
    "fit_mlp_stack": "probing.probes.mlp",
    "NonFiniteStates": "probing.probes.standardize",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
