"""``affprobe act``'s outputs for one query: ``act.json`` and an overlay.

One query writes into ``--out`` (an output folder of kind ``affprobe act``): ``act.json`` (the
:meth:`~act.actor.ActResult.as_dict` record plus ``models``), ``overlay.png`` and ``run.json``.
A queries file writes ``answers.jsonl`` instead (:mod:`act.queries`). The two never share a
folder: each refuses the other's, so neither deletes what the other wrote. The settings, the
router and the run folder, the image and its depth (decoded, of one size) are checked before
the output folder is opened and a model loads.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from act.actor import Actor, ActResult
from act.config import ActConfig
from act.inputs import check_query_inputs
from affprobe.errors import FolderOwnershipError
from affprobe.io import write_json
from affprobe.kinds import AFFPROBE_ACT
from affprobe.runfolder import mark_folder, output_folder
from probing.router import load_router
from segmentation.checkpoint import read_run_config
from segmentation.evaluate import write_rgb_png

ANSWERS = "answers.jsonl"
PARTIAL = ".answers.jsonl.partial"
ACT_JSON = "act.json"


def load_actor(config: ActConfig | Any) -> Actor:
    """The :class:`Actor` of a config's ``models`` settings."""
    m = config.models
    return Actor.load(m.vla, m.router, m.segmenter, checkpoint=m.checkpoint, device=m.device,
                      dtype=m.dtype, weights=m.weights, allow_download=m.allow_download,
                      tau=m.tau, fit=m.fit, batch_size=m.batch_size)


def check_parts(config: ActConfig | Any) -> tuple[Any, Any]:
    """Name a missing router or run folder (and a ``top_k`` above the router's classes) before
    an output folder is made; returns the router and the run's training config."""

    router = load_router(config.models.router)
    top_k = getattr(config, "top_k", 1)
    if top_k > len(router.classes):
        raise ValueError(f"--top-k: expected 1..{len(router.classes)} (the classes of the "
                         f"router {config.models.router}), got {top_k}")
    return router, read_run_config(config.models.segmenter)[0]


def check_folder_use(folder: Path, queries: bool) -> None:
    """Refuse a folder that holds the other mode's answers (``answers.jsonl`` of a queries
    file, or ``act.json`` of one query), before anything is loaded or written."""
    if not folder.is_dir():
        return
    if queries and (folder / ACT_JSON).exists():
        raise FolderOwnershipError(
            f"output folder {folder} holds the answer of one query ({ACT_JSON}); `affprobe act "
            "--queries` writes answers.jsonl into a folder of its own: choose another --out")
    held = [name for name in (ANSWERS, PARTIAL) if (folder / name).exists()]
    if not queries and held:
        raise FolderOwnershipError(
            f"output folder {folder} holds the answers of a queries file ({held[0]}); `affprobe "
            f"act IMAGE INSTRUCTION` writes {ACT_JSON} into a folder of its own: choose another "
            "--out")


def record(result: ActResult, actor: Actor, **extra: Any) -> dict[str, Any]:
    """The JSON record of one answer."""
    return {**extra, **result.as_dict(), "models": actor.models}


def act(config: ActConfig, image: str | os.PathLike[str], instruction: str,
        depth: str | os.PathLike[str] | None = None,
        out: str | os.PathLike[str] | None = None, *, overwrite: bool = False) -> ActResult:
    """``affprobe act IMAGE INSTRUCTION``: answer one query, writing into ``out`` if given
    (a folder holding an earlier answer is replaced only with ``overwrite``)."""

    config.validate()
    if not instruction.strip():
        raise ValueError("INSTRUCTION is empty; expected the words of an instruction, e.g. "
                         "'Pour me some coffee.'")
    check_parts(config)
    check_query_inputs(image, depth)
    if out is None:
        return load_actor(config).act(image, instruction, depth, intrinsics=config.intrinsics,
                                      top_k=config.top_k)
    check_folder_use(Path(out), queries=False)  # the other mode's folder: said as such
    with output_folder(out, AFFPROBE_ACT, overwrite=overwrite) as folder:
        check_folder_use(folder, queries=False)
        actor = load_actor(config)
        result = actor.act(image, instruction, depth, intrinsics=config.intrinsics,
                           top_k=config.top_k)
        files = {"json": str(folder / ACT_JSON)}
        if config.overlays:
            files["overlay"] = str(write_rgb_png(folder / "overlay.png",
                                                 actor.overlay(result, image)))
        write_json(folder / ACT_JSON, {**record(result, actor), "files": files})
        mark_folder(folder, AFFPROBE_ACT, config, image=str(image), instruction=instruction,
                    depth=None if depth is None else str(depth), models=actor.models)
    return result
