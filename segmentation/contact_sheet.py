"""Contact sheets of predictions: one row per image, like the paper's qualitative figure.

Columns: the input (with the isolation box, when there is one), the image the network saw when
the object was isolated, the Eq. (3) affordance map over the image, the predicted normals
(``(n + 1) / 2`` as RGB, black where there is none) and the grasp packets (each packet's mask,
a ring at its contact point, the normal as an arrow; the packets' text below). Panels are
thumbnails of :data:`MAX_SIDE` pixels on their long side (small images upscaled, nearest
neighbour).

Nothing is clipped: every panel fits a cell :data:`CELL_WIDTH` inches wide and at most
:data:`MAX_CELL_HEIGHT` high (a tall strip is scaled down to it), each row is as tall as its
own image needs, a page ends before :data:`MAX_PAGE_HEIGHT` inches, the packets' text and the
image's name are wrapped to their cell, and the column titles and the legend sit inside the
page (constrained layout).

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

from affprobe.figures import save_figure
from affprobe.taxonomy import AFFORDANCES
from segmentation.config import DEFAULT_TAU
from segmentation.overlay import render_overlay
from segmentation.palette import PALETTE, colorize_labels, colorize_normals

#: The long side of a panel, pixels.
MAX_SIDE = 320
#: A panel's cell: its width and largest height, inches (a strip is scaled down to fit).
CELL_WIDTH = 2.8
MAX_CELL_HEIGHT = 3.5
#: The tallest page, inches: a page holds fewer than ``rows_per_page`` rows of tall images.
MAX_PAGE_HEIGHT = 24.0
#: What the layout's padding takes from a cell's width, inches (captions wrap to the rest), the
#: space between rows, and the heights of the column titles and of the legend.
_PADDING = 0.2
_ROW_GAP = 0.15
_TITLES = 0.45
_LEGEND = 0.45
#: The packets' text under the last panel, points.
CAPTION_POINTS = 7.0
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


def packet_text(packet: Any, point_note: str | None = None) -> str:
    """One line for a grasp packet: contact pixel, normal, and the point or why it is missing
    (``point_note``: why a packet found with depth has none)."""
    if not packet.found:
        return f"{packet.task}: not found"
    text = f"{packet.task}: (u, v) = {packet.pixel}"
    if packet.normal is not None:
        text += ", n = (" + ", ".join(f"{x:+.2f}" for x in packet.normal) + ")"
    if packet.point is not None:
        text += ", p = (" + ", ".join(f"{x:.3f}" for x in packet.point) + ") m"
    elif point_note:
        text += ", no 3-D point: not 4:3 and no --intrinsics"
    else:
        text += ", 3-D point needs depth"
    return text


def wrap_lines(lines: Sequence[str], width_inches: float,
               points: float = CAPTION_POINTS) -> list[str]:
    """``lines`` wrapped at spaces so that each is at most ``width_inches`` wide in
    matplotlib's default font at ``points`` (measured; continuations indented). A word wider
    than that is cut."""
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import text_to_path

    font = FontProperties(size=points)
    limit = width_inches * 72  # points

    def fits(text: str) -> bool:
        return text_to_path.get_text_width_height_descent(text, font, ismath=False)[0] <= limit

    wrapped: list[str] = []
    for line in lines:
        current = ""
        for word in line.split(" "):
            candidate = f"{current} {word}" if current else word
            if current and not fits(candidate):
                wrapped.append(current)
                candidate = f"  {word}"
            while not fits(candidate) and len(candidate) > 3:  # a word wider than the cell
                cut = next(i for i in range(len(candidate), 0, -1) if fits(candidate[:i]))
                wrapped.append(candidate[:cut])
                candidate = "  " + candidate[cut:]
            current = candidate
        wrapped.append(current)
    return wrapped


def _shrink(array: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    """``array`` resized to ``size`` (nearest for label ids and normals, and when enlarging)."""
    from PIL import Image

    if array.shape[1::-1] == size:
        return array
    nearest = nearest or size[0] > array.shape[1]
    resample = Image.Resampling.NEAREST if nearest else Image.Resampling.BILINEAR
    return np.asarray(Image.fromarray(array).resize(size, resample))


def sheet_row(name: str, rgb: np.ndarray, result: Any, overlay: np.ndarray | None = None,
              tau: float = DEFAULT_TAU, max_side: int = MAX_SIDE) -> SheetRow:
    """The panels of a :class:`segmentation.predict.PredictResult` of the image ``rgb``
    (``overlay``: its :func:`~segmentation.overlay.render_overlay`, drawn here when None)."""
    height, width = rgb.shape[:2]
    scale = max_side / max(height, width)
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
        notes=[packet_text(p, result.note(p)) for p in result.packets]
        or ["no class above tau"],
    )


def _blend(rgb: np.ndarray, labels: np.ndarray) -> np.ndarray:
    out = rgb.astype(np.float32)
    mask = labels > 0
    out[mask] = 0.45 * out[mask] + 0.55 * colorize_labels(labels)[mask]
    return out.clip(0, 255).astype(np.uint8)


def _cell_height(row: SheetRow) -> float:
    """The height of a row's cells, inches: its image's aspect at :data:`CELL_WIDTH`, at most
    :data:`MAX_CELL_HEIGHT`."""
    height, width = row.image.shape[:2]
    return min(MAX_CELL_HEIGHT, CELL_WIDTH * height / width)


def _line_inches(points: float) -> float:
    return 1.3 * points / 72


def row_inches(row: SheetRow) -> float:
    """The height a row takes on a page, inches: its cells, its wrapped packets' text and the
    space between rows."""
    lines = len(wrap_lines(row.notes, CELL_WIDTH - _PADDING))
    return _cell_height(row) + lines * _line_inches(CAPTION_POINTS) + _ROW_GAP


def _sheet_figure(rows: Sequence[SheetRow], columns: int) -> tuple[Any, list[Any]]:
    """A page for ``rows``: cells of :func:`_cell_height`, room for each row's wrapped
    packets' text, the column titles and the legend; constrained layout keeps them inside."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    heights = [_cell_height(row) for row in rows]
    total = sum(row_inches(row) for row in rows) + _TITLES + _LEGEND
    fig = Figure(figsize=(CELL_WIDTH * columns, total), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(len(rows), columns, height_ratios=heights)
    axes = [fig.add_subplot(grid[r, c]) for r in range(len(rows)) for c in range(columns)]
    fig.legend([Patch(color=np.array(PALETTE[c]) / 255) for c in range(1, 8)],
               AFFORDANCES, loc="outside lower center", ncols=len(AFFORDANCES), fontsize="small",
               frameon=False)
    return fig, axes


def _cell_inches(ax: Any) -> tuple[float, float]:
    """Width and height of an axes, inches (as laid out now)."""
    fig = ax.get_figure()
    box = ax.get_position()
    return box.width * fig.get_figwidth(), box.height * fig.get_figheight()


def plot_contact_sheet(rows: Sequence[SheetRow], *, axes: Any = None) -> Any:
    """One row per image (see the module); ``axes``: a rows x columns grid to draw into (the
    captions are wrapped to those axes' widths).

    The ``isolated`` column is shown when some row was isolated. Returns the ``Figure``.
    """
    from matplotlib.patches import Rectangle

    if not rows:
        raise ValueError("a contact sheet needs at least one row")
    isolated = any(row.isolated is not None for row in rows)
    columns = [(key, title) for key, title in COLUMNS if isolated or key != "isolated"]
    if axes is None:
        fig, flat = _sheet_figure(rows, len(columns))
        sizes = [(CELL_WIDTH - _PADDING, _cell_height(row)) for row in rows]
    else:
        flat = list(np.asarray(axes, dtype=object).ravel())
        if len(flat) != len(rows) * len(columns):
            raise ValueError(f"axes: expected {len(rows)} x {len(columns)} axes, got {len(flat)}")
        fig = flat[0].get_figure()
        sizes = [_cell_inches(flat[r * len(columns)]) for r in range(len(rows))]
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
        width, height = sizes[r]
        grid[r, 0].set_ylabel("\n".join(wrap_lines([row.name], height, 8.0)), fontsize=8.0)
        if row.box is not None:
            x0, y0, x1, y1 = row.box
            grid[r, 0].add_patch(Rectangle((x0 - 0.5, y0 - 0.5), x1 - x0, y1 - y0, fill=False,
                                           edgecolor="white", linewidth=1.5))
        # centred under the panel, so that a caption as wide as the cell stays inside it when
        # the panel is narrower (a tall strip); its lines aligned left
        grid[r, -1].set_xlabel("\n".join(wrap_lines(row.notes, width)),
                               fontsize=CAPTION_POINTS, multialignment="left")
    return fig


class ContactSheet:
    """Pages ``contact_sheet_NN.png`` of at most ``rows_per_page`` rows, written as they fill
    up; a page is also full at :data:`MAX_PAGE_HEIGHT` inches (rows of tall images)."""

    def __init__(self, folder: str | os.PathLike[str], rows_per_page: int = 8) -> None:
        self.folder, self.rows_per_page = Path(folder), rows_per_page
        self.rows: list[SheetRow] = []
        self.pages: list[Path] = []

    def add(self, name: str, rgb: np.ndarray, result: Any, overlay: np.ndarray) -> None:
        """Add the row of a prediction (``overlay``: its packet overlay of ``rgb``)."""
        row = sheet_row(name, rgb, result, overlay)
        height = sum(map(row_inches, self.rows)) + row_inches(row) + _TITLES + _LEGEND
        if self.rows and height > MAX_PAGE_HEIGHT:
            self._flush()
        self.rows.append(row)
        if len(self.rows) == self.rows_per_page:
            self._flush()

    def close(self) -> list[Path]:
        """Write the last, partial page; return every page written."""
        if self.rows:
            self._flush()
        return self.pages

    def _flush(self) -> None:
        path = self.folder / f"contact_sheet_{len(self.pages) + 1:02d}.png"
        # tight: the page ends where its titles, captions and legend end
        self.pages.append(save_figure(plot_contact_sheet(self.rows), path, bbox_inches="tight",
                                      pad_inches=0.1))
        self.rows = []
