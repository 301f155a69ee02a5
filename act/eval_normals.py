"""What ``affprobe act-eval``'s normal error is measured against: exact normals, or normals
derived from depth.

A synthetic set (:mod:`affprobe.synth`) stores each frame's exact normals (``_normals.npz``);
act-eval uses them when every frame it shows has one. Otherwise (real UMD, or any UMD-layout
folder with depth and no normal files) every frame's reference is derived from its depth as
training derives it (Sec. 4.3): :func:`segmentation.normals.normals_from_depth` with the
dataset's intrinsics (``intrinsics.json``, else Kinect v1) and the decoder's training ``median``
and ``max_jump``; pixels without a valid derived normal are not scored. The report says which.
A frame with neither depth nor exact normals is one error naming it.

Example (a wall 0.8 m in front of the camera: the derived normal faces the camera):
    >>> from affprobe.umd import Intrinsics
    >>> reference = NormalsReference("depth", Intrinsics(52.5, 52.5, 31.5, 23.5), 5, 0.05)
    >>> normals = reference.from_depth(np.full((48, 64), 0.8, np.float32))
    >>> bool(np.allclose(normals, (0.0, 0.0, -1.0))), reference.record()["measured_against"]
    (True, 'normal error against normals derived from depth (Sec. 4.3), not exact normals')
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from affprobe.umd import SUFFIXES, Intrinsics
from segmentation.config import DEFAULT_MAX_JUMP, DEFAULT_MEDIAN
from segmentation.normals import normals_from_depth

EXACT = "normal error against the exact normals of the synthetic set (`_normals.npz`)"
FROM_DEPTH = "normal error against normals derived from depth (Sec. 4.3), not exact normals"


@dataclass(frozen=True)
class NormalsReference:
    """The normals a packet's normal is compared with: ``exact`` (the files) or ``depth``."""

    source: str
    intrinsics: Intrinsics
    median: int = DEFAULT_MEDIAN
    max_jump: float = DEFAULT_MAX_JUMP

    def from_depth(self, depth: np.ndarray) -> np.ndarray:
        """Unit normals ``[H, W, 3]`` of a depth map in metres (0 where none is valid)."""
        return normals_from_depth(depth, self.intrinsics, self.median, self.max_jump)[0]

    def read(self, dataset: Any, frame: Any) -> np.ndarray:
        """The reference normals ``[H, W, 3]`` of one frame."""
        if self.source == "exact":
            return dataset.read_normals(frame)
        return self.from_depth(dataset.read_depth(frame))

    def describe(self) -> str:
        """The report's sentence on what the normal error is measured against."""
        if self.source == "exact":
            return f"N{EXACT[1:]}."
        k = self.intrinsics
        return (f"N{FROM_DEPTH[1:]}: `segmentation.normals.normals_from_depth` of each "
                f"frame's depth with the dataset's intrinsics (fx {k.fx:g}, fy {k.fy:g}, "
                f"cx {k.cx:g}, cy {k.cy:g}) and the decoder's training settings (median "
                f"{self.median}, max jump {self.max_jump:g}); pixels without a valid derived "
                "normal are not scored.")

    def record(self) -> dict[str, Any]:
        """What ``summary.json`` says of it."""
        out: dict[str, Any] = {"source": self.source,
                               "measured_against": EXACT if self.source == "exact"
                               else FROM_DEPTH}
        if self.source == "depth":
            k = self.intrinsics
            out.update(intrinsics=[k.fx, k.fy, k.cx, k.cy], median=self.median,
                       max_jump=self.max_jump)
        return out


def _name(frame: Any) -> str:
    return f"frame {frame.instance}_{frame.frame} ({frame.rgb_path})"


def normals_reference(dataset: Any, frames: Sequence[Any],
                      train_config: Any = None) -> NormalsReference:
    """Exact normals when every frame has its file, else normals from every frame's depth (the
    decoder's training ``median`` and ``max_jump``); a frame without what that needs is one
    error naming it."""
    frames = list(dict.fromkeys(frames))
    if all(f.normals_path is not None for f in frames):
        return NormalsReference("exact", dataset.intrinsics)
    lacking = next(f for f in frames if f.normals_path is None)
    for frame in frames:
        if frame.depth_path.is_file():
            continue
        if frame.normals_path is None:
            normals = frame.label_path.with_name(
                f"{frame.instance}_{frame.frame}{SUFFIXES['normals']}").name
            raise FileNotFoundError(
                f"{_name(frame)} has neither depth ({frame.depth_path.name}) nor exact normals "
                f"({normals}): act-eval measures the normal error against one of them")
        raise FileNotFoundError(
            f"{_name(frame)} has no depth file {frame.depth_path.name}, and {_name(lacking)} "
            "has no exact normals: act-eval then measures every frame against normals derived "
            "from depth; give every frame its depth")
    return NormalsReference("depth", dataset.intrinsics,
                            int(getattr(train_config, "median", DEFAULT_MEDIAN)),
                            float(getattr(train_config, "max_jump", DEFAULT_MAX_JUMP)))
