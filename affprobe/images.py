"""Image and depth files read with one contract, for every stage of both halves.

A missing file is a ``FileNotFoundError`` and an unreadable one a
:class:`~affprobe.errors.CorruptFileError` (a ``ValueError``), each naming the file and what was
expected there, so a command prints one line (:func:`affprobe.errors.one_line`). Images are
fully decoded on reading: a truncated file fails here, not later inside a model.

``exif`` turns a photo upright by its EXIF orientation (what a camera records when it was held
sideways). ``segment predict`` and ``affprobe act`` apply it; the UMD reader and the probing
extraction read pixels as stored, as they always have (``exif=False``).

Example:
    >>> from PIL import Image
    >>> Image.new("RGB", (4, 3), (255, 0, 0)).save(scratch / "red.png")
    >>> read_rgb(scratch / "red.png").shape
    (3, 4, 3)
    >>> _ = (scratch / "half.png").write_bytes(b"\\x89PNG\\r\\n\\x1a\\n")
    >>> read_rgb(scratch / "half.png")
    Traceback (most recent call last):
    ...
    affprobe.errors.CorruptFileError: corrupt image .../half.png (...); expected an image file ...
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from affprobe.errors import CorruptFileError

if TYPE_CHECKING:
    from PIL.Image import Image

#: What an RGB image file should be, for the error message.
IMAGE_EXPECTED = "an image file (PNG, JPEG, ...)"
#: What a depth image should be.
DEPTH_EXPECTED = "a 16-bit single-channel PNG in millimetres"
_DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I")


def _missing(path: Path, what: str = "image file") -> FileNotFoundError:
    return FileNotFoundError(f"{what} {path} not found")


def _corrupt(path: Path, err: BaseException, expected: str) -> CorruptFileError:
    return CorruptFileError(f"corrupt image {path} ({err}); expected {expected}")


def open_image(path: str | os.PathLike[str], *, exif: bool = False,
               expected: str = IMAGE_EXPECTED) -> Image:
    """The decoded PIL image of ``path`` in its own mode; errors name the file and ``expected``."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise _missing(path)
    try:
        with Image.open(path) as image:
            image.load()
            return ImageOps.exif_transpose(image) if exif else image.copy()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise _corrupt(path, err, expected) from None


def open_rgb(path: str | os.PathLike[str], *, exif: bool = True) -> Image:
    """``path`` as an RGB PIL image (for processors that take PIL images)."""
    return open_image(path, exif=exif).convert("RGB")


def read_rgb(path: str | os.PathLike[str], *, exif: bool = True) -> np.ndarray:
    """``path`` as RGB uint8 [H, W, 3]."""
    return np.asarray(open_rgb(path, exif=exif), dtype=np.uint8)


def image_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """Height and width of an image, read from its header only."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise _missing(path)
    try:
        with Image.open(path) as image:
            width, height = image.size
    except (OSError, SyntaxError, ValueError) as err:  # PIL's UnidentifiedImageError: an OSError
        raise _corrupt(path, err, IMAGE_EXPECTED) from None
    return height, width


def read_depth(path: str | os.PathLike[str]) -> np.ndarray:
    """A uint16 millimetre depth PNG as float32 metres [H, W] (0 = no reading)."""
    path = Path(path)
    image = open_image(path, expected=DEPTH_EXPECTED)
    if image.mode not in _DEPTH_MODES:
        raise ValueError(
            f"depth file {path} has PIL mode {image.mode!r}; expected {DEPTH_EXPECTED}"
        )
    mm = np.asarray(image).astype(np.int64)
    if mm.ndim != 2 or mm.min(initial=0) < 0 or mm.max(initial=0) > 65535:
        raise ValueError(f"depth file {path} does not hold uint16 millimetres")
    return (mm.astype(np.float32) / np.float32(1000.0)).astype(np.float32)


def read_depth_file(path: str | os.PathLike[str]) -> np.ndarray:
    """Depth in metres from a uint16 millimetre PNG or a float ``.npy`` in metres (non-finite
    and non-positive values become 0, no reading)."""
    path = Path(path)
    if path.suffix != ".npy":
        return read_depth(path)
    if not path.is_file():
        raise _missing(path, "depth file")
    depth = np.load(path, allow_pickle=False)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(
            f"depth file {path}: expected float metres [H, W], got {depth.dtype} "
            f"{list(depth.shape)}"
        )
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
