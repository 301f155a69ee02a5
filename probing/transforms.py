"""Image transforms applied to every image before the processor sees it (``--image-transform``).

Psi0 resizes each frame with torchvision before its Qwen3-VL processor sees it
(physical-superintelligence-lab/Psi0: ``src/psi/config/augmentation.py``, where ``ResizeImage``
is ``v2.Resize(size, interpolation=NEAREST)`` and ``CenterCrop`` is ``v2.CenterCrop``), with the
size its training stage used. The presets reproduce those ops on the PIL image:

* ``psi0-egodex``: ``v2.Resize((270, 480), NEAREST)``, EgoDex pretraining
  (``scripts/train/psi0/pretrain-egodex-psi0-fast.sh``: ``--data.transform.model.resize.size 270
  480``);
* ``psi0-he``: ``v2.Resize((240, 320), NEAREST)``, Humanoid Everyday pretraining
  (``pretrain-he-psi0-fast.sh``: ``... resize.size 240 320``);
* ``psi0-post``: ``v2.Resize(224, NEAREST)`` then ``v2.CenterCrop(224)``, post-training
  (``Psi0ModelTransform`` in ``src/psi/config/transform.py``);
* ``native``: nothing, the processor's own sizing;
* ``HxW``: ``v2.Resize((H, W), NEAREST)``.

The processor then sizes the transformed image as it sizes any image (Qwen3-VL: to multiples of
its patch and merge size), exactly as in Psi0. Each registry model names its default
(``probing.models.ModelSpec.image_transform``); a store's manifest records the transform's name
and ops (:meth:`ImageTransform.record`).

Example:
    >>> from PIL import Image
    >>> image = Image.new("RGB", (640, 480))
    >>> apply_image_transform(image, "psi0-he").size           # PIL sizes are (W, H)
    (320, 240)
    >>> apply_image_transform(image, "psi0-post").size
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
    int for the shorter edge), then ``CenterCrop(center_crop)``; ``None`` skips an op.

    Attributes:
        name: the preset name, or ``HxW``.
        resize: the ``v2.Resize`` size.
        center_crop: the ``v2.CenterCrop`` size.
    """

    name: str
    resize: int | tuple[int, int] | None = None
    center_crop: int | None = None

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


#: The named transforms (the module's description gives each one's source in Psi0's code).
PRESETS: dict[str, ImageTransform] = {
    t.name: t
    for t in (
        ImageTransform("native"),
        ImageTransform("psi0-egodex", resize=(270, 480)),
        ImageTransform("psi0-he", resize=(240, 320)),
        ImageTransform("psi0-post", resize=224, center_crop=224),
    )
}
#: What ``--image-transform`` accepts, for help texts and errors.
CHOICES_TEXT = f"{', '.join(PRESETS)}, or HxW (e.g. 240x320)"


def parse_image_transform(text: str) -> ImageTransform:
    """A preset name or ``HxW`` as an :class:`ImageTransform`; ``ValueError`` naming the
    choices otherwise."""
    if text in PRESETS:
        return PRESETS[text]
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
