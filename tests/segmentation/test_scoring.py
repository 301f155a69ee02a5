"""The scorer against independent implementations written here from the formulas.

References: Eq. (3) and (17) of the paper; Margolin et al. (2014) for the weighted F-measure,
re-implemented below with explicit loops (only the Euclidean distance transform comes from
scipy, whose nearest-pixel tie-breaking the official toolkit also uses); scikit-learn's
confusion matrix per class, as the official toolkit computes TP/FP/FN.
"""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest
import torch
from scipy import ndimage
from sklearn.metrics import confusion_matrix

from segmentation.collapse import collapse
from segmentation.scoring import (
    NormalScorer,
    SegmentationScorer,
    angular_error_deg,
    best_constant_normal,
    check_label_map,
    confusion_counts,
    weighted_fbeta,
)


def random_label_maps(seed: int, n: int = 6, shape: tuple[int, int] = (36, 44)):
    """Blocky label maps (like parts) with a perturbed copy as the prediction."""
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(n):
        coarse = rng.integers(0, 8, size=(shape[0] // 6, shape[1] // 4))
        coarse[rng.random(coarse.shape) < 0.4] = 0
        gt = np.kron(coarse, np.ones((6, 4), dtype=np.int64)).astype(np.uint8)
        pred = gt.copy()
        flip = rng.random(shape) < 0.15
        pred[flip] = rng.integers(0, 8, size=int(flip.sum()))
        pred = np.roll(pred, rng.integers(-2, 3), axis=1)
        pairs.append((pred, gt))
    return pairs


# --- independent references -----------------------------------------------------------------


def reference_counts(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    out = np.zeros((7, 3), dtype=np.int64)
    for c in range(1, 8):
        cm = confusion_matrix((gt == c).ravel(), (pred == c).ravel(), labels=[False, True])
        tn, fp, fn, tp = cm.ravel()
        out[c - 1] = (tp, fp, fn)
    return out


def reference_fbeta(gt: np.ndarray, fg: np.ndarray, beta2: float) -> float:
    """Margolin et al. (2014), Sec. 4, written out step by step with loops."""
    gt = gt.astype(bool)
    fg = fg.astype(np.float64)
    h, w = gt.shape
    err = np.abs(fg - gt.astype(np.float64))
    dist, idx = ndimage.distance_transform_edt(~gt, return_indices=True)
    # Gaussian 7x7, sigma 5, normalised (fspecial).
    kernel = np.empty((7, 7))
    for i in range(7):
        for j in range(7):
            kernel[i, j] = math.exp(-((i - 3) ** 2 + (j - 3) ** 2) / (2 * 25.0))
    kernel /= kernel.sum()
    et = err.copy()
    for y in range(h):
        for x in range(w):
            if not gt[y, x]:
                et[y, x] = err[idx[0, y, x], idx[1, y, x]]
    padded = np.zeros((h + 6, w + 6))
    padded[3:-3, 3:-3] = et
    ea = np.zeros((h, w))
    for dy in range(7):
        for dx in range(7):
            ea += kernel[dy, dx] * padded[dy : dy + h, dx : dx + w]
    ew = np.empty((h, w))
    for y in range(h):
        for x in range(w):
            e = err[y, x]
            if gt[y, x]:
                ew[y, x] = min(e, ea[y, x])
            else:
                ew[y, x] = e * (2.0 - math.exp(math.log(0.5) / 5.0 * dist[y, x]))
    tp_w = gt.sum() - ew[gt].sum()
    fp_w = ew[~gt].sum()
    recall = 1.0 - ew[gt].mean()
    precision = tp_w / (tp_w + fp_w) if tp_w + fp_w > 0 else 0.0
    denom = beta2 * precision + recall
    return (1 + beta2) * precision * recall / denom if denom > 0 else 0.0


# --- Eq. (3) -------------------------------------------------------------------------------


def test_collapse_matches_per_pixel_rule_and_is_strict_at_tau():
    rng = np.random.default_rng(0)
    probs = rng.random((7, 9, 11)).astype(np.float32) ** 3
    probs[:, 0, 0] = 0.5  # max exactly tau -> background (strict inequality)
    labels = collapse(probs, tau=0.5)
    for y in range(9):
        for x in range(11):
            column = probs[:, y, x]
            expected = int(np.argmax(column)) + 1 if column.max() > 0.5 else 0
            assert labels[y, x] == expected
    assert labels[0, 0] == 0
    batched = collapse(torch.from_numpy(np.stack([probs, probs[::-1]])), tau=0.5)
    assert batched.dtype == torch.uint8
    np.testing.assert_array_equal(batched[0].numpy(), labels)
    np.testing.assert_array_equal(batched[1].numpy(), collapse(probs[::-1].copy()))


def test_collapse_rejects_wrong_channel_count():
    with pytest.raises(ValueError, match=r"\[7, H, W\]"):
        collapse(np.zeros((3, 4, 4)))


# --- Jaccard -------------------------------------------------------------------------------


def test_jaccard_matches_sklearn_counts_exactly():
    pairs = random_label_maps(1)
    scorer = SegmentationScorer()
    totals = np.zeros((7, 3), dtype=np.int64)
    for i, (pred, gt) in enumerate(pairs):
        scorer.add(f"img{i}", pred, gt)
        ref = reference_counts(pred, gt)
        np.testing.assert_array_equal(confusion_counts(pred, gt), ref)
        totals += ref
    rows = scorer.per_class()
    for k, row in enumerate(rows):
        tp, fp, fn = totals[k]
        assert (row["tp"], row["fp"], row["fn"]) == (tp, fp, fn)
        assert row["jaccard"] == pytest.approx(100.0 * tp / (tp + fp + fn), abs=1e-12)
    expected_mean = np.mean([100.0 * t[0] / t.sum() for t in totals])
    assert scorer.summary()["jaccard"] == pytest.approx(expected_mean, abs=1e-12)


def test_jaccard_pools_counts_over_images_not_per_image_means():
    # Image a: class 1 right on 1 pixel of 1; image b: class 1 wrong on 9 pixels.
    gt_a = np.zeros((4, 4), np.uint8)
    gt_a[0, 0] = 1
    gt_b = np.zeros((4, 4), np.uint8)
    pred_b = np.zeros((4, 4), np.uint8)
    pred_b[1:4, 1:4] = 1
    scorer = SegmentationScorer()
    scorer.add("a", gt_a, gt_a)
    scorer.add("b", pred_b, gt_b)
    assert scorer.per_class()[0]["jaccard"] == pytest.approx(100.0 / 10.0)


# --- weighted F-measure ---------------------------------------------------------------------


@pytest.mark.parametrize("beta2", [0.3, 1.0])
def test_weighted_fbeta_matches_reference_on_random_maps(beta2):
    for pred, gt in random_label_maps(2, n=4):
        for c in np.unique(gt):
            if c == 0:
                continue
            ours = weighted_fbeta(gt == c, (pred == c).astype(float), beta2)
            ref = reference_fbeta(gt == c, (pred == c).astype(float), beta2)
            assert ours == pytest.approx(ref, abs=1e-6)


def test_weighted_fbeta_on_soft_maps_matches_reference():
    rng = np.random.default_rng(3)
    gt = np.zeros((30, 30), bool)
    gt[8:20, 5:25] = True
    fg = np.clip(gt + rng.normal(0, 0.3, gt.shape), 0, 1)
    assert weighted_fbeta(gt, fg) == pytest.approx(reference_fbeta(gt, fg, 0.3), abs=1e-6)


def test_per_class_fbeta_is_the_mean_over_images_where_the_class_is_in_gt():
    pairs = random_label_maps(4)
    scorer = SegmentationScorer(beta2=0.3)
    for i, (pred, gt) in enumerate(pairs):
        scorer.add(f"img{i}", pred, gt)
    for k, row in enumerate(scorer.per_class()):
        c = k + 1
        values = [
            reference_fbeta(gt == c, (pred == c).astype(float), 0.3)
            for pred, gt in pairs
            if (gt == c).any()
        ]
        assert row["fbeta_images"] == len(values)
        assert row["fbeta"] == pytest.approx(100.0 * np.mean(values), abs=1e-4)


def test_class_absent_from_gt_does_not_enter_that_images_fbeta():
    gt = np.zeros((20, 20), np.uint8)
    gt[2:10, 2:10] = 2
    scorer = SegmentationScorer()
    scorer.add("clean", gt, gt)
    before = scorer.per_class()[2]  # scoop: absent everywhere so far
    assert math.isnan(before["fbeta"]) and before["fbeta_images"] == 0
    # A second image whose GT has no scoop, but the prediction paints scoop everywhere.
    gt2 = np.zeros((20, 20), np.uint8)
    gt2[5:15, 5:15] = 2
    pred2 = np.full((20, 20), 3, np.uint8)
    score = scorer.add("spurious", pred2, gt2)
    assert math.isnan(score.fbeta[2])
    rows = scorer.per_class()
    assert math.isnan(rows[2]["fbeta"]) and rows[2]["fbeta_images"] == 0
    assert rows[2]["fp"] == 400  # ... though the Jaccard counts the false positives
    assert rows[2]["jaccard"] == 0.0
    assert "scoop" not in scorer.summary()["classes_scored"]["fbeta"]
    assert "scoop" in scorer.summary()["classes_scored"]["jaccard"]


def test_perfect_prediction_scores_100():
    scorer = SegmentationScorer()
    for i, (_, gt) in enumerate(random_label_maps(5)):
        scorer.add(f"img{i}", gt, gt)
    summary = scorer.summary()
    assert summary["jaccard"] == pytest.approx(100.0, abs=1e-9)
    assert summary["fbeta"] == pytest.approx(100.0, abs=1e-9)


def test_worse_prediction_scores_lower():
    pairs = random_label_maps(6)
    perfect, noisy = SegmentationScorer(), SegmentationScorer()
    for i, (pred, gt) in enumerate(pairs):
        perfect.add(f"{i}", gt, gt)
        noisy.add(f"{i}", pred, gt)
    assert noisy.summary()["fbeta"] < perfect.summary()["fbeta"]
    assert noisy.summary()["jaccard"] < perfect.summary()["jaccard"]


# --- bad input ------------------------------------------------------------------------------


def test_label_ids_outside_range_are_rejected_with_the_name():
    bad = np.zeros((4, 4), np.uint8)
    bad[1, 1] = 9
    with pytest.raises(ValueError, match=r"knife_01_00000001 \(prediction\).*0\.\.7.*\[9\]"):
        SegmentationScorer().add("knife_01_00000001", bad, np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="2-D"):
        check_label_map(np.zeros((4, 4, 3), np.uint8))


def test_sizes_that_differ_are_rejected():
    with pytest.raises(ValueError, match=r"prediction size 5x4 differs from ground truth size 4x4"):
        confusion_counts(np.zeros((4, 5), np.uint8), np.zeros((4, 4), np.uint8), name="x")


# --- normals --------------------------------------------------------------------------------


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def test_normal_errors_and_thresholds_match_the_formula():
    rng = np.random.default_rng(7)
    target = unit(rng.normal(size=(12, 10, 3)) + np.array([0, 0, -3.0]))
    pred = unit(target + rng.normal(scale=0.4, size=target.shape))
    mask = rng.random((12, 10)) < 0.7
    target_holes = target.copy()
    target_holes[0, :] = 0.0  # invalid depth -> 0 vectors, excluded
    scorer = NormalScorer()
    scorer.add("mug_01_00000001", pred, target_holes, mask)
    keep = mask.copy()
    keep[0, :] = False
    angles = np.degrees(np.arccos(np.clip((pred[keep] * target[keep]).sum(-1), -1, 1)))
    model = scorer.summary()["model"]
    assert model["pixels"] == keep.sum()
    assert model["mean"] == pytest.approx(angles.mean(), abs=1e-4)
    for limit in (11.25, 22.5, 30.0):
        assert model[f"within_{limit:g}"] == pytest.approx(100 * (angles <= limit).mean())
    # Renormalisation: a scaled prediction has the same error.
    np.testing.assert_allclose(angular_error_deg(3 * pred, target), angular_error_deg(pred, target))


def test_best_constant_normal_beats_every_direction_on_a_fine_grid():
    rng = np.random.default_rng(8)
    # A skewed cluster: the mean direction is not the minimiser of the mean angle.
    target = unit(
        np.concatenate(
            [rng.normal([0, 0, -1], 0.1, (300, 3)), rng.normal([0.8, -0.3, -0.5], 0.05, (60, 3))]
        )
    )
    n = best_constant_normal(target)
    ours = angular_error_deg(np.broadcast_to(n, target.shape), target).mean()
    grid = fibonacci_sphere(40000)  # about 1 degree spacing
    grid_errors = np.degrees(np.arccos(np.clip(target @ grid.T, -1, 1))).mean(axis=0)
    assert ours <= grid_errors.min() + 1e-6
    mean_dir = unit(target.mean(axis=0))
    assert ours < angular_error_deg(np.broadcast_to(mean_dir, target.shape), target).mean()


def test_per_tool_means_pool_pixels_of_each_tool():
    rng = np.random.default_rng(9)
    scorer = NormalScorer()
    errors: dict[str, list[np.ndarray]] = {"mug_01": [], "knife_02": []}
    for name in ("mug_01_00000001", "mug_01_00000002", "knife_02_00000001"):
        target = unit(rng.normal(size=(6, 7, 3)) + np.array([0, 0, -2.0]))
        pred = unit(target + rng.normal(scale=0.5, size=target.shape))
        mask = rng.random((6, 7)) < 0.5
        scorer.add(name, pred, target, mask)
        errors[name.rsplit("_", 1)[0]].append(angular_error_deg(pred[mask], target[mask]))
    rows = {r["tool"]: r for r in scorer.per_tool()}
    assert rows["mug_01"]["images"] == 2
    for tool, parts in errors.items():
        assert rows[tool]["mean"] == pytest.approx(np.concatenate(parts).mean(), abs=1e-4)
    summary = scorer.summary()
    assert summary["constant_baseline"]["mean"] >= 0 and summary["tools"] == 2
    # The spread across tools is the sample std (ddof 1), as every table of both halves.
    means = [np.concatenate(parts).mean() for parts in errors.values()]
    assert summary["per_tool_mean_std"] == pytest.approx(statistics.stdev(means), abs=1e-4)
