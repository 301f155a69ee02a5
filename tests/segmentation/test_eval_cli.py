"""`segment eval`, `segment predict`, `segment report` and the DeepLabV3 control, end to end.

Runs are tiny: a narrow decoder over the tiny random DINOv2 (and a DeepLabV3-ResNet50), saved
untrained in the trainer's run format, on a 4-frame synthetic set. Properties asserted are those
of the pipeline (pairing, export, re-scoring, mapping back to the frame), not model quality.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from affprobe.io import write_run_info
from affprobe.synth import render_dataset
from segmentation.cli import main
from segmentation.collapse import collapse
from segmentation.data import UMDSegmentationDataset
from segmentation.deeplab import DeepLabV3Affordance, build_deeplabv3
from segmentation.evaluate import (
    EvalConfig,
    evaluate_checkpoint,
    evaluate_folders,
    read_label_png,
    write_label_png,
)
from segmentation.model import build_model
from segmentation.predict import predict_file
from segmentation.seg_report import write_report
from segmentation.train import TrainConfig, load_run, save_weights

NARROW = dict(
    backbone="tiny",
    detail_channels=(4, 4, 4, 4),
    proj_channels=8,
    fusion_channels=8,
    decoder_channels=(8, 8, 8, 8),
    normal_hidden=4,
    crop=56,
    size=56,
    normals_source="file",
    normals_cache="none",
)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalcli")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("AFFPROBE_CACHE", str(root / "cache"))
        data = render_dataset(
            root / "synth",
            2,
            1,
            seed=3,
            height=64,
            width=80,
            progress=False,
            categories=["knife", "mug"],
        )
        yield root, data


def make_run(folder: Path, data: Path, **overrides) -> Path:
    config = TrainConfig(data=str(data), out=str(folder), **{**NARROW, **overrides})
    torch.manual_seed(0)
    model = build_model(config)
    write_run_info(folder, config)
    save_weights(model, folder / "best.safetensors", config.arch)
    return folder


@pytest.fixture(scope="module")
def run(env):
    root, data = env
    return make_run(root / "run", data)


def cli(argv: list[str], capsys) -> tuple[int, str, str]:
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# --- checkpoint evaluation ------------------------------------------------------------------


def test_checkpoint_eval_exports_pairable_pngs_that_rescore_identically(env, run, capsys):
    root, data = env
    out = root / "eval-ckpt"
    code, stdout, _ = cli(
        ["eval", "--checkpoint", str(run), "--data", str(data), "--out", str(out), "--no-progress"],
        capsys,
    )
    assert code == 0 and "| **Mean** |" in stdout and "normals: mean" in stdout
    dataset = UMDSegmentationDataset(data, "test", load_run(run)[1], augment=False)
    names = sorted(f"{f.instance}_{f.frame}.png" for f in dataset.frames)
    assert sorted(p.name for p in (out / "pred").iterdir()) == names
    assert sorted(p.name for p in (out / "gt").iterdir()) == names
    for i, frame in enumerate(dataset.frames):  # ground truth = the crop the model saw
        gt = read_label_png(out / "gt" / f"{frame.instance}_{frame.frame}.png")
        np.testing.assert_array_equal(gt, dataset[i]["label"].numpy())
    summary = json.loads((out / "summary.json").read_text())
    again = evaluate_folders(out / "pred", out / "gt", config=EvalConfig(progress=False))
    for key in ("jaccard", "fbeta"):
        assert again.summary[key] == pytest.approx(summary[key], abs=1e-12, nan_ok=True)
    # Normals: pooled over annotated pixels (label > 0 with a valid target normal).
    pixels = sum(
        int(((item["label"] > 0) & (item["normals"].norm(dim=0) > 0.5)).sum())
        for item in (dataset[i] for i in range(len(dataset)))
    )
    assert summary["normals"]["model"]["pixels"] == pixels
    assert summary["arch"] == "dinov2-decoder" and summary["split"] == "test"
    per_image = (out / "per_image.csv").read_text().splitlines()
    assert per_image[0].startswith("image,tool,category,grasp_tp,grasp_fp,grasp_fn,grasp_fbeta")
    assert len(per_image) == 1 + len(names)
    assert sorted((out / "examples").glob("*_rgb.png"))


def test_checkpoint_of_another_architecture_is_one_clear_error(env, run, capsys, tmp_path):
    _, data = env
    info = json.loads((run / "run.json").read_text())
    info["config"]["arch"] = "deeplabv3"
    other = tmp_path / "relabelled"
    other.mkdir()
    (other / "run.json").write_text(json.dumps(info))
    (other / "best.safetensors").write_bytes((run / "best.safetensors").read_bytes())
    code, _, err = cli(["eval", "--checkpoint", str(other), "--data", str(data)], capsys)
    assert code == 2
    assert "holds a 'dinov2-decoder' model but a 'deeplabv3' model was asked for" in err
    assert len(err.strip().splitlines()) == 1
    code, _, err = cli(["eval", "--checkpoint", str(tmp_path), "--data", str(data)], capsys)
    assert code == 2 and "is not a training run" in err


def test_deeplabv3_control_runs_through_the_same_evaluation(env, tmp_path):
    _, data = env
    run = make_run(tmp_path / "dl", data, arch="deeplabv3")
    model, config = load_run(run)
    assert isinstance(model, DeepLabV3Affordance) and config.arch == "deeplabv3"
    out = model(torch.rand(2, 3, 56, 56))
    assert out["logits"].shape == (2, 7, 56, 56) and out["normals"] is None
    # Fully fine-tuned: every parameter trains, even from a 1-image batch (ASPP pooling).
    model.train()
    model(torch.rand(1, 3, 56, 56))["logits"].sum().backward()
    assert all(p.requires_grad and p.grad is not None for p in model.parameters())
    model.eval()
    result = evaluate_checkpoint(run, data, "test", tmp_path / "ev", EvalConfig(progress=False))
    assert result.summary["normals"] is None and result.summary["arch"] == "deeplabv3"
    assert result.summary["images"] == 2


def test_deeplabv3_local_weights_load_exactly_and_nothing_is_downloaded(tmp_path):
    torch.manual_seed(1)
    source = build_deeplabv3(None).eval()
    torch.save(source.net.state_dict(), tmp_path / "full.pth")
    torch.save(source.net.backbone.state_dict(), tmp_path / "backbone.pth")
    x = torch.rand(1, 3, 64, 64)

    class Config:
        deeplab_weights = str(tmp_path / "full.pth")

    torch.manual_seed(2)
    loaded = build_deeplabv3(Config()).eval()
    torch.testing.assert_close(loaded(x)["logits"], source(x)["logits"])
    torch.manual_seed(3)
    backbone_only = build_deeplabv3(None)
    assert backbone_only.load_local_weights(tmp_path / "backbone.pth") == []
    for key, value in source.net.backbone.state_dict().items():
        torch.testing.assert_close(backbone_only.net.backbone.state_dict()[key], value)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        backbone_only.load_local_weights(tmp_path / "absent.pth")


# --- PNG folders: bad input -------------------------------------------------------------------


def write_pairs(folder: Path, names: list[str], maps: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, labels in zip(names, maps, strict=True):
        write_label_png(folder / name, labels)
    return folder


def test_folder_eval_writes_tables_and_matches_the_api(tmp_path, capsys):
    rng = np.random.default_rng(0)
    gts = [rng.integers(0, 8, (20, 24)).astype(np.uint8) for _ in range(3)]
    preds = [np.where(rng.random(g.shape) < 0.8, g, 0).astype(np.uint8) for g in gts]
    names = ["knife_02_00000001.png", "knife_02_00000002.png", "mug_02_00000001.png"]
    write_pairs(tmp_path / "gt", names, gts)
    write_pairs(tmp_path / "pred", names, preds)
    code, stdout, _ = cli(
        [
            "eval",
            "--pred",
            str(tmp_path / "pred"),
            "--gt",
            str(tmp_path / "gt"),
            "--out",
            str(tmp_path / "out"),
            "--beta2",
            "1",
            "--no-progress",
        ],
        capsys,
    )
    assert code == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    api = evaluate_folders(
        tmp_path / "pred", tmp_path / "gt", config=EvalConfig(beta2=1.0, progress=False)
    )
    assert summary["jaccard"] == pytest.approx(api.summary["jaccard"])
    assert summary["beta2"] == 1.0
    assert f"**{api.summary['jaccard']:.2f}**" in stdout
    rows = (tmp_path / "out" / "per_class.csv").read_text().splitlines()
    assert rows[0].startswith("class_id,class,tp,fp,fn,jaccard,fbeta") and len(rows) == 8
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["config"]["beta2"] == 1.0


def test_unpaired_names_are_one_clear_error(tmp_path, capsys):
    z = np.zeros((8, 8), np.uint8)
    write_pairs(tmp_path / "gt", ["a_01_1.png", "b_01_1.png"], [z, z])
    write_pairs(tmp_path / "pred", ["a_01_1.png", "c_01_1.png"], [z, z])
    code, _, err = cli(
        ["eval", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")], capsys
    )
    assert code == 2 and "do not pair up" in err
    assert "b_01_1.png" in err and "c_01_1.png" in err and len(err.strip().splitlines()) == 1


def test_sizes_that_differ_are_one_clear_error(tmp_path, capsys):
    write_pairs(tmp_path / "gt", ["a_01_1.png"], [np.zeros((8, 8), np.uint8)])
    write_pairs(tmp_path / "pred", ["a_01_1.png"], [np.zeros((8, 9), np.uint8)])
    code, _, err = cli(
        ["eval", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")], capsys
    )
    assert code == 2 and "is 9x8 but ground truth" in err and "a_01_1.png" in err


def test_label_ids_outside_range_are_one_clear_error(tmp_path, capsys):
    write_pairs(tmp_path / "gt", ["a_01_1.png"], [np.zeros((8, 8), np.uint8)])
    (tmp_path / "pred").mkdir()
    bad = np.zeros((8, 8), np.uint8)
    bad[2, 2] = 12
    Image.fromarray(bad).save(tmp_path / "pred" / "a_01_1.png")
    code, _, err = cli(
        ["eval", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")], capsys
    )
    assert code == 2 and "label ids must be in 0..7" in err and "[12]" in err
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "pred" / "a_01_1.png")
    code, _, err = cli(
        ["eval", "--pred", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt")], capsys
    )
    assert code == 2 and "single-channel" in err


# --- predict --------------------------------------------------------------------------------


def test_predict_maps_back_to_the_frame_and_packs_on_the_mask(env, run, capsys, tmp_path):
    _, data = env
    frame = next(iter((data / "tools" / "mug_02").glob("*_rgb.jpg")))
    depth_png = frame.with_name(frame.name.replace("_rgb.jpg", "_depth.png"))
    k = (70.0, 70.0, 39.5, 31.5)
    maps = predict_file(run, frame, depth=depth_png, intrinsics=k).prediction
    probs = maps.probabilities
    # Inside the centre window the maps are the model's output on the evaluation crop.
    model, config = load_run(run)
    dataset = UMDSegmentationDataset(data, "test", config, augment=False)
    index = [f.rgb_path for f in dataset.frames].index(frame)
    with torch.inference_mode():
        expected = torch.sigmoid(model(dataset[index]["image"][None])["logits"])[0].numpy()
    x0, y0, crop = maps.window
    assert (x0, y0, crop) == (12, 4, 56)
    np.testing.assert_allclose(probs[:, y0 : y0 + crop, x0 : x0 + crop], expected, atol=1e-5)
    outside = np.ones(probs.shape[1:], bool)
    outside[y0 : y0 + crop, x0 : x0 + crop] = False
    assert (probs[:, outside] == 0).all()
    # The untrained model is unsure everywhere: pick tau so that about 30% of the window of
    # 'contain' lies above it, which gives a real, non-convex mask to pack.
    tau = float(np.quantile(expected[3], 0.7))
    code, stdout, _ = cli(
        [
            "predict",
            str(frame),
            "--checkpoint",
            str(run),
            "--depth",
            str(depth_png),
            "--intrinsics",
            ",".join(map(str, k)),
            "--task",
            "contain,wrap-grasp",
            "--tau",
            str(tau),
            "--out",
            str(tmp_path),
        ],
        capsys,
    )
    assert code == 0
    printed = json.loads(stdout)
    assert [p["task"] for p in printed["packets"]] == ["contain", "wrap-grasp"]
    result = predict_file(
        run, frame, depth=depth_png, intrinsics=k, tasks=["contain", "wrap-grasp"], tau=tau
    )
    depth = np.asarray(Image.open(depth_png), dtype=np.float64) / 1000.0
    assert result.packets[0].found
    for packet, shown in zip(result.packets, printed["packets"], strict=True):
        assert shown["found"] == packet.found
        if not packet.found:
            continue
        u, v = packet.pixel
        assert probs[packet.class_id - 1, v, u] > tau
        assert x0 <= u < x0 + crop and y0 <= v < y0 + crop
        if depth[v, u] > 0:
            ray = np.array([(u - k[2]) / k[0], (v - k[3]) / k[1], 1.0])
            np.testing.assert_allclose(packet.point, depth[v, u] * ray, atol=1e-6)
        assert np.linalg.norm(packet.normal) == pytest.approx(1.0, abs=1e-6)
    stem = frame.stem
    overlay = Image.open(tmp_path / f"{stem}_overlay.png")
    assert overlay.size == (80, 64) and overlay.mode == "RGB"
    labels = read_label_png(tmp_path / f"{stem}_labels.png")
    np.testing.assert_array_equal(labels, collapse(probs))
    assert json.loads((tmp_path / f"{stem}_packets.json").read_text())["packets"] == json.loads(
        json.dumps(printed["packets"])
    )


def test_predict_rejects_unknown_task_and_mismatched_depth(env, run, capsys, tmp_path):
    _, data = env
    frame = next(iter((data / "tools" / "knife_02").glob("*_rgb.jpg")))
    code, _, err = cli(["predict", str(frame), "--checkpoint", str(run), "--task", "slice"], capsys)
    assert code == 2 and "unknown affordance 'slice'" in err
    np.save(tmp_path / "d.npy", np.ones((10, 10), np.float32))
    code, _, err = cli(
        ["predict", str(frame), "--checkpoint", str(run), "--depth", str(tmp_path / "d.npy")],
        capsys,
    )
    assert code == 2 and "is 10x10 but image" in err


# --- report ---------------------------------------------------------------------------------


def test_report_tables_show_mean_and_std_over_seeds(env, run, tmp_path, capsys):
    rng = np.random.default_rng(5)
    gt = [rng.integers(0, 8, (16, 16)).astype(np.uint8) for _ in range(2)]
    names = ["knife_02_00000001.png", "mug_02_00000001.png"]
    write_pairs(tmp_path / "gt", names, gt)
    evals = []
    for seed in range(2):
        noisy = [
            np.where(rng.random(g.shape) < 0.7 + 0.1 * seed, g, 0).astype(np.uint8) for g in gt
        ]
        write_pairs(tmp_path / f"pred{seed}", names, noisy)
        evaluate_folders(
            tmp_path / f"pred{seed}",
            tmp_path / "gt",
            tmp_path / f"ev{seed}",
            EvalConfig(progress=False),
        )
        evals.append(json.loads((tmp_path / f"ev{seed}" / "summary.json").read_text()))
    code, stdout, _ = cli(
        [
            "report",
            "--run",
            f"ours={tmp_path / 'ev0'},{tmp_path / 'ev1'}",
            "--out",
            str(tmp_path / "rep"),
        ],
        capsys,
    )
    assert code == 0
    tab3 = (tmp_path / "rep" / "tab3_per_class.md").read_text()
    cut = [s["per_class"]["cut"]["jaccard"] for s in evals]
    assert f"| cut | {np.mean(cut):.2f} ± {np.std(cut):.2f} | " in tab3
    assert "| 87.43 |" in tab3.split("| cut |")[1].splitlines()[0]  # published M2F-AFF
    tab2 = (tmp_path / "rep" / "tab2_main.csv").read_text()
    assert "M2F-AFF [3] (previous best),75.86" in tab2 and "ours (2 runs)" in tab2
    assert r"\begin{tabular}" in (tmp_path / "rep" / "tab2_main.tex").read_text()
    assert Image.open(tmp_path / "rep" / "fig3_per_class.png").size[0] > 100
    assert not (tmp_path / "rep" / "fig4_examples.png").exists()  # folder evals have no examples
    code, _, err = cli(["report", "--run", "ours", "--out", str(tmp_path / "r2")], capsys)
    assert code == 2 and "LABEL=DIR" in err


def test_report_fig4_grid_from_checkpoint_examples(env, run, tmp_path):
    _, data = env
    ev = tmp_path / "ev"
    evaluate_checkpoint(run, data, "test", ev, EvalConfig(progress=False, examples=2))
    written = write_report({"tiny": [ev]}, tmp_path / "rep")
    grid = Image.open(written["fig4_examples.png"])
    assert grid.size[1] > grid.size[0] / 4  # two rows of four panels
    tab4 = (tmp_path / "rep" / "tab4_normals.md").read_text()
    summary = json.loads((ev / "summary.json").read_text())
    assert f"{summary['normals']['model']['mean']:.2f}°" in tab4
    assert not math.isnan(summary["normals"]["constant_baseline"]["mean"])
