"""The packet overlay of a prediction: its masks and each normal as an arrow, over the image.

A :class:`Prediction` is the full-frame output of one image (maps, normals, the Eq. (3) label
map and the window the network saw); :func:`render_overlay` draws it with its grasp packets.
Both the prediction files (:mod:`segmentation.predict`) and the contact sheets
(:mod:`segmentation.contact_sheet`) use them.

Example:
    >>> import numpy as np
    >>> probabilities = np.zeros((7, 30, 40), np.float32); probabilities[0, 10:20, 10:30] = 0.9
    >>> labels = (probabilities[0] > 0.5).astype(np.uint8)
    >>> prediction = Prediction(probabilities, None, labels, (5, 0, 30))
    >>> render_overlay(np.zeros((30, 40, 3), np.uint8), prediction, [], (30, 30, 20, 15)).shape
    (30, 40, 3)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from affprobe.taxonomy import NUM_AFFORDANCES
from segmentation.config import DEFAULT_TAU
from segmentation.grasp import GraspPacket
from segmentation.palette import PALETTE

#: Length of the drawn normal arrow, metres (when depth is known) or pixels (when not).
ARROW_METRES = 0.05
ARROW_PIXELS = 40.0


@dataclass
class Prediction:
    """Full-frame outputs of one image."""

    probabilities: np.ndarray  # [7, H, W]
    normals: np.ndarray | None  # [H, W, 3], 0 outside the window
    labels: np.ndarray  # [H, W] uint8 (Eq. 3)
    window: tuple[int, int, int]  # x0, y0, side of the square the network saw
    fit: str = "crop"  # "crop" or "square"


def _project(point: np.ndarray, k: tuple[float, float, float, float]) -> tuple[float, float]:
    fx, fy, cx, cy = k
    return fx * point[0] / point[2] + cx, fy * point[1] / point[2] + cy


def render_overlay(
    rgb: np.ndarray,
    prediction: Prediction,
    packets: list[GraspPacket],
    intrinsics: tuple[float, float, float, float],
    tau: float = DEFAULT_TAU,
) -> np.ndarray:
    """RGB uint8 overlay: the packets' masks (or all classes) and each normal as an arrow.

    The arrow starts at the packet's pixel and ends at the projection of ``p + 5 cm * n``
    (or 40 px along ``(n_x, n_y)`` when the point is unknown); a ring marks ``u_c``.
    """
    from PIL import Image, ImageDraw

    out = np.asarray(rgb, dtype=np.float32).copy()
    classes = [p.class_id for p in packets] or list(range(1, NUM_AFFORDANCES + 1))
    for c in classes:
        mask = prediction.probabilities[c - 1] > tau
        if len(packets) != 1:
            mask &= prediction.labels == c  # several classes: show the Eq. (3) map
        out[mask] = 0.45 * out[mask] + 0.55 * np.array(PALETTE[c], np.float32)
    x0, y0, crop = prediction.window
    image = Image.fromarray(np.clip(out, 0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(image)
    draw.rectangle([x0 - 0.5, y0 - 0.5, x0 + crop - 0.5, y0 + crop - 0.5], outline=(255, 255, 255))
    scale = max(1.0, min(image.size) / 240.0)
    for packet in packets:
        if not packet.found or packet.pixel is None:
            continue
        u, v = packet.pixel
        colour = PALETTE[packet.class_id]
        if packet.normal is not None:
            n = np.asarray(packet.normal)
            if packet.point is not None:
                end = _project(np.asarray(packet.point) + ARROW_METRES * n, intrinsics)
            else:
                end = (u + ARROW_PIXELS * scale * n[0], v + ARROW_PIXELS * scale * n[1])
            _arrow(draw, (u, v), end, width=max(2, int(2 * scale)))
        r = 4 * scale
        draw.ellipse(
            [u - r, v - r, u + r, v + r], outline=(255, 255, 255), width=max(1, int(scale))
        )
        draw.text((u + r + 2, v - r - 10), packet.task, fill=colour)
    return np.asarray(image)


def _arrow(draw: Any, start: tuple[float, float], end: tuple[float, float], width: int) -> None:
    draw.line([start, end], fill=(255, 255, 255), width=width)
    d = np.subtract(end, start)
    length = float(np.hypot(*d))
    if length < 1e-6:
        return
    d /= length
    head = min(10.0, 0.4 * length) * width / 2
    left = np.array(end) - head * d + 0.5 * head * np.array([-d[1], d[0]])
    right = np.array(end) - head * d - 0.5 * head * np.array([-d[1], d[0]])
    draw.polygon([tuple(end), tuple(left), tuple(right)], fill=(255, 255, 255))
