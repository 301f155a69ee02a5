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
needs depth. Without ``intrinsics`` an image that is not 4:3 gets no 3-D point
(:func:`segmentation.grasp.default_camera`); its packets' ``point_note`` says why.

A batch keeps going: every image is decoded before the model loads, the ones that cannot be
read (or do not fit) are listed in :attr:`PredictionRun.failures` (and ``failures.csv``) and
every other one is predicted.

With ``isolation`` (``gdino-name``, ``gdino-generic``) the object is first composited
onto gray (:mod:`segmentation.isolation`) and the network sees that image. Where the
isolation falls back (no box, or an empty SAM mask), ``isolation_fallback="raw"`` predicts on the
image as it is and ``"skip"`` does not predict: the result has no maps and no packets, and its
``skipped`` says why (only its packets JSON is written).

Example:
    >>> rgb = synth_root / "tools" / "cup_02" / "cup_02_00000001_rgb.jpg"
    >>> depth = rgb.with_name("cup_02_00000001_depth.png")
    >>> # seg_run is trained for one step: tau=1e-6 takes the whole crop window as the mask
    >>> result = predict_file(seg_run, rgb, depth=depth, out_dir=seg_out, tasks=("contain",),
    ...                       tau=1e-6)
    >>> packet = result.packets[0]
    >>> packet.task, packet.found, packet.pixel, packet.depth_source, packet.point
    ('contain', True, (39, 31), 'pixel', None)
    >>> result.point_note  # an 80 x 64 frame is not 4:3
    'no --intrinsics and the image is not 4:3 (80x64): the Kinect v1 defaults would be ...'
    >>> sorted(result.files)
    ['labels', 'overlay', 'packets']
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from affprobe.device import resolve_device
from affprobe.images import read_depth_file, read_rgb
from affprobe.io import write_json, write_text
from affprobe.kinds import SEGMENT_PREDICT
from affprobe.runfolder import check_ownership, mark_folder, output_folder
from affprobe.taxonomy import AFFORDANCES, NUM_AFFORDANCES
from affprobe.umd import UMD_HEIGHT, UMD_WIDTH
from segmentation.augment import crop_matrix, warp
from segmentation.checkpoint import load_run
from segmentation.collapse import collapse
from segmentation.config import PredictConfig, configure, frame_size
from segmentation.contact_sheet import ContactSheet
from segmentation.evaluate import write_label_png, write_rgb_png
from segmentation.grasp import GraspPacket, default_camera, grasp_packets, intrinsics_tuple
from segmentation.grasp import default_intrinsics as default_intrinsics  # re-exported (act)
from segmentation.isolation import isolation_settings, load_isolator
from segmentation.overlay import Prediction, render_overlay
from segmentation.run_config import read_run_config

#: File suffixes read as images when a folder is given.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
#: What a prediction writes into its folder (removed when the folder is predicted into again).
OUTPUT_PATTERNS = ("*_overlay.png", "*_labels.png", "*_packets.json", "*_isolated.png",
                   "contact_sheet_*.png", "failures.csv")
#: The images that could not be predicted: ``image, error`` (written only when some failed).
FAILURES = "failures.csv"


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
    point_note: str | None = None  # why the packets found with depth have no 3-D point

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
            "packets": [{**p.as_dict(), "point_note": self.note(p)} for p in self.packets],
            "files": {k: str(v) for k, v in self.files.items()},
        }

    def note(self, packet: GraspPacket) -> str | None:
        """Why a found packet has no 3-D point although depth was given (else None)."""
        return self.point_note if packet.found and packet.point is None else None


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


def image_files(inputs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]) -> list[Path]:
    """The image files of ``inputs``: files as given, then each folder's images (the
    :data:`IMAGE_SUFFIXES`, sorted by name, not recursive; in a UMD-layout folder a frame's
    ``<frame>_depth.png`` beside its ``<frame>_rgb.jpg`` is its depth, not an image). Their
    stems name the outputs, so two images with one stem are refused."""
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    files: list[Path] = []
    for item in map(Path, inputs):
        if item.is_dir():
            found = sorted(p for p in item.iterdir() if p.is_file() and not p.name.startswith(".")
                           and p.suffix.lower() in IMAGE_SUFFIXES and not _frame_depth(p))
            if not found:
                raise FileNotFoundError(f"folder {item} holds no images "
                                        f"({', '.join(IMAGE_SUFFIXES)})")
            files += found
        else:  # a missing or unreadable file is the reader's to name
            files.append(item)
    if not files:
        raise ValueError("no image given")
    by_stem: dict[str, Path] = {}
    for path in files:
        other = by_stem.setdefault(path.stem, path)
        if other != path:
            raise ValueError(f"images {other} and {path} share the stem {path.stem!r}, which "
                             "names the output files; rename one")
    return list(dict.fromkeys(files))


def _frame_depth(path: Path) -> bool:
    """Whether ``path`` is a UMD frame's depth map: ``<frame>_depth.png`` beside
    ``<frame>_rgb.jpg``."""
    frame = path.name.removesuffix("_depth.png")
    return frame != path.name and path.with_name(f"{frame}_rgb.jpg").is_file()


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
    overwrite: bool = False,
    **settings: Any,
) -> list[PredictResult]:
    """The results of every image (see :func:`iter_predictions`, which yields them one at a
    time instead of holding every full-size map, and keeps going past unreadable images).
    Here an image that cannot be read is an error naming every such image, before the model
    loads."""
    run = iter_predictions(checkpoint, images, depth=depth, out_dir=out_dir, config=config,
                           overwrite=overwrite, **settings)
    if run.failures:
        raise ValueError(f"{len(run.failures)} of {run.total} images cannot be predicted: "
                         + "; ".join(f.line() for f in run.failures)
                         + " (iter_predictions predicts the others)")
    return list(run)


def predict_file(
    checkpoint: str | os.PathLike[str],
    image: str | os.PathLike[str],
    *,
    depth: str | os.PathLike[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    config: PredictConfig | None = None,
    overwrite: bool = False,
    **settings: Any,
) -> PredictResult:
    """Predict on one image file (see :func:`iter_predictions`)."""
    return predict_images(checkpoint, [image], depth=depth, out_dir=out_dir, config=config,
                          overwrite=overwrite, **settings)[0]


@dataclass(frozen=True)
class ImageFailure:
    """An input image that cannot be predicted, and why (one line naming the file)."""

    image: Path
    error: str
    kind: type[Exception] = ValueError

    def line(self) -> str:
        return self.error if str(self.image) in self.error else f"{self.image}: {self.error}"


def write_failures(path: Path, failures: Sequence[ImageFailure]) -> Path:
    """``failures.csv``: ``image, error``, one line per image that was not predicted."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["image", "error"])
    for failure in failures:
        writer.writerow([str(failure.image), failure.error])
    return write_text(path, buffer.getvalue())


@dataclass
class _Inputs:
    """The checked inputs of a prediction: what each readable image needs, and the failures."""

    images: list[Path]  # the readable ones, in order
    fits: dict[Path, str]  # crop or square, per readable image
    failures: list[ImageFailure]
    depth: Path | None = None
    depth_map: np.ndarray | None = None
    point_notes: dict[Path, str] = field(default_factory=dict)  # why no 3-D point (with depth)


def _decode(files: list[Path]) -> tuple[dict[Path, tuple[int, int]], list[ImageFailure]]:
    """The size of every image that decodes fully, and a failure for each that does not."""
    shapes: dict[Path, tuple[int, int]] = {}
    failures: list[ImageFailure] = []
    for path in files:
        try:
            shapes[path] = read_rgb(path).shape[:2]
        except (ValueError, OSError) as err:  # missing, a folder, truncated, not an image
            failures.append(ImageFailure(path, str(err), type(err)))
    return shapes, failures


def check_inputs(checkpoint: str | os.PathLike[str],
                 images: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
                 depth: str | os.PathLike[str] | None, config: PredictConfig) -> _Inputs:
    """Every input of a prediction checked before any model loads: each image decoded (the
    ones that do not are failures, unless nothing else is left: then one error naming each),
    the depth map (with a single image), the run folder, and each image's fit."""
    files = image_files(images)
    if depth is not None and len(files) != 1:
        raise ValueError(f"a depth map goes with a single image; {len(files)} images were given")
    shapes, failures = _decode(files)
    if not shapes:
        _nothing_left(failures)
    inputs = _Inputs(list(shapes), {}, failures)
    if depth is not None:
        (path, (height, width)), = shapes.items()
        inputs.depth, inputs.depth_map = Path(depth), read_depth_file(depth)
        if inputs.depth_map.shape != (height, width):
            raise ValueError(
                f"depth {depth} is {inputs.depth_map.shape[1]}x{inputs.depth_map.shape[0]} but "
                f"image {path} is {width}x{height}")
        note = _intrinsics(config, (height, width))[2]
        if note is not None:
            inputs.point_notes[path] = note
    train_config, _ = read_run_config(checkpoint)  # a missing or foreign run: nothing created
    frame_hw = run_frame_size(train_config)
    for path, shape in shapes.items():
        inputs.fits[path] = resolve_fit(config.fit, shape, frame_hw)
        if inputs.fits[path] == "crop" and train_config.crop > min(shape):
            inputs.failures.append(ImageFailure(path, (
                f"{path} is {shape[1]}x{shape[0]} but the run works on a centre "
                f"{train_config.crop}x{train_config.crop} crop (--fit crop); use --fit square")))
    failed = {f.image for f in inputs.failures}
    inputs.images = [path for path in inputs.images if path not in failed]
    inputs.failures.sort(key=lambda f: files.index(f.image))
    if not inputs.images:
        _nothing_left(inputs.failures)
    return inputs


def _nothing_left(failures: list[ImageFailure]) -> NoReturn:
    """Raise the error of the one image given, or one naming each image."""
    if len(failures) == 1:
        raise failures[0].kind(failures[0].line())
    raise ValueError(f"none of the {len(failures)} images can be predicted: "
                     + "; ".join(f.line() for f in failures))


class PredictionRun:
    """The predictions of :func:`iter_predictions`. Iterating yields a :class:`PredictResult`
    per readable image, one at a time (the model loads on the first); it can be iterated once.

    ``failures`` are the images that cannot be predicted (:class:`ImageFailure`, in input
    order), ``total`` counts every input image; once the iteration has ended, ``sheets`` are
    the contact-sheet pages written and ``failures_file`` the ``failures.csv`` (with an output
    folder and some failures; else None).
    """

    def __init__(self, checkpoint: str | os.PathLike[str], inputs: _Inputs,
                 out_dir: str | os.PathLike[str] | None, config: PredictConfig,
                 overwrite: bool) -> None:
        self.checkpoint, self.inputs, self.config = checkpoint, inputs, config
        self.out = None if out_dir is None else Path(out_dir)
        self.overwrite = overwrite
        self.failures = list(inputs.failures)
        self.total = len(inputs.images) + len(inputs.failures)
        self.skipped = 0  # images not predicted because their isolation fell back (skip)
        self.sheets: list[Path] = []
        self.failures_file: Path | None = None
        self._iterated = False

    @property
    def warnings(self) -> list[str]:
        """A line per image whose packets get no 3-D point: not 4:3, no ``--intrinsics``."""
        return [f"{path}: {note}" for path, note in self.inputs.point_notes.items()]

    def __iter__(self) -> Iterator[PredictResult]:
        if self._iterated:
            raise RuntimeError("a PredictionRun is iterated once; call iter_predictions again")
        self._iterated = True
        return _predictions(self)

    def summary(self) -> str:
        """One line: how many images were predicted, where, and which failed."""
        predicted = self.total - len(self.failures) - self.skipped
        line = f"predicted {predicted} of {self.total} images"
        if self.out is not None:
            line += f": {self.out}"
        if self.skipped:
            line += f"; {self.skipped} skipped (isolation fell back)"
        if self.failures and self.failures_file is not None:
            line += f"; {len(self.failures)} failed, listed in {self.failures_file}"
        elif self.failures:
            line += f"; {len(self.failures)} failed: " + "; ".join(f.line()
                                                                    for f in self.failures)
        return line


def iter_predictions(
    checkpoint: str | os.PathLike[str],
    images: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    *,
    depth: str | os.PathLike[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    config: PredictConfig | None = None,
    overwrite: bool = False,
    **settings: Any,
) -> PredictionRun:
    """Maps, packets (every class found, or ``tasks``) and files of each image, one at a time.

    ``images``: image files and folders (:func:`image_files`); ``depth`` (a uint16 millimetre
    PNG or ``.npy`` metres) goes with a single image. ``config`` and/or ``settings``
    (:class:`PredictConfig` fields: ``tasks``, ``intrinsics``, ``tau``, ``fit``, ``isolation``,
    ``object_name``, ...) choose what is computed. Before any model loads, the settings, every
    image (decoded whole), the depth, the run folder and the output folder are checked
    (:func:`check_inputs`): the images that cannot be predicted become the run's ``failures``
    and the others are predicted; when none can be (or the one image given cannot), that is
    one error and nothing is written. Without ``intrinsics``, an image that is not 4:3 gets no
    3-D point (:func:`segmentation.grasp.default_camera`): its packets' ``point_note`` says why.

    With ``out_dir`` (opened with :func:`affprobe.runfolder.output_folder`; a folder of an
    earlier prediction is replaced only with ``overwrite``, its outputs removed first): per
    image ``<stem>_overlay.png`` (:func:`segmentation.overlay.render_overlay`),
    ``<stem>_labels.png`` (Eq. 3 label ids, 8-bit), ``<stem>_packets.json`` and, isolated,
    ``<stem>_isolated.png``; ``contact_sheet_NN.png`` pages of ``sheet_rows`` images
    (:mod:`segmentation.contact_sheet`); ``failures.csv`` (``image, error``) when some image
    failed; ``run.json`` (kind ``segment predict``). An image skipped by
    ``isolation_fallback="skip"`` (its isolation fell back) gets only its
    ``<stem>_packets.json`` and no contact-sheet row. ``progress`` shows a bar over the images
    (stderr; not for a single image).
    """
    if settings.get("intrinsics") is not None:  # also an Intrinsics object or a 3x3 K
        settings["intrinsics"] = intrinsics_tuple(settings["intrinsics"])
    config = configure(PredictConfig, config, **settings)
    inputs = check_inputs(checkpoint, images, depth, config)
    if out_dir is not None:
        check_ownership(Path(out_dir).expanduser(), SEGMENT_PREDICT, overwrite=overwrite)
    return PredictionRun(checkpoint, inputs, out_dir, config, overwrite)


def _predictions(run: PredictionRun) -> Iterator[PredictResult]:
    config, inputs = run.config, run.inputs
    device = resolve_device(config.device)
    folder = (contextlib.nullcontext() if run.out is None
              else output_folder(run.out, SEGMENT_PREDICT, overwrite=run.overwrite))
    with folder as out:
        model, train_config = load_run(run.checkpoint, device, config.weights)
        isolator = load_isolator(config.isolation, config.isolator, device)
        sheet = None
        if out is not None:
            _start(out, config, checkpoint=str(run.checkpoint),
                   images=[str(f) for f in inputs.images],
                   failed=[str(f.image) for f in run.failures],
                   depth=None if inputs.depth is None else str(inputs.depth),
                   isolation=isolation_settings(config.isolation, config.isolator),
                   classes=list(AFFORDANCES))
            sheet = ContactSheet(out, config.sheet_rows) if config.sheet_rows else None
        with tqdm(total=len(inputs.images), desc="predict", unit="image",
                  disable=not config.progress or len(inputs.images) < 2) as bar:
            for path in inputs.images:
                try:
                    rgb = read_rgb(path)
                except (ValueError, OSError) as err:  # changed since it was checked
                    run.failures.append(ImageFailure(path, str(err), type(err)))
                    bar.update()
                    continue
                isolation = None if isolator is None else isolator(rgb, name=config.object_name)
                result = _predict_one(model, train_config, device, run, path, rgb, isolation)
                if out is not None:
                    _write_outputs(result, rgb, out, config.tau, sheet)
                run.skipped += result.skipped is not None
                bar.update()
                yield result
        if sheet is not None:
            run.sheets = sheet.close()
        if out is not None and run.failures:
            run.failures_file = write_failures(out / FAILURES, run.failures)


def _predict_one(model: Any, train_config: Any, device: Any, run: PredictionRun, path: Path,
                 rgb: np.ndarray, isolation: Any) -> PredictResult:
    """The result of one image (maps, packets), or why it was skipped."""
    config, inputs = run.config, run.inputs
    k, source, note = _intrinsics(config, rgb.shape[:2])
    skipped = _skipped(isolation, config.isolation_fallback)
    if skipped:
        return PredictResult([], None, k, source, image=path, isolation=isolation,
                             skipped=skipped)
    seen = rgb if isolation is None else isolation.image
    prediction = predict_maps(model, seen, train_config.crop, train_config.size, device,
                              fit=inputs.fits[path])
    packets = grasp_packets(prediction.probabilities,
                            None if config.tasks is None else list(config.tasks),
                            depth=inputs.depth_map, intrinsics=k, normals=prediction.normals,
                            tau=config.tau)
    note = note if inputs.depth_map is not None else None
    if note is not None:  # guessed, anisotropic intrinsics: no 3-D point from them
        packets = [dataclasses.replace(p, point=None) for p in packets]
    return PredictResult(packets, prediction, k, source, image=path, isolation=isolation,
                         point_note=note)


def _write_outputs(result: PredictResult, rgb: np.ndarray, out: Path, tau: float,
                   sheet: ContactSheet | None) -> None:
    """Write an image's files (only its packets JSON when it was skipped) and its sheet row."""
    stem = result.image.stem
    if result.skipped:
        result.files["packets"] = out / f"{stem}_packets.json"
        write_json(result.files["packets"], result.as_dict())
        return
    overlay = _write_files(result, rgb, stem, out, tau)
    if sheet is not None:
        sheet.add(stem, rgb, result, overlay)


def _skipped(isolation: Any, rule: str) -> str | None:
    """Why an image is not predicted: its isolation fell back and ``rule`` is ``skip``."""
    if isolation is None or isolation.source != "fallback" or rule != "skip":
        return None
    return (f"not predicted: isolation fell back ({isolation.fallback}: {isolation.warning}) and "
            "--isolation-fallback is skip")


def _intrinsics(config: PredictConfig, image_hw: tuple[int, int]
                ) -> tuple[tuple[float, float, float, float], str, str | None]:
    """The intrinsics of an image, where they came from, and why they give no 3-D point."""
    if config.intrinsics is not None:
        return intrinsics_tuple(config.intrinsics), "given", None
    return default_camera(*image_hw)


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
