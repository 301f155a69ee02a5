"""Eq. (11)-(14) against direct re-implementations written pixel by pixel in numpy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from segmentation.losses import (
    AffordanceLoss,
    class_weights,
    edge_aware_smoothness,
    normal_cosine,
    soft_dice,
    weighted_bce,
)
from segmentation.targets import annotated_region, multilabel_target


def batch(seed: int = 0, b: int = 2, h: int = 6, w: int = 5) -> tuple[dict, dict]:
    g = torch.Generator().manual_seed(seed)
    label = torch.randint(0, 8, (b, h, w), generator=g)
    target = torch.stack([multilabel_target(x) for x in label])
    normals = torch.nn.functional.normalize(torch.randn(b, 3, h, w, generator=g), dim=1)
    normals[:, :, 0, 0] = 0.0  # one pixel without a target normal
    outputs = {
        "logits": torch.randn(b, 7, h, w, generator=g),
        "normals": torch.nn.functional.normalize(torch.randn(b, 3, h, w, generator=g), dim=1),
    }
    return outputs, {
        "target": target,
        "normals": normals,
        "image": torch.rand(b, 3, h, w, generator=g),
    }


def test_class_weights_formula_cap_and_empty_class():
    pos, total = [10, 100, 1, 4000, 50, 7, 9], 10_000
    w = class_weights(pos, total)
    expected = [min(math.sqrt((total - p) / p), 15.0) for p in pos]
    np.testing.assert_allclose(w.numpy(), expected, rtol=1e-6)
    assert w.max() == 15.0
    with pytest.raises(ValueError, match="scoop"):
        class_weights([10, 10, 0, 10, 10, 10, 10], total)


def test_weighted_bce_matches_eq_12():
    outputs, data = batch()
    w = torch.tensor([1.0, 2.0, 15.0, 3.0, 0.5, 7.0, 12.0])
    m = 1.0 / (1.0 + np.exp(-outputs["logits"].double().numpy()))
    y = data["target"].numpy()
    wc = w.numpy()[None, :, None, None]
    expected = -(wc * y * np.log(m) + (1 - y) * np.log(1 - m)).mean()
    got = weighted_bce(outputs["logits"], data["target"], w)
    assert float(got) == pytest.approx(expected, rel=1e-5)


def test_soft_dice_matches_eq_13_per_image_and_channel():
    outputs, data = batch(1)
    probs = torch.sigmoid(outputs["logits"])
    p, y = probs.double().numpy(), data["target"].numpy()
    terms = [
        1 - (2 * (p[i, c] * y[i, c]).sum() + 1) / (p[i, c].sum() + y[i, c].sum() + 1)
        for i in range(p.shape[0])
        for c in range(7)
    ]
    assert float(soft_dice(probs, data["target"])) == pytest.approx(np.mean(terms), rel=1e-6)
    perfect = soft_dice(data["target"], data["target"])
    assert float(perfect) < float(soft_dice(probs, data["target"]))


def test_normal_cosine_on_annotated_pixels_only():
    outputs, data = batch(2)
    region = annotated_region(data["target"]) & (data["normals"].norm(dim=1) > 0.5)
    pred, gt = outputs["normals"].numpy(), data["normals"].numpy()
    values = []
    for i, yy, xx in zip(*np.nonzero(region.numpy()), strict=True):
        values.append(1 - float(np.dot(pred[i, :, yy, xx], gt[i, :, yy, xx])))
    assert float(normal_cosine(outputs["normals"], data["normals"], region)) == pytest.approx(
        np.mean(values), rel=1e-5
    )
    empty = torch.zeros_like(region)
    assert float(normal_cosine(outputs["normals"], data["normals"], empty)) == 0.0


def test_edge_aware_smoothness_matches_eq_14():
    outputs, data = batch(3)
    n, img = outputs["normals"].double().numpy(), data["image"].double().numpy()
    total = 0.0
    for axis in (3, 2):
        dn = np.abs(np.diff(n, axis=axis)).mean(axis=1)
        di = np.abs(np.diff(img, axis=axis)).mean(axis=1)
        total += (dn * np.exp(-10.0 * di)).mean()
    got = edge_aware_smoothness(outputs["normals"], data["image"], gamma=10.0)
    assert float(got) == pytest.approx(total, rel=1e-5)
    # a strong image edge switches the penalty off across it
    field = torch.zeros(1, 3, 4, 4)
    field[:, 2] = -1.0
    field[:, 0, :, 2:] = 1.0
    field = torch.nn.functional.normalize(field, dim=1)
    flat, edge = torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 4)
    edge[..., 2:] = 1.0
    assert float(edge_aware_smoothness(field, edge)) < 0.01 * float(
        edge_aware_smoothness(field, flat)
    )


def test_total_is_eq_11_and_mask_only_without_normals():
    outputs, data = batch(4)
    w = torch.full((7,), 3.0)
    parts = AffordanceLoss(w, lambda_n=5.0, lambda_s=0.5)(outputs, data)
    expected = parts["wbce"] + parts["dice"] + 5.0 * parts["normal"] + 0.5 * parts["smooth"]
    assert float(parts["total"]) == pytest.approx(float(expected), rel=1e-6)
    assert float(parts["normal"]) > 0 and float(parts["smooth"]) > 0
    mask_only = AffordanceLoss(w)({"logits": outputs["logits"], "normals": None}, data)
    assert float(mask_only["total"]) == pytest.approx(float(parts["wbce"] + parts["dice"]))
    assert float(mask_only["normal"]) == 0.0


def test_multilabel_target_from_label_map():
    label = torch.tensor([[0, 1, 7], [4, 4, 0]])
    target = multilabel_target(label)
    assert target.shape == (7, 2, 3)
    for c in range(1, 8):
        assert torch.equal(target[c - 1].bool(), label == c)
    assert torch.equal(annotated_region(target), label > 0)
    with pytest.raises(ValueError, match=r"label ids \[9\]"):
        multilabel_target(torch.tensor([[0, 9]]))
    mask = torch.zeros(7, 2, 2)
    mask[[0, 3], 0, 0] = 1.0  # grasp and contain on one pixel
    assert torch.equal(multilabel_target(mask), mask)
