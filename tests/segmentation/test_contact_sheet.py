"""The contact sheet: one row per image with its panels, the isolation column and box, the
packets' text; drawn into given axes or a new figure."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.patches import Rectangle
from PIL import Image

from affprobe.figures import new_figure
from segmentation.collapse import collapse
from segmentation.contact_sheet import (
    MAX_CELL_HEIGHT,
    MAX_PAGE_HEIGHT,
    ContactSheet,
    SheetRow,
    packet_text,
    plot_contact_sheet,
    sheet_row,
)
from segmentation.grasp import grasp_packets
from segmentation.isolation import Isolation
from segmentation.overlay import overlay_scale, render_overlay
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


def _drawn(fig) -> tuple:
    fig.canvas.draw()  # lays the page out (constrained layout) as saving does
    return fig.canvas.get_renderer(), fig.bbox


def test_a_one_row_sheet_keeps_its_titles_inside_the_page_and_its_captions_in_their_cell():
    rgb, result = _result(isolated=True)
    row = sheet_row("a photo with a rather long file name of its own", rgb, result)
    fig = plot_contact_sheet([row])
    renderer, page = _drawn(fig)
    axes = fig.axes
    tol = 0.5  # pixels: rounding of text extents
    for ax in axes:
        title = ax.title.get_window_extent(renderer)
        assert page.x0 - tol <= title.x0 and title.x1 <= page.x1 + tol
        assert title.y1 <= page.y1 + tol, ax.get_title()
    caption = axes[-1].xaxis.label.get_window_extent(renderer)
    neighbour = axes[-2].get_window_extent(renderer)
    assert neighbour.x1 <= caption.x0 and caption.x1 <= page.x1 + tol
    assert caption.y0 >= page.y0 - tol
    # wrapped, not cut: the lines hold every word of the packets' text
    lines = axes[-1].get_xlabel().split("\n")
    assert len(lines) > len(row.notes)
    assert " ".join(" ".join(lines).split()) == " ".join(" ".join(row.notes).split())
    name = axes[0].yaxis.label.get_window_extent(renderer)
    assert page.y0 - tol <= name.y0 and name.y1 <= page.y1 + tol and name.x0 >= page.x0 - tol


def test_a_tall_strip_fits_a_bounded_cell_and_pages_stay_a_sane_size(tmp_path):
    strip = np.random.default_rng(2).integers(0, 256, (1200, 200, 3), dtype=np.uint8)
    probs = np.zeros((7, 1200, 200), np.float32)
    probs[0, 500:700, 50:150] = 0.9
    prediction = Prediction(probs, None, collapse(probs), (0, 500, 200), "square")
    result = PredictResult(grasp_packets(probs, ["grasp"]), prediction, (1, 1, 0, 0), "given")
    row = sheet_row("strip", strip, result)
    fig = plot_contact_sheet([row])
    renderer, page = _drawn(fig)
    # the page: a cell of at most MAX_CELL_HEIGHT, its caption, the titles and the legend
    assert fig.get_figheight() <= MAX_CELL_HEIGHT + 2.0
    for ax in fig.axes:
        shown = ax.images[0].get_window_extent(renderer)
        assert page.y0 <= shown.y0 and shown.y1 <= page.y1
    sheet = ContactSheet(tmp_path, rows_per_page=8)
    for i in range(8):
        sheet.add(f"strip{i}", strip, result, row.packets)
    pages = sheet.close()
    assert len(pages) > 1  # eight strips would not fit one page
    for path in pages:
        width, height = Image.open(path).size
        assert height <= (MAX_PAGE_HEIGHT + 0.5) * 120 and width <= 5 * 2.8 * 120


def test_the_overlay_colours_each_packets_own_mask_and_upscales_a_small_image():
    rgb = np.full((30, 40, 3), 100, np.uint8)
    probs = np.zeros((7, 30, 40), np.float32)
    probs[0, 2:14, 2:38] = 0.6  # grasp
    probs[1, 8:28, 2:38] = 0.9  # cut, above grasp where they overlap: Eq. (3) says cut there
    prediction = Prediction(probs, None, collapse(probs), (5, 0, 30), "square")
    packets = grasp_packets(probs, ["grasp", "cut"])
    overlay = render_overlay(rgb, prediction, packets, (1, 1, 0, 0))
    k = overlay_scale(30, 40)
    assert k == 12 and overlay.shape == (30 * k, 40 * k, 3)  # 480 px on the long side

    def colour(row: int, col: int) -> np.ndarray:  # the centre of an image pixel, upscaled
        return overlay[row * k + k // 2, col * k + k // 2]

    def blended(class_id: int) -> np.ndarray:
        return np.round(0.45 * 100 + 0.55 * np.array(PALETTE[class_id], np.float64))

    assert collapse(probs)[10, 3] == 2  # the overlap is cut by Eq. (3) ...
    np.testing.assert_array_equal(colour(10, 3), blended(1))  # ... but the first packet's mask
    np.testing.assert_array_equal(colour(3, 3), blended(1))  # is drawn whole, on top
    np.testing.assert_array_equal(colour(26, 3), blended(2))
    np.testing.assert_array_equal(colour(29, 3), [100, 100, 100])  # outside both masks


def test_labels_of_packets_at_the_same_pixel_do_not_overlap():
    """Names of packets drawn at nearly one pixel are moved down until no two boxes meet."""
    from segmentation.overlay import _free_spot

    placed: list = []
    for box in [(10, 10, 60, 24), (12, 11, 50, 25), (10, 10, 60, 24), (200, 10, 240, 24)]:
        placed.append(_free_spot(box, placed))
    for i, a in enumerate(placed):
        for b in placed[i + 1:]:
            assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]), (a, b)
    assert placed[0] == (10, 10, 60, 24) and placed[3] == (200, 10, 240, 24)  # free: kept
    assert [round(b[3] - b[1]) for b in placed] == [14, 14, 14, 14]  # moved, not resized
