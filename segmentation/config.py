"""The settings of every segmentation stage, one dataclass each: the single source of defaults.

Each field declares its command-line flag with :func:`affprobe.config.option`; the ``segment``
commands generate their flags from these classes and build the config back from them.
``validate()`` checks a whole config (sizes, ranges, names, files, the device) before a model
loads or data is read, and returns it; every stage calls it first. Configs are written into the
``run.json`` beside every output. This module imports neither torch nor numpy, so the command
line starts fast.

=================  ==============================  ===========================================
stage              config                          used by
=================  ==============================  ===========================================
training           :class:`TrainConfig`            ``train``, ``segment train``
(its parts)        :class:`DataConfig`,            ``UMDSegmentationDataset``, ``build_model``
                   :class:`ModelConfig`,
                   :class:`AugmentConfig`
evaluation         :class:`EvalConfig`             ``evaluate_folders/_checkpoint``, ``eval``
prediction         :class:`PredictConfig`          ``predict_images``, ``segment predict``
isolation          :class:`IsolationConfig`        nested in the two above
report             :class:`ReportConfig`           ``write_report``, ``segment report``
normals            :class:`NormalsConfig`,         ``segment normals``, ``audit_dataset``
                   :class:`AuditConfig`
=================  ==============================  ===========================================

Example:
    >>> config = TrainConfig(data=str(synth_root), out="runs/seed42", backbone="tiny", size=100)
    >>> config.validate()
    Traceback (most recent call last):
    ...
    ValueError: size 100 is not divisible by the backbone patch size 14; use e.g. 98
    >>> configure(EvalConfig, None, split="val").split
    'val'
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from affprobe.config import (
    Interval,
    argument_type,
    check_numbers,
    device_option,
    nested,
    option,
    split_list,
)
from affprobe.device import check_device, cuda_available
from affprobe.taxonomy import affordance_id
from affprobe.weights import check_pickle

#: Registry names of the backbones and the Hugging Face ids they stand for (``tiny`` and
#: ``tiny-small`` are random DINOv2s built locally, see :mod:`segmentation.backbone`).
BACKBONES: dict[str, str | None] = {
    "dinov2-base": "facebook/dinov2-with-registers-base",
    "dinov2-small": "facebook/dinov2-with-registers-small",
    "tiny": None,
    "tiny-small": None,
}
#: The ViT-S counterpart of a registry backbone: the backbone ablation of Sec. 6.3.
SMALL_BACKBONES = {"dinov2-base": "dinov2-small", "tiny": "tiny-small"}
#: Registry names of the object-isolation models (Sec. 6.3, Tab. 5) and their Hugging Face ids.
#: The paper names neither size; the defaults are SAM ViT-H (the SAM authors' default model)
#: and Grounding DINO base (the larger of the two transformers releases).
SEGMENTERS: dict[str, str] = {
    "sam-vit-base": "facebook/sam-vit-base",
    "sam-vit-large": "facebook/sam-vit-large",
    "sam-vit-huge": "facebook/sam-vit-huge",
}
DETECTORS: dict[str, str] = {
    "grounding-dino-tiny": "IDEA-Research/grounding-dino-tiny",
    "grounding-dino-base": "IDEA-Research/grounding-dino-base",
}
#: The isolation regimes of Tab. 5: the object composited onto gray through a SAM mask, its box
#: from the ground truth (``oracle``) or Grounding DINO prompted with the category name or a
#: generic prompt (:mod:`segmentation.isolation`).
REGIMES = ("oracle", "gdino-name", "gdino-generic")
#: Every setting of ``isolation``: ``none`` (the raw image) and the regimes.
ISOLATIONS = ("none", *REGIMES)
#: The settings of ``isolation`` a prediction takes: a plain image has no ground-truth box.
PREDICT_ISOLATIONS = ("none", "gdino-name", "gdino-generic")
#: What a frame whose isolation fell back (no box, or an empty SAM mask) becomes: scored on its
#: raw image (``raw``), or left out of the scores (``skip``; ``segment predict``: not predicted).
ISOLATION_FALLBACKS = ("raw", "skip")
#: The gray the background becomes.
DEFAULT_GRAY = 128
#: How ``segment predict`` fits an image to the network input (see :class:`PredictConfig`).
FITS = ("auto", "crop", "square")
#: Patch size and depth shared by every registry backbone (ViT-x/14, 12 blocks).
BACKBONE_PATCH_SIZE = 14
BACKBONE_BLOCKS = 12
#: 0-based blocks tapped by default; ``hidden_states[k + 1]`` is block k's output.
DEFAULT_TAPS: tuple[int, ...] = (2, 5, 8, 11)
ARCHITECTURES = ("dinov2-decoder", "deeplabv3")
#: Splits of a UMD folder (see :mod:`segmentation.data`).
SPLITS = ("train", "val", "trainval", "test")
NORMAL_SOURCES = ("depth", "file")
NORMAL_REGIONS = ("object", "valid")
#: Which weights of a run a stage reads: those of the best validation loss so far, or the last
#: epoch's (the files :func:`weights_file` names).
WEIGHTS = ("best", "last")
#: The Eq. (3) / Eq. (2) threshold on the sigmoid maps.
DEFAULT_TAU = 0.5
#: Normals from depth (Sec. 4.3): median filter size and the largest relative depth step
#: between two neighbours of one surface.
DEFAULT_MEDIAN = 5
DEFAULT_MAX_JUMP = 0.05
#: Cap of the class weights w_c (Eq. 12).
DEFAULT_WEIGHT_CAP = 15.0
#: Ranges of number settings shared by several fields (see :func:`affprobe.config.option`).
SEED_INTERVAL = "[0, inf)"
WIDTH_INTERVAL = "[1, inf)"
LOSS_WEIGHT_INTERVAL = "[0, 100]"
#: The smallest focal length accepted, in pixels (``affprobe act`` checks the same): under one
#: pixel a 640-pixel-wide image would span more than 179.6 degrees, no pinhole camera, and
#: intrinsics normalised by the image size (fx ~ 0.8, cx ~ 0.5) are refused instead of giving
#: points hundreds of times too far out.
MIN_FOCAL_PX = 1.0

Config = TypeVar("Config")


def weights_file(which: str) -> str:
    """The file name of a run's ``best`` or ``last`` weights (:data:`WEIGHTS`).

    >>> weights_file("best")
    'best.safetensors'
    """
    _check_choice("weights", which, WEIGHTS)
    return f"{which}.safetensors"


def configure(cls: type[Config], config: Config | None = None, **settings: Any) -> Config:
    """``config`` (default: ``cls()``) with ``settings`` (field values) replaced, validated."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(settings) - names)
    if unknown:
        raise TypeError(f"{cls.__name__} has no setting {', '.join(unknown)}; its settings are "
                        f"{', '.join(sorted(names))}")
    config = dataclasses.replace(config if config is not None else cls(), **settings)
    config.validate()
    return config


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def check_intrinsics(values: Sequence[float] | None, flag: str = "--intrinsics") -> None:
    """``None``, or four finite numbers ``fx, fy, cx, cy`` in pixels with ``fx, fy >=``
    :data:`MIN_FOCAL_PX` (as ``affprobe act`` accepts); else one error naming ``flag``.

    >>> check_intrinsics((525.0, 525.0, 319.5, 239.5))
    >>> check_intrinsics((0.8, 0.8, 0.5, 0.5))
    Traceback (most recent call last):
    ...
    ValueError: --intrinsics: expected four numbers fx,fy,cx,cy in pixels, ... [0.8, 0.8, 0.5, 0.5]
    """
    if values is None:
        return
    values = [float(v) for v in values]
    _require(
        len(values) == 4 and all(math.isfinite(v) for v in values)
        and min(values[:2]) >= MIN_FOCAL_PX,
        f"{flag}: expected four numbers fx,fy,cx,cy in pixels, all finite, with fx, fy >= "
        f"{MIN_FOCAL_PX:g} (the focal lengths), got {len(values)} numbers {values}",
    )


def check_median(size: int) -> None:
    """A median filter size: 0 or 1 (none), or an odd number."""
    _require(size >= 0 and (size <= 1 or size % 2 == 1),
             f"median filter size must be 0 (none) or odd, got {size}")


def check_run_device(device: str) -> None:
    """``auto``, ``cpu``, ``cuda`` or ``cuda:N``; CUDA only where torch sees a GPU."""
    check_device(device)
    if device.startswith("cuda"):
        _require(cuda_available(), f"device {device!r} requested but torch sees no CUDA device")


#: The threshold's range: a pixel is in a mask where p > tau, so 0 would take every pixel and
#: 1 none.
TAU_INTERVAL = "(0, 1)"


def _check_tau(tau: float) -> None:
    _require(tau in Interval.parse(TAU_INTERVAL), f"tau must be in {TAU_INTERVAL}, got {tau} "
             "(--tau: a pixel is in a mask where p > tau)")


def _check_choice(name: str, value: Any, choices: Sequence[Any]) -> None:
    _require(value in choices,
             f"unknown {name} {value!r}; expected one of {', '.join(map(str, choices))}")


def check_predict_isolation(isolation: str) -> str:
    """An ``isolation`` a prediction takes (:data:`PREDICT_ISOLATIONS`); ``oracle`` is refused
    with why: it takes its box from the ground truth."""
    _require(isolation != "oracle", "isolation 'oracle' takes its box from the ground truth, "
             "which plain images lack; use gdino-name or gdino-generic (oracle is for segment "
             "eval)")
    _check_choice("isolation", isolation, PREDICT_ISOLATIONS)
    return isolation


def frame_size(root: str | os.PathLike[str]) -> tuple[int, int]:
    """Height and width of the first frame of a UMD-layout folder (read from its RGB header)."""
    from affprobe.images import image_size  # lazy: keeps this leaf free of numpy and PIL
    from affprobe.umd import UMDDataset  # lazy: as above

    frames = UMDDataset(root).frames()
    _require(bool(frames), f"{root} holds no frames (no tools/<tool>_<NN>/*_rgb.jpg)")
    return image_size(frames[0].rgb_path)


@dataclass
class AugmentConfig:
    """Ranges of the random joint augmentation of training items (Eq. 16)."""

    rotate_deg: float = option(15.0, help="largest in-plane rotation, degrees",
                               interval="[0, 180]", metavar="DEG")
    flip_prob: float = option(0.5, help="probability of a horizontal flip", interval="[0, 1]",
                              metavar="P")
    scale_min: float = option(0.85, help="smallest zoom factor", interval="(0, 10]", metavar="S")
    scale_max: float = option(1.2, help="largest zoom factor", interval="(0, 10]", metavar="S")
    translate_frac: float = option(0.1, help="largest shift, as a fraction of the input size",
                                   interval="[0, 1]", metavar="FRAC")
    brightness: float = option(0.2, help="largest relative brightness change", interval="[0, 1)",
                               metavar="FRAC")
    contrast: float = option(0.2, help="largest relative contrast change", interval="[0, 1)",
                             metavar="FRAC")
    saturation: float = option(0.2, help="largest relative saturation change", interval="[0, 1)",
                               metavar="FRAC")

    def validate(self) -> AugmentConfig:
        check_numbers(self)  # every number finite and in its field's interval, first
        _require(self.scale_min <= self.scale_max,
                 f"need 0 < scale_min <= scale_max (--aug-scale-min, --aug-scale-max), got "
                 f"{self.scale_min} and {self.scale_max}")
        return self


@dataclass
class DataConfig:
    """How frames become items: crop, size, carve-out, normals and augmentation."""

    crop: int = option(448, help="centre crop of the frame, pixels (then resized to --size)",
                       interval="[1, inf)", metavar="N")
    size: int = option(448, help="network input size, pixels (a multiple of the patch size)",
                       interval="[1, inf)", metavar="N")
    seed: int = option(42, help="seed of the training run: initialisation, batch order and "
                                "augmentation", interval=SEED_INTERVAL, metavar="SEED")
    split_seed: int = option(0, help="seed of the validation carve-out (and so of the class "
                                     "weights), fixed apart from --seed so that every seed "
                                     "trains on the same frames", interval=SEED_INTERVAL,
                             metavar="SEED")
    val_fraction: float = option(0.3, help="share of the official training frames held out "
                                           "for validation", metavar="FRAC")
    median: int = option(DEFAULT_MEDIAN, help="median filter size of normals from depth "
                                              "(0: none)", interval="[0, inf)", metavar="N")
    max_jump: float = option(DEFAULT_MAX_JUMP, help="largest depth step between neighbours of "
                                                    "one surface, relative to the depth",
                             interval="(0, inf)", metavar="FRAC")
    intrinsics: tuple[float, ...] | None = option(
        None, help="fx,fy,cx,cy in pixels, fx, fy >= 1 (default: the folder's intrinsics.json, "
                   "else Kinect v1)", metavar="FX,FY,CX,CY")
    normals_source: str = option("depth", choices=NORMAL_SOURCES,
                                 help="depth (Sec. 4.3) or a synthetic set's exact normal files")
    normals_cache: str = option("auto", help="auto (the affprobe cache), none, or a folder",
                                metavar="auto|none|DIR")
    augment: bool = option(True, help="random joint augmentation of training items")
    augmentation: AugmentConfig = nested(AugmentConfig, prefix="aug-")
    max_frames: int | None = option(None, metavar="N",
                                    help="use N evenly spaced frames of each split",
                                    interval="[1, inf)")

    def validate(self) -> DataConfig:
        check_numbers(self)  # every number finite and in its field's interval, first
        _require(0.0 < self.val_fraction < 1.0,
                 f"val_fraction must be in (0, 1), got {self.val_fraction} (--val-fraction)")
        check_median(self.median)
        check_intrinsics(self.intrinsics)
        _check_choice("normals_source", self.normals_source, NORMAL_SOURCES)
        self.augmentation.validate()
        return self


@dataclass
class ModelConfig:
    """What :func:`segmentation.model.build_model` needs (default widths: Sec. 4.1)."""

    arch: str = option("dinov2-decoder", choices=ARCHITECTURES,
                       help="the decoder over frozen DINOv2, or the DeepLabV3 control")
    backbone: str = option("dinov2-base",
                           help="dinov2-base, dinov2-small, tiny, tiny-small, a local folder or "
                                "a hub id", metavar="NAME|PATH|HUB_ID")
    allow_download: bool = option(False, help="fetch the backbone if it is not cached")
    allow_pickle: bool = option(False, help="load a backbone (or --deeplab-weights) stored only "
                                            "as pickled weights (.bin, .pt: they can run code "
                                            "when loaded); only for files you trust")
    no_normals: bool = option(False, help="segmentation only: no normal head, "
                                          "lambda_n = lambda_s = 0")
    taps: tuple[int, ...] = option(DEFAULT_TAPS, help="0-based backbone blocks tapped",
                                   interval="[0, inf)", metavar="LIST")
    tap_norm: bool = option(True, help="apply the backbone's final LayerNorm to every tap "
                                       "(default on: the taps DINOv2's own "
                                       "get_intermediate_layers(norm=True) gives and DPT / Depth "
                                       "Anything heads read); --no-tap-norm: the raw block "
                                       "outputs")
    detail_channels: tuple[int, ...] = option((32, 64, 96, 128),
                                              help="widths of the spatial-detail encoder",
                                              interval=WIDTH_INTERVAL, metavar="LIST")
    proj_channels: int = option(256, help="width of each tap's 1x1 projection",
                                interval=WIDTH_INTERVAL, metavar="N")
    fusion_channels: int = option(256, help="width of the fused tap features",
                                  interval=WIDTH_INTERVAL, metavar="N")
    decoder_channels: tuple[int, ...] = option((160, 112, 64, 32),
                                               help="widths of the fusion stages",
                                               interval=WIDTH_INTERVAL, metavar="LIST")
    normal_hidden: int = option(32, help="hidden width of the normal head",
                                interval=WIDTH_INTERVAL, metavar="N")
    deeplab_weights: str | None = option(
        None, metavar="FILE",
        help="deeplabv3: a local torchvision DeepLabV3-ResNet50 or ResNet-50 state dict to start "
             "from, as the paper's fine-tuned control (nothing downloads); without it the control "
             "starts from random weights and is labelled 'random init' in every report")

    def validate(self) -> ModelConfig:
        check_numbers(self)
        _check_choice("arch", self.arch, ARCHITECTURES)
        if self.arch == "dinov2-decoder":
            _check_backbone(self.backbone)
            registry = self.backbone in BACKBONES
            _require(bool(self.taps) and len(set(self.taps)) == len(self.taps)
                     and min(self.taps) >= 0
                     and (not registry or max(self.taps) < BACKBONE_BLOCKS),
                     f"taps {list(self.taps)} must be distinct blocks in 0.."
                     f"{BACKBONE_BLOCKS - 1 if registry else 'N-1'}")
            _require(len(self.decoder_channels) == len(self.detail_channels),
                     f"decoder_channels {list(self.decoder_channels)} and detail_channels "
                     f"{list(self.detail_channels)} must have the same length (one fusion "
                     "stage per skip)")
            _require(self.deeplab_weights is None,
                     "deeplab_weights is only used with --arch deeplabv3")
        elif self.deeplab_weights is not None:
            path = Path(self.deeplab_weights).expanduser()
            _require(path.is_file(), f"DeepLabV3 weights file {path} does not exist")
            check_pickle([path], self.allow_pickle)  # a .pth only with --allow-pickle
        return self

    def patch_size(self) -> int | None:
        """The backbone's patch size where it is known without loading it."""
        if self.arch != "dinov2-decoder":
            return None
        if self.backbone in BACKBONES:
            return BACKBONE_PATCH_SIZE
        config_file = Path(self.backbone).expanduser() / "config.json"
        try:
            return int(json.loads(config_file.read_text(encoding="utf-8"))["patch_size"])
        except (OSError, ValueError, KeyError, TypeError):
            return None  # a hub id, or no readable config: checked when the backbone loads


def _check_backbone(name: str) -> None:
    _check_model("backbone", name, BACKBONES)


def _check_model(what: str, name: str, registry: dict[str, Any]) -> None:
    if name in registry or Path(name).expanduser().is_dir():
        return
    hub_id = name.count("/") == 1 and not name.startswith(("/", ".", "~"))
    _require(hub_id, f"{what} {name!r} is neither a registry name "
                     f"({', '.join(registry)}), a local folder nor a Hugging Face id "
                     "(owner/name)")


@dataclass
class TrainConfig(DataConfig, ModelConfig):
    """Every setting of a training run; the defaults are Tab. 1's."""

    data: str = option("", help="UMD-layout folder (real UMD or affprobe synthetic scenes)",
                       metavar="DIR")
    out: str = option("", help="run folder", required=True, metavar="DIR")
    epochs: int = option(25, help="epochs of the schedule", interval="[1, inf)", metavar="N")
    batch_size: int = option(8, help="global batch size (split over the processes)", metavar="N")
    lr: float = option(1e-4, help="AdamW peak learning rate", interval="(0, 1]")
    weight_decay: float = option(1e-4, help="AdamW weight decay", interval="[0, 1]", metavar="WD")
    warmup_epochs: float = option(2.0, help="linear warm-up, then cosine decay to 0",
                                  interval="[0, inf)", metavar="EPOCHS")
    lambda_n: float = option(5.0, help="weight of the normal cosine loss",
                             interval=LOSS_WEIGHT_INTERVAL, metavar="W")
    lambda_s: float = option(0.5, help="weight of the edge-aware smoothness prior",
                             interval=LOSS_WEIGHT_INTERVAL, metavar="W")
    gamma: float = option(10.0, help="image-edge sensitivity of the smoothness prior",
                          interval="[0, 1000]")
    weight_cap: float = option(DEFAULT_WEIGHT_CAP, help="cap of the class weights w_c",
                               interval="(0, 1000]", metavar="W")
    num_workers: int = option(2, help="data-loading worker processes", interval="[0, inf)",
                              metavar="N")
    device: str = device_option("where the model trains")
    amp: bool = option(True, help="bf16 autocast on CUDA")
    curves: bool = option(True, help="draw curves.png (Fig. 2) after every epoch")
    resume: bool = option(False, help="continue the run in --out (flags not given keep the "
                                      "run's values)")

    def validate(self) -> TrainConfig:
        """Check every setting, then the data folder (its first frame's size) and the device;
        return ``self``."""
        check_numbers(self)  # every number finite and in its field's interval, first
        DataConfig.validate(self)
        ModelConfig.validate(self)
        _require(self.batch_size >= 1,
                 f"batch_size must be >= 1, got {self.batch_size} (--batch-size)")
        patch = self.patch_size()
        if patch:
            _require(self.size % patch == 0,
                     f"size {self.size} is not divisible by the backbone patch size {patch}; "
                     f"use e.g. {patch * max(1, self.size // patch)}")
        _require(bool(self.data and self.out),
                 "data (--data, a UMD-layout folder) and out (--out, the run folder) are required")
        _require(Path(self.data).is_dir(), f"data folder {self.data} does not exist")
        height, width = frame_size(self.data)
        _require(self.crop <= min(height, width),
                 f"crop {self.crop} is larger than the frames of {self.data} ({height}x{width})")
        check_run_device(self.device)
        return self


@dataclass
class IsolationConfig:
    """The models of object isolation (Sec. 6.3, Tab. 5; :mod:`segmentation.isolation`)."""

    segmenter: str = option("sam-vit-huge", help="SAM checkpoint: sam-vit-base, sam-vit-large, "
                                                 "sam-vit-huge, a local folder or a hub id",
                            metavar="NAME|PATH|HUB_ID")
    detector: str = option("grounding-dino-base",
                           help="Grounding DINO checkpoint of the gdino-* regimes: "
                                "grounding-dino-tiny, grounding-dino-base, a local folder or a "
                                "hub id", metavar="NAME|PATH|HUB_ID")
    box_threshold: float = option(0.35, help="Grounding DINO keeps the boxes scoring above it",
                                  interval="[0, 1)", metavar="SCORE")
    gray: int = option(DEFAULT_GRAY, help="gray level (0-255, every channel) of the background",
                       interval="[0, 255]", metavar="LEVEL")
    allow_download: bool = option(False, help="fetch a checkpoint that is not cached")

    def validate(self) -> IsolationConfig:
        check_numbers(self)
        _check_model("segmenter", self.segmenter, SEGMENTERS)
        _check_model("detector", self.detector, DETECTORS)
        return self


@dataclass
class EvalConfig:
    """Settings of an evaluation (written to ``run.json``).

    ``beta2`` is 0.3 as in the paper's Tab. 2 (the official toolkit's own default call is
    equivalent to 1.0). ``split``, ``weights``, ``batch_size``, ``device``, ``examples`` and
    ``normal_region`` apply to checkpoint evaluations, as does ``isolation`` (the object
    composited onto gray before the model sees it, Tab. 5) with its models in ``isolator``.
    """

    beta2: float = option(0.3, help="beta^2 of the weighted F-measure", interval="(0, inf)")
    tau: float = option(DEFAULT_TAU, help="Eq. (3) threshold on the sigmoid maps",
                        interval=TAU_INTERVAL)
    split: str = option("test", choices=SPLITS, help="split to evaluate")
    weights: str = option("best", choices=WEIGHTS, help="which weights of the run")
    normal_region: str = option("object", choices=NORMAL_REGIONS,
                                help="pixels scored for normals: object (label > 0) or every "
                                     "pixel with a valid target normal")
    batch_size: int = option(4, help="frames per forward pass", interval="[1, inf)", metavar="N")
    device: str = device_option("where the model runs")
    examples: int = option(6, help="frames (one per tool) saved for the Fig. 4 grid",
                           interval="[0, inf)", metavar="N")
    limit: int | None = option(None, metavar="N", help="evaluate only the first N images",
                               interval="[1, inf)")
    progress: bool = option(True, help="show progress bars")
    isolation: str = option("none", choices=ISOLATIONS,
                            help="composite the object onto gray through a SAM mask first "
                                 "(Tab. 5), its box from the ground truth (oracle) or Grounding "
                                 "DINO with the category name or a generic prompt")
    isolation_fallback: str = option(
        "raw", choices=ISOLATION_FALLBACKS,
        help="a frame whose isolation fell back (no box, or an empty SAM mask): raw: scored on "
             "its raw image; skip: left out of the scores (the isolation table says how many "
             "frames were scored)")
    isolator: IsolationConfig = nested(IsolationConfig, prefix="")

    def validate(self) -> EvalConfig:
        check_numbers(self)  # every number finite and in its field's interval, first
        _check_tau(self.tau)
        _check_choice("split", self.split, SPLITS)
        _check_choice("weights", self.weights, WEIGHTS)
        _check_choice("normal_region", self.normal_region, NORMAL_REGIONS)
        _check_choice("isolation", self.isolation, ISOLATIONS)
        _check_choice("isolation_fallback", self.isolation_fallback, ISOLATION_FALLBACKS)
        self.isolator.validate()
        check_run_device(self.device)
        return self


@dataclass
class PredictConfig:
    """Settings of ``predict_file`` / ``segment predict`` (written to ``run.json``)."""

    tasks: tuple[str, ...] | None = option(
        None, flag="task", parse=split_list, metavar="TASK[,TASK]",
        help="affordances to pack (comma-separated; default: every class found)")
    intrinsics: tuple[float, ...] | None = option(
        None, metavar="FX,FY,CX,CY",
        help="the image's fx,fy,cx,cy in pixels, fx, fy >= 1 (default: Kinect v1, scaled to the "
             "image size)")
    tau: float = option(DEFAULT_TAU, help="mask threshold of the packets (Eq. 2)",
                        interval=TAU_INTERVAL)
    device: str = device_option("where the models run")
    weights: str = option("best", choices=WEIGHTS, help="which weights of the run")
    fit: str = option("auto", choices=FITS,
                      help="crop: the run's centre crop window (as in evaluation); square: the "
                           "largest centred square, resized to the run's input size; auto: crop "
                           "for images of the size of the run's frames, else square")
    isolation: str = option("none", parse=argument_type(check_predict_isolation),
                            metavar="{" + ",".join(PREDICT_ISOLATIONS) + "}",
                            help="composite the object onto gray through a SAM mask first, its "
                                 "box from Grounding DINO prompted with --object-name "
                                 "(gdino-name) or a generic prompt (gdino-generic)")
    object_name: str | None = option(None, metavar="NAME",
                                     help="the object's name, for --isolation gdino-name (only "
                                          "there)")
    isolation_fallback: str = option(
        "raw", choices=ISOLATION_FALLBACKS,
        help="an image whose isolation fell back (no box, or an empty SAM mask): raw: predicted "
             "on as it is; skip: not predicted (no packets; its JSON says why)")
    isolator: IsolationConfig = nested(IsolationConfig, prefix="")
    sheet_rows: int = option(8, help="images per contact-sheet page written with --out "
                                     "(0: none)", interval="[0, inf)", metavar="N")
    progress: bool = option(True, help="show a progress bar over the images (stderr)")

    def validate(self) -> PredictConfig:
        check_numbers(self)
        for task in self.tasks or ():
            affordance_id(task)
        check_intrinsics(self.intrinsics)
        _check_tau(self.tau)
        _check_choice("weights", self.weights, WEIGHTS)
        _check_choice("fit", self.fit, FITS)
        check_predict_isolation(self.isolation)
        _check_choice("isolation_fallback", self.isolation_fallback, ISOLATION_FALLBACKS)
        _require(self.isolation != "gdino-name" or bool(self.object_name),
                 "isolation 'gdino-name' prompts Grounding DINO with the object's name; give "
                 "it with --object-name (object_name)")
        _require(self.object_name is None or self.isolation == "gdino-name",
                 f"--object-name {self.object_name!r} prompts Grounding DINO under --isolation "
                 f"gdino-name only; with --isolation {self.isolation} it would be ignored: drop "
                 "it, or pass --isolation gdino-name")
        self.isolator.validate()
        check_run_device(self.device)
        return self


@dataclass
class ReportConfig:
    """Settings of ``write_report`` / ``segment report``."""

    max_examples: int = option(6, help="rows of the Fig. 4 grid", metavar="N")
    title: str = option("Segmentation report", metavar="TEXT", help="the heading of REPORT.md")
    note: str | None = option(None, metavar="TEXT",
                              help="a line shown under the heading and under every figure")

    def validate(self) -> ReportConfig:
        check_numbers(self)
        _require(self.max_examples >= 1, f"max_examples must be >= 1, got {self.max_examples} "
                                         "(--max-examples; --report-max-examples of segment "
                                         "run)")
        return self


@dataclass
class NormalsConfig:
    """Settings of ``segment normals`` (normals of one depth map)."""

    intrinsics: tuple[float, ...] | None = option(
        None, metavar="FX,FY,CX,CY",
        help="fx,fy,cx,cy in pixels, fx, fy >= 1 (default: Kinect v1 525,525,320,240)")
    median: int = option(DEFAULT_MEDIAN, help="median filter size (0: none)", interval="[0, inf)",
                         metavar="N")
    max_jump: float = option(DEFAULT_MAX_JUMP, help="largest depth step between neighbours of "
                                                    "one surface, relative to the depth",
                             metavar="FRAC")

    def validate(self) -> NormalsConfig:
        check_numbers(self)
        check_intrinsics(self.intrinsics)
        check_median(self.median)
        _require(self.max_jump > 0, f"max_jump must be > 0, got {self.max_jump} (--max-jump)")
        return self


@dataclass
class AuditConfig:
    """Settings of ``audit_dataset`` / ``segment normals-audit``."""

    split: str = option("train", choices=("train", "test", "all"), help="frames to audit")
    limit: int | None = option(50, metavar="N", help="a seeded sample of N frames (0: all)")
    seed: int = option(0, help="seed of the frame sample", interval=SEED_INTERVAL, metavar="SEED")
    median: int = option(DEFAULT_MEDIAN, help="median filter size of the filtered field",
                         interval="[0, inf)", metavar="N")
    all_pixels: bool = option(False, help="all valid pixels, not only the annotated region")
    intrinsics: tuple[float, ...] | None = option(
        None, metavar="FX,FY,CX,CY",
        help="fx,fy,cx,cy in pixels, fx, fy >= 1 (default: the folder's or Kinect v1)")
    progress: bool = option(True, help="show a progress bar")

    def validate(self) -> AuditConfig:
        check_numbers(self)
        _check_choice("split", self.split, ("train", "test", "all"))
        _require(self.limit is None or self.limit >= 0,
                 f"limit must be >= 0, got {self.limit} (--limit; --audit-limit of segment run)")
        check_median(self.median)
        check_intrinsics(self.intrinsics)
        return self
