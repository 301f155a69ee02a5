"""Scores as the aff-seg-eval toolkit (Apicella et al.) computes them, plus normal errors (Tab. 4).

Segmentation (Sec. 5, Eq. 17):

* Jaccard per class ``c`` = sum_i TP_c / (sum_i TP_c + sum_i FP_c + sum_i FN_c) over all test
  images (background excluded), then the mean over the 7 classes.
* Weighted F-measure of Margolin et al. (2014), ``F^w_beta = (1 + b2) P^w R^w / (b2 P^w + R^w)``,
  per image and class, only where the class occurs in that image's ground truth, then averaged
  per class over those images and over classes. ``b2 = beta^2`` (0.3 as in the paper's Tab. 2).

Deliberate departures from the toolkit's code (see ``docs/segmentation.md``, "Evaluation"):

* Its call uses ``beta = 1`` and its formula writes ``beta`` where Margolin has ``beta^2`` in
  the denominator; the two agree only at ``beta = 1``. We use Margolin's formula with ``beta2``
  configurable; ``beta2=1`` reproduces the toolkit's default numbers.
* A class that never occurs (no TP, FP or FN on the whole set) gives a NaN Jaccard and makes the
  toolkit's mean NaN; a class absent from every ground truth scores F = 0 in the toolkit. Here
  both are NaN for that class and left out of the means (``classes_scored`` says which entered).

Normals: the angle between unit predicted and target normals, over the annotated pixels.

Example:
    >>> import numpy as np
    >>> scorer = SegmentationScorer()
    >>> gt = np.zeros((8, 8), np.uint8); gt[2:6, 2:6] = 2
    >>> _ = scorer.add("knife_01_00000001", gt, gt)
    >>> round(scorer.summary()["jaccard"], 2), round(scorer.summary()["fbeta"], 2)
    (100.0, 100.0)
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from affprobe.taxonomy import AFFORDANCES, NUM_AFFORDANCES

CLASS_IDS: tuple[int, ...] = tuple(range(1, NUM_AFFORDANCES + 1))
NORMAL_THRESHOLDS: tuple[float, ...] = (11.25, 22.5, 30.0)
_EPS = float(np.spacing(1))
_UMD_NAME = re.compile(r"^(?P<tool>(?P<category>[a-z]+)_\d+)_\d+$")


def check_label_map(labels: Any, *, name: str = "label map") -> np.ndarray:
    """Return ``labels`` as a 2-D uint8 array after checking ids are in 0..7."""
    arr = np.asarray(labels)
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D label map [H, W], got shape {list(arr.shape)}")
    if not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool):
        raise ValueError(f"{name}: expected integer label ids, got dtype {arr.dtype}")
    bad = (arr < 0) | (arr > NUM_AFFORDANCES)
    if bad.any():
        found = np.unique(arr[bad])[:5].tolist()
        raise ValueError(
            f"{name}: label ids must be in 0..{NUM_AFFORDANCES} (0 background, "
            f"1..{NUM_AFFORDANCES} = {', '.join(AFFORDANCES)}); found {found}"
        )
    return arr.astype(np.uint8)


def _check_pair(pred: Any, gt: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    pred = check_label_map(pred, name=f"{name} (prediction)")
    gt = check_label_map(gt, name=f"{name} (ground truth)")
    if pred.shape != gt.shape:
        raise ValueError(
            f"{name}: prediction size {pred.shape[1]}x{pred.shape[0]} differs from ground truth "
            f"size {gt.shape[1]}x{gt.shape[0]} (width x height)"
        )
    return pred, gt


def confusion_counts(pred: Any, gt: Any, *, name: str = "image") -> np.ndarray:
    """TP, FP, FN of each class 1..7 for one image, as an int64 array ``[7, 3]``."""
    pred, gt = _check_pair(pred, gt, name)
    k = NUM_AFFORDANCES + 1
    matrix = np.bincount(gt.ravel().astype(np.int64) * k + pred.ravel(), minlength=k * k)
    matrix = matrix.reshape(k, k)  # rows: ground truth, columns: prediction
    tp = np.diag(matrix)
    fp = matrix.sum(axis=0) - tp
    fn = matrix.sum(axis=1) - tp
    return np.stack([tp, fp, fn], axis=1)[1:].astype(np.int64)


def jaccard_from_counts(counts: np.ndarray) -> np.ndarray:
    """Per-class Jaccard from summed ``[7, 3]`` (TP, FP, FN) counts; NaN where nothing occurs."""
    counts = np.asarray(counts, dtype=np.float64)
    union = counts.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, counts[:, 0] / union, np.nan)


def _gaussian_kernel(size: int = 7, sigma: float = 5.0) -> np.ndarray:
    # MATLAB's fspecial('gaussian', 7, 5), as in Margolin's WFb.m.
    half = (size - 1) / 2
    x, y = np.meshgrid(np.arange(size) - half, np.arange(size) - half)
    kernel = np.exp(-(x * x + y * y) / (2.0 * sigma * sigma))
    kernel[kernel < np.finfo(kernel.dtype).eps * kernel.max()] = 0
    return kernel / kernel.sum()


_KERNEL = _gaussian_kernel()


def weighted_fbeta(gt_mask: Any, pred: Any, beta2: float = 0.3) -> float:
    """Margolin et al.'s weighted F-measure of a foreground map against a binary mask.

    Args:
        gt_mask: boolean ground-truth mask [H, W]; NaN is returned when it is empty.
        pred: candidate map [H, W] with values in [0, 1] (a binary mask for label maps).
        beta2: beta^2, the weight of precision relative to recall.
    """
    gt = np.asarray(gt_mask, dtype=bool)
    fg = np.asarray(pred, dtype=np.float64)
    if fg.shape != gt.shape:
        raise ValueError(f"prediction shape {fg.shape} differs from mask shape {gt.shape}")
    if fg.size and (fg.min() < 0.0 or fg.max() > 1.0):
        raise ValueError("prediction values must lie in [0, 1]")
    if not gt.any():
        return math.nan
    outside = ~gt
    error = np.abs(fg - gt)
    # Distance to, and index of, the nearest ground-truth pixel for every pixel outside the mask.
    dist, (rows, cols) = ndimage.distance_transform_edt(outside, return_indices=True)
    # Pixel dependency: outside the mask take the error of the nearest mask pixel, then smooth.
    spread = np.where(outside, error[rows, cols], error)
    smoothed = ndimage.convolve(spread, _KERNEL, mode="constant", cval=0.0)
    dependent = np.where(gt & (smoothed < error), smoothed, error)
    # Pixel importance: errors further from the mask weigh more (up to 2).
    importance = np.where(outside, 2.0 - np.exp(math.log(0.5) / 5.0 * dist), 1.0)
    weighted = dependent * importance
    tp_w = gt.sum() - weighted[gt].sum()
    fp_w = weighted[outside].sum()
    recall = 1.0 - weighted[gt].mean()
    precision = tp_w / (_EPS + tp_w + fp_w)
    return float((1.0 + beta2) * recall * precision / (_EPS + recall + beta2 * precision))


def fbeta_per_class(pred: Any, gt: Any, beta2: float = 0.3, *, name: str = "image") -> np.ndarray:
    """Weighted F-measure of each class 1..7 on one image; NaN where the class is not in ``gt``."""
    pred, gt = _check_pair(pred, gt, name)
    scores = np.full(NUM_AFFORDANCES, np.nan)
    for c in np.unique(gt):
        if c == 0:
            continue
        scores[c - 1] = weighted_fbeta(gt == c, (pred == c).astype(np.float64), beta2)
    return scores


def parse_umd_name(name: str) -> tuple[str, str]:
    """``"knife_01_00000003"`` -> ``("knife_01", "knife")``; other names map to themselves."""
    stem = name.rsplit(".", 1)[0] if name.endswith(".png") else name
    match = _UMD_NAME.match(stem)
    if not match:
        return stem, stem
    return match["tool"], match["category"]


def _nanmean(values: np.ndarray) -> float:
    values = np.asarray(values, dtype=np.float64)
    return float(np.mean(values[~np.isnan(values)])) if (~np.isnan(values)).any() else math.nan


@dataclass
class ImageScore:
    """One image's counts ``[7, 3]`` (TP, FP, FN) and per-class F-measure (NaN if absent)."""

    name: str
    counts: np.ndarray
    fbeta: np.ndarray


@dataclass
class SegmentationScorer:
    """Accumulate the aff-seg-eval scores image by image.

    ``summary()`` gives percentages (x100) like the paper's tables.
    """

    beta2: float = 0.3
    images: list[ImageScore] = field(default_factory=list)

    def add(self, name: str, pred: Any, gt: Any) -> ImageScore:
        """Score one prediction (label ids 0..7) against its ground truth."""
        counts = confusion_counts(pred, gt, name=name)
        score = ImageScore(name, counts, fbeta_per_class(pred, gt, self.beta2, name=name))
        self.images.append(score)
        return score

    def total_counts(self) -> np.ndarray:
        """TP, FP, FN per class summed over all images, ``[7, 3]``."""
        if not self.images:
            return np.zeros((NUM_AFFORDANCES, 3), dtype=np.int64)
        return np.sum([im.counts for im in self.images], axis=0)

    def per_class(self) -> list[dict[str, Any]]:
        """One row per class: id, name, summed TP/FP/FN, Jaccard and F-measure (x100)."""
        counts = self.total_counts()
        jaccard = jaccard_from_counts(counts)
        fb = np.array([im.fbeta for im in self.images]).reshape(-1, NUM_AFFORDANCES)
        rows = []
        for k, c in enumerate(CLASS_IDS):
            scored = fb[~np.isnan(fb[:, k]), k]
            rows.append(
                {
                    "class_id": c,
                    "class": AFFORDANCES[k],
                    "tp": int(counts[k, 0]),
                    "fp": int(counts[k, 1]),
                    "fn": int(counts[k, 2]),
                    "jaccard": 100.0 * jaccard[k],
                    "fbeta": 100.0 * float(scored.mean()) if scored.size else math.nan,
                    "fbeta_images": int(scored.size),
                }
            )
        return rows

    def per_image(self) -> list[dict[str, Any]]:
        """One row per image: name, tool, then TP, FP, FN and F-measure of every class."""
        rows = []
        for im in self.images:
            tool, category = parse_umd_name(im.name)
            row: dict[str, Any] = {"image": im.name, "tool": tool, "category": category}
            for k, cls in enumerate(AFFORDANCES):
                tp, fp, fn = (int(x) for x in im.counts[k])
                row |= {f"{cls}_tp": tp, f"{cls}_fp": fp, f"{cls}_fn": fn}
                row[f"{cls}_fbeta"] = float(im.fbeta[k])
            rows.append(row)
        return rows

    def summary(self) -> dict[str, Any]:
        """Mean Jaccard and F-measure (x100) over the classes that could be scored."""
        rows = self.per_class()
        jaccard = np.array([r["jaccard"] for r in rows])
        fbeta = np.array([r["fbeta"] for r in rows])
        return {
            "jaccard": _nanmean(jaccard),
            "fbeta": _nanmean(fbeta),
            "beta2": self.beta2,
            "images": len(self.images),
            "classes_scored": {
                "jaccard": [r["class"] for r in rows if not math.isnan(r["jaccard"])],
                "fbeta": [r["class"] for r in rows if not math.isnan(r["fbeta"])],
            },
            "per_class": {r["class"]: {"jaccard": r["jaccard"], "fbeta": r["fbeta"]} for r in rows},
        }


# --- surface normals (Tab. 4) ---------------------------------------------------------------


def angular_error_deg(pred: Any, target: Any) -> np.ndarray:
    """Angle in degrees between normal vectors ``[..., 3]`` (both renormalised)."""
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    if p.shape != t.shape or p.shape[-1:] != (3,):
        raise ValueError(
            "expected two normal arrays [..., 3] of one shape, got "
            f"{list(p.shape)} and {list(t.shape)}"
        )
    p = p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-12)
    t = t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    return np.degrees(np.arccos(np.clip((p * t).sum(axis=-1), -1.0, 1.0)))


def best_constant_normal(target: Any, iterations: int = 100) -> np.ndarray:
    """The unit vector with the least mean angle to the unit vectors ``target [N, 3]``.

    The spherical median: start at the normalised mean, then Weiszfeld steps on the sphere
    (each a weighted mean of the unit tangent directions towards the targets), keeping a step
    only while it lowers the mean angle.
    """
    t = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    mean = t.sum(axis=0)
    n = mean / np.linalg.norm(mean) if np.linalg.norm(mean) > 1e-12 else t[0]
    best = angular_error_deg(np.broadcast_to(n, t.shape), t).mean()
    for _ in range(iterations):
        cos = np.clip(t @ n, -1.0, 1.0)
        theta = np.arccos(cos)
        keep = theta > 1e-9
        if not keep.any():
            break
        sin = np.sin(theta[keep])[:, None]
        directions = (t[keep] - cos[keep, None] * n) / sin  # unit tangents towards each target
        step = directions.sum(axis=0) / (1.0 / theta[keep]).sum()
        length = np.linalg.norm(step)
        if length < 1e-12:
            break
        candidate = math.cos(length) * n + math.sin(length) * step / length
        candidate /= np.linalg.norm(candidate)
        error = angular_error_deg(np.broadcast_to(candidate, t.shape), t).mean()
        if error >= best - 1e-12:
            break
        n, best = candidate, error
    return n


@dataclass
class ErrorStats:
    """Sufficient statistics of a set of angular errors: count, sum, counts within thresholds."""

    pixels: int = 0
    total: float = 0.0
    within: np.ndarray = field(default_factory=lambda: np.zeros(len(NORMAL_THRESHOLDS), np.int64))

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStats:
        within = np.array([(errors <= t).sum() for t in NORMAL_THRESHOLDS], dtype=np.int64)
        return cls(int(errors.size), float(errors.sum(dtype=np.float64)), within)

    def __add__(self, other: ErrorStats) -> ErrorStats:
        return ErrorStats(
            self.pixels + other.pixels, self.total + other.total, self.within + other.within
        )

    @property
    def mean(self) -> float:
        return self.total / self.pixels if self.pixels else math.nan

    def as_dict(self) -> dict[str, float]:
        """``{"mean": degrees, "within_11.25": %, "within_22.5": %, "within_30": %, "pixels"}``."""
        out: dict[str, Any] = {"mean": self.mean}
        for limit, count in zip(NORMAL_THRESHOLDS, self.within, strict=True):
            out[f"within_{limit:g}"] = 100.0 * count / self.pixels if self.pixels else math.nan
        out["pixels"] = self.pixels
        return out


@dataclass
class NormalScorer:
    """Accumulate angular errors over annotated pixels; also the constant-normal baseline.

    Each ``add`` keeps the image's error statistics for the model and for the image's best
    constant normal (``best_constant_normal`` of its targets); means pool pixels over images.
    """

    images: list[tuple[str, str, ErrorStats, ErrorStats]] = field(default_factory=list)

    def add(self, name: str, pred: Any, target: Any, mask: Any) -> float:
        """Score ``pred`` against ``target`` (both ``[H, W, 3]``) where ``mask`` is true.

        Target pixels holding a 0 vector (no depth) are left out. Returns the image's mean
        error in degrees (NaN when no pixel is left).
        """
        pred = np.asarray(pred)
        target = np.asarray(target)
        mask = np.asarray(mask, dtype=bool)
        if pred.shape != target.shape or pred.shape[:2] != mask.shape or pred.shape[2:] != (3,):
            raise ValueError(
                f"{name}: expected predicted and target normals [H, W, 3] and a mask [H, W] of "
                f"one size, got {list(pred.shape)}, {list(target.shape)}, {list(mask.shape)}"
            )
        mask = mask & (np.linalg.norm(target, axis=-1) > 0.5)
        t = target[mask]
        errors = angular_error_deg(pred[mask], t)
        if t.size:
            constant = np.broadcast_to(best_constant_normal(t), t.shape)
            baseline = angular_error_deg(constant, t)
        else:
            baseline = errors
        tool = parse_umd_name(name)[0]
        self.images.append((name, tool, ErrorStats.of(errors), ErrorStats.of(baseline)))
        return float(errors.mean()) if errors.size else math.nan

    def _pooled(self, tool: str | None = None) -> tuple[ErrorStats, ErrorStats]:
        model, base = ErrorStats(), ErrorStats()
        for _, t, m, b in self.images:
            if tool is None or t == tool:
                model, base = model + m, base + b
        return model, base

    def per_tool(self) -> list[dict[str, Any]]:
        """Pooled mean error per tool instance (``knife_01``), with its constant baseline."""
        rows = []
        for tool in sorted({t for _, t, _, _ in self.images}):
            model, base = self._pooled(tool)
            rows.append(
                {
                    "tool": tool,
                    "images": sum(1 for _, t, _, _ in self.images if t == tool),
                    "pixels": model.pixels,
                    "mean": model.mean,
                    "baseline_mean": base.mean,
                }
            )
        return rows

    def summary(self) -> dict[str, Any]:
        """Tab. 4: mean error and % of pixels within 11.25/22.5/30 degrees, and the baseline."""
        model, base = self._pooled()
        tool_means = np.array([r["mean"] for r in self.per_tool()], dtype=np.float64)
        scored = tool_means[~np.isnan(tool_means)]
        return {
            "model": model.as_dict(),
            "constant_baseline": base.as_dict(),
            "images": len(self.images),
            "tools": int(tool_means.size),
            "per_tool_mean_std": float(scored.std(ddof=1)) if scored.size > 1 else math.nan,
        }
