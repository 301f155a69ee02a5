"""``affprobe act``'s outputs: one query to ``act.json`` and an overlay, a queries file to JSONL.

One query writes into ``--out`` (an output folder of kind ``affprobe act``): ``act.json`` (the
:meth:`~act.actor.ActResult.as_dict` record plus ``models``), ``overlay.png`` and
``run.json``. A queries file (CSV with columns ``image, instruction`` and optionally ``depth``;
relative paths are read from the CSV's folder) writes ``answers.jsonl``, one record per row in
the file's order (``row`` is the 1-based data row), and ``overlays/<row>.png``. Answers are
appended to ``.answers.jsonl.partial`` as each batch finishes and renamed to ``answers.jsonl``
at the end; a rerun of the same command over the same file and models continues after the last
complete line. Every row is checked (its image and depth exist) before a model loads.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import Any

from act.actor import Actor, ActResult, Query
from act.config import ActConfig
from affprobe.io import commit, fsync_path, sha256_file, sha256_json, write_json
from affprobe.kinds import AFFPROBE_ACT
from affprobe.runfolder import mark_folder, output_folder, read_run_record
from probing.router import load_router
from segmentation.checkpoint import read_run_config
from segmentation.evaluate import write_rgb_png

ANSWERS = "answers.jsonl"
PARTIAL = ".answers.jsonl.partial"


def load_actor(config: ActConfig | Any) -> Actor:
    """The :class:`Actor` of a config's ``models`` settings."""
    m = config.models
    return Actor.load(m.vla, m.router, m.segmenter, checkpoint=m.checkpoint, device=m.device,
                      dtype=m.dtype, weights=m.weights, allow_download=m.allow_download,
                      tau=m.tau, fit=m.fit, batch_size=m.batch_size)


def check_parts(config: ActConfig | Any) -> tuple[Any, Any]:
    """Name a missing router or run folder before an output folder is made; returns the router
    and the run's training config."""

    router = load_router(config.models.router)
    return router, read_run_config(config.models.segmenter)[0]


def _check_file(path: Path | None, what: str) -> None:
    if path is not None and not path.is_file():
        raise FileNotFoundError(f"missing {what} {path}")


def record(result: ActResult, actor: Actor, **extra: Any) -> dict[str, Any]:
    """The JSON record of one answer."""
    return {**extra, **result.as_dict(), "models": actor.models}


def act(config: ActConfig, image: str | os.PathLike[str], instruction: str,
        depth: str | os.PathLike[str] | None = None,
        out: str | os.PathLike[str] | None = None) -> ActResult:
    """``affprobe act IMAGE INSTRUCTION``: answer one query, writing into ``out`` if given."""

    _check_file(Path(image), "image")
    _check_file(None if depth is None else Path(depth), "depth file")
    if not instruction.strip():
        raise ValueError("the instruction is empty")
    check_parts(config)
    if out is None:
        return load_actor(config).act(image, instruction, depth, intrinsics=config.intrinsics,
                                      top_k=config.top_k)
    with output_folder(out, AFFPROBE_ACT) as folder:
        (folder / ANSWERS).unlink(missing_ok=True)
        actor = load_actor(config)
        result = actor.act(image, instruction, depth, intrinsics=config.intrinsics,
                           top_k=config.top_k)
        files = {"json": str(folder / "act.json")}
        if config.overlays:
            files["overlay"] = str(write_rgb_png(folder / "overlay.png",
                                                 actor.overlay(result, image)))
        write_json(folder / "act.json", {**record(result, actor), "files": files})
        mark_folder(folder, AFFPROBE_ACT, config, image=str(image), instruction=instruction,
                    depth=None if depth is None else str(depth), models=actor.models)
    return result


def read_queries(path: str | os.PathLike[str]) -> list[Query]:
    """The rows of a queries CSV (``image, instruction[, depth]``), each checked; an error names
    the file and the row."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing queries file {path}")
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        columns = [c.strip() for c in reader.fieldnames or []]
        missing = [c for c in ("image", "instruction") if c not in columns]
        extra = [c for c in columns if c not in ("image", "instruction", "depth")]
        if missing or extra:
            raise ValueError(f"{path}: expected the columns image, instruction[, depth]; got "
                             f"{', '.join(columns) or 'none'}")
        queries = []
        for row, values in enumerate(reader, start=1):
            values = {k.strip(): (v or "").strip() for k, v in values.items() if k is not None}
            where = f"{path} row {row}"
            if not values.get("image") or not values.get("instruction"):
                raise ValueError(f"{where}: the image and the instruction must not be empty")
            image = path.parent / values["image"]
            depth = path.parent / values["depth"] if values.get("depth") else None
            if not image.is_file():
                raise FileNotFoundError(f"{where}: missing image {image}")
            if depth is not None and not depth.is_file():
                raise FileNotFoundError(f"{where}: missing depth file {depth}")
            queries.append(Query(image, values["instruction"], depth))
    if not queries:
        raise ValueError(f"{path}: no queries (only a header)")
    return queries


def _done_lines(partial: Path) -> int:
    """Complete JSON lines at the start of ``partial``; a torn last line is cut off."""
    if not partial.is_file():
        return 0
    data = partial.read_bytes()
    keep, count = 0, 0
    for line in data.splitlines(keepends=True):
        if not line.endswith(b"\n"):
            break
        try:
            json.loads(line)
        except ValueError:
            break
        keep, count = keep + len(line), count + 1
    if keep != len(data):
        with partial.open("r+b") as fh:
            fh.truncate(keep)
    return count


def act_queries(config: ActConfig, queries_file: str | os.PathLike[str],
                out: str | os.PathLike[str]) -> Path:
    """``affprobe act --queries FILE.csv --out DIR``: answer every row to ``answers.jsonl``."""

    queries = read_queries(queries_file)
    check_parts(config)
    key = sha256_json({"queries": sha256_file(queries_file), "config": config})
    with output_folder(out, AFFPROBE_ACT) as folder:
        previous = read_run_record(folder) or {}
        partial = folder / PARTIAL
        if previous.get("resume_key") != key:
            partial.unlink(missing_ok=True)
        (folder / ANSWERS).unlink(missing_ok=True)
        (folder / "act.json").unlink(missing_ok=True)
        actor = load_actor(config)
        mark_folder(folder, AFFPROBE_ACT, config, queries=str(queries_file), rows=len(queries),
                    resume_key=key, models=actor.models)
        done = _done_lines(partial)
        todo = queries[done:]
        with partial.open("a", encoding="utf-8") as fh:
            answers = actor.act_many(todo, intrinsics=config.intrinsics, top_k=config.top_k)
            for row, (query, result) in enumerate(zip(todo, answers, strict=True), start=done + 1):
                files = {}
                if config.overlays:
                    overlay = folder / "overlays" / f"{row:05d}.png"
                    files["overlay"] = str(write_rgb_png(overlay, actor.overlay(result,
                                                                                query.image)))
                line = record(result, actor, row=row)
                fh.write(json.dumps({**line, "files": files}) + "\n")
                if row % actor.batch_size == 0 or row == len(queries):
                    fh.flush()
                    os.fsync(fh.fileno())
        fsync_path(partial)
        return commit(partial, folder / ANSWERS)
