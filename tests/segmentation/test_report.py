"""`segment report` and the figures: mean ± sample std over seeds, published rows and columns
with their sources, Tab. 1 / Fig. 2 from the training runs, Fig. 3 / Fig. 4, the random-init
label of a DeepLabV3 control, and plot functions that draw into a given axes."""

from __future__ import annotations

import csv
import json
import math
import statistics

import numpy as np
import pytest
from matplotlib.container import BarContainer
from PIL import Image

from affprobe.figures import new_figure
from segmentation.evaluate import evaluate_checkpoint, evaluate_folders
from segmentation.plots import plot_curves, plot_examples, plot_per_class
from segmentation.published import M2F_AFF, PUBLISHED_PER_CLASS, PUBLISHED_TAB2
from segmentation.report import load_groups, write_report


def _seed_evals(write_pairs, tmp_path) -> list[dict]:
    """Two "seeds" of folder evaluations of noisy predictions, in ``tmp_path/ev0``, ``ev1``."""
    rng = np.random.default_rng(5)
    gt = [rng.integers(0, 8, (16, 16)).astype(np.uint8) for _ in range(2)]
    names = ["knife_02_00000001.png", "mug_02_00000001.png"]
    write_pairs(tmp_path / "gt", names, gt)
    evals = []
    for seed in range(2):
        noisy = [np.where(rng.random(g.shape) < 0.7 + 0.1 * seed, g, 0).astype(np.uint8)
                 for g in gt]
        write_pairs(tmp_path / f"pred{seed}", names, noisy)
        result = evaluate_folders(tmp_path / f"pred{seed}", tmp_path / "gt",
                                  tmp_path / f"ev{seed}", progress=False)
        evals.append(result.summary)
    return evals


@pytest.mark.slow
def test_report_tables_show_mean_and_std_over_seeds(segment, write_pairs, tmp_path):
    evals = _seed_evals(write_pairs, tmp_path)
    code, _, _ = segment(["report", "--run", f"ours={tmp_path / 'ev0'},{tmp_path / 'ev1'}",
                          "--out", str(tmp_path / "rep")])
    assert code == 0
    tab3 = (tmp_path / "rep" / "tab3_per_class.md").read_text()
    cut = [s["per_class"]["cut"]["jaccard"] for s in evals]
    cut_row = tab3.split("| cut |")[1].splitlines()[0]
    # Sample std (ddof 1), not numpy's population default.
    assert f"| cut | {np.mean(cut):.2f} ± {statistics.stdev(cut):.2f} | " in tab3
    assert statistics.stdev(cut) != pytest.approx(np.std(cut))
    # The published columns sit in the row of their class (cut is label 2).
    assert f"| {M2F_AFF.values[1]:.2f} |" in cut_row
    assert tab3.splitlines()[1] == "|---" + "|---:" * (1 + len(PUBLISHED_PER_CLASS)) + "|"
    tab2 = list(csv.reader((tmp_path / "rep" / "tab2_main.csv").open()))
    assert tab2[1 : 1 + len(PUBLISHED_TAB2)] == [[r.method, r.jaccard, r.fbeta]
                                                 for r in PUBLISHED_TAB2]
    assert tab2[-1][0] == "ours (2 runs)"
    assert r"\begin{tabular}{lrr}" in (tmp_path / "rep" / "tab2_main.tex").read_text()
    report = (tmp_path / "rep" / "REPORT.md").read_text()
    assert report.startswith("# Segmentation report\n\n**Tab. 2 style: aff-seg-eval protocol")
    # Every table states the std convention; each published row and column its source.
    assert report.count("sample standard deviation (ddof 1)") == 3  # Tab. 2, 3, 4
    for row in PUBLISHED_TAB2:
        assert f"- {row.method}: {row.source}\n" in report
    for column in PUBLISHED_PER_CLASS:
        assert f"- {column.name}: {column.source}\n" in report
    assert f"M2F-AFF: {M2F_AFF.source}" in report  # under Fig. 3 too
    assert "Tab. 1" not in report  # folder evaluations name no training run
    assert Image.open(tmp_path / "rep" / "fig3_per_class.png").size[0] > 100
    assert not (tmp_path / "rep" / "fig4_examples.png").exists()  # folder evals have no examples
    # A report written again into its folder (--overwrite; refused without) leaves no file of
    # an earlier one (with Tab. 5).
    stale = [tmp_path / "rep" / name for name in ("tab5_isolation.md", "fig4_examples.png")]
    for path in stale:
        path.write_text("an earlier report's")
    again = ["report", "--run", f"ours={tmp_path / 'ev0'},{tmp_path / 'ev1'}", "--out",
             str(tmp_path / "rep")]
    code, _, err = segment(again)
    assert code == 2 and "--overwrite" in err and all(path.exists() for path in stale)
    assert segment([*again, "--overwrite"])[0] == 0
    assert not any(path.exists() for path in stale)
    code, _, err = segment(["report", "--run", "ours", "--out", str(tmp_path / "r2")])
    assert code == 2 and "LABEL=DIR" in err


@pytest.mark.slow
def test_report_fig4_grid_from_checkpoint_examples(eval_scenes, narrow_run, tmp_path):
    result = evaluate_checkpoint(narrow_run, eval_scenes, tmp_path / "ev", progress=False,
                                 examples=2)
    written = write_report({"tiny": [result]}, tmp_path / "rep")  # an in-memory result
    grid = Image.open(written["fig4_examples.png"])
    assert grid.size[1] > grid.size[0] / 4  # two rows of four panels
    tab4 = (tmp_path / "rep" / "tab4_normals.md").read_text()
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert f"{summary['normals']['model']['mean']:.2f}°" in tab4
    assert not math.isnan(summary["normals"]["constant_baseline"]["mean"])
    record = json.loads(written["run.json"].read_text())
    assert record["runs"] == {"tiny": [str(tmp_path / "ev")]}
    assert record["kind"] == "segment report"


def test_plots_draw_into_the_given_axes_and_return_its_figure(write_pairs, tmp_path):
    _seed_evals(write_pairs, tmp_path)
    fig, (ax,) = new_figure()
    groups = load_groups({"ours": [tmp_path / "ev0", tmp_path / "ev1"]})
    assert plot_per_class(groups, ax=ax) is fig
    bars = [c for c in ax.containers if isinstance(c, BarContainer)]
    assert len(bars) == 2 and len(bars[0]) == 7  # ours and published M2F-AFF, 7 classes
    means = [np.mean([g.stat("per_class", c, "jaccard")[0] for g in groups])
             for c in ("grasp", "cut")]
    np.testing.assert_allclose([b.get_height() for b in bars[0][:2]], np.nan_to_num(means))

    metrics = tmp_path / "run" / "metrics.csv"
    metrics.parent.mkdir()
    metrics.write_text("epoch,val_loss,val_miou,val_normal_deg\n1,0.9,0.1,40\n2,0.7,0.2,35\n")
    fig, axes = new_figure(3)
    assert plot_curves([metrics], axes=axes, path=tmp_path / "curves.png") is fig
    assert [list(ax.lines[0].get_ydata()) for ax in axes] == [[0.9, 0.7], [0.1, 0.2], [40, 35]]
    assert Image.open(tmp_path / "curves.png").size[0] > 100


def test_plot_examples_fills_a_grid_of_axes(tmp_path):
    examples = tmp_path / "examples"
    examples.mkdir()
    rgb = np.zeros((8, 8, 3), np.uint8)
    for name in ("knife_02_00000001", "mug_02_00000001"):
        for part in ("rgb", "gt", "pred"):
            Image.fromarray(rgb).save(examples / f"{name}_{part}.png")
    Image.fromarray(rgb + 128).save(examples / "mug_02_00000001_normals.png")
    fig, axes = new_figure(4, 2, width=2.0, height=2.0)
    assert plot_examples(examples, axes=axes) is fig
    # A model without normals has no normals image: that panel says so instead.
    assert [len(ax.images) for ax in axes] == [1, 1, 1, 0, 1, 1, 1, 1]
    assert axes[3].texts[0].get_text() == "no normals"
    assert [ax.get_title() for ax in axes[:4]] == ["RGB", "Ground truth", "Prediction",
                                                   "Predicted normals"]


def test_a_deeplabv3_control_from_random_weights_is_labelled_so_in_every_table_and_figure():
    """The paper's control is fine-tuned from pretrained weights: a control trained without
    --deeplab-weights is labelled "random init" (with a note) everywhere, a pretrained one not."""
    from types import SimpleNamespace

    from segmentation.config import TrainConfig
    from segmentation.deeplab import initialisation
    from segmentation.report import RANDOM_INIT_NOTE, table_main, table_per_class

    assert initialisation(TrainConfig(arch="deeplabv3")) == "random init"
    assert initialisation(TrainConfig(arch="deeplabv3", deeplab_weights="r50.pth")) == "pretrained"
    assert initialisation(TrainConfig()) is None

    def control(init: str) -> SimpleNamespace:
        per_class = {"grasp": {"jaccard": 50.0}}
        return SimpleNamespace(summary={"arch": "deeplabv3", "init": init, "jaccard": 50.0,
                                        "fbeta": 60.0, "per_class": per_class})

    for init, labelled in (("random init", True), ("pretrained", False)):
        groups = load_groups({"DeepLabV3 control": [control(init)]})
        label = "DeepLabV3 control (random init)" if labelled else "DeepLabV3 control"
        tab2, tab3 = table_main(groups), table_per_class(groups)
        assert tab2.rows[-1][0] == label and tab3.header[1] == label
        assert (RANDOM_INIT_NOTE in tab2.notes) == labelled == (RANDOM_INIT_NOTE in tab3.notes)
        if labelled:  # Fig. 3's legend
            assert plot_per_class(groups).axes[0].get_legend_handles_labels()[1][0] == label


@pytest.mark.slow
def test_segment_report_takes_the_backbone_ablation_and_the_normals_audit(
        eval_scenes, narrow_run, make_run, segment, tmp_path):
    """The two tables `segment run` writes, from separately made folders and files: the
    ablation's rows from the evaluations and the runs they scored, the audit's from the JSON of
    `segment normals-audit --out`, each beside the paper's figures with its source."""
    small = make_run(tmp_path / "small", eval_scenes, backbone="tiny-small")
    folders = {}
    for role, run in (("vit-b", narrow_run), ("vit-s", small)):
        folders[role] = evaluate_checkpoint(run, eval_scenes, tmp_path / role, tau=1e-6,
                                            progress=False).out_dir
    code, _, err = segment(["normals-audit", "--data", str(eval_scenes), "--split", "all",
                            "--out", str(tmp_path / "audit.json"), "--no-progress"])
    assert code == 0, err
    audit = json.loads((tmp_path / "audit.json").read_text())
    code, _, err = segment(["report", "--run", f"ours={folders['vit-b']}", "--out",
                            str(tmp_path / "rep"), "--backbone-ablation",
                            f"vit-b={folders['vit-b']}", "--backbone-ablation",
                            f"vit-s={folders['vit-s']}", "--normals-audit",
                            str(tmp_path / "audit.json")])
    assert code == 0, err
    rows = list(csv.reader((tmp_path / "rep" / "backbone_ablation.csv").open()))
    summaries = {role: json.loads((folder / "summary.json").read_text())
                 for role, folder in folders.items()}
    params = {role: json.loads((run / "run.json").read_text()).get("trained_parameters")
              for role, run in (("vit-b", narrow_run), ("vit-s", small))}
    for row, role, backbone in ((rows[1], "vit-b", "tiny"), (rows[2], "vit-s", "tiny-small")):
        assert row[0].endswith(f": {backbone})") and row[1] == f"{summaries[role]['jaccard']:.2f}"
        assert row[6] == ("?" if params[role] is None else f"{params[role]:,}")
        assert row[7] == {"vit-b": "80.18", "vit-s": "76.72"}[role]
    difference = summaries["vit-b"]["jaccard"] - summaries["vit-s"]["jaccard"]
    assert rows[3][:2] == ["ViT-B minus ViT-S", f"{difference:+.2f}"]
    audit_rows = list(csv.reader((tmp_path / "rep" / "normals_audit.csv").open()))
    assert audit_rows[1][1:] == [f"{audit['consistency_raw_deg']:.2f}°", "19.2°"]
    assert audit_rows[2][1:] == [f"{audit['consistency_filtered_deg']:.2f}°", "15.5°"]
    report = (tmp_path / "rep" / "REPORT.md").read_text()
    assert "paper Sec. 4.3" in report and "paper Sec. 6.3" in report
    code, _, err = segment(["report", "--run", f"ours={folders['vit-b']}", "--out",
                            str(tmp_path / "bad"), "--normals-audit",
                            str(folders["vit-b"] / "summary.json")])
    assert code == 2 and "not the figures of a normals audit" in err and err.count("\n") == 1
    code, _, err = segment(["report", "--run", f"ours={folders['vit-b']}", "--out",
                            str(tmp_path / "bad"), "--backbone-ablation",
                            f"vit-l={folders['vit-b']}"])
    assert code == 2 and "unknown backbone ablation role vit-l" in err


def _check_class_names(fig, ax) -> float:
    """Fig. 3's class names in ``ax`` do not collide and its legend is below them; returns
    their rotation."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    labels = ax.get_xticklabels()
    boxes = [label.get_window_extent(renderer) for label in labels]
    rotation = labels[0].get_rotation()
    for a, b in zip(boxes, boxes[1:], strict=False):
        if rotation == 0:
            assert a.x1 < b.x0
        else:  # slanted names: the gap across their baselines exceeds a line's height
            spacing = (b.x1 - a.x1) * np.sin(np.radians(rotation))
            assert spacing > labels[0].get_fontsize() * fig.dpi / 72
    legend = ax.get_legend().get_window_extent(renderer)
    assert legend.y1 < min(box.y0 for box in boxes)
    return rotation


def test_figures_drawn_together_stay_legible(write_pairs, tmp_path):
    """The docs' overview: Fig. 2's panels over Fig. 3 in a third of the width. Class names
    never collide (slanted when crowded), the legend sits below them, no title overlaps a
    label; Fig. 3 on its own keeps its names level."""
    _seed_evals(write_pairs, tmp_path)
    metrics = tmp_path / "run" / "metrics.csv"
    metrics.parent.mkdir()
    metrics.write_text("epoch,val_loss,val_miou,val_normal_deg\n1,0.9,0.1,40\n2,0.7,0.2,35\n")
    groups = load_groups({"ours": [tmp_path / "ev0", tmp_path / "ev1"]})
    fig, axes = new_figure(3, 2, width=13 / 3, height=3.5)
    plot_curves([metrics], axes=axes[:3])
    plot_per_class(groups, ax=axes[3])
    assert _check_class_names(fig, axes[3]) > 0  # crowded: slanted
    renderer = fig.canvas.get_renderer()
    title = axes[3].title.get_window_extent(renderer)
    for above in axes[:3]:
        assert not title.overlaps(above.xaxis.get_tightbbox(renderer))
    fig = plot_per_class(groups)
    assert _check_class_names(fig, fig.axes[0]) == 0  # Fig. 3 of the report: level names
