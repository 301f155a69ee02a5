"""The packet overlay of a prediction: its masks and each normal as an arrow, over the image.

A :class:`Prediction` is the full-frame output of one image (maps, normals, the Eq. (3) label
map and the window the network saw); :func:`render_overlay` draws it with its grasp packets:
each packet's own mask (its class map above the packets' tau) in the class colour, or the
Eq. (3) map when there is no packet, the window, each contact pixel and normal. Images under
:data:`MIN_LONG_SIDE` pixels on the long side are upscaled by a whole factor first. Both the
prediction files (:mod:`segmentation.predict`) and the contact sheets
(:mod:`segmentation.contact_sheet`) use them.

Example:
    >>> import numpy as np
    >>> probabilities = np.zeros((7, 30, 40), np.float32); probabilities[0, 10:20, 10:30] = 0.9
    >>> labels = (probabilities[0] > 0.5).astype(np.uint8)
    >>> prediction = Prediction(probabilities, None, labels, (5, 0, 30))
    >>> render_overlay(np.zeros((30, 40, 3), np.uint8), prediction, [], (30, 30, 20, 15)).shape
    (360, 480, 3)
"""

from __future__ import annotations

import math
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
#: The long side of an overlay is at least this many pixels (small images are upscaled by a
#: whole factor, nearest neighbour).
MIN_LONG_SIDE = 480
#: How much of a class's colour a masked pixel takes.
MASK_ALPHA = 0.55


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


def overlay_scale(height: int, width: int) -> int:
    """The whole factor an image is upscaled by in its overlay: at least
    :data:`MIN_LONG_SIDE` pixels on the long side (1 for larger images)."""
    return max(1, math.ceil(MIN_LONG_SIDE / max(height, width)))


def drawn_masks(prediction: Prediction, packets: list[GraspPacket],
                tau: float = DEFAULT_TAU) -> list[tuple[int, np.ndarray]]:
    """What the overlay colours, bottom first: each found packet's own mask (its class map
    ``> tau``; where masks overlap the first packet's colour is drawn), or the Eq. (3) label
    map when there is no packet."""
    if not packets:
        return [(c, prediction.labels == c) for c in range(1, NUM_AFFORDANCES + 1)]
    return [(p.class_id, prediction.probabilities[p.class_id - 1] > tau)
            for p in reversed(packets) if p.found]


def render_overlay(
    rgb: np.ndarray,
    prediction: Prediction,
    packets: list[GraspPacket],
    intrinsics: tuple[float, float, float, float],
    tau: float = DEFAULT_TAU,
) -> np.ndarray:
    """RGB uint8 overlay: the masks (:func:`drawn_masks`) in the class colours, the window the
    network saw, a ring at each packet's contact pixel ``u_c`` and its normal as an arrow.

    The arrow starts at the packet's pixel and ends at the projection of ``p + 5 cm * n``
    (or 40 px along ``(n_x, n_y)`` when the point is unknown). An image under
    :data:`MIN_LONG_SIDE` pixels on its long side is upscaled by a whole factor
    (:func:`overlay_scale`, nearest neighbour) so that the marks stay legible.
    """
    from PIL import Image, ImageDraw, ImageFont

    out = np.asarray(rgb, dtype=np.float32).copy()
    shown = np.zeros(out.shape[:2], np.uint8)  # the class drawn at each pixel: the top mask's
    for c, mask in drawn_masks(prediction, packets, tau):
        shown[mask] = c
    for c in np.unique(shown[shown > 0]):
        mask = shown == c
        out[mask] = (1 - MASK_ALPHA) * out[mask] + MASK_ALPHA * np.array(PALETTE[c], np.float32)
    k = overlay_scale(*out.shape[:2])
    photo = np.clip(out, 0, 255).round().astype(np.uint8)
    image = Image.fromarray(np.repeat(np.repeat(photo, k, 0), k, 1))

    def at(u: float, v: float) -> tuple[float, float]:  # a pixel's centre, upscaled
        return (u + 0.5) * k - 0.5, (v + 0.5) * k - 0.5

    draw = ImageDraw.Draw(image)
    # marks grow with the picture, but stay within a narrow strip's width
    scale = max(1.0, min(max(image.size) / 320.0, min(image.size) / 100.0))
    x0, y0, crop = prediction.window
    draw.rectangle([x0 * k - 0.5, y0 * k - 0.5, (x0 + crop) * k - 0.5, (y0 + crop) * k - 0.5],
                   outline=(255, 255, 255), width=max(1, int(scale / 2)))
    font = ImageFont.load_default(size=round(11 * scale))
    placed: list[tuple[float, float, float, float]] = []
    for packet in packets:
        if not packet.found or packet.pixel is None:
            continue
        u, v = at(*packet.pixel)
        if packet.normal is not None:
            n = np.asarray(packet.normal)
            if packet.point is not None:
                end = at(*_project(np.asarray(packet.point) + ARROW_METRES * n, intrinsics))
            else:
                end = (u + ARROW_PIXELS * scale * n[0], v + ARROW_PIXELS * scale * n[1])
            _arrow(draw, (u, v), end, width=max(2, int(2 * scale)))
        r = 4 * scale
        draw.ellipse(
            [u - r, v - r, u + r, v + r], outline=(255, 255, 255), width=max(1, int(scale))
        )
        stroke, anchor = max(1, int(scale)), (u + r + 2, v - r - font.size)
        box = draw.textbbox(anchor, packet.task, font=font, stroke_width=stroke)
        spot = _free_spot(box, placed)
        placed.append(spot)
        draw.text((anchor[0], anchor[1] + spot[1] - box[1]), packet.task,
                  fill=PALETTE[packet.class_id], font=font, stroke_width=stroke,
                  stroke_fill=(0, 0, 0))
    return np.asarray(image)


def _free_spot(box: tuple[float, float, float, float],
               placed: list[tuple[float, float, float, float]]) -> tuple[float, ...]:
    """``box`` moved down a line at a time until it overlaps no label already drawn (packets
    at nearly the same pixel would otherwise print their names over each other)."""
    x0, y0, x1, y1 = box
    step = y1 - y0 + 2
    while any(x0 < b[2] and b[0] < x1 and y0 < b[3] and b[1] < y1 for b in placed):
        y0, y1 = y0 + step, y1 + step
    return x0, y0, x1, y1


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
