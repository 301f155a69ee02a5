"""Contact sheets of predictions: one row per image, like the paper's qualitative figure.

Columns: the input (with the isolation box, when there is one), the image the network saw when
the object was isolated, the Eq. (3) affordance map over the image, the predicted normals
(``(n + 1) / 2`` as RGB, black where there is none) and the grasp packets (each task's mask,
a ring at its contact point, the normal as an arrow; the packets' text below). Panels are
thumbnails at most :data:`MAX_SIDE` pixels wide or high.

Example:
    >>> import numpy as np
    >>> rgb = np.full((30, 40, 3), 90, np.uint8)
    >>> labels = np.zeros((30, 40), np.uint8); labels[10:20, 10:30] = 1
    >>> row = SheetRow("mug", rgb, None, None, labels, None, rgb, ["grasp: (20, 15)"])
    >>> fig = plot_contact_sheet([row])
    >>> [ax.get_title() for ax in fig.axes]
    ['input', 'affordances (Eq. 3)', 'normals', 'grasp packets']
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from affprobe.figures import new_figure, save_figure
from affprobe.taxonomy import AFFORDANCES
from segmentation.config import DEFAULT_TAU
from segmentation.overlay import render_overlay
from segmentation.palette import PALETTE, colorize_labels, colorize_normals

#: Largest side of a panel, pixels.
MAX_SIDE = 320
COLUMNS = (
    ("input", "input"),
    ("isolated", "isolated (network input)"),
    ("affordances", "affordances (Eq. 3)"),
    ("normals", "normals"),
    ("packets", "grasp packets"),
)


@dataclass
class SheetRow:
    """The panels of one image (uint8 arrays of one size) and its packets' text."""

    name: str
    image: np.ndarray  # the input, [H, W, 3]
    isolated: np.ndarray | None  # what the network saw, when the object was isolated
    box: tuple[float, float, float, float] | None  # the isolation box, in panel pixels
    labels: np.ndarray  # Eq. (3) label ids [H, W]
    normals: np.ndarray | None  # [H, W, 3]
    packets: np.ndarray  # the packet overlay, [H, W, 3]
    notes: list[str]


def packet_text(packet: Any) -> str:
    """One line for a grasp packet: contact pixel, normal, and the point or why it is missing."""
    if not packet.found:
        return f"{packet.task}: not found"
    text = f"{packet.task}: (u, v) = {packet.pixel}"
    if packet.normal is not None:
        text += ", n = (" + ", ".join(f"{x:+.2f}" for x in packet.normal) + ")"
    if packet.point is not None:
        text += ", p = (" + ", ".join(f"{x:.3f}" for x in packet.point) + ") m"
    else:
        text += ", 3-D point needs depth"
    return text


def _shrink(array: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    from PIL import Image

    if array.shape[1::-1] == size:
        return array
    resample = Image.Resampling.NEAREST if nearest else Image.Resampling.BILINEAR
    return np.asarray(Image.fromarray(array).resize(size, resample))


def sheet_row(name: str, rgb: np.ndarray, result: Any, overlay: np.ndarray | None = None,
              tau: float = DEFAULT_TAU, max_side: int = MAX_SIDE) -> SheetRow:
    """The panels of a :class:`segmentation.predict.PredictResult` of the image ``rgb``
    (``overlay``: its :func:`~segmentation.overlay.render_overlay`, drawn here when None)."""
    height, width = rgb.shape[:2]
    scale = min(1.0, max_side / max(height, width))
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    prediction, isolation = result.prediction, result.isolation
    if overlay is None:
        overlay = render_overlay(rgb, prediction, result.packets, result.intrinsics, tau)
    normals = None
    if prediction.normals is not None:
        normals = _shrink(colorize_normals(prediction.normals), size, nearest=True)
    box = None
    if isolation is not None and isolation.box is not None:
        sx, sy = size[0] / width, size[1] / height
        x0, y0, x1, y1 = isolation.box
        box = (x0 * sx, y0 * sy, x1 * sx, y1 * sy)
    return SheetRow(
        name=name,
        image=_shrink(np.asarray(rgb, np.uint8), size, nearest=False),
        isolated=None if isolation is None else _shrink(isolation.image, size, nearest=False),
        box=box,
        labels=_shrink(prediction.labels, size, nearest=True),
        normals=normals,
        packets=_shrink(overlay, size, nearest=False),
        notes=[packet_text(p) for p in result.packets] or ["no class above tau"],
    )


def _blend(rgb: np.ndarray, labels: np.ndarray) -> np.ndarray:
    out = rgb.astype(np.float32)
    mask = labels > 0
    out[mask] = 0.45 * out[mask] + 0.55 * colorize_labels(labels)[mask]
    return out.clip(0, 255).astype(np.uint8)


def plot_contact_sheet(rows: Sequence[SheetRow], *, axes: Any = None) -> Any:
    """One row per image (see the module); ``axes``: a rows x columns grid to draw into.

    The ``isolated`` column is shown when some row was isolated. Returns the ``Figure``.
    """
    from matplotlib.patches import Patch, Rectangle

    if not rows:
        raise ValueError("a contact sheet needs at least one row")
    isolated = any(row.isolated is not None for row in rows)
    columns = [(key, title) for key, title in COLUMNS if isolated or key != "isolated"]
    if axes is None:
        aspect = max(row.image.shape[0] / row.image.shape[1] for row in rows)
        fig, flat = new_figure(len(columns), len(rows), width=2.8,
                               height=2.8 * min(aspect, 2.0) + 0.45)
        fig.legend([Patch(color=np.array(PALETTE[c]) / 255) for c in range(1, 8)],
                   AFFORDANCES, loc="outside lower center", ncols=len(AFFORDANCES),
                   fontsize="small", frameon=False)
    else:
        flat = list(np.asarray(axes, dtype=object).ravel())
        if len(flat) != len(rows) * len(columns):
            raise ValueError(f"axes: expected {len(rows)} x {len(columns)} axes, got {len(flat)}")
        fig = flat[0].get_figure()
    grid = np.asarray(flat, dtype=object).reshape(len(rows), len(columns))
    for r, row in enumerate(rows):
        panels = {
            "input": row.image,
            "isolated": row.isolated if row.isolated is not None else row.image,
            "affordances": _blend(row.isolated if row.isolated is not None else row.image,
                                  row.labels),
            "normals": row.normals if row.normals is not None else np.zeros_like(row.image),
            "packets": row.packets,
        }
        for c, (key, title) in enumerate(columns):
            ax = grid[r, c]
            ax.imshow(panels[key], interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(title, fontsize="medium")
        grid[r, 0].set_ylabel(row.name, fontsize="small")
        if row.box is not None:
            x0, y0, x1, y1 = row.box
            grid[r, 0].add_patch(Rectangle((x0 - 0.5, y0 - 0.5), x1 - x0, y1 - y0, fill=False,
                                           edgecolor="white", linewidth=1.5))
        grid[r, -1].set_xlabel("\n".join(row.notes), fontsize="x-small", loc="left")
    return fig


class ContactSheet:
    """Pages ``contact_sheet_NN.png`` of ``rows_per_page`` rows, written as they fill up."""

    def __init__(self, folder: str | os.PathLike[str], rows_per_page: int = 8) -> None:
        self.folder, self.rows_per_page = Path(folder), rows_per_page
        self.rows: list[SheetRow] = []
        self.pages: list[Path] = []

    def add(self, name: str, rgb: np.ndarray, result: Any, overlay: np.ndarray) -> None:
        """Add the row of a prediction (``overlay``: its packet overlay of ``rgb``)."""
        self.rows.append(sheet_row(name, rgb, result, overlay))
        if len(self.rows) == self.rows_per_page:
            self._flush()

    def close(self) -> list[Path]:
        """Write the last, partial page; return every page written."""
        if self.rows:
            self._flush()
        return self.pages

    def _flush(self) -> None:
        path = self.folder / f"contact_sheet_{len(self.pages) + 1:02d}.png"
        self.pages.append(save_figure(plot_contact_sheet(self.rows), path))
        self.rows = []
