"""The contact sheet: one row per image with its panels, the isolation column and box, the
packets' text; drawn into given axes or a new figure."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.patches import Rectangle
from PIL import Image

from affprobe.figures import new_figure
from segmentation.collapse import collapse
from segmentation.contact_sheet import SheetRow, packet_text, plot_contact_sheet, sheet_row
from segmentation.grasp import grasp_packets
from segmentation.isolation import Isolation
from segmentation.palette import PALETTE
from segmentation.predict import Prediction, PredictResult

HEIGHT, WIDTH = 300, 700  # thumbnails: 320 x 137


def _result(isolated: bool) -> tuple[np.ndarray, PredictResult]:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    probs = np.zeros((7, HEIGHT, WIDTH), np.float32)
    probs[1, 100:200, 300:500] = 0.9  # cut
    normals = np.zeros((HEIGHT, WIDTH, 3), np.float32)
    normals[..., 2] = -1.0
    prediction = Prediction(probs, normals, collapse(probs), (200, 0, 300), "square")
    packets = grasp_packets(probs, ["cut", "pound"], normals=normals)
    isolation = None
    if isolated:
        mask = np.zeros((HEIGHT, WIDTH), bool)
        mask[50:250, 250:550] = True
        isolation = Isolation(np.where(mask[..., None], rgb, 128).astype(np.uint8), mask,
                              "gdino-generic", "detector", box=(250.0, 50.0, 550.0, 250.0))
    return rgb, PredictResult(packets, prediction, (500.0, 500.0, 350.0, 150.0), "given",
                              isolation=isolation)


def test_rows_hold_thumbnails_the_box_and_the_packets_text():
    rgb, result = _result(isolated=True)
    row = sheet_row("photo", rgb, result)
    assert row.image.shape == (137, 320, 3) and row.labels.shape == (137, 320)
    expected = np.asarray(Image.fromarray(rgb).resize((320, 137), Image.Resampling.BILINEAR))
    np.testing.assert_array_equal(row.image, expected)
    sx, sy = 320 / WIDTH, 137 / HEIGHT
    assert row.box == pytest.approx((250 * sx, 50 * sy, 550 * sx, 250 * sy))
    assert row.notes == [
        "cut: (u, v) = (399, 149), n = (+0.00, +0.00, -1.00), 3-D point needs depth",
        "pound: not found",
    ]


def test_the_sheet_has_a_row_per_image_and_an_isolated_column_when_isolating():
    rows = [sheet_row(name, *_result(isolated)) for name, isolated in (("a", False), ("b", True))]
    fig = plot_contact_sheet(rows)
    axes = np.asarray(fig.axes).reshape(2, 5)
    assert [ax.get_title() for ax in axes[0]] == [
        "input", "isolated (network input)", "affordances (Eq. 3)", "normals", "grasp packets"]
    assert [ax.get_ylabel() for ax in axes[:, 0]] == ["a", "b"]
    # the Eq. (3) panel: 0.45 image + 0.55 class colour where a class is predicted
    panel = axes[0, 2].images[0].get_array()
    r, c = 65, 170  # inside the cut block of the 320 x 137 thumbnail
    expected = 0.45 * rows[0].image[r, c].astype(np.float32) + 0.55 * np.array(PALETTE[2])
    np.testing.assert_array_equal(panel[r, c], expected.astype(np.uint8))
    np.testing.assert_array_equal(panel[0, 0], rows[0].image[0, 0])
    np.testing.assert_array_equal(axes[1, 1].images[0].get_array(), rows[1].isolated)
    boxes = [p for p in axes[1, 0].patches if isinstance(p, Rectangle)]
    x0, y0, x1, y1 = rows[1].box
    assert len(boxes) == 1 and boxes[0].get_xy() == pytest.approx((x0 - 0.5, y0 - 0.5))
    assert boxes[0].get_width() == pytest.approx(x1 - x0)
    assert not [p for p in axes[0, 0].patches if isinstance(p, Rectangle)]
    assert "3-D point needs depth" in axes[0, -1].get_xlabel()
    # without isolation: four columns, drawn into the caller's axes
    mine, grid = new_figure(4, 1)
    assert plot_contact_sheet(rows[:1], axes=grid) is mine
    assert grid[0].get_title() == "input" and grid[3].get_title() == "grasp packets"
    with pytest.raises(ValueError, match="expected 2 x 5 axes, got 4"):
        plot_contact_sheet(rows, axes=grid)


def test_packet_text_gives_the_point_when_depth_was_known():
    depth = np.full((HEIGHT, WIDTH), 0.8, np.float32)
    _, result = _result(isolated=False)
    packet = grasp_packets(result.prediction.probabilities, ["cut"], depth=depth,
                           intrinsics=(500, 500, 350, 150),
                           normals=result.prediction.normals)[0]
    assert packet_text(packet) == ("cut: (u, v) = (399, 149), n = (+0.00, +0.00, -1.00), "
                                   "p = (0.078, -0.002, 0.800) m")
    row = SheetRow("x", np.zeros((4, 4, 3), np.uint8), None, None, np.zeros((4, 4), np.uint8),
                   None, np.zeros((4, 4, 3), np.uint8), ["none"])
    assert len(plot_contact_sheet([row]).axes) == 4
