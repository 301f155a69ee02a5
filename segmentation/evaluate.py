"""Evaluate predictions as the aff-seg-eval toolkit does: PNG folders, or a checkpoint end to end.

Label maps travel as 8-bit single-channel PNGs holding the ids 0..7, named like the official
ground-truth PNGs (``<tool>_<NN>_<frame>.png``, the UMD frame stem), so a prediction folder and
a ground-truth folder written here can also be fed unchanged to the official scorer
(``eval_toolkit.py --pred_dir ... --ann_dir ...``), which pairs files by name.

Outputs of an evaluation folder:

* ``per_image.csv``: image, tool, category, then ``<class>_tp/_fp/_fn/_fbeta`` for 7 classes
  (an empty ``_fbeta`` where the class is not in that image's ground truth);
* ``per_class.csv`` and ``per_class.md``: summed TP/FP/FN, Jaccard and F^w_beta (x100);
* ``summary.json``: mean Jaccard and F^w_beta, per-class values, normal metrics when present;
* ``normals_per_tool.csv`` (checkpoints predicting normals);
* ``pred/`` and ``gt/`` label PNGs and ``examples/`` (Fig. 4 material) for checkpoints;
* ``isolation.csv`` (checkpoints evaluated with ``isolation``): per image, how the object was
  isolated (:mod:`segmentation.isolation`), why it fell back if it did, and whether it was
  scored (``isolation_fallback``: ``raw`` scores a fallen-back frame on its raw image, ``skip``
  leaves it out of every output but this file); ``summary.json``'s ``isolation_frames`` counts
  the frames, the fallbacks by reason and the frames scored;
* ``run.json``: kind ``segment eval``, the config and library versions; for a checkpoint, also
  the ``epoch`` (as in ``summary.json``) and the ``weights_sha256`` it scored: the run's
  committed epoch (``current.json``) and the SHA-256 of its weights file, which must be that
  epoch's (a weights file replaced or edited after training is refused by name). The digest
  names the file, not the tensors (safetensors orders its header per process), so it stays
  out of ``summary.json``, which a resumed run reproduces.

The folder is opened with :func:`affprobe.runfolder.output_folder` (owned by ``segment eval``,
locked, checked for writability before the model loads) and marked before anything else is
written; a folder of an earlier evaluation is refused unless ``overwrite`` (``--overwrite``)
replaces it, which removes the previous outputs first, and ``summary.json`` is written last, so
a folder with a ``summary.json`` holds a complete evaluation.

Example:
    >>> result = evaluate_checkpoint(seg_run, synth_root, seg_out / "eval", split="val")
    >>> result.summary["images"], sorted(p.name for p in result.out_dir.iterdir())[:5]
    (4, ['.affprobe.lock', 'examples', 'gt', 'normals_per_tool.csv', 'per_class.csv'])
    >>> again = evaluate_folders(result.out_dir / "pred", result.out_dir / "gt", progress=False)
    >>> again.summary["jaccard"] == result.summary["jaccard"]
    True
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from affprobe.device import resolve_device
from affprobe.images import open_image
from affprobe.io import atomic_path, write_json, write_text
from affprobe.kinds import SEGMENT_EVAL
from affprobe.runfolder import mark_folder, output_folder
from affprobe.tables import Table
from segmentation.checkpoint import load_run
from segmentation.collapse import collapse
from segmentation.config import EvalConfig, configure
from segmentation.data import UMDSegmentationDataset
from segmentation.deeplab import initialisation
from segmentation.epochs import scored_weights
from segmentation.isolation import (
    EMPTY_MASK,
    NO_BOX,
    IsolatedFrames,
    isolation_settings,
    load_isolator,
)
from segmentation.palette import colorize_labels, colorize_normals
from segmentation.run_config import read_run_config
from segmentation.scoring import NormalScorer, SegmentationScorer, check_label_map


@dataclass
class EvalResult:
    """What an evaluation measured (percentages x100) and where it was written."""

    summary: dict[str, Any]
    per_class: list[dict[str, Any]]
    per_image: list[dict[str, Any]]
    normals_per_tool: list[dict[str, Any]] = field(default_factory=list)
    out_dir: Path | None = None


#: The files and folders an evaluation writes (removed first when a folder is evaluated again).
OUTPUT_FILES = ("per_image.csv", "per_class.csv", "per_class.md", "normals_per_tool.csv",
                "isolation.csv", "summary.json")
CHECKPOINT_FOLDERS = ("pred", "gt", "examples")
#: What a label PNG must be, for the error messages.
LABEL_EXPECTED = "a single-channel label PNG (8-bit greyscale ids 0..7)"


# --- label PNGs -----------------------------------------------------------------------------


def label_png_name(instance: str, frame: str) -> str:
    """The official ground-truth file name of a UMD frame: ``knife_01_00000003.png``."""
    return f"{instance}_{frame}.png"


def write_label_png(path: str | os.PathLike[str], labels: Any) -> Path:
    """Write a label map (ids 0..7) as an 8-bit greyscale PNG, atomically."""
    from PIL import Image

    path = Path(path)
    arr = check_label_map(labels, name=str(path))
    with atomic_path(path) as tmp:
        Image.fromarray(arr).save(tmp, format="PNG")
    return path


def read_label_png(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a single-channel label PNG as uint8 [H, W], checking ids are in 0..7."""
    path = Path(path)
    image = open_image(path, expected=LABEL_EXPECTED)
    mode, arr = image.mode, np.asarray(image)
    if mode not in ("L", "P", "I", "I;16", "I;16B", "I;16L"):
        raise ValueError(
            f"{path}: PIL mode {mode!r}; expected {LABEL_EXPECTED} as the official scorer reads "
            "them, not a colour image"
        )
    return check_label_map(arr.astype(np.int64), name=str(path))


def pair_label_folders(
    pred_dir: str | os.PathLike[str], gt_dir: str | os.PathLike[str]
) -> list[tuple[str, Path, Path]]:
    """``(name, pred_path, gt_path)`` for every PNG, requiring the two folders' names to match."""
    pred_dir, gt_dir = Path(pred_dir), Path(gt_dir)
    for folder, what in ((pred_dir, "prediction"), (gt_dir, "ground-truth")):
        if not folder.is_dir():
            raise FileNotFoundError(f"{what} folder {folder} does not exist")
    preds = {p.name for p in pred_dir.iterdir() if p.suffix.lower() == ".png"}
    gts = {p.name for p in gt_dir.iterdir() if p.suffix.lower() == ".png"}
    if not gts:
        raise FileNotFoundError(f"ground-truth folder {gt_dir} holds no .png label maps")
    only_pred, only_gt = sorted(preds - gts), sorted(gts - preds)
    if only_pred or only_gt:

        def some(names: list[str]) -> str:
            return ", ".join(names[:3]) + (f" (+{len(names) - 3} more)" if len(names) > 3 else "")

        parts = []
        if only_gt:
            parts.append(f"{len(only_gt)} in {gt_dir} have no prediction: {some(only_gt)}")
        if only_pred:
            parts.append(f"{len(only_pred)} in {pred_dir} have no ground truth: {some(only_pred)}")
        raise ValueError("PNG names do not pair up: " + "; ".join(parts))
    return [(name[:-4], pred_dir / name, gt_dir / name) for name in sorted(gts)]


# --- outputs --------------------------------------------------------------------------------


def _csv_text(rows: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    if rows:
        writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow(
                {k: "" if isinstance(v, float) and math.isnan(v) else v for k, v in row.items()}
            )
    return buffer.getvalue()


def per_class_markdown(per_class: list[dict[str, Any]], summary: dict[str, Any]) -> str:
    """The per-class table (Jaccard and F^w_beta x100, summed TP/FP/FN) in Markdown."""

    def num(x: float) -> str:
        return "—" if math.isnan(x) else f"{x:.2f}"

    header = ["Class", "Jaccard", f"F^w_beta (beta^2={summary['beta2']:g})", "TP", "FP", "FN",
              "F images"]
    rows = [[r["class"], num(r["jaccard"]), num(r["fbeta"]), r["tp"], r["fp"], r["fn"],
             r["fbeta_images"]] for r in per_class]
    rows.append(["**Mean**", f"**{num(summary['jaccard'])}**", f"**{num(summary['fbeta'])}**",
                 "", "", "", ""])
    return Table(header, rows, align="lrrrrrr").markdown()


def write_outputs(
    out_dir: str | os.PathLike[str],
    scorer: SegmentationScorer,
    normals: NormalScorer | None = None,
    *,
    empty_ok: bool = False,
    **extra: Any,
) -> EvalResult:
    """Write the CSV, Markdown and JSON outputs of an evaluation (``summary.json`` last);
    return the result (``empty_ok``: see :func:`collect`)."""
    result = collect(scorer, normals, empty_ok=empty_ok, **extra)
    out = Path(out_dir)
    write_text(out / "per_image.csv", _csv_text(result.per_image))
    write_text(out / "per_class.csv", _csv_text(result.per_class))
    write_text(out / "per_class.md", per_class_markdown(result.per_class, result.summary))
    if normals is not None:
        write_text(out / "normals_per_tool.csv", _csv_text(result.normals_per_tool))
    write_json(out / "summary.json", result.summary)
    result.out_dir = out
    return result


def _start(out: Path, config: EvalConfig, folders: tuple[str, ...] = (), **extra: Any) -> None:
    """Mark an (open) evaluation folder and remove the outputs of an earlier evaluation."""
    mark_folder(out, SEGMENT_EVAL, config, **extra)
    for name in OUTPUT_FILES:
        (out / name).unlink(missing_ok=True)
    for name in folders:
        shutil.rmtree(out / name, ignore_errors=True)


def collect(
    scorer: SegmentationScorer, normals: NormalScorer | None = None, *,
    empty_ok: bool = False, **extra: Any
) -> EvalResult:
    """Gather the scorers' tables into an :class:`EvalResult` (nothing written). No scored image
    is an error unless ``empty_ok`` (isolation skipped every frame: the scores are NaN)."""
    if not scorer.images and not empty_ok:
        raise ValueError("nothing was evaluated: no image pairs")
    summary = scorer.summary()
    summary["normals"] = None if normals is None else normals.summary()
    summary |= extra
    return EvalResult(
        summary=summary,
        per_class=scorer.per_class(),
        per_image=scorer.per_image(),
        normals_per_tool=[] if normals is None else normals.per_tool(),
    )


# --- PNG folders ----------------------------------------------------------------------------


def evaluate_folders(
    pred_dir: str | os.PathLike[str],
    gt_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    config: EvalConfig | None = None,
    *,
    overwrite: bool = False,
    **settings: Any,
) -> EvalResult:
    """Score a folder of predicted label PNGs against a folder of ground-truth PNGs.

    Every file must pair by name and size; ids must be in 0..7. Writes the outputs to
    ``out_dir`` when given (a folder of an earlier evaluation is replaced only with
    ``overwrite``). ``config`` and/or ``settings`` (:class:`EvalConfig` fields, e.g.
    ``beta2=1.0``) set the protocol.
    """
    from tqdm import tqdm

    config = configure(EvalConfig, config, **settings)
    if config.isolation != "none":
        raise ValueError(f"isolation {config.isolation!r} changes what a model sees; it applies "
                         "to checkpoint evaluations (--checkpoint RUN --data DIR), not to "
                         "label-PNG folders")
    pairs = pair_label_folders(pred_dir, gt_dir)
    if config.limit is not None:
        pairs = pairs[: config.limit]
    extra = {"pred_dir": str(pred_dir), "gt_dir": str(gt_dir)}
    folder = (contextlib.nullcontext() if out_dir is None
              else output_folder(out_dir, SEGMENT_EVAL, overwrite=overwrite))
    with folder as out:
        if out is not None:
            _start(out, config, **extra)
        scorer = SegmentationScorer(beta2=config.beta2)
        for name, pred_path, gt_path in tqdm(pairs, desc="scoring", disable=not config.progress):
            pred, gt = read_label_png(pred_path), read_label_png(gt_path)
            if pred.shape != gt.shape:
                raise ValueError(
                    f"{name}: prediction {pred_path} is {pred.shape[1]}x{pred.shape[0]} but "
                    f"ground truth {gt_path} is {gt.shape[1]}x{gt.shape[0]} (width x height)"
                )
            scorer.add(name, pred, gt)
        return collect(scorer, **extra) if out is None else write_outputs(out, scorer, **extra)


# --- a checkpoint end to end ----------------------------------------------------------------


def write_rgb_png(path: str | os.PathLike[str], rgb: np.ndarray) -> Path:
    """Write an RGB uint8 image [H, W, 3] as a PNG, atomically."""
    from PIL import Image

    path = Path(path)
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(tmp, "PNG")
    return path


def _save_example(
    folder: Path, name: str, image, label: np.ndarray, pred: np.ndarray, normals
) -> None:
    rgb = (image.permute(1, 2, 0).clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
    write_rgb_png(folder / f"{name}_rgb.png", rgb)
    write_rgb_png(folder / f"{name}_gt.png", colorize_labels(label))
    write_rgb_png(folder / f"{name}_pred.png", colorize_labels(pred))
    if normals is not None:
        write_rgb_png(folder / f"{name}_normals.png", colorize_normals(normals))


def evaluate_checkpoint(
    run_dir: str | os.PathLike[str],
    data_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    config: EvalConfig | None = None,
    *,
    overwrite: bool = False,
    **settings: Any,
) -> EvalResult:
    """Run a trained model over a split, export label PNGs, score them and the normals.

    Frames go through the run's own data settings (centre crop, size, normal source) without
    augmentation; the exported ground truth is the same crop, so both folders pair by name and
    size for the official scorer. ``config`` and/or ``settings`` (:class:`EvalConfig` fields:
    ``split``, ``weights``, ``device``, ``isolation``, ...) choose what is run; ``out_dir``
    defaults to ``<run_dir>/eval-<split>`` (``eval-<split>-<isolation>`` with isolation). A
    folder of an earlier evaluation is replaced only with ``overwrite``.

    With ``isolation`` (``oracle``, ``gdino-name``, ``gdino-generic``) each full frame has its
    object composited onto gray before the crop (:class:`segmentation.isolation.IsolatedFrames`);
    the ground truth is the frame's own, ``isolation.csv`` records each frame's box and source.
    A frame whose isolation fell back (no box, or an empty SAM mask) is scored on its raw image
    (``isolation_fallback="raw"``) or left out of the scores, label PNGs and examples
    (``"skip"``); ``summary["isolation_frames"]`` counts the frames, the fallbacks by reason and
    the frames scored.
    """
    config = configure(EvalConfig, config, **settings)
    isolated = config.isolation != "none"
    default = f"eval-{config.split}" + (f"-{config.isolation}" if isolated else "")
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / default
    train_config = read_run_config(run_dir)[0]
    epoch, digest = scored_weights(run_dir, config.weights)  # refused if not the run's own
    extra = {
        "checkpoint": str(run_dir),
        "weights": config.weights,
        "epoch": epoch,
        "arch": train_config.arch,
        "init": initialisation(train_config),
        "data": str(data_dir),
        "split": config.split,
        "crop": train_config.crop,
        "size": train_config.size,
        "isolation": isolation_settings(config.isolation, config.isolator),
    }
    with output_folder(out, SEGMENT_EVAL, overwrite=overwrite):
        device = resolve_device(config.device)
        model, train_config = load_run(run_dir, device, config.weights)
        isolator = load_isolator(config.isolation, config.isolator, device)
        _start(out, config, CHECKPOINT_FOLDERS, **extra, weights_sha256=digest)
        scorer, normal_scorer, records = _run_checkpoint(model, train_config, data_dir, out,
                                                         config, device, isolator)
        if isolated:
            write_text(out / "isolation.csv", _csv_text(
                [{"image": name, **_flat_record(record)} for name, record in records.items()]))
            extra["isolation"]["fallbacks"] = sum(
                r["source"] == "fallback" for r in records.values())
            extra["isolation_frames"] = isolation_counts(records, config.isolation_fallback)
        return write_outputs(out, scorer, normal_scorer, empty_ok=isolated, **extra)


def isolation_counts(records: dict[str, dict[str, Any]], rule: str) -> dict[str, Any]:
    """How the frames of an isolated evaluation went: all of them, the fallbacks by reason
    (no box, empty mask), the fallback rule and the frames scored.

    >>> isolation_counts({"a": {"fallback": None, "scored": True},
    ...                   "b": {"fallback": "no-box", "scored": False}}, "skip")
    {'frames': 2, 'no_box': 1, 'empty_mask': 0, 'fallback': 'skip', 'scored': 1}
    """
    reasons = [r["fallback"] for r in records.values()]
    return {"frames": len(records), "no_box": reasons.count(NO_BOX),
            "empty_mask": reasons.count(EMPTY_MASK), "fallback": rule,
            "scored": sum(bool(r["scored"]) for r in records.values())}


def _flat_record(record: dict[str, Any]) -> dict[str, Any]:
    """An isolation record as CSV columns (the box as x0, y0, x1, y1)."""
    x0, y0, x1, y1 = record["box"] or (None,) * 4
    return {"source": record["source"], "fallback": record["fallback"] or "",
            "prompt": record["prompt"], "x0": x0, "y0": y0, "x1": x1, "y1": y1,
            **{k: record[k] for k in ("score", "detections", "mask_pixels", "warning",
                                      "scored")}}


def _run_checkpoint(
    model: Any, train_config: Any, data_dir: str | os.PathLike[str], out: Path,
    config: EvalConfig, device: Any, isolator: Any = None,
) -> tuple[SegmentationScorer, NormalScorer | None, dict[str, dict[str, Any]]]:
    """Predict a split with a run's model, writing label PNGs and examples; score them. Returns
    the scorers and, with an ``isolator``, each frame's isolation record."""
    from tqdm import tqdm

    data_config = dataclasses.replace(train_config, max_frames=None)
    if isolator is None:
        dataset = UMDSegmentationDataset(data_dir, config.split, data_config, augment=False)
    else:
        dataset = IsolatedFrames(data_dir, config.split, data_config, isolator)
    if config.limit is not None:
        dataset.frames = dataset.frames[: config.limit]
    records: dict[str, dict[str, Any]] = getattr(dataset, "records", {})
    loader = DataLoader(dataset, batch_size=config.batch_size, shuffle=False, num_workers=0)
    scorer = SegmentationScorer(beta2=config.beta2)
    normal_scorer: NormalScorer | None = None
    example_tools: set[str] = set()
    examples: list[tuple] = []
    with torch.inference_mode():
        for batch in tqdm(loader, desc=f"eval {config.split}", disable=not config.progress):
            outputs = model(batch["image"].to(device))
            probs = torch.sigmoid(outputs["logits"].float()).cpu()
            preds = collapse(probs, config.tau).numpy()
            normals = outputs.get("normals")
            normals = None if normals is None else normals.float().cpu()
            if normals is not None and normal_scorer is None:
                normal_scorer = NormalScorer()
            for i in range(preds.shape[0]):
                instance, frame = batch["frame"]["instance"][i], batch["frame"]["frame"][i]
                name = label_png_name(instance, frame)[:-4]
                if not _scored(records.get(name), config.isolation_fallback):
                    continue
                label = batch["label"][i].numpy().astype(np.uint8)
                write_label_png(out / "pred" / f"{name}.png", preds[i])
                write_label_png(out / "gt" / f"{name}.png", label)
                scorer.add(name, preds[i], label)
                pred_n = None
                if normals is not None:
                    pred_n = normals[i].permute(1, 2, 0).numpy()
                    target_n = batch["normals"][i].permute(1, 2, 0).numpy()
                    region = label > 0 if config.normal_region == "object" else None
                    mask = np.ones(label.shape, bool) if region is None else region
                    normal_scorer.add(name, pred_n, target_n, mask)
                if len(examples) < config.examples and instance not in example_tools:
                    example_tools.add(instance)
                    examples.append((name, batch["image"][i], label, preds[i], pred_n))
    for example in examples:
        _save_example(out / "examples", *example)
    return scorer, normal_scorer, records


def _scored(record: dict[str, Any] | None, rule: str) -> bool:
    """Whether a frame enters the scores (recorded in its isolation record): every frame, but
    under ``rule`` ``skip`` one whose isolation fell back."""
    if record is None:  # no isolation
        return True
    record["scored"] = record["source"] != "fallback" or rule == "raw"
    return record["scored"]
