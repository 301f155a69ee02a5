"""Predict on one image: affordance maps, normals and grasp packets, with a Fig. 4 style overlay.

The image goes through the run's own preprocessing (the centre ``crop`` window, resized to
``size`` when the two differ); the maps are mapped back onto the full frame (zero outside the
window), so the packets' pixels are in the input image's coordinates and the 3-D points use the
full frame's intrinsics. Cropping and resizing only change intrinsics, so the points are the
same either way.

Example:
    >>> rgb = synth_root / "tools" / "cup_02" / "cup_02_00000001_rgb.jpg"
    >>> depth = rgb.with_name("cup_02_00000001_depth.png")
    >>> # seg_run is trained for one step: tau=0 takes the whole crop window as the mask
    >>> result = predict_file(seg_run, rgb, depth=depth, out_dir=seg_out, tasks=("contain",),
    ...                       tau=0.0)
    >>> packet = result.packets[0]
    >>> packet.task, packet.found, packet.pixel, packet.depth_source
    ('contain', True, (39, 31), 'pixel')
    >>> sorted(result.files)
    ['labels', 'overlay', 'packets']
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from affprobe.device import resolve_device
from affprobe.io import atomic_path, write_json
from affprobe.runfolder import mark_folder
from affprobe.taxonomy import AFFORDANCES, NUM_AFFORDANCES
from affprobe.umd import KINECT_V1, UMD_HEIGHT, UMD_WIDTH, Intrinsics
from segmentation.collapse import collapse
from segmentation.config import DEFAULT_TAU, PredictConfig, configure
from segmentation.grasp import GraspPacket, grasp_packets, intrinsics_tuple
from segmentation.outputs import PREDICT, open_output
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
    window: tuple[int, int, int]  # x0, y0, crop


@dataclass
class PredictResult:
    """Packets, the full-frame prediction and the files written."""

    packets: list[GraspPacket]
    prediction: Prediction
    intrinsics: tuple[float, float, float, float]
    intrinsics_source: str
    files: dict[str, Path] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "intrinsics": list(self.intrinsics),
            "intrinsics_source": self.intrinsics_source,
            "packets": [p.as_dict() for p in self.packets],
            "files": {k: str(v) for k, v in self.files.items()},
        }


def predict_maps(
    model: Any, rgb: np.ndarray, crop: int, size: int, device: Any = "cpu"
) -> Prediction:
    """Run ``model`` on the centre ``crop`` window of an RGB uint8 image, resized to ``size``.

    ``device`` is where the model is (a ``torch.device`` or a name such as ``cpu``).
    """
    import torch
    import torch.nn.functional as F

    from segmentation.augment import crop_matrix, warp

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB image [H, W, 3], got shape {list(rgb.shape)}")
    height, width = rgb.shape[:2]
    if crop > height or crop > width:
        raise ValueError(
            f"the image is {width}x{height} but the model works on a centre {crop}x{crop} crop"
        )
    x0, y0 = (width - crop) // 2, (height - crop) // 2
    image = torch.from_numpy(np.array(rgb, dtype=np.uint8)).permute(2, 0, 1).float() / 255.0
    if crop == size:
        window = image[:, y0 : y0 + crop, x0 : x0 + crop]
    else:
        window = warp({"image": image}, crop_matrix((height, width), crop, size), (size, size))[
            "image"
        ]
    if isinstance(device, str):
        device = resolve_device(device)
    with torch.inference_mode():
        out = model(window[None].to(device))
    probs = torch.sigmoid(out["logits"].float()).cpu()
    normals = out.get("normals")
    normals = None if normals is None else normals.float().cpu()
    if crop != size:
        probs = F.interpolate(probs, size=(crop, crop), mode="bilinear", align_corners=False)
        if normals is not None:
            normals = F.interpolate(
                normals, size=(crop, crop), mode="bilinear", align_corners=False
            )
            normals = F.normalize(normals, dim=1, eps=1e-6)
    full = np.zeros((NUM_AFFORDANCES, height, width), np.float32)
    full[:, y0 : y0 + crop, x0 : x0 + crop] = probs[0].numpy()
    full_normals = None
    if normals is not None:
        full_normals = np.zeros((height, width, 3), np.float32)
        full_normals[y0 : y0 + crop, x0 : x0 + crop] = normals[0].permute(1, 2, 0).numpy()
    return Prediction(full, full_normals, collapse(full), (x0, y0, crop))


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


def default_intrinsics(height: int, width: int) -> Intrinsics:
    """Kinect v1 intrinsics, scaled to a frame that is not 640 x 480."""
    if (height, width) == (UMD_HEIGHT, UMD_WIDTH):
        return KINECT_V1
    return KINECT_V1.scaled(width / UMD_WIDTH, height / UMD_HEIGHT)


def read_depth_file(path: str | os.PathLike[str]) -> np.ndarray:
    """Depth in metres from a uint16 millimetre PNG or a float ``.npy`` in metres."""
    path = Path(path)
    if path.suffix == ".npy":
        if not path.is_file():
            raise FileNotFoundError(f"missing depth file {path}")
        depth = np.load(path, allow_pickle=False)
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(
                f"depth file {path}: expected float metres [H, W], got {depth.dtype} "
                f"{list(depth.shape)}"
            )
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    from affprobe.umd import read_depth

    return read_depth(path)


def predict_file(
    checkpoint: str | os.PathLike[str],
    image: str | os.PathLike[str],
    *,
    depth: str | os.PathLike[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    config: PredictConfig | None = None,
    **settings: Any,
) -> PredictResult:
    """Predict on an image file and compute grasp packets (every class found, or ``tasks``).

    ``config`` and/or ``settings`` (:class:`PredictConfig` fields: ``tasks``, ``intrinsics``,
    ``tau``, ``device``, ``weights``) choose what is computed. With ``out_dir``: writes
    ``<stem>_overlay.png``, ``<stem>_labels.png`` (Eq. 3 label ids, 8-bit) and
    ``<stem>_packets.json``, plus ``run.json`` (kind ``segment predict``; the folder is opened
    with :func:`segmentation.outputs.open_output` before the model loads).
    """
    from affprobe.umd import read_rgb
    from segmentation.checkpoint import load_run, read_run_config

    if settings.get("intrinsics") is not None:  # also an Intrinsics object or a 3x3 K
        settings["intrinsics"] = intrinsics_tuple(settings["intrinsics"])
    config = configure(PredictConfig, config, **settings)
    tasks = None if config.tasks is None else list(config.tasks)
    rgb = read_rgb(image)
    height, width = rgb.shape[:2]
    depth_map = None
    if depth is not None:
        depth_map = read_depth_file(depth)
        if depth_map.shape != (height, width):
            raise ValueError(
                f"depth {depth} is {depth_map.shape[1]}x{depth_map.shape[0]} but image {image} "
                f"is {width}x{height}"
            )
    if config.intrinsics is None:
        k = intrinsics_tuple(default_intrinsics(height, width))
        source = f"default: Kinect v1 (525, 525, 320, 240) for 640x480, scaled to {width}x{height}"
    else:
        k, source = intrinsics_tuple(config.intrinsics), "given"
    device = resolve_device(config.device)
    read_run_config(checkpoint)  # a missing or foreign run folder: one error, nothing created
    folder = contextlib.nullcontext() if out_dir is None else open_output(out_dir, PREDICT)
    with folder as out:
        model, train_config = load_run(checkpoint, device, config.weights)
        if out is not None:
            mark_folder(out, PREDICT, config, checkpoint=str(checkpoint), image=str(image),
                        depth=None if depth is None else str(depth), intrinsics_used=k,
                        classes=list(AFFORDANCES))
        prediction = predict_maps(model, rgb, train_config.crop, train_config.size, device)
        packets = grasp_packets(
            prediction.probabilities,
            tasks,
            depth=depth_map,
            intrinsics=k,
            normals=prediction.normals,
            tau=config.tau,
        )
        result = PredictResult(packets, prediction, k, source)
        if out is not None:
            _write_files(result, rgb, Path(image).stem, out, config.tau)
    return result


def _write_files(result: PredictResult, rgb: np.ndarray, stem: str, out: Path,
                 tau: float) -> None:
    """The overlay, the label map and the packets of one image, each written atomically."""
    from PIL import Image

    from segmentation.evaluate import write_label_png

    overlay = render_overlay(rgb, result.prediction, result.packets, result.intrinsics, tau)
    with atomic_path(out / f"{stem}_overlay.png") as tmp:
        Image.fromarray(overlay).save(tmp, format="PNG")
    result.files["overlay"] = out / f"{stem}_overlay.png"
    result.files["labels"] = write_label_png(out / f"{stem}_labels.png", result.prediction.labels)
    result.files["packets"] = out / f"{stem}_packets.json"
    write_json(result.files["packets"], result.as_dict())
