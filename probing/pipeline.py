"""The whole probing protocol in one call: extract two models, sweep, report.

``run(RunConfig(model="psi0", control="qwen3-vl-2b", out="runs/paper"))`` is the paper's
protocol (Sec. 4.4, 7.1) for a machine with a GPU and both checkpoints; ``demo()`` runs the same
pipeline offline on two small random models (``tiny`` and ``tiny-control``) and the synthetic
image set, on a laptop CPU in a few minutes. Layout of ``out``::

    out/stores/<model>/   activation stores (probing.store format)
    out/sweep/            results.csv, summary.csv, delta.csv, run.json
    out/REPORT.md         plots, tables (out/tables/), run.json with this run's config

Everything is validated first: a bad setting, or a layer outside a model's range (read from its
``config.json``), fails before any extraction.

Example:
    >>> config = demo_config("reports/demo")
    >>> config.model, config.control, config.sweep.probes, config.sweep.seeds
    ('tiny', 'tiny-control', ('linear', 'mlp'), (41, 42, 43))
    >>> run(RunConfig(model="psi0", control="qwen3-vl-2b", out="runs/paper"))  # doctest: +SKIP
    PosixPath('runs/paper/REPORT.md')
"""

from __future__ import annotations

import dataclasses
import os
import re
from dataclasses import asdict
from pathlib import Path

from probing.config import ExtractConfig, ReportConfig, RunConfig, SweepConfig, parse_layers
from probing.models import ResolvedModel, num_hidden_states, resolve_model

DEMO_NOTE = (
    "Demo on two small *random* Qwen3-VL models (`tiny`, with `tiny-control` as its control) "
    "and synthetic images. It shows the pipeline end to end; its numbers say nothing about "
    "Psi0 or Qwen3-VL-2B."
)


def store_name(model: str) -> str:
    """A folder name for a model given as registry name, path or hub id."""
    name = Path(model).expanduser().name if Path(model).expanduser().is_dir() else model
    return re.sub(r"[^A-Za-z0-9._-]+", "--", name).strip("-") or "model"


def _check_layers(config: SweepConfig, resolved: ResolvedModel) -> None:
    """Every probe's layers exist in the model (``config.json`` alone: no weights are read)."""
    n_states = num_hidden_states(resolved.path)
    for probe in config.probes:
        parse_layers(config.layer_spec(probe), n_states, f"model {resolved.name!r}")


def run(config: RunConfig, *, progress: bool = True) -> Path:
    """Extract every model's store, sweep them together and write the report.

    Extraction resumes compatible partial stores, so an interrupted run continues. Returns the
    path of ``REPORT.md``.
    """
    from probing.extract import extract_store
    from probing.layer_sweep import sweep
    from probing.reports import report

    config.validate()
    out = Path(config.out)
    models = []
    for model, checkpoint in config.models():
        resolved = resolve_model(model, checkpoint, config.extract.allow_download)
        _check_layers(config.sweep, resolved)
        extract = dataclasses.replace(
            config.extract, model=model, checkpoint=checkpoint,
            out=str(out / "stores" / store_name(model)),
        )
        models.append((extract, resolved))
    stores = [
        extract_store(extract, resolved=resolved, progress=progress) for extract, resolved in models
    ]
    result = sweep(stores, out / "sweep", config.sweep, progress=progress)
    return report(result, out, config.report, pipeline=asdict(config))


def demo_config(out: str | os.PathLike[str] = "reports/demo") -> RunConfig:
    """The demo: ``tiny`` vs ``tiny-control`` on the synthetic images, every default condition,
    linear and MLP probes on all layers, on CPU in float32."""
    return RunConfig(
        model="tiny",
        control="tiny-control",
        out=str(out),
        extract=ExtractConfig(dtype="float32", device="cpu"),
        sweep=SweepConfig(probes=("linear", "mlp"), device="cpu"),
        report=ReportConfig(note=DEMO_NOTE),
    )


def demo(
    out: str | os.PathLike[str] = "reports/demo",
    *,
    config: RunConfig | None = None,
    progress: bool = True,
) -> Path:
    """Run the demo (``demo_config(out)`` unless ``config`` is given); returns REPORT.md."""
    return run(config or demo_config(out), progress=progress)
