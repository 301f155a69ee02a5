"""Tab. 1 as the configs actually used: the settings each training run recorded in its ``run.json``.

One column per training run, one row per item of the paper's Tab. 1 (and the few a run adds:
the head, the seed, the trained parameters, the selected epoch).

Example:
    >>> table = table_settings({"tiny": [seg_run]})
    >>> table.header, table.rows[0]
    (['Setting', 'tiny, seed 42'], ['Optimizer', 'AdamW, lr 0.0001, wd 0.0001'])
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from affprobe.tables import Table
from segmentation.config import TrainConfig
from segmentation.run_config import read_run_config


@dataclass
class TrainingRun:
    """A training run folder, its config and the rest of its ``run.json``."""

    label: str
    folder: Path
    config: TrainConfig
    info: dict[str, Any]

    @property
    def name(self) -> str:
        """The run's column name: its label and seed."""
        return f"{self.label}, seed {self.config.seed}"


def read_trainings(trainings: Mapping[str, Sequence[str | os.PathLike[str]]]
                   ) -> list[TrainingRun]:
    """Every run folder of ``label -> [run_dir, ...]``, read (a bad folder is named)."""
    runs = []
    for label, folders in trainings.items():
        for folder in folders:
            config, info = read_run_config(folder)
            runs.append(TrainingRun(label, Path(folder), config, info))
    return runs


def _backbone(c: TrainConfig) -> str:
    if c.arch == "deeplabv3":
        init = (f"pretrained ({Path(c.deeplab_weights).name})" if c.deeplab_weights
                else "random init")
        return f"DeepLabV3-ResNet50, fully fine-tuned, {init}"
    taps = "/".join(map(str, c.taps))
    norm = "final LayerNorm on the taps" if c.tap_norm else "raw taps"
    return f"frozen {c.backbone}, taps {taps}, {norm}"


def _augmentation(c: TrainConfig) -> str:
    if not c.augment:
        return "none"
    a = c.augmentation
    return (f"joint: rotation ±{a.rotate_deg:g}°, flip p {a.flip_prob:g}, scale "
            f"{a.scale_min:g}-{a.scale_max:g}, shift ±{a.translate_frac:.0%}; colour "
            f"±{a.brightness:g}/{a.contrast:g}/{a.saturation:g}; normals turned with the image")


def _column(run: TrainingRun) -> list[str]:
    c, info = run.config, run.info
    frames = info.get("frames", {})
    maps_only = c.no_normals or c.arch != "dinov2-decoder"
    head = ("affordance maps only (lambda_n = lambda_s = 0)" if maps_only
            else f"affordance maps + normals (lambda_n {c.lambda_n:g}, lambda_s {c.lambda_s:g})")
    trained = info.get("trained_parameters")
    return [
        f"AdamW, lr {c.lr:g}, wd {c.weight_decay:g}",
        f"{c.warmup_epochs:g}-epoch warmup + cosine decay",
        f"{c.batch_size} / {c.epochs}",
        _backbone(c),
        head,
        f"{c.size}x{c.size} from the {c.crop}x{c.crop} centre crop",
        _augmentation(c),
        f"best val loss on a {c.val_fraction:.0%} carve-out (split seed {c.split_seed}; train "
        f"{frames.get('train', '?')} / val {frames.get('val', '?')})",
        str(c.seed),
        "?" if trained is None else f"{trained:,}",
        f"{info.get('best_epoch', '?')} of {info.get('epochs_done', '?')}",
    ]


ROWS = ("Optimizer", "LR schedule", "Batch / epochs", "Backbone", "Head", "Input",
        "Augmentation", "Selection", "Seed", "Trained parameters", "Selected epoch")


def table_settings(trainings: Mapping[str, Sequence[str | os.PathLike[str]]]
                   | Sequence[TrainingRun]) -> Table:
    """Tab. 1 of the given runs (``label -> [run_dir, ...]``, or runs already read)."""
    runs = read_trainings(trainings) if isinstance(trainings, Mapping) else list(trainings)
    columns = [_column(run) for run in runs]
    rows = [[name, *(column[i] for column in columns)] for i, name in enumerate(ROWS)]
    return Table(["Setting", *(run.name for run in runs)], rows,
                 "Tab. 1 style: training settings, as each run recorded them",
                 notes=["read from each training run's run.json (the config it was trained "
                        "with); every run uses the same data folder and test split"])
