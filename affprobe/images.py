"""Image and depth files read with one contract, for every stage of both halves.

A missing file is a ``FileNotFoundError`` and an unreadable one a
:class:`~affprobe.errors.CorruptFileError` (a ``ValueError``), each naming the file and what was
expected there, so a command prints one line (:func:`affprobe.errors.one_line`); a folder or a
broken link where the file should be is named as such. Images are fully decoded on reading: a
truncated file fails here, not later inside a model.

Decompression bombs: an image whose header declares more than :func:`max_pixels` pixels
(:data:`MAX_PIXELS`, 178,956,970, about 13,377 x 13,377, unless ``AFFPROBE_MAX_IMAGE_PIXELS``
says otherwise) is refused from its header, before any pixel is decoded, with one line naming
the file, its size and the limit (:class:`~affprobe.errors.ImageTooLargeError`). The limit is
PIL's own hard one (twice its ``MAX_IMAGE_PIXELS``); PIL's check itself is replaced by this one
while the reader opens a file, so its ``DecompressionBombWarning`` / ``Error`` never reach the
user.

Every image reaches the models as 8-bit RGB through :func:`to_rgb`, whatever its mode: 16-bit
greyscale (PIL modes ``I;16`` and ``I``) is scaled from the 16-bit range (65535 -> 255), not
clipped to white; float greyscale (``F``) is read as [0, 1]; an alpha channel (RGBA, LA, a palette
with transparency) is composited onto :data:`BACKGROUND`, the neutral gray the object isolation
uses, so transparent pixels are gray, never their hidden colour. ``exif`` turns a photo upright by
its EXIF orientation (what a camera records when it was held sideways): every reader of photos
applies it (``probe extract``, ``segment predict``, ``affprobe act``, on both the VLA's and the
decoder's side), so the router and the decoder see the same pixels. The UMD reader alone reads
pixels as stored (``exif=False``): its label maps and depth are aligned with the stored pixels.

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

import contextlib
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from affprobe.errors import CorruptFileError, ImageTooLargeError
from affprobe.io import existing_file

if TYPE_CHECKING:
    from PIL.Image import Image

#: What transparent pixels become: the neutral gray of the object isolation (Tab. 5).
BACKGROUND = (128, 128, 128)
_HIGH_BIT_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I")
#: What an RGB image file should be, for the error message.
IMAGE_EXPECTED = "an image file (PNG, JPEG, ...)"
#: What a depth image should be.
DEPTH_EXPECTED = "a 16-bit single-channel PNG in millimetres"
_DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I")


#: The largest image read, in pixels, unless :data:`MAX_PIXELS_ENV` says otherwise.
MAX_PIXELS = 178_956_970
#: The environment variable that sets another limit (a whole number of pixels).
MAX_PIXELS_ENV = "AFFPROBE_MAX_IMAGE_PIXELS"
_PIL_LIMIT = threading.Lock()


def max_pixels() -> int:
    """The pixel limit of the reader: ``$AFFPROBE_MAX_IMAGE_PIXELS``, else :data:`MAX_PIXELS`."""
    text = os.environ.get(MAX_PIXELS_ENV, "").strip()
    if not text:
        return MAX_PIXELS
    try:
        value = int(text.replace("_", "").replace(",", ""))
    except ValueError:
        value = 0
    if value < 1:
        raise ValueError(f"{MAX_PIXELS_ENV}={text!r}: expected a whole number of pixels >= 1")
    return value


def _existing(path: str | os.PathLike[str], what: str, expected: str) -> Path:
    return existing_file(path, f"{what} {Path(path)} not found", expected)


def _corrupt(path: Path, err: BaseException, expected: str) -> CorruptFileError:
    return CorruptFileError(f"corrupt image {path} ({err}); expected {expected}")


@contextlib.contextmanager
def _opened(path: Path, expected: str) -> Iterator[Image]:
    """``PIL.Image.open(path)`` under this module's pixel limit instead of PIL's own."""
    from PIL import Image, UnidentifiedImageError

    limit = max_pixels()
    try:
        with _PIL_LIMIT:  # PIL reads its limit from a global while it parses the header
            saved, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
            try:
                image = Image.open(path)
            finally:
                Image.MAX_IMAGE_PIXELS = saved
    except Image.DecompressionBombError as err:  # not expected with the limit lifted
        raise ImageTooLargeError(f"{path}: {err}; raise the limit with {MAX_PIXELS_ENV}=N if "
                                 "you trust the file") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise _corrupt(path, err, expected) from None
    with image:
        width, height = image.size
        if width * height > limit:
            raise ImageTooLargeError(
                f"{path}: an image of {width} x {height} = {width * height:,} pixels, over the "
                f"limit of {limit:,} (a decompression bomb, or a very large image); check the "
                f"file, or raise the limit with {MAX_PIXELS_ENV}=N if you trust it")
        yield image


def open_image(path: str | os.PathLike[str], *, exif: bool = False,
               expected: str = IMAGE_EXPECTED) -> Image:
    """The decoded PIL image of ``path`` in its own mode; errors name the file and ``expected``."""
    from PIL import ImageOps, UnidentifiedImageError

    path = _existing(path, "image file", expected)
    with _opened(path, expected) as image:
        try:
            image.load()
            return ImageOps.exif_transpose(image) if exif else image.copy()
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
            raise _corrupt(path, err, expected) from None


def to_rgb(image: Image) -> Image:
    """Any PIL image as 8-bit RGB: high-bit greyscale scaled from its full range, alpha
    composited onto :data:`BACKGROUND`.

    Example:
        >>> from PIL import Image
        >>> grey16 = Image.fromarray(np.array([[0, 32768, 65535]], np.uint16))
        >>> np.asarray(to_rgb(grey16))[0, :, 0].tolist()
        [0, 128, 255]
        >>> clear = Image.new("RGBA", (1, 1), (255, 0, 0, 0))
        >>> np.asarray(to_rgb(clear))[0, 0].tolist()
        [128, 128, 128]
    """
    from PIL import Image

    if image.mode in _HIGH_BIT_MODES:
        grey = np.clip(np.asarray(image, dtype=np.float64) / 65535.0, 0.0, 1.0)
        return Image.fromarray(np.rint(grey * 255.0).astype(np.uint8), "L").convert("RGB")
    if image.mode == "F":
        grey = np.clip(np.nan_to_num(np.asarray(image, dtype=np.float64)), 0.0, 1.0)
        return Image.fromarray(np.rint(grey * 255.0).astype(np.uint8), "L").convert("RGB")
    if image.mode in ("RGBA", "LA", "PA", "RGBa", "La") or "transparency" in image.info:
        rgba = image.convert("RGBA")
        background = Image.new("RGBA", rgba.size, (*BACKGROUND, 255))
        return Image.alpha_composite(background, rgba).convert("RGB")
    return image.convert("RGB")


def open_rgb(path: str | os.PathLike[str], *, exif: bool = True) -> Image:
    """``path`` as an 8-bit RGB PIL image (:func:`to_rgb`), upright by its EXIF orientation."""
    return to_rgb(open_image(path, exif=exif))


def read_rgb(path: str | os.PathLike[str], *, exif: bool = True) -> np.ndarray:
    """``path`` as RGB uint8 [H, W, 3] (:func:`open_rgb`)."""
    return np.asarray(open_rgb(path, exif=exif), dtype=np.uint8)


def image_size(path: str | os.PathLike[str]) -> tuple[int, int]:
    """Height and width of an image, read from its header only (the pixel limit applies)."""
    path = _existing(path, "image file", IMAGE_EXPECTED)
    with _opened(path, IMAGE_EXPECTED) as image:
        width, height = image.size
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
    path = _existing(path, "depth file", "a float .npy of metres [H, W]")
    try:
        depth = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise CorruptFileError(f"corrupt depth file {path} ({err}); expected a float .npy of "
                               "metres [H, W]") from None
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(
            f"depth file {path}: expected float metres [H, W], got {depth.dtype} "
            f"{list(depth.shape)}"
        )
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
