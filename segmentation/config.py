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

from affprobe.config import nested, option, split_list
from affprobe.device import check_device, cuda_available
from affprobe.taxonomy import affordance_id

#: Registry names of the backbones and the Hugging Face ids they stand for (``tiny`` is a
#: random DINOv2 built locally, see :mod:`segmentation.backbone`).
BACKBONES: dict[str, str | None] = {
    "dinov2-base": "facebook/dinov2-with-registers-base",
    "dinov2-small": "facebook/dinov2-with-registers-small",
    "tiny": None,
}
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


def check_intrinsics(values: Sequence[float] | None) -> None:
    """``None``, or four finite numbers ``fx, fy, cx, cy`` with ``fx, fy > 0``."""
    if values is None:
        return
    values = tuple(values)
    _require(
        len(values) == 4 and all(math.isfinite(v) for v in values) and min(values[:2]) > 0,
        f"intrinsics must be four numbers fx,fy,cx,cy with fx, fy > 0, got {list(values)}",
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


def _check_tau(tau: float) -> None:
    _require(0.0 <= tau < 1.0, f"tau must be in [0, 1), got {tau}")


def _check_choice(name: str, value: Any, choices: Sequence[Any]) -> None:
    _require(value in choices,
             f"unknown {name} {value!r}; expected one of {', '.join(map(str, choices))}")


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

    rotate_deg: float = option(15.0, help="largest in-plane rotation, degrees")
    flip_prob: float = option(0.5, help="probability of a horizontal flip")
    scale_min: float = option(0.85, help="smallest zoom factor")
    scale_max: float = option(1.2, help="largest zoom factor")
    translate_frac: float = option(0.1, help="largest shift, as a fraction of the input size")
    brightness: float = option(0.2, help="largest relative brightness change")
    contrast: float = option(0.2, help="largest relative contrast change")
    saturation: float = option(0.2, help="largest relative saturation change")

    def validate(self) -> AugmentConfig:
        _require(self.rotate_deg >= 0, f"rotate_deg must be >= 0, got {self.rotate_deg}")
        _require(0.0 <= self.flip_prob <= 1.0, f"flip_prob must be in [0, 1], got {self.flip_prob}")
        _require(0 < self.scale_min <= self.scale_max,
                 f"need 0 < scale_min <= scale_max, got {self.scale_min} and {self.scale_max}")
        _require(self.translate_frac >= 0,
                 f"translate_frac must be >= 0, got {self.translate_frac}")
        for name in ("brightness", "contrast", "saturation"):
            value = getattr(self, name)
            _require(0.0 <= value < 1.0, f"{name} must be in [0, 1), got {value}")
        return self


@dataclass
class DataConfig:
    """How frames become items: crop, size, carve-out, normals and augmentation."""

    crop: int = option(448, help="centre crop of the frame, pixels (then resized to --size)")
    size: int = option(448, help="network input size, pixels (a multiple of the patch size)")
    seed: int = option(42, help="seed of the training run: initialisation, batch order and "
                                "augmentation")
    split_seed: int = option(0, help="seed of the validation carve-out (and so of the class "
                                     "weights), fixed apart from --seed so that every seed "
                                     "trains on the same frames")
    val_fraction: float = option(0.3, help="share of the official training frames held out "
                                           "for validation")
    median: int = option(DEFAULT_MEDIAN, help="median filter size of normals from depth "
                                              "(0: none)")
    max_jump: float = option(DEFAULT_MAX_JUMP, help="largest depth step between neighbours of "
                                                    "one surface, relative to the depth")
    intrinsics: tuple[float, ...] | None = option(
        None, help="fx,fy,cx,cy (default: the folder's intrinsics.json, else Kinect v1)",
        metavar="FX,FY,CX,CY")
    normals_source: str = option("depth", choices=NORMAL_SOURCES,
                                 help="depth (Sec. 4.3) or a synthetic set's exact normal files")
    normals_cache: str = option("auto", help="auto (the affprobe cache), none, or a folder")
    augment: bool = option(True, help="random joint augmentation of training items")
    augmentation: AugmentConfig = nested(AugmentConfig, prefix="aug-")
    max_frames: int | None = option(None, metavar="N",
                                    help="use N evenly spaced frames of each split")

    def validate(self) -> DataConfig:
        _require(self.crop > 0 and self.size > 0,
                 f"crop and size must be positive, got {self.crop} and {self.size}")
        _require(0.0 < self.val_fraction < 1.0,
                 f"val_fraction must be in (0, 1), got {self.val_fraction}")
        check_median(self.median)
        _require(self.max_jump > 0, f"max_jump must be > 0, got {self.max_jump}")
        check_intrinsics(self.intrinsics)
        _check_choice("normals_source", self.normals_source, NORMAL_SOURCES)
        _require(self.max_frames is None or self.max_frames >= 1,
                 f"max_frames must be >= 1, got {self.max_frames}")
        self.augmentation.validate()
        return self


@dataclass
class ModelConfig:
    """What :func:`segmentation.model.build_model` needs (default widths: Sec. 4.1)."""

    arch: str = option("dinov2-decoder", choices=ARCHITECTURES,
                       help="the decoder over frozen DINOv2, or the DeepLabV3 control")
    backbone: str = option("dinov2-base",
                           help="dinov2-base, dinov2-small, tiny, a local folder or a hub id")
    allow_download: bool = option(False, help="fetch the backbone if it is not cached")
    no_normals: bool = option(False, help="segmentation only: no normal head, "
                                          "lambda_n = lambda_s = 0")
    taps: tuple[int, ...] = option(DEFAULT_TAPS, help="0-based backbone blocks tapped")
    tap_norm: bool = option(True, help="apply the backbone's final LayerNorm to every tap "
                                       "(default on: the taps DINOv2's own "
                                       "get_intermediate_layers(norm=True) gives and DPT / Depth "
                                       "Anything heads read); --no-tap-norm: the raw block "
                                       "outputs")
    detail_channels: tuple[int, ...] = option((32, 64, 96, 128),
                                              help="widths of the spatial-detail encoder")
    proj_channels: int = option(256, help="width of each tap's 1x1 projection")
    fusion_channels: int = option(256, help="width of the fused tap features")
    decoder_channels: tuple[int, ...] = option((160, 112, 64, 32),
                                               help="widths of the fusion stages")
    normal_hidden: int = option(32, help="hidden width of the normal head")
    deeplab_weights: str | None = option(
        None, metavar="FILE",
        help="deeplabv3: a local torchvision DeepLabV3-ResNet50 or ResNet-50 state dict to start "
             "from, as the paper's fine-tuned control (nothing downloads); without it the control "
             "starts from random weights and is labelled 'random init' in every report")

    def validate(self) -> ModelConfig:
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
            widths = (*self.detail_channels, *self.decoder_channels, self.proj_channels,
                      self.fusion_channels, self.normal_hidden)
            _require(min(widths) > 0, f"every channel width must be positive, got {widths}")
            _require(self.deeplab_weights is None,
                     "deeplab_weights is only used with --arch deeplabv3")
        elif self.deeplab_weights is not None:
            path = Path(self.deeplab_weights).expanduser()
            _require(path.is_file(), f"DeepLabV3 weights file {path} does not exist")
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

    data: str = option("", help="UMD-layout folder (real UMD or affprobe synthetic scenes)")
    out: str = option("", help="run folder", required=True)
    epochs: int = option(25, help="epochs of the schedule")
    batch_size: int = option(8, help="global batch size (split over the processes)")
    lr: float = option(1e-4, help="AdamW peak learning rate")
    weight_decay: float = option(1e-4, help="AdamW weight decay")
    warmup_epochs: float = option(2.0, help="linear warm-up, then cosine decay to 0")
    lambda_n: float = option(5.0, help="weight of the normal cosine loss")
    lambda_s: float = option(0.5, help="weight of the edge-aware smoothness prior")
    gamma: float = option(10.0, help="image-edge sensitivity of the smoothness prior")
    weight_cap: float = option(DEFAULT_WEIGHT_CAP, help="cap of the class weights w_c")
    num_workers: int = option(2, help="data-loading worker processes")
    device: str = option("auto", help="auto, cpu, cuda or cuda:N")
    amp: bool = option(True, help="bf16 autocast on CUDA")
    curves: bool = option(True, help="draw curves.png (Fig. 2) after every epoch")
    resume: bool = option(False, help="continue the run in --out (flags not given keep the "
                                      "run's values)")

    def validate(self) -> TrainConfig:
        """Check every setting, then the data folder (its first frame's size) and the device;
        return ``self``."""
        DataConfig.validate(self)
        ModelConfig.validate(self)
        for name in ("epochs", "batch_size"):
            _require(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        _require(self.lr > 0, f"lr must be > 0, got {self.lr}")
        for name in ("weight_decay", "warmup_epochs", "lambda_n", "lambda_s", "gamma",
                     "num_workers"):
            _require(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        _require(self.weight_cap > 0, f"weight_cap must be > 0, got {self.weight_cap}")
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
                                                 "sam-vit-huge, a local folder or a hub id")
    detector: str = option("grounding-dino-base",
                           help="Grounding DINO checkpoint of the gdino-* regimes: "
                                "grounding-dino-tiny, grounding-dino-base, a local folder or a "
                                "hub id")
    box_threshold: float = option(0.35, help="Grounding DINO keeps the boxes scoring above it")
    gray: int = option(DEFAULT_GRAY, help="gray level (0-255, every channel) of the background")
    allow_download: bool = option(False, help="fetch a checkpoint that is not cached")

    def validate(self) -> IsolationConfig:
        _check_model("segmenter", self.segmenter, SEGMENTERS)
        _check_model("detector", self.detector, DETECTORS)
        _require(0.0 <= self.box_threshold < 1.0,
                 f"box_threshold must be in [0, 1), got {self.box_threshold}")
        _require(0 <= self.gray <= 255, f"gray must be in 0..255, got {self.gray}")
        return self


@dataclass
class EvalConfig:
    """Settings of an evaluation (written to ``run.json``).

    ``beta2`` is 0.3 as in the paper's Tab. 2 (the official toolkit's own default call is
    equivalent to 1.0). ``split``, ``weights``, ``batch_size``, ``device``, ``examples`` and
    ``normal_region`` apply to checkpoint evaluations, as does ``isolation`` (the object
    composited onto gray before the model sees it, Tab. 5) with its models in ``isolator``.
    """

    beta2: float = option(0.3, help="beta^2 of the weighted F-measure")
    tau: float = option(DEFAULT_TAU, help="Eq. (3) threshold on the sigmoid maps")
    split: str = option("test", choices=SPLITS, help="split to evaluate")
    weights: str = option("best", choices=WEIGHTS, help="which weights of the run")
    normal_region: str = option("object", choices=NORMAL_REGIONS,
                                help="pixels scored for normals: object (label > 0) or every "
                                     "pixel with a valid target normal")
    batch_size: int = option(4, help="frames per forward pass")
    device: str = option("cpu", help="cpu, cuda, cuda:N or auto")
    examples: int = option(6, help="frames (one per tool) saved for the Fig. 4 grid")
    limit: int | None = option(None, metavar="N", help="evaluate only the first N images")
    progress: bool = option(True, help="show progress bars")
    isolation: str = option("none", choices=ISOLATIONS,
                            help="composite the object onto gray through a SAM mask first "
                                 "(Tab. 5), its box from the ground truth (oracle) or Grounding "
                                 "DINO with the category name or a generic prompt")
    isolator: IsolationConfig = nested(IsolationConfig, prefix="")

    def validate(self) -> EvalConfig:
        _require(self.beta2 > 0, f"beta2 must be > 0, got {self.beta2}")
        _check_tau(self.tau)
        _check_choice("split", self.split, SPLITS)
        _check_choice("weights", self.weights, WEIGHTS)
        _check_choice("normal_region", self.normal_region, NORMAL_REGIONS)
        _require(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        _require(self.examples >= 0, f"examples must be >= 0, got {self.examples}")
        _require(self.limit is None or self.limit >= 1, f"limit must be >= 1, got {self.limit}")
        _check_choice("isolation", self.isolation, ISOLATIONS)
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
        help="the image's fx,fy,cx,cy (default: Kinect v1, scaled to the image size)")
    tau: float = option(DEFAULT_TAU, help="mask threshold of the packets (Eq. 2)")
    device: str = option("cpu", help="cpu, cuda, cuda:N or auto")
    weights: str = option("best", choices=WEIGHTS, help="which weights of the run")
    fit: str = option("auto", choices=FITS,
                      help="crop: the run's centre crop window (as in evaluation); square: the "
                           "largest centred square, resized to the run's input size; auto: crop "
                           "for images of the size of the run's frames, else square")
    isolation: str = option("none", choices=ISOLATIONS,
                            help="composite the object onto gray through a SAM mask first, its "
                                 "box from Grounding DINO prompted with --object-name "
                                 "(gdino-name) or a generic prompt (gdino-generic)")
    object_name: str | None = option(None, metavar="NAME",
                                     help="the object's name, for --isolation gdino-name")
    isolator: IsolationConfig = nested(IsolationConfig, prefix="")
    sheet_rows: int = option(8, help="images per contact-sheet page written with --out "
                                     "(0: none)")

    def validate(self) -> PredictConfig:
        for task in self.tasks or ():
            affordance_id(task)
        check_intrinsics(self.intrinsics)
        _check_tau(self.tau)
        _check_choice("weights", self.weights, WEIGHTS)
        _check_choice("fit", self.fit, FITS)
        _check_choice("isolation", self.isolation, ISOLATIONS)
        _require(self.isolation != "oracle", "isolation 'oracle' takes its box from the ground "
                 "truth, which plain images lack; use gdino-name or gdino-generic (oracle is "
                 "for segment eval)")
        _require(self.isolation != "gdino-name" or bool(self.object_name),
                 "isolation 'gdino-name' prompts Grounding DINO with the object's name; give "
                 "it with --object-name (object_name)")
        _require(self.sheet_rows >= 0, f"sheet_rows must be >= 0, got {self.sheet_rows}")
        self.isolator.validate()
        check_run_device(self.device)
        return self


@dataclass
class ReportConfig:
    """Settings of ``write_report`` / ``segment report``."""

    max_examples: int = option(6, help="rows of the Fig. 4 grid")
    title: str = option("Segmentation report", help="the heading of REPORT.md")
    note: str | None = option(None, metavar="TEXT",
                              help="a line shown under the heading and under every figure")

    def validate(self) -> ReportConfig:
        _require(self.max_examples >= 1, f"max_examples must be >= 1, got {self.max_examples}")
        return self


@dataclass
class NormalsConfig:
    """Settings of ``segment normals`` (normals of one depth map)."""

    intrinsics: tuple[float, ...] | None = option(
        None, metavar="FX,FY,CX,CY", help="fx,fy,cx,cy (default: Kinect v1 525,525,320,240)")
    median: int = option(DEFAULT_MEDIAN, help="median filter size (0: none)")
    max_jump: float = option(DEFAULT_MAX_JUMP, help="largest depth step between neighbours of "
                                                    "one surface, relative to the depth")

    def validate(self) -> NormalsConfig:
        check_intrinsics(self.intrinsics)
        check_median(self.median)
        _require(self.max_jump > 0, f"max_jump must be > 0, got {self.max_jump}")
        return self


@dataclass
class AuditConfig:
    """Settings of ``audit_dataset`` / ``segment normals-audit``."""

    split: str = option("train", choices=("train", "test", "all"), help="frames to audit")
    limit: int | None = option(50, metavar="N", help="a seeded sample of N frames (0: all)")
    seed: int = option(0, help="seed of the frame sample")
    median: int = option(DEFAULT_MEDIAN, help="median filter size of the filtered field")
    all_pixels: bool = option(False, help="all valid pixels, not only the annotated region")
    intrinsics: tuple[float, ...] | None = option(
        None, metavar="FX,FY,CX,CY", help="fx,fy,cx,cy (default: the folder's or Kinect v1)")
    progress: bool = option(True, help="show a progress bar")

    def validate(self) -> AuditConfig:
        _check_choice("split", self.split, ("train", "test", "all"))
        _require(self.limit is None or self.limit >= 0, f"limit must be >= 0, got {self.limit}")
        check_median(self.median)
        check_intrinsics(self.intrinsics)
        return self
