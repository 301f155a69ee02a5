"""Object isolation (Sec. 6.3, Tab. 5): the object composited onto neutral gray through a SAM mask.

A box prompts SAM (transformers' ``SamModel``); the box comes from one of three regimes:

* ``oracle``: the tight box of every labelled pixel of the ground truth (label > 0), as inclusive
  pixel indices ``[x0, y0, x1, y1]`` (SAM's own mask-to-box convention);
* ``gdino-name``: Grounding DINO (``GroundingDinoForObjectDetection``) prompted with the object's
  name, ``"a <name>."`` (the frame's category in an evaluation);
* ``gdino-generic``: Grounding DINO prompted with :data:`GENERIC_PROMPT`.

Detections are the post-processor's: a box's score is the largest sigmoid over the prompt's
tokens, its corners are the predicted centre and size scaled to the image's own pixels (then
clipped to the image); only boxes scoring above ``box_threshold`` are kept. The box used is the
highest-scoring one; between equal scores the largest box, then the first query. With no box
(no detection, or a ground truth without labelled pixels) the image is left as it is (the whole
image is taken as the object) and the warning is recorded (``fallback`` ``"no-box"``). SAM gives
one mask for the box (``multimask_output=False``, the SAM authors' choice for box prompts),
upsampled by its processor to the image's size and thresholded at logit 0; an empty mask also
leaves the image as it is, with a warning (``fallback`` ``"empty-mask"``). What an evaluation or
a prediction does with such a frame is its ``isolation_fallback`` setting. Inside the mask the
pixels are unchanged, outside they become ``gray`` (128 in every channel by default).

Both models load offline like every checkpoint (:func:`affprobe.checkpoints.resolve_checkpoint`):
a registry name (:data:`~segmentation.config.SEGMENTERS`, :data:`~segmentation.config.DETECTORS`),
a local folder, or a hub id in the local Hugging Face cache; ``allow_download`` fetches the JSON,
text and safetensors files of the repo. Weights load from safetensors only.

Example:
    >>> import numpy as np
    >>> rgb = np.full((3, 4, 3), 200, np.uint8)
    >>> mask = np.zeros((3, 4), bool); mask[1, 1:3] = True
    >>> composite(rgb, mask)[:, :, 0].tolist()
    [[128, 128, 128, 128], [128, 200, 200, 128], [128, 128, 128, 128]]
    >>> label = np.zeros((4, 5), np.uint8); label[1, 3] = 2; label[2, 1] = 1
    >>> oracle_box(label)
    (1.0, 1.0, 3.0, 2.0)
    >>> choose_box(np.array([[0, 0, 2, 2], [0, 0, 3, 3], [1, 1, 2, 2]]), np.array([0.5, 0.5, 0.4]))
    1
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from affprobe.checkpoints import resolve_checkpoint
from affprobe.io import read_json
from affprobe.weights import loading_weights
from segmentation.backbone import _quiet_transformers
from segmentation.config import DEFAULT_GRAY, DETECTORS, REGIMES, SEGMENTERS, IsolationConfig
from segmentation.data import UMDSegmentationDataset

#: The generic prompt of the ``gdino-generic`` regime (Sec. 6.3).
GENERIC_PROMPT = "a handheld tool. a utensil. an implement."
#: Token threshold of the detector's post-processor; it only picks the phrase shown per box.
TEXT_THRESHOLD = 0.25
#: Why an isolation fell back to the whole image: no box to prompt SAM with, or SAM's mask for
#: the box was empty.
NO_BOX, EMPTY_MASK = "no-box", "empty-mask"
#: Files fetched with ``allow_download`` (configs, tokenizer, safetensors weights).
DOWNLOAD_PATTERNS = ("*.json", "*.txt", "*.safetensors")
_PROCESSOR_FILES = ("preprocessor_config.json", "processor_config.json")

Box = tuple[float, float, float, float]


def object_prompt(name: str) -> str:
    """The Grounding DINO prompt of an object name: ``"knife"`` -> ``"a knife."``."""
    text = " ".join(name.replace("_", " ").lower().split()).rstrip(".")
    if not text:
        raise ValueError("an object name for the gdino-name prompt is empty")
    return f"a {text}."


def oracle_box(label: np.ndarray) -> Box | None:
    """The tight box ``(x0, y0, x1, y1)`` of the labelled pixels (inclusive indices), or None."""
    rows, cols = np.nonzero(np.asarray(label) > 0)
    if rows.size == 0:
        return None
    return float(cols.min()), float(rows.min()), float(cols.max()), float(rows.max())


def choose_box(boxes: np.ndarray, scores: np.ndarray) -> int | None:
    """Index of the box to use: the highest score; ties: the largest area, then the first."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.size == 0:
        return None
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    tied = np.flatnonzero(scores == scores.max())
    areas = (boxes[tied, 2] - boxes[tied, 0]) * (boxes[tied, 3] - boxes[tied, 1])
    return int(tied[int(np.argmax(areas))])


def composite(rgb: np.ndarray, mask: np.ndarray, gray: int = DEFAULT_GRAY) -> np.ndarray:
    """``rgb`` inside ``mask``, ``gray`` (every channel) outside; uint8 [H, W, 3]."""
    rgb, mask = np.asarray(rgb, dtype=np.uint8), np.asarray(mask, dtype=bool)
    if mask.shape != rgb.shape[:2]:
        raise ValueError(f"mask {list(mask.shape)} does not match image {list(rgb.shape[:2])}")
    return np.where(mask[..., None], rgb, np.uint8(gray)).astype(np.uint8)


# --- the two models -------------------------------------------------------------------------


def _load_pretrained(name: str, registry: dict[str, str], what: str, model_type: str,
                     model_class: Any, processor_class: Any, allow_download: bool,
                     device: torch.device) -> tuple[Any, Any]:
    folder = resolve_checkpoint(registry.get(name, name), allow_download=allow_download,
                                what=what, flag="--allow-download",
                                allow_patterns=DOWNLOAD_PATTERNS)
    fix = "restore the checkpoint folder, or fetch it again with --allow-download"
    found = read_json(folder / "config.json", fix=fix).get("model_type")
    if found != model_type:
        raise ValueError(f"{folder} holds a {found!r} checkpoint, not {what} ({model_type!r})")
    if not any(folder.glob("*.safetensors")):
        raise FileNotFoundError(f"{folder} holds no safetensors weights (model.safetensors); "
                                f"{what} loads from safetensors only")
    if not any((folder / file).is_file() for file in _PROCESSOR_FILES):
        raise FileNotFoundError(f"{folder} has no processor settings "
                                f"({' or '.join(_PROCESSOR_FILES)}); {fix}")
    with loading_weights(folder, what, fix), _quiet_transformers():
        model = model_class.from_pretrained(folder, use_safetensors=True, dtype=torch.float32)
        processor = processor_class.from_pretrained(folder)
    return model.to(device).eval(), processor


class Segmenter:
    """SAM prompted with one box: ``segmenter(rgb, box)`` -> the object's mask, bool [H, W]."""

    def __init__(self, name: str = "sam-vit-huge", *, allow_download: bool = False,
                 device: str | torch.device = "cpu") -> None:
        from transformers import SamModel, SamProcessor

        self.name, self.device = name, torch.device(device)
        self.model, self.processor = _load_pretrained(
            name, SEGMENTERS, "the SAM segmenter", "sam", SamModel, SamProcessor,
            allow_download, self.device)

    def __call__(self, rgb: np.ndarray, box: Box) -> np.ndarray:
        inputs = self.processor(images=np.array(rgb, dtype=np.uint8), input_boxes=[[list(box)]],
                                return_tensors="pt")
        with torch.inference_mode():
            out = self.model(pixel_values=inputs["pixel_values"].to(self.device),
                             input_boxes=inputs["input_boxes"].to(self.device, torch.float32),
                             multimask_output=False)
        masks = self.processor.post_process_masks(
            out.pred_masks.float().cpu(), inputs["original_sizes"],
            inputs["reshaped_input_sizes"])
        return masks[0][0, 0].numpy().astype(bool)


@dataclass(frozen=True)
class Detection:
    """One detector box in the image's pixels, its score and the phrase it matched."""

    box: Box
    score: float
    phrase: str


class Detector:
    """Grounding DINO: ``detector(rgb, prompt)`` -> the detections above ``box_threshold``."""

    def __init__(self, name: str = "grounding-dino-base", *, box_threshold: float = 0.35,
                 allow_download: bool = False, device: str | torch.device = "cpu") -> None:
        from transformers import GroundingDinoForObjectDetection, GroundingDinoProcessor

        self.name, self.device, self.box_threshold = name, torch.device(device), box_threshold
        self.model, self.processor = _load_pretrained(
            name, DETECTORS, "the Grounding DINO detector", "grounding-dino",
            GroundingDinoForObjectDetection, GroundingDinoProcessor, allow_download,
            self.device)

    def __call__(self, rgb: np.ndarray, prompt: str) -> list[Detection]:
        height, width = np.asarray(rgb).shape[:2]
        inputs = self.processor(images=np.array(rgb, dtype=np.uint8), text=prompt,
                                return_tensors="pt").to(self.device)
        with torch.inference_mode():
            out = self.model(**inputs)
        found = self.processor.post_process_grounded_object_detection(
            out, inputs["input_ids"], threshold=self.box_threshold,
            text_threshold=TEXT_THRESHOLD, target_sizes=[(height, width)])[0]
        boxes = found["boxes"].float().cpu().numpy().reshape(-1, 4)
        boxes = np.clip(boxes, 0, [width, height, width, height])
        return [Detection(tuple(float(v) for v in box), float(score), phrase)
                for box, score, phrase in zip(boxes, found["scores"].float().cpu().tolist(),
                                              found["text_labels"], strict=True)]


# --- isolation ------------------------------------------------------------------------------


@dataclass
class Isolation:
    """The composited image, its mask and how the box was found."""

    image: np.ndarray  # uint8 [H, W, 3]
    mask: np.ndarray  # bool [H, W]; everywhere True where the image was left as it is
    regime: str
    source: str  # "oracle", "detector" or "fallback"
    box: Box | None = None
    score: float | None = None
    prompt: str | None = None
    detections: int = 0
    warning: str = ""
    fallback: str | None = None  # with source "fallback": NO_BOX or EMPTY_MASK

    def record(self) -> dict[str, Any]:
        """What was done, without the arrays (for CSV and JSON outputs)."""
        return {"regime": self.regime, "source": self.source, "fallback": self.fallback,
                "prompt": self.prompt,
                "box": None if self.box is None else [round(v, 3) for v in self.box],
                "score": self.score, "detections": self.detections,
                "mask_pixels": int(self.mask.sum()), "warning": self.warning}


class Isolator:
    """One regime with its models: ``isolator(rgb, label=..., name=...)`` -> :class:`Isolation`."""

    def __init__(self, regime: str, segmenter: Segmenter, detector: Detector | None = None,
                 gray: int = DEFAULT_GRAY) -> None:
        if regime not in REGIMES:
            raise ValueError(f"unknown isolation regime {regime!r}; expected "
                             f"{', '.join(REGIMES[:-1])} or {REGIMES[-1]}")
        if regime != "oracle" and detector is None:
            raise ValueError(f"isolation {regime!r} needs a Grounding DINO detector")
        self.regime, self.segmenter, self.detector, self.gray = regime, segmenter, detector, gray

    def __call__(self, rgb: np.ndarray, *, label: np.ndarray | None = None,
                 name: str | None = None) -> Isolation:
        rgb = np.asarray(rgb, dtype=np.uint8)
        prompt, score, detections = None, None, 0
        if self.regime == "oracle":
            if label is None:
                raise ValueError("isolation 'oracle' needs the ground-truth label map")
            box, source = oracle_box(label), "oracle"
            missing = "the ground truth has no labelled pixel"
        else:
            if self.regime == "gdino-name":
                if not name:
                    raise ValueError("isolation 'gdino-name' needs the object's name")
                prompt = object_prompt(name)
            else:
                prompt = GENERIC_PROMPT
            found = self.detector(rgb, prompt)
            detections = len(found)
            pick = choose_box([d.box for d in found], [d.score for d in found])
            box = None if pick is None else found[pick].box
            score = None if pick is None else found[pick].score
            source = "detector"
            missing = (f"Grounding DINO found no box scoring above "
                       f"{self.detector.box_threshold:g} for {prompt!r}")
        if box is None:
            return self._unchanged(rgb, NO_BOX, f"{missing}: the whole image is used", prompt,
                                   detections)
        mask = self.segmenter(rgb, box)
        if not mask.any():
            return self._unchanged(rgb, EMPTY_MASK,
                                   "SAM's mask for the box is empty: the whole image is used",
                                   prompt, detections, box, score)
        return Isolation(composite(rgb, mask, self.gray), mask, self.regime, source, box, score,
                         prompt, detections)

    def _unchanged(self, rgb: np.ndarray, reason: str, warning: str, prompt: str | None,
                   detections: int, box: Box | None = None,
                   score: float | None = None) -> Isolation:
        return Isolation(rgb.copy(), np.ones(rgb.shape[:2], bool), self.regime, "fallback", box,
                         score, prompt, detections, warning, reason)


def load_isolator(regime: str, config: IsolationConfig | None = None,
                  device: str | torch.device = "cpu") -> Isolator | None:
    """The :class:`Isolator` of ``regime`` with ``config``'s models (None for ``"none"``)."""
    if regime == "none":
        return None
    config = config if config is not None else IsolationConfig()
    config.validate()
    detector = None
    if regime != "oracle":
        detector = Detector(config.detector, box_threshold=config.box_threshold,
                            allow_download=config.allow_download, device=device)
    segmenter = Segmenter(config.segmenter, allow_download=config.allow_download, device=device)
    return Isolator(regime, segmenter, detector, config.gray)


def isolation_settings(regime: str, config: IsolationConfig) -> dict[str, Any]:
    """The models and settings a regime uses, for ``run.json`` and summaries."""
    if regime == "none":
        return {"regime": "none"}
    settings = {"regime": regime, "segmenter": config.segmenter, "gray": config.gray}
    if regime != "oracle":
        settings |= {"detector": config.detector, "box_threshold": config.box_threshold,
                     "prompt": GENERIC_PROMPT if regime == "gdino-generic" else "a <name>."}
    return settings


class IsolatedFrames(UMDSegmentationDataset):
    """The frames of a split with the object isolated in the full frame, before the crop.

    ``oracle`` boxes come from the frame's label map, ``gdino-name`` prompts with its category;
    :attr:`records` maps each frame's name (``<instance>_<frame>``) to its
    :meth:`Isolation.record`.
    """

    def __init__(self, root: str | os.PathLike[str], split: str, config: Any,
                 isolator: Isolator) -> None:
        super().__init__(root, split, config, augment=False)
        self.isolator = isolator
        self.records: dict[str, dict[str, Any]] = {}

    def read_frame(self, frame: Any) -> dict[str, torch.Tensor]:
        sample = super().read_frame(frame)
        rgb = (sample["image"].permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)
        result = self.isolator(rgb, label=sample["label"].numpy(), name=frame.category)
        self.records[f"{frame.instance}_{frame.frame}"] = result.record()
        sample["image"] = torch.from_numpy(result.image).permute(2, 0, 1).float() / 255.0
        return sample

