"""The whole probing protocol in one call: extract two models, sweep, report.

``run(RunConfig(model="psi0", control="qwen3-vl-2b", out="runs/paper"))`` is the paper's
protocol (Sec. 4.4, 7.1) for a machine with a GPU and both checkpoints; ``demo()`` runs the same
pipeline offline on two small random models (``tiny`` and ``tiny-control``) and the synthetic
image set, on a laptop CPU in a few minutes. Layout of ``out``::

    out/stores/<model>/   activation stores (probing.store format)
    out/sweep/            results.csv, summary.csv, delta.csv, run.json
    out/REPORT.md         plots, tables (out/tables/), run.json with this run's config

Example:
    >>> from probing.pipeline import demo
    >>> demo("reports/demo")  # doctest: +SKIP
    PosixPath('reports/demo/REPORT.md')
"""

from __future__ import annotations

import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from probing.report import report
from probing.store import CONDITIONS
from probing.sweep import MLPSettings, SweepConfig, check_config, sweep

DEMO_NOTE = (
    "Demo on two small *random* Qwen3-VL models (`tiny`, with `tiny-control` as its control) "
    "and synthetic images. It shows the pipeline end to end; its numbers say nothing about "
    "Psi0 or Qwen3-VL-2B."
)


@dataclass
class RunConfig:
    """Everything ``run`` does; written into the report's ``run.json``.

    Attributes:
        model: the model probed (registry name, checkpoint folder or hub id).
        control: the control model sharing its backbone (None: the model alone).
        out: the output folder.
        checkpoint, control_checkpoint: local folders to read the models from.
        images: a UMD-layout folder (None: the embedded synthetic set).
        per_category: images per category (4 in the paper).
        conditions, dtype, device, batch_size, pool, allow_download: extraction settings
            (see ``probing.extract.extract_store``).
        sweep: the sweep settings.
    """

    model: str
    control: str | None
    out: str
    checkpoint: str | None = None
    control_checkpoint: str | None = None
    images: str | None = None
    per_category: int = 4
    conditions: tuple[str, ...] = CONDITIONS
    dtype: str = "auto"
    device: str = "auto"
    batch_size: int = 8
    pool: str = "last"
    allow_download: bool = False
    sweep: SweepConfig = field(
        default_factory=lambda: SweepConfig(probes=("linear", "mlp"), device="auto")
    )


def store_name(model: str) -> str:
    """A folder name for a model given as registry name, path or hub id."""
    name = Path(model).expanduser().name if Path(model).expanduser().is_dir() else model
    return re.sub(r"[^A-Za-z0-9._-]+", "--", name).strip("-") or "model"


def run(config: RunConfig, *, note: str | None = None, progress: bool = True) -> Path:
    """Extract every model's store, sweep them together and write the report.

    Extraction resumes compatible partial stores, so an interrupted run continues. Returns the
    path of ``REPORT.md``.
    """
    from probing.extract import extract_store

    check_config(config.sweep)
    models = [(config.model, config.checkpoint)]
    if config.control is not None:
        if config.control == config.model:
            raise ValueError(f"the control model must differ from the model ({config.model!r})")
        models.append((config.control, config.control_checkpoint))
    out = Path(config.out)
    stores = []
    for model, checkpoint in models:
        stores.append(
            extract_store(
                model,
                out / "stores" / store_name(model),
                conditions=config.conditions,
                images=config.images,
                per_category=config.per_category,
                checkpoint=checkpoint,
                dtype=config.dtype,
                device=config.device,
                batch_size=config.batch_size,
                pool=config.pool,
                allow_download=config.allow_download,
                progress=progress,
            )
        )
    sweep(stores, out / "sweep", config.sweep, progress=progress)
    return report([out / "sweep"], out, note=note, pipeline=asdict(config))


def demo_config(
    out: str | os.PathLike[str] = "reports/demo",
    *,
    per_category: int = 4,
    seeds: tuple[int, ...] = (41, 42, 43),
    mlp: MLPSettings | None = None,
    bootstrap: int = 1000,
    permutations: int = 1000,
) -> RunConfig:
    """The demo's config: ``tiny`` vs ``tiny-control``, all conditions, linear + MLP, all layers.

    The keyword arguments exist to shrink the demo (tests); the defaults are the demo.
    """
    return RunConfig(
        model="tiny",
        control="tiny-control",
        out=str(out),
        per_category=per_category,
        conditions=CONDITIONS,
        dtype="float32",
        device="cpu",
        sweep=SweepConfig(
            layers="all",
            probes=("linear", "mlp"),
            seeds=seeds,
            split="phrase",
            bootstrap=bootstrap,
            permutations=permutations,
            device="cpu",
            mlp=mlp or MLPSettings(),
        ),
    )


def demo(
    out: str | os.PathLike[str] = "reports/demo",
    *,
    config: RunConfig | None = None,
    progress: bool = True,
) -> Path:
    """Run the demo (``demo_config(out)`` unless ``config`` is given); returns REPORT.md."""
    return run(config or demo_config(out), note=DEMO_NOTE, progress=progress)
