"""The settings of ``affprobe act``, ``act-eval`` and ``demo-act`` (each written to its
``run.json``)."""

from __future__ import annotations

from dataclasses import dataclass

from affprobe.config import float_list, nested, option
from affprobe.device import DTYPES
from segmentation.config import DEFAULT_TAU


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
    device: str = option("cpu", help="cpu, cuda, cuda:N or auto (both models)")
    dtype: str = option("float32", choices=DTYPES, help="the VLA's dtype")
    batch_size: int = option(8, metavar="N", help="queries per VLA forward")
    tau: float = option(DEFAULT_TAU, help="mask threshold of the grasp packets (Eq. 2)")
    fit: str = option("auto", choices=("auto", "crop", "square"),
                      help="the decoder's window (segment predict's --fit)")
    allow_download: bool = option(False, help="fetch a missing VLA from the Hugging Face hub")


@dataclass
class ActConfig:
    """``affprobe act``: one query, or a queries file."""

    models: ModelsConfig = nested(ModelsConfig, prefix="")
    top_k: int = option(1, metavar="K", help="packets for the K most probable classes")
    intrinsics: tuple[float, ...] | None = option(
        None, parse=float_list, metavar="FX,FY,CX,CY",
        help="camera intrinsics of the image (default: Kinect v1 scaled to the image)")
    overlays: bool = option(True, help="write an overlay PNG per query")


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
