"""The settings of ``affprobe act``, ``act-eval`` and ``demo-act`` (each written to its
``run.json``).

Every number is checked in ``validate()`` before anything is read or loaded: finite and inside
the interval its field declares (:func:`affprobe.config.check_numbers`), and the intrinsics as a
pinhole camera in pixels (:func:`check_intrinsics`). A bad value is one line naming the flag::

    >>> ActConfig(models=ModelsConfig(tau=float("nan"))).validate()
    Traceback (most recent call last):
    ...
    ValueError: --tau: expected a finite number, got nan
    >>> ActConfig(intrinsics=(0.0, 0.0, 0.0, 0.0)).validate()
    Traceback (most recent call last):
    ...
    ValueError: --intrinsics: expected fx,fy,cx,cy in pixels with fx, fy >= 1 ...
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from affprobe.config import (
    check_numbers,
    device_option,
    dtype_option,
    float_list,
    nested,
    option,
)
from segmentation.config import DEFAULT_TAU, TAU_INTERVAL

#: The smallest focal length accepted, in pixels. Under one pixel, a 640-pixel-wide image would
#: span more than 179.6 degrees: no pinhole camera; normalised intrinsics (fx ~ 1, cx ~ 0.5)
#: fail here instead of giving points hundreds of times too far out.
MIN_FOCAL_PX = 1.0


def check_intrinsics(values: Sequence[float] | None, flag: str = "--intrinsics") -> None:
    """``None``, or four finite numbers ``fx, fy, cx, cy`` in pixels with ``fx, fy >=``
    :data:`MIN_FOCAL_PX`; else a ``ValueError`` naming ``flag`` and what was expected.

    >>> check_intrinsics((525.0, 525.0, 319.5, 239.5))
    >>> check_intrinsics((525.0, 525.0, 320.0))
    Traceback (most recent call last):
    ...
    ValueError: --intrinsics: expected fx,fy,cx,cy ... got 3 numbers [525.0, 525.0, 320.0]
    """
    if values is None:
        return
    values = [float(v) for v in values]
    expected = (f"{flag}: expected fx,fy,cx,cy in pixels with fx, fy >= {MIN_FOCAL_PX:g} "
                f"(focal lengths) and cx, cy finite (the principal point)")
    if len(values) != 4:
        raise ValueError(f"{expected}, got {len(values)} numbers {values}")
    if not all(math.isfinite(v) for v in values) or min(values[:2]) < MIN_FOCAL_PX:
        raise ValueError(f"{expected}, got {values}")


def check_frames(frames: Any) -> int:
    """``--frames``: a whole number >= 1."""
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"--frames: expected a whole number >= 1, got {frames!r}")
    return frames


@dataclass
class ModelsConfig:
    """The three parts and how they run."""

    vla: str = option("", required=True, metavar="MODEL",
                      help="the VLA: a registry name (tiny, psi0, ...), a folder or a hub id")
    checkpoint: str | None = option(None, metavar="DIR",
                                    help="a local folder read instead of the registry's")
    router: str = option("", required=True, metavar="DIR",
                         help="a router folder (`probe router`) fitted on this VLA")
    segmenter: str = option("", required=True, metavar="RUN",
                            help="a `segment train` run folder (the decoder)")
    weights: str = option("best", choices=("best", "last"), help="which weights of the run")
    device: str = device_option("where both models run")
    dtype: str = dtype_option("the VLA's dtype")
    batch_size: int = option(8, metavar="N", help="queries per VLA forward",
                             interval="[1, inf)")
    tau: float = option(DEFAULT_TAU, help="mask threshold of the grasp packets (Eq. 2)",
                        interval=TAU_INTERVAL)
    fit: str = option("auto", choices=("auto", "crop", "square"),
                      help="the decoder's window (segment predict's --fit)")
    allow_download: bool = option(False, help="fetch a missing VLA from the Hugging Face hub")
    progress: bool = option(True, help="show progress bars (results and summaries always print)")


@dataclass
class ActConfig:
    """``affprobe act``: one query, or a queries file."""

    models: ModelsConfig = nested(ModelsConfig, prefix="")
    top_k: int = option(1, metavar="K", help="packets for the K most probable classes",
                        interval="[1, inf)")
    intrinsics: tuple[float, ...] | None = option(
        None, parse=float_list, metavar="FX,FY,CX,CY",
        help="camera intrinsics of the image in pixels, fx, fy >= 1 (default: Kinect v1 "
             "scaled to a 4:3 image; other images get no 3-D point)")
    overlays: bool = option(True, help="write an overlay PNG per query")

    def validate(self) -> ActConfig:
        """Raise ``ValueError`` naming the first setting that cannot run; else ``self``."""
        check_numbers(self)
        check_intrinsics(self.intrinsics)
        return self


@dataclass
class ActEvalConfig:
    """``affprobe act-eval``: the router's held-out instructions on scenes of known parts."""

    models: ModelsConfig = nested(ModelsConfig, prefix="")
    data: str = option("", required=True, metavar="UMD",
                       help="a UMD-layout folder: a synthetic set (affprobe.synth / `segment "
                            "synth`: exact parts and normals) or UMD with depth (normals "
                            "derived from depth)")
    split: str = option("test", choices=("test", "train", "all"),
                        help="which instances' frames are shown")
    frames: int = option(1, metavar="N", help="frames per object (each paired with every "
                                              "held-out instruction of that object)")
    seed: int | None = option(None, help="phrase-split seed of the held-out instructions "
                                         "(default: the router's; a seed whose held-out "
                                         "phrasings include any the router saw is refused)")

    def validate(self) -> ActEvalConfig:
        """Raise ``ValueError`` naming the first setting that cannot run; else ``self``."""
        check_numbers(self)
        check_frames(self.frames)
        return self
