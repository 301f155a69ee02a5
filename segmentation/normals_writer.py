"""``segment normals``: the surface normals of one depth map, written into an output folder.

:func:`write_normals` computes the normals of a uint16 millimetre depth PNG as training does
(Sec. 4.3, :func:`segmentation.normals.normals_from_depth`) and writes them as a colour PNG
(``(n + 1) / 2`` as RGB) and a float ``.npy`` [H, W, 3], with the folder's ``run.json`` (kind
``segment normals``).

Example:
    >>> depth = sorted((synth_root / "tools").glob("*/*_depth.png"))[0]
    >>> written = write_normals(depth, seg_out / "normals")
    >>> written.png.name == depth.name.replace("_depth.png", "_normals.png"), written.npy.suffix
    (True, '.npy')
    >>> 0.0 < written.valid_fraction <= 1.0
    True
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from affprobe.images import read_depth
from affprobe.io import atomic_path
from affprobe.kinds import SEGMENT_NORMALS
from affprobe.runfolder import mark_folder, output_folder
from affprobe.umd import KINECT_V1
from segmentation.config import NormalsConfig, configure
from segmentation.normals import (
    neighbour_consistency_deg,
    normals_from_depth,
    normals_to_rgb,
    parse_intrinsics,
)


@dataclass(frozen=True)
class NormalsOutput:
    """The files :func:`write_normals` wrote, and how good the field is."""

    png: Path
    npy: Path
    valid_fraction: float  # share of the pixels that have a normal
    consistency_deg: float  # mean angle between neighbouring normals


def write_normals(depth: str | os.PathLike[str], out: str | os.PathLike[str],
                  config: NormalsConfig | None = None, *, overwrite: bool = False,
                  **settings: Any) -> NormalsOutput:
    """Write ``<stem>_normals.png`` and ``<stem>_normals.npy`` of the depth PNG ``depth`` into
    the folder ``out`` (``config`` and/or ``settings``: :class:`NormalsConfig` fields; the
    intrinsics default to Kinect v1). A folder of an earlier ``segment normals`` is replaced
    (its normals files removed first) only with ``overwrite``."""
    config = configure(NormalsConfig, config, **settings)
    intrinsics = parse_intrinsics(config.intrinsics) if config.intrinsics else KINECT_V1
    depth_path = Path(depth)
    depth_map = read_depth(depth_path)
    normals, valid = normals_from_depth(depth_map, intrinsics, config.median, config.max_jump)
    stem = depth_path.name.removesuffix(".png").removesuffix("_depth")
    with output_folder(out, SEGMENT_NORMALS, overwrite=overwrite) as folder:
        mark_folder(folder, SEGMENT_NORMALS, config, depth=str(depth_path),
                    intrinsics_used=intrinsics)
        for pattern in ("*_normals.png", "*_normals.npy"):  # an earlier run's
            for path in folder.glob(pattern):
                path.unlink()
        png, npy = folder / f"{stem}_normals.png", folder / f"{stem}_normals.npy"
        with atomic_path(png) as tmp:
            Image.fromarray(normals_to_rgb(normals)).save(tmp, format="PNG")
        with atomic_path(npy) as tmp, open(tmp, "wb") as fh:
            np.save(fh, normals)
    return NormalsOutput(png, npy, float(valid.mean()),
                         float(neighbour_consistency_deg(normals, valid)))
