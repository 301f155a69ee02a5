"""Per-epoch metrics of a training run: the meter summed over a pass, and ``metrics.csv``.

``metrics.csv`` has one row per epoch: the learning rate, the train and validation losses and
their four parts, ``val_miou`` (the mean over classes of the set-level IoU of sigmoid > 0.5,
classes absent from both prediction and ground truth left out), ``val_normal_deg`` (the mean
angular error over the annotated region), the sample counts and the seconds taken.

Example:
    >>> rows = read_rows(seg_run / "metrics.csv")
    >>> list(rows[0])[:3], rows[0]["epoch"]
    (['epoch', 'lr', 'train_loss'], '1')
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import torch

from affprobe.distributed import DistContext
from affprobe.taxonomy import NUM_AFFORDANCES
from segmentation.targets import annotated_region

METRIC_COLUMNS = (
    "epoch",
    "lr",
    "train_loss",
    "train_wbce",
    "train_dice",
    "train_normal",
    "train_smooth",
    "val_loss",
    "val_wbce",
    "val_dice",
    "val_normal",
    "val_smooth",
    "val_miou",
    "val_normal_deg",
    "train_samples",
    "val_samples",
    "seconds",
)
_LOSS_PARTS = ("total", "wbce", "dice", "normal", "smooth")


class EpochMeter:
    """Sums for one pass: loss parts (sample-weighted), IoU counts and normal errors."""

    def __init__(self, device: torch.device) -> None:
        self.loss = torch.zeros(len(_LOSS_PARTS), dtype=torch.float64, device=device)
        self.inter = torch.zeros(NUM_AFFORDANCES, dtype=torch.float64, device=device)
        self.union = torch.zeros(NUM_AFFORDANCES, dtype=torch.float64, device=device)
        self.angle = torch.zeros(2, dtype=torch.float64, device=device)
        self.samples = torch.zeros(1, dtype=torch.float64, device=device)

    def add_loss(self, parts: dict[str, torch.Tensor], count: int) -> None:
        self.loss += torch.stack([parts[k].detach().double() for k in _LOSS_PARTS]) * count
        self.samples += count

    def add_predictions(self, outputs: dict[str, torch.Tensor | None], batch: dict) -> None:
        pred = outputs["logits"].detach() > 0
        target = batch["target"] > 0.5
        self.inter += (pred & target).sum(dim=(0, 2, 3)).double()
        self.union += (pred | target).sum(dim=(0, 2, 3)).double()
        normals = outputs.get("normals")
        if normals is not None:
            gt = batch["normals"]
            region = annotated_region(batch["target"]) & (gt.norm(dim=1) > 0.5)
            cos = (normals.detach().float() * gt).sum(dim=1).clamp(-1.0, 1.0)
            self.angle += torch.stack(
                [torch.rad2deg(torch.arccos(cos))[region].double().sum(), region.sum().double()]
            )

    def reduce(self, ctx: DistContext) -> None:
        """Sum every count over the processes (a collective: every rank calls it)."""
        for name in ("loss", "inter", "union", "angle", "samples"):
            setattr(self, name, ctx.all_reduce(getattr(self, name)))

    def row(self, prefix: str, with_predictions: bool) -> dict[str, float]:
        n = max(float(self.samples), 1.0)
        keys = ("loss", "wbce", "dice", "normal", "smooth")
        row = {f"{prefix}_{k}": float(v) / n for k, v in zip(keys, self.loss, strict=True)}
        row[f"{prefix}_samples"] = int(self.samples)
        if with_predictions:
            present = self.union > 0
            iou = self.inter[present] / self.union[present]
            row["val_miou"] = float(iou.mean()) if present.any() else float("nan")
            row["val_normal_deg"] = (
                float(self.angle[0] / self.angle[1]) if self.angle[1] > 0 else float("nan")
            )
        return row


def read_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a ``metrics.csv`` as written (text)."""
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def rows_text(rows: list[dict]) -> str:
    """The text of ``metrics.csv``: a row read back as text is written back unchanged."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=METRIC_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()
