"""Image transforms applied to every image before the processor sees it (``--image-transform``).

Psi0 resizes each frame with torchvision before its Qwen3-VL processor sees it
(physical-superintelligence-lab/Psi0: ``src/psi/config/augmentation.py``, where ``ResizeImage``
is ``v2.Resize(size, interpolation=NEAREST)`` and ``CenterCrop`` is ``v2.CenterCrop``), with the
size its released training script passes. One preset per script (:data:`PRESET_SOURCES` names
each one's script and ops):

* ``psi0-egodex``: ``v2.Resize((270, 480), NEAREST)``, EgoDex pretraining
  (``scripts/train/psi0/pretrain-egodex-psi0-fast.sh``, ``Qwen3vlModelTransform``: resize only);
* ``psi0-he``: ``v2.Resize((240, 320), NEAREST)``, Humanoid Everyday pretraining
  (``pretrain-he-psi0-fast.sh``);
* ``psi0-posttrain-he``: ``v2.Resize((240, 320), NEAREST)`` then ``v2.CenterCrop((240, 320))``,
  Humanoid Everyday post-training and the real-robot fine-tune (``posttrain-he-psi0.sh``,
  ``finetune-real-psi0.sh``: ``Psi0ModelTransform`` with ``resize.size 240 320`` and
  ``center_crop.size 240 320``);
* ``psi0-finetune-simple``: ``v2.Resize((180, 320), NEAREST)`` then ``v2.CenterCrop((180,
  320))``, the simulation fine-tune (``finetune-simple-psi0.sh``);
* ``psi0-class-default``: ``v2.Resize(224, NEAREST)`` then ``v2.CenterCrop(224)``, the class
  default of ``Psi0ModelTransform`` (``src/psi/config/transform.py``), which every released
  post-training and fine-tuning script overrides;
* ``native``: nothing, the processor's own sizing;
* ``HxW``: ``v2.Resize((H, W), NEAREST)``.

The processor then sizes the transformed image as it sizes any image: Qwen3-VL's resizes it to
multiples of ``patch_size x merge_size`` within its pixel bounds (``smart_resize``, torchvision
bicubic). Psi0 calls ``qwen_vl_utils.process_vision_info`` first, which does the same
``smart_resize`` to multiples of 32 with PIL bicubic; the toolkit leaves that step to the
processor, so the size is the same where both pixel bounds admit it, the interpolation is the
processor's (``docs/probing.md``). Each registry model names its default
(``probing.models.ModelSpec.image_transform``); a store's manifest records the transform's name
and ops (:meth:`ImageTransform.record`). The old name ``psi0-post`` is refused with the new
names; a store or router recording it reads as ``psi0-class-default`` (:func:`canonical_name`).

Example:
    >>> from PIL import Image
    >>> image = Image.new("RGB", (640, 480))
    >>> apply_image_transform(image, "psi0-he").size           # PIL sizes are (W, H)
    (320, 240)
    >>> apply_image_transform(image, "psi0-finetune-simple").size
    (320, 180)
    >>> apply_image_transform(image, "psi0-class-default").size
    (224, 224)
    >>> apply_image_transform(image, "native") is image
    True
    >>> parse_image_transform("90x160").describe()
    ['v2.Resize(size=(90, 160), interpolation=InterpolationMode.NEAREST)']
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

_NEAREST = "interpolation=InterpolationMode.NEAREST"
_SIZE = re.compile(r"^\s*(\d+)\s*x\s*(\d+)\s*$")


@dataclass(frozen=True)
class ImageTransform:
    """torchvision v2 ops applied to a PIL image: ``Resize(resize, NEAREST)`` (``(H, W)``, or an
    int for the shorter edge), then ``CenterCrop(center_crop)`` (``(H, W)`` or an int);
    ``None`` skips an op.

    Attributes:
        name: the preset name, or ``HxW``.
        resize: the ``v2.Resize`` size.
        center_crop: the ``v2.CenterCrop`` size.
    """

    name: str
    resize: int | tuple[int, int] | None = None
    center_crop: int | tuple[int, int] | None = None

    def ops(self) -> list[Any]:
        """The torchvision ops, in the order they run."""
        from torchvision.transforms import InterpolationMode, v2

        ops = []
        if self.resize is not None:
            ops.append(v2.Resize(self.resize, interpolation=InterpolationMode.NEAREST))
        if self.center_crop is not None:
            ops.append(v2.CenterCrop(self.center_crop))
        return ops

    def describe(self) -> list[str]:
        """The ops as text, as the manifest records them."""
        ops = []
        if self.resize is not None:
            ops.append(f"v2.Resize(size={self.resize!r}, {_NEAREST})")
        if self.center_crop is not None:
            ops.append(f"v2.CenterCrop(size={self.center_crop!r})")
        return ops

    def record(self) -> dict[str, Any]:
        """The manifest's ``image_transform`` entry: the name and the exact ops."""
        return {"name": self.name, "ops": self.describe()}

    def __call__(self, image: Any) -> Any:
        for op in self.ops():
            image = op(image)
        return image


#: The named transforms, each with the Psi0 script (or class) whose ops it reproduces.
PRESET_SOURCES: dict[str, tuple[ImageTransform, str]] = {
    t.name: (t, source)
    for t, source in (
        (ImageTransform("native"), "none: the processor's own sizing"),
        (ImageTransform("psi0-egodex", resize=(270, 480)),
         "scripts/train/psi0/pretrain-egodex-psi0-fast.sh (EgoDex pretraining)"),
        (ImageTransform("psi0-he", resize=(240, 320)),
         "scripts/train/psi0/pretrain-he-psi0-fast.sh (Humanoid Everyday pretraining)"),
        (ImageTransform("psi0-posttrain-he", resize=(240, 320), center_crop=(240, 320)),
         "scripts/train/psi0/posttrain-he-psi0.sh (Humanoid Everyday post-training) and "
         "finetune-real-psi0.sh (real-robot fine-tune)"),
        (ImageTransform("psi0-finetune-simple", resize=(180, 320), center_crop=(180, 320)),
         "scripts/train/psi0/finetune-simple-psi0.sh (simulation fine-tune)"),
        (ImageTransform("psi0-class-default", resize=224, center_crop=224),
         "Psi0ModelTransform's class default (src/psi/config/transform.py); every released "
         "script overrides it"),
    )
}
PRESETS: dict[str, ImageTransform] = {name: t for name, (t, _) in PRESET_SOURCES.items()}
#: Old preset names and the name each now has (a store or router recording one reads as it).
RENAMED: dict[str, str] = {"psi0-post": "psi0-class-default"}
#: What ``--image-transform`` accepts, for help texts and errors.
CHOICES_TEXT = f"{', '.join(PRESETS)}, or HxW (e.g. 240x320)"


def canonical_name(name: str) -> str:
    """The current name of a recorded transform name (``psi0-post`` -> ``psi0-class-default``)."""
    return RENAMED.get(name, name)


def canonical_record(record: Any) -> Any:
    """A manifest's ``image_transform`` entry with its name made current (other values as
    given)."""
    if isinstance(record, dict) and isinstance(record.get("name"), str):
        return {**record, "name": canonical_name(record["name"])}
    return record


def parse_image_transform(text: str) -> ImageTransform:
    """A preset name or ``HxW`` as an :class:`ImageTransform`; ``ValueError`` naming the
    choices otherwise."""
    if text in PRESETS:
        return PRESETS[text]
    if text in RENAMED:
        raise ValueError(
            f"image transform {text!r} is now {RENAMED[text]!r} (Resize 224 + CenterCrop 224, "
            "Psi0ModelTransform's class default); Psi0's released scripts use psi0-egodex, "
            "psi0-he, psi0-posttrain-he or psi0-finetune-simple"
        )
    match = _SIZE.match(text)
    if match is None:
        raise ValueError(f"unknown image transform {text!r}; expected {CHOICES_TEXT}")
    height, width = int(match[1]), int(match[2])
    if height < 1 or width < 1:
        raise ValueError(f"image transform {text!r}: height and width must be at least 1")
    return ImageTransform(f"{height}x{width}", resize=(height, width))


def check_image_transform(text: str) -> str:
    """``text`` if it names a transform (:func:`parse_image_transform`), else ``ValueError``."""
    parse_image_transform(text)
    return text


def resolve_image_transform(requested: str | None, spec: Any = None) -> ImageTransform:
    """The transform a run uses: ``requested``, else the registry ``spec``'s default, else
    ``native`` (a checkpoint folder or hub id outside the registry)."""
    if requested is None:
        requested = getattr(spec, "image_transform", None) or "native"
    return parse_image_transform(requested)


def apply_image_transform(image: Any, transform: str | ImageTransform) -> Any:
    """``image`` (PIL) after ``transform`` (a name, ``HxW``, or an :class:`ImageTransform`), as
    the processor is to see it; ``native`` returns ``image`` itself."""
    if isinstance(transform, str):
        transform = parse_image_transform(transform)
    return transform(image)
