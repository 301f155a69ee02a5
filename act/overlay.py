"""The picture of one answer: what was asked, where it was routed, and what was drawn.

:func:`render_act_overlay` draws an :class:`~act.actor.ActResult` over its image and returns an
:class:`ActOverlay`: the RGB picture plus a record of what it shows (the masks drawn, every
line of text), so what a person sees can be checked. The picture has three parts:

- a header: the instruction, the routed class with its probability and the router's layer, and
  a line per packet; a class without a packet says so plainly, e.g. ``no packet for contain:
  highest p(contain) = 0.05 < tau 0.5``, also when another class's packet is drawn;
- the photo, upscaled by a whole factor (nearest neighbour) to at least
  :data:`MIN_LONG_SIDE` pixels on its long side, with each packet's mask (exactly the packet's:
  the decoder's map of its class ``> tau``, at the tau the packets used), the decoder's window,
  a ring on the contact pixel and the normal as an arrow;
- a legend: the colour of each drawn class and its name.

Text uses matplotlib's bundled DejaVu Sans (the same on every machine).

Example:
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> from segmentation.overlay import Prediction
    >>> probs = np.zeros((7, 120, 160), np.float32)
    >>> result = SimpleNamespace(instruction="Pour me some coffee.", routed="contain",
    ...     probabilities={"contain": 0.9}, layer=2, packets=[], intrinsics=(1, 1, 0, 0),
    ...     prediction=Prediction(probs, None, probs[0].astype(np.uint8), (20, 0, 120)))
    >>> overlay = render_act_overlay(np.zeros((120, 160, 3), np.uint8), result, 0.5)
    >>> overlay.scale, overlay.image.shape[1] >= 480
    (3, True)
    >>> overlay.texts[1]
    'routed: contain (p 0.90, layer 2)'
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from matplotlib import font_manager
from PIL import Image, ImageDraw, ImageFont

from segmentation.overlay import ARROW_METRES, ARROW_PIXELS
from segmentation.palette import PALETTE

#: The long side of the photo in the overlay is at least this many pixels (small inputs are
#: upscaled by a whole factor).
MIN_LONG_SIDE = 480
#: How much of a class's colour a masked pixel takes.
MASK_ALPHA = 0.55
_BACKGROUND = (32, 32, 32)
_TEXT = (240, 240, 240)


@dataclass
class ActOverlay:
    """An overlay and what it shows."""

    image: np.ndarray  # RGB uint8, the whole picture
    panel: tuple[int, int]  # (x, y) of the photo's top-left corner in ``image``
    scale: int  # the photo's whole upscaling factor
    masks: dict[str, np.ndarray] = field(default_factory=dict)  # class -> drawn mask [H, W]
    texts: list[str] = field(default_factory=list)  # every sentence drawn, unwrapped


@lru_cache(maxsize=8)
def _font(size: int) -> Any:
    return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size)


def _wrap(text: str, font: Any, width: float) -> list[str]:
    """``text`` in lines no wider than ``width`` pixels (a word longer than that stays whole)."""
    lines: list[str] = []
    for word in text.split():
        if lines and font.getlength(f"{lines[-1]} {word}") <= width:
            lines[-1] += f" {word}"
        else:
            lines.append(word)
    return lines or [""]


def _no_packet(task: str, prediction: Any, class_id: int, tau: float) -> str:
    highest = float(prediction.probabilities[class_id - 1].max())
    return f"highest p({task}) = {highest:.2f} {'<' if highest < tau else '<='} tau {tau:g}"


def header_lines(result: Any, tau: float) -> list[str]:
    """The header's sentences: the instruction, the routing, and each packet or its absence."""
    p = result.probabilities.get(result.routed, float("nan"))
    lines = [f'"{result.instruction}"', f"routed: {result.routed} (p {p:.2f}, layer "
             f"{result.layer})"]
    found = [q for q in result.packets if q.found]
    for packet in result.packets:
        why = _no_packet(packet.task, result.prediction, packet.class_id, tau)
        routed = packet.task == result.routed
        if packet.found:
            lines.append(f"{packet.task}: packet at pixel {tuple(packet.pixel)}"
                         f"{' (routed)' if routed else ''}")
        elif routed and found:
            lines.append(f"no packet for the routed class {packet.task}: {why}; drawn: "
                         + ", ".join(q.task for q in found))
        elif routed or not result.packets:
            lines.append(f"no packet: {why}")
        else:
            lines.append(f"no packet for {packet.task}: {why}")
    if getattr(result, "route_note", None):
        lines.append(result.route_note)
    elif not result.packets:
        lines.append("no packet: none asked for")
    return lines


def _photo(rgb: np.ndarray, result: Any, tau: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The photo with each found packet's mask blended in its class colour (the routed class
    last, on top), and those masks."""
    out = np.asarray(rgb, dtype=np.float32).copy()
    masks: dict[str, np.ndarray] = {}
    for packet in reversed(result.packets):
        if not packet.found:
            continue
        mask = result.prediction.probabilities[packet.class_id - 1] > tau  # the packet's mask
        colour = np.array(PALETTE[packet.class_id], np.float32)
        out[mask] = (1 - MASK_ALPHA) * out[mask] + MASK_ALPHA * colour
        masks[packet.task] = mask
    return np.clip(out, 0, 255).round().astype(np.uint8), masks


def _markers(draw: Any, result: Any, scale: int, font: Any) -> None:
    """The decoder's window, and each packet's ring, normal arrow and name, at ``scale``."""
    def at(u: float, v: float) -> tuple[float, float]:
        return (u + 0.5) * scale - 0.5, (v + 0.5) * scale - 0.5

    if result.prediction is None:  # a route alone: the decoder did not run
        return
    x0, y0, side = result.prediction.window
    draw.rectangle([x0 * scale, y0 * scale, (x0 + side) * scale - 1, (y0 + side) * scale - 1],
                   outline=(255, 255, 255))
    r = 6.0
    for packet in result.packets:
        if not packet.found or packet.pixel is None:
            continue
        u, v = packet.pixel
        start = at(u, v)
        if packet.normal is not None:
            n = np.asarray(packet.normal, dtype=np.float64)
            if packet.point is not None:
                fx, fy, cx, cy = result.intrinsics
                tip = np.asarray(packet.point) + ARROW_METRES * n
                end = at(fx * tip[0] / tip[2] + cx, fy * tip[1] / tip[2] + cy)
            else:
                end = (start[0] + ARROW_PIXELS * n[0], start[1] + ARROW_PIXELS * n[1])
            draw.line([start, end], fill=(255, 255, 255), width=3)
            draw.ellipse([end[0] - 3, end[1] - 3, end[0] + 3, end[1] + 3], fill=(255, 255, 255))
        draw.ellipse([start[0] - r, start[1] - r, start[0] + r, start[1] + r],
                     outline=(255, 255, 255), width=2)
        draw.text((start[0] + r + 3, start[1] - r - font.size), packet.task,
                  fill=PALETTE[packet.class_id], font=font, stroke_width=2,
                  stroke_fill=(0, 0, 0))


def _legend(packets: list[Any], routed: str, font: Any, width: int, pad: int
            ) -> tuple[list[tuple[Any, str, float, int]], str]:
    """Where each legend entry goes, ``(packet, name, x, line)``, wrapped to ``width``, and the
    legend as text."""
    if not packets:
        return [], "drawn: nothing"
    entries = []
    x, line = pad + font.getlength("drawn: "), 0
    for packet in packets:
        name = packet.task + (" (routed)" if packet.task == routed else "")
        size = font.size + 4 + font.getlength(name)
        if entries and x + size > width - pad:
            x, line = pad + font.getlength("drawn: "), line + 1
        entries.append((packet, name, x, line))
        x += size + 2 * font.size
    return entries, "drawn: " + ", ".join(e[1] for e in entries)


def render_act_overlay(rgb: np.ndarray, result: Any, tau: float) -> ActOverlay:
    """The overlay of ``result`` (an :class:`~act.actor.ActResult`) on its image ``rgb``, the
    packets' masks at ``tau`` (see the module docstring)."""
    photo, masks = _photo(rgb, result, tau)
    h, w = photo.shape[:2]
    scale = max(1, math.ceil(MIN_LONG_SIDE / max(h, w)))
    panel = Image.fromarray(np.repeat(np.repeat(photo, scale, 0), scale, 1))
    width = max(panel.width, MIN_LONG_SIDE)
    font = _font(max(14, width // 40))
    _markers(ImageDraw.Draw(panel), result, scale, font)
    step, pad = round(font.size * 1.3), font.size // 2
    sentences = header_lines(result, tau)
    lines = [line for sentence in sentences for line in _wrap(sentence, font, width - 2 * pad)]
    entries, legend = _legend([q for q in result.packets if q.task in masks], result.routed,
                              font, width, pad)
    top = pad + step * len(lines)
    bottom = top + panel.height + pad
    height = bottom + step * (1 + max([e[3] for e in entries], default=0)) + pad
    canvas = Image.new("RGB", (width, height), _BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    for i, line in enumerate(lines):
        draw.text((pad, pad + i * step), line, fill=_TEXT, font=font)
    x_panel = (width - panel.width) // 2
    canvas.paste(panel, (x_panel, top))
    draw.text((pad, bottom), "drawn:" if entries else legend, fill=_TEXT, font=font)
    for packet, name, x, line in entries:
        y = bottom + line * step
        draw.rectangle([x, y + 2, x + font.size, y + font.size + 2],
                       fill=PALETTE[packet.class_id], outline=_TEXT)
        draw.text((x + font.size + 4, y), name, fill=_TEXT, font=font)
    return ActOverlay(np.asarray(canvas), (x_panel, top), scale, masks,
                      [*sentences, legend])
