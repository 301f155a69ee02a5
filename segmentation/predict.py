"""Predict on images of any size: affordance maps, normals, grasp packets, overlays, contact sheets.

An image reaches the network through a square window resized to the run's input ``size``:

* ``crop``: the run's own centre ``crop`` window, as in training and evaluation (the image must
  be at least ``crop`` x ``crop``), resampled exactly as the evaluation does;
* ``square``: the largest centred square (side = the shorter side), resized with antialiasing;
  any image size works, portrait or landscape;
* ``auto`` (default): ``crop`` for an image of the size of the run's frames (the first frame of
  the run's ``data`` folder; 640 x 480 when that folder is not there), else ``square``.

The maps are mapped back onto the full image (zero outside the window), so the packets' pixels
are in the input image's coordinates and the 3-D points use the full image's intrinsics.
Cropping and resizing only change intrinsics, so the points are the same either way. Without
depth a packet holds the 2-D contact point and the normal; its message says that the 3-D point
needs depth. With ``isolation`` (``gdino-name``, ``gdino-generic``) the object is first
composited onto gray (:mod:`segmentation.isolation`) and the network sees that image. Where the
isolation falls back (no box, or an empty SAM mask), ``isolation_fallback="raw"`` predicts on the
image as it is and ``"skip"`` does not predict: the result has no maps and no packets, and its
``skipped`` says why (only its packets JSON is written).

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
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from affprobe.device import resolve_device
from affprobe.images import read_depth_file, read_rgb
from affprobe.io import write_json
from affprobe.kinds import SEGMENT_PREDICT
from affprobe.runfolder import mark_folder, output_folder
from affprobe.taxonomy import AFFORDANCES, NUM_AFFORDANCES
from affprobe.umd import KINECT_V1, UMD_HEIGHT, UMD_WIDTH, Intrinsics
from segmentation.augment import crop_matrix, warp
from segmentation.checkpoint import load_run
from segmentation.collapse import collapse
from segmentation.config import PredictConfig, configure, frame_size
from segmentation.contact_sheet import ContactSheet
from segmentation.evaluate import write_label_png, write_rgb_png
from segmentation.grasp import GraspPacket, grasp_packets, intrinsics_tuple
from segmentation.isolation import isolation_settings, load_isolator
from segmentation.overlay import Prediction, render_overlay
from segmentation.run_config import read_run_config

#: File suffixes read as images when a folder is given.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
#: What a prediction writes into its folder (removed when the folder is predicted into again).
OUTPUT_PATTERNS = ("*_overlay.png", "*_labels.png", "*_packets.json", "*_isolated.png",
                   "contact_sheet_*.png")


@dataclass
class PredictResult:
    """Packets, the full-frame prediction and the files written."""

    packets: list[GraspPacket]
    prediction: Prediction | None  # None when the image was skipped
    intrinsics: tuple[float, float, float, float]
    intrinsics_source: str
    files: dict[str, Path] = field(default_factory=dict)
    image: Path | None = None
    isolation: Any = None  # a segmentation.isolation.Isolation, or None
    skipped: str | None = None  # why the image was not predicted (isolation_fallback "skip")

    def as_dict(self) -> dict[str, Any]:
        window = None
        if self.prediction is not None:
            x0, y0, side = self.prediction.window
            window = {"x0": x0, "y0": y0, "side": side}
        return {
            "image": None if self.image is None else str(self.image),
            "skipped": self.skipped,
            "fit": None if self.prediction is None else self.prediction.fit,
            "window": window,
            "isolation": None if self.isolation is None else self.isolation.record(),
            "intrinsics": list(self.intrinsics),
            "intrinsics_source": self.intrinsics_source,
            "packets": [p.as_dict() for p in self.packets],
            "files": {k: str(v) for k, v in self.files.items()},
        }


def predict_maps(
    model: Any, rgb: np.ndarray, crop: int, size: int, device: Any = "cpu", *,
    fit: str = "crop",
) -> Prediction:
    """Run ``model`` on a centred square of an RGB uint8 image, resized to ``size``.

    ``fit="crop"``: the centre ``crop`` window, resampled as the evaluation does;
    ``fit="square"``: the largest centred square (``crop`` is not used), resized with
    antialiasing. ``device`` is where the model is (a ``torch.device`` or a name).
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB image [H, W, 3], got shape {list(rgb.shape)}")
    if fit not in ("crop", "square"):
        raise ValueError(f"unknown fit {fit!r}; expected crop or square")
    height, width = rgb.shape[:2]
    if fit == "square":
        crop = min(height, width)
    if crop > height or crop > width:
        raise ValueError(
            f"the image is {width}x{height} but the model works on a centre {crop}x{crop} crop; "
            "fit it as the largest centred square instead (fit 'square')"
        )
    x0, y0 = (width - crop) // 2, (height - crop) // 2
    image = torch.from_numpy(np.array(rgb, dtype=np.uint8)).permute(2, 0, 1).float() / 255.0
    if crop == size:
        window = image[:, y0 : y0 + crop, x0 : x0 + crop]
    elif fit == "square":
        window = F.interpolate(image[None, :, y0 : y0 + crop, x0 : x0 + crop], size=(size, size),
                               mode="bilinear", align_corners=False, antialias=True)[0]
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
    return Prediction(full, full_normals, collapse(full), (x0, y0, crop), fit)


def default_intrinsics(height: int, width: int) -> Intrinsics:
    """Kinect v1 intrinsics, scaled to a frame that is not 640 x 480."""
    if (height, width) == (UMD_HEIGHT, UMD_WIDTH):
        return KINECT_V1
    return KINECT_V1.scaled(width / UMD_WIDTH, height / UMD_HEIGHT)


def image_files(inputs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]) -> list[Path]:
    """The image files of ``inputs``: files as given, then each folder's images (the
    :data:`IMAGE_SUFFIXES`, sorted by name, not recursive). Their stems name the outputs, so two
    images with one stem are refused."""
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    files: list[Path] = []
    for item in map(Path, inputs):
        if item.is_dir():
            found = sorted(p for p in item.iterdir() if p.is_file() and not p.name.startswith(".")
                           and p.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise FileNotFoundError(f"folder {item} holds no images "
                                        f"({', '.join(IMAGE_SUFFIXES)})")
            files += found
        elif item.is_file():
            files.append(item)
        else:
            raise FileNotFoundError(f"image {item} does not exist")
    if not files:
        raise ValueError("no image given")
    by_stem: dict[str, Path] = {}
    for path in files:
        other = by_stem.setdefault(path.stem, path)
        if other != path:
            raise ValueError(f"images {other} and {path} share the stem {path.stem!r}, which "
                             "names the output files; rename one")
    return list(dict.fromkeys(files))


def run_frame_size(train_config: Any) -> tuple[int, int]:
    """Height and width of a run's frames: its data folder's first frame, else 640 x 480."""
    try:
        return frame_size(train_config.data)
    except (OSError, ValueError):
        return UMD_HEIGHT, UMD_WIDTH


def resolve_fit(fit: str, image_hw: tuple[int, int], frame_hw: tuple[int, int]) -> str:
    """``crop`` or ``square``: ``auto`` is ``crop`` for an image of the run's frame size."""
    if fit != "auto":
        return fit
    return "crop" if tuple(image_hw) == tuple(frame_hw) else "square"


def predict_images(
    checkpoint: str | os.PathLike[str],
    images: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    depth: str | os.PathLike[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    config: PredictConfig | None = None,
    **settings: Any,
) -> list[PredictResult]:
    """Predict on image files and folders of images of any size (see :func:`iter_predictions`,
    which yields the results one at a time instead of holding every full-size map)."""
    return list(iter_predictions(checkpoint, images, depth=depth, out_dir=out_dir,
                                 config=config, **settings))


def predict_file(
    checkpoint: str | os.PathLike[str],
    image: str | os.PathLike[str],
    *,
    depth: str | os.PathLike[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    config: PredictConfig | None = None,
    **settings: Any,
) -> PredictResult:
    """Predict on one image file (see :func:`iter_predictions`)."""
    return predict_images(checkpoint, [image], depth=depth, out_dir=out_dir, config=config,
                          **settings)[0]


def iter_predictions(
    checkpoint: str | os.PathLike[str],
    images: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    depth: str | os.PathLike[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    config: PredictConfig | None = None,
    **settings: Any,
) -> Iterator[PredictResult]:
    """Maps, packets (every class found, or ``tasks``) and files of each image, one at a time.

    ``images``: image files and folders (:func:`image_files`); ``depth`` (a uint16 millimetre
    PNG or ``.npy`` metres) goes with a single image. ``config`` and/or ``settings``
    (:class:`PredictConfig` fields: ``tasks``, ``intrinsics``, ``tau``, ``fit``, ``isolation``,
    ``object_name``, ...) choose what is computed. The settings, the run folder, the depth and
    every image are checked before the output folder is opened (a corrupt image writes
    nothing). With ``out_dir`` (opened with :func:`affprobe.runfolder.output_folder` before the
    models load; earlier prediction outputs there are removed): per image ``<stem>_overlay.png``,
    ``<stem>_labels.png`` (Eq. 3 label ids, 8-bit), ``<stem>_packets.json`` and, isolated,
    ``<stem>_isolated.png``; ``contact_sheet_NN.png`` pages of ``sheet_rows`` images
    (:mod:`segmentation.contact_sheet`); ``run.json`` (kind ``segment predict``). An image
    skipped by ``isolation_fallback="skip"`` (its isolation fell back) gets only its
    ``<stem>_packets.json`` and no contact-sheet row.
    """
    if settings.get("intrinsics") is not None:  # also an Intrinsics object or a 3x3 K
        settings["intrinsics"] = intrinsics_tuple(settings["intrinsics"])
    config = configure(PredictConfig, config, **settings)
    files = image_files(images)
    if depth is not None and len(files) != 1:
        raise ValueError(f"a depth map goes with a single image; {len(files)} images were given")
    shapes = [read_rgb(path).shape[:2] for path in files]  # corrupt images, before any write
    depth_map = None
    if depth is not None:
        depth_map = read_depth_file(depth)
        (height, width), = shapes
        if depth_map.shape != (height, width):
            raise ValueError(
                f"depth {depth} is {depth_map.shape[1]}x{depth_map.shape[0]} but image "
                f"{files[0]} is {width}x{height}"
            )
    read_run_config(checkpoint)  # a missing or foreign run folder: one error, nothing created
    return _predictions(checkpoint, files, depth, depth_map, out_dir, config)


def _predictions(checkpoint: str | os.PathLike[str], files: list[Path],
                 depth: str | os.PathLike[str] | None, depth_map: np.ndarray | None,
                 out_dir: str | os.PathLike[str] | None,
                 config: PredictConfig) -> Iterator[PredictResult]:
    device = resolve_device(config.device)
    folder = (contextlib.nullcontext() if out_dir is None
              else output_folder(out_dir, SEGMENT_PREDICT))
    with folder as out:
        model, train_config = load_run(checkpoint, device, config.weights)
        isolator = load_isolator(config.isolation, config.isolator, device)
        frame_hw = run_frame_size(train_config)
        sheet = None
        if out is not None:
            _start(out, config, checkpoint=str(checkpoint), images=[str(f) for f in files],
                   depth=None if depth is None else str(depth),
                   isolation=isolation_settings(config.isolation, config.isolator),
                   classes=list(AFFORDANCES))
            sheet = ContactSheet(out, config.sheet_rows) if config.sheet_rows else None
        for path in files:
            rgb = read_rgb(path)
            isolation = None if isolator is None else isolator(rgb, name=config.object_name)
            skipped = _skipped(isolation, config.isolation_fallback)
            if skipped:
                result = PredictResult([], None, *_intrinsics(config, rgb.shape[:2]), image=path,
                                       isolation=isolation, skipped=skipped)
                if out is not None:
                    result.files["packets"] = out / f"{path.stem}_packets.json"
                    write_json(result.files["packets"], result.as_dict())
                yield result
                continue
            seen = rgb if isolation is None else isolation.image
            fit = resolve_fit(config.fit, rgb.shape[:2], frame_hw)
            prediction = predict_maps(model, seen, train_config.crop, train_config.size, device,
                                      fit=fit)
            k, source = _intrinsics(config, rgb.shape[:2])
            packets = grasp_packets(prediction.probabilities,
                                    None if config.tasks is None else list(config.tasks),
                                    depth=depth_map, intrinsics=k, normals=prediction.normals,
                                    tau=config.tau)
            result = PredictResult(packets, prediction, k, source, image=path,
                                   isolation=isolation)
            if out is not None:
                overlay = _write_files(result, rgb, path.stem, out, config.tau)
                if sheet is not None:
                    sheet.add(path.stem, rgb, result, overlay)
            yield result
        if sheet is not None:
            sheet.close()


def _skipped(isolation: Any, rule: str) -> str | None:
    """Why an image is not predicted: its isolation fell back and ``rule`` is ``skip``."""
    if isolation is None or isolation.source != "fallback" or rule != "skip":
        return None
    return (f"not predicted: isolation fell back ({isolation.fallback}: {isolation.warning}) and "
            "--isolation-fallback is skip")


def _intrinsics(config: PredictConfig,
                image_hw: tuple[int, int]) -> tuple[tuple[float, float, float, float], str]:
    if config.intrinsics is not None:
        return intrinsics_tuple(config.intrinsics), "given"
    height, width = image_hw
    return (intrinsics_tuple(default_intrinsics(height, width)),
            f"default: Kinect v1 (525, 525, 320, 240) for 640x480, scaled to {width}x{height}")


def _start(out: Path, config: PredictConfig, **extra: Any) -> None:
    """Mark an (open) prediction folder and remove the outputs of an earlier prediction."""
    mark_folder(out, SEGMENT_PREDICT, config, **extra)
    for pattern in OUTPUT_PATTERNS:
        for path in out.glob(pattern):
            path.unlink(missing_ok=True)


def _write_files(result: PredictResult, rgb: np.ndarray, stem: str, out: Path,
                 tau: float) -> np.ndarray:
    """Write the overlay, the label map, the packets (and the isolated image) of one image,
    each atomically; return the overlay."""
    overlay = render_overlay(rgb, result.prediction, result.packets, result.intrinsics, tau)
    result.files["overlay"] = write_rgb_png(out / f"{stem}_overlay.png", overlay)
    result.files["labels"] = write_label_png(out / f"{stem}_labels.png", result.prediction.labels)
    if result.isolation is not None:
        result.files["isolated"] = write_rgb_png(out / f"{stem}_isolated.png",
                                              result.isolation.image)
    result.files["packets"] = out / f"{stem}_packets.json"
    write_json(result.files["packets"], result.as_dict())
    return overlay
