"""`segment run`: the paper's six trainings, their evaluations, the normals audit and every
table and figure from one command; a kill at write boundaries of a training, an evaluation, the
audit and the report, then the same command again, ends with the uninterrupted run's outputs
(weights bit for bit on CPU).

The protocol runs on the smallest settings that keep its structure: the tiny backbone (and its
ViT-S counterpart, tiny-small) under a narrow decoder at 28 px, 2 epochs for the decoder runs
(so a kill can fall between two epochs of one training) and 1 for the DeepLabV3 control.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import signal
import statistics
from contextlib import redirect_stdout
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from affprobe import faults
from affprobe.device import torch_threads
from segmentation.cli import main
from segmentation.config import REGIMES
from segmentation.epochs import BEST, LAST, METRICS
from segmentation.normals import audit_dataset
from segmentation.plan import ProtocolConfig, plan
from segmentation.published import PUBLISHED_AUDIT_SOURCE, PUBLISHED_BACKBONE, PUBLISHED_TAB5
from segmentation.report import write_report

pytestmark = pytest.mark.slow

SETTINGS = ["--backbone", "tiny", "--detail-channels", "4,4,4,4", "--proj-channels", "8",
            "--fusion-channels", "8", "--decoder-channels", "8,8,8,8", "--normal-hidden", "4",
            "--crop", "56", "--size", "28", "--epochs", "2", "--control-epochs", "1",
            "--batch-size", "4", "--lr", "0.01", "--warmup-epochs", "1", "--num-workers", "0",
            "--normals-source", "file", "--normals-cache", "none", "--no-curves",
            "--device", "cpu", "--examples", "2", "--no-progress"]
TRAININGS = ["seed41", "seed42", "seed43", "no-normals-seed42", "vit-s-seed42",
             "deeplabv3-seed42"]
REPORT_FILES = [f"{stem}.{kind}" for stem in ("tab1_settings", "tab2_main", "tab3_per_class",
                                              "tab4_normals", "normals_audit")
                for kind in ("csv", "md", "tex")]
REPORT_FILES += ["REPORT.md", "fig2_curves.png", "fig3_per_class.png", "fig4_examples.png"]
#: Written only with the ablations (the ViT-S run).
ABLATION_FILES = [f"backbone_ablation.{kind}" for kind in ("csv", "md", "tex")]


def _argv(data: Path, out: Path, *extra: str) -> list[str]:
    return ["run", "--data", str(data), "--out", str(out), *SETTINGS, *extra]


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(fh)]


def run_outputs(out: Path, trainings=TRAININGS) -> dict[str, object]:
    """What must not depend on interruptions: the weights, metrics and evaluation tables."""
    found: dict[str, object] = {}
    for name in trainings:
        run = out / "train" / name
        for weights in (BEST, LAST):
            found[f"train/{name}/{weights}"] = load_file(run / weights)
        found[f"train/{name}/{METRICS}"] = _rows(run / METRICS)
        evaluation = out / "eval" / name
        for table in ("per_image.csv", "per_class.csv", "per_class.md"):
            found[f"eval/{name}/{table}"] = (evaluation / table).read_text()
        summary = json.loads((evaluation / "summary.json").read_text())
        found[f"eval/{name}/summary"] = {k: v for k, v in summary.items()
                                         if k not in ("checkpoint", "data")}
    return found


def report_outputs(folder: Path) -> dict[str, str]:
    """The report's tables (Markdown, CSV, LaTeX) and REPORT.md."""
    return {name: (folder / name).read_text() for name in REPORT_FILES
            if not name.endswith(".png")}


def assert_same(got: dict[str, object], expected: dict[str, object]) -> None:
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        if isinstance(value, dict) and value and all(torch.is_tensor(v) for v in value.values()):
            assert got[key].keys() == value.keys(), key
            assert all(torch.equal(got[key][k], value[k]) for k in value), key
        else:
            assert got[key] == value, key


@pytest.fixture(scope="module")
def reference(scenes: Path, seg_cache: Path, tmp_path_factory) -> Path:
    """The uninterrupted protocol (what it printed: ``stdout.txt`` beside its folder)."""
    out = tmp_path_factory.mktemp("reference") / "run"
    printed = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, torch_threads(1), redirect_stdout(printed):
        mp.setenv("AFFPROBE_CACHE", str(seg_cache))
        assert main(_argv(scenes, out)) == 0
    (out.parent / "stdout.txt").write_text(printed.getvalue())
    return out


def test_one_command_trains_evaluates_and_reports_the_paper_protocol(reference):
    out = reference
    # --no-progress hides the bars, not the results: each training's lines carry its name
    printed = (out.parent / "stdout.txt").read_text().splitlines()
    titles = ["seed 41", "seed 42", "seed 43", "no-normals ablation (seed 42)",
              "ViT-S ablation (seed 42)", "DeepLabV3 control (seed 42)"]
    assert [line.split(": trained parameters")[0] for line in printed
            if ": trained parameters" in line] == titles
    for title, epochs in zip(titles, (2, 2, 2, 2, 2, 1), strict=True):
        assert sum(line.startswith(f"{title}: epoch ") for line in printed) == epochs, title
    assert sorted(p.name for p in (out / "train").iterdir()) == sorted(TRAININGS)
    assert sorted(p.name for p in (out / "eval").iterdir()) == sorted(TRAININGS)
    assert sorted(p.name for p in (out / "report").iterdir() if not p.name.startswith(".")) \
        == sorted([*REPORT_FILES, *ABLATION_FILES, "run.json"])
    records = {name: json.loads((out / "train" / name / "run.json").read_text())
               for name in TRAININGS}
    seeds = {name: r["config"]["seed"] for name, r in records.items()}
    assert seeds == {"seed41": 41, "seed42": 42, "seed43": 43, "no-normals-seed42": 42,
                     "vit-s-seed42": 42, "deeplabv3-seed42": 42}
    assert {name: r["config"]["backbone"] for name, r in records.items()
            if name != "deeplabv3-seed42"} == {**dict.fromkeys(TRAININGS[:4], "tiny"),
                                               "vit-s-seed42": "tiny-small"}
    assert records["no-normals-seed42"]["config"]["no_normals"]
    assert records["deeplabv3-seed42"]["config"]["arch"] == "deeplabv3"
    assert records["deeplabv3-seed42"]["epochs_done"] == 1 and records["seed41"]["epochs_done"] == 2
    # The seeds share the carve-out and so the class weights (split seed 0), as in the paper.
    assert len({json.dumps([r["class_weights"], r["frames"]]) for r in records.values()}) == 1
    assert json.loads((out / "run.json").read_text())["kind"] == "segment run"
    report = (out / "report" / "REPORT.md").read_text()
    tab2 = list(csv.reader((out / "report" / "tab2_main.csv").open()))
    summaries = [json.loads((out / "eval" / f"seed{s}" / "summary.json").read_text())
                 for s in (41, 42, 43)]
    cells = [f"{statistics.mean(v):.2f} ± {statistics.stdev(v):.2f}"
             for v in ([s["jaccard"] for s in summaries], [s["fbeta"] for s in summaries])]
    assert tab2[-3] == ["Ours (multi-task, w/ normals) (3 runs)", *cells]
    assert tab2[-1][0] == "DeepLabV3 control (random init)"
    tab1 = list(csv.reader((out / "report" / "tab1_settings.csv").open()))
    assert tab1[0][1:] == [f"Ours (multi-task, w/ normals), seed {s}" for s in (41, 42, 43)] + [
        "Ours (multi-task, w/o normals), seed 42", "Ours (multi-task, w/ normals, ViT-S), seed 42",
        "DeepLabV3 control (random init), seed 42"]
    assert dict((row[0], row[-1]) for row in tab1[1:])["Batch / epochs"] == "4 / 1"
    for heading in ("Tab. 1", "Tab. 2", "Tab. 3", "Tab. 4", "fig2_curves.png",
                    "fig3_per_class.png", "fig4_examples.png", "random init: a DeepLabV3",
                    "Sec. 6.3 style: backbone ablation", "Sec. 4.3 style: audit of the"):
        assert heading in report, heading
    # The ViT-S run is the ablation's own table, not a row of Tab. 2.
    assert [row[0] for row in tab2[-3:]] == ["Ours (multi-task, w/ normals) (3 runs)",
                                             "Ours (multi-task, w/o normals)",
                                             "DeepLabV3 control (random init)"]


def test_the_backbone_ablation_and_the_normals_audit_are_reported_beside_the_paper(
        reference, scenes):
    out = reference
    rows = list(csv.reader((out / "report" / "backbone_ablation.csv").open()))
    assert rows[0] == ["Backbone", "Jaccard", "F^w_beta x100", "scoop", "support", "Normals err.",
                       "Trained parameters", "Paper: Jaccard", "Paper: parameters"]
    measured = {}
    for row, name, backbone, paper in ((rows[1], "seed42", "tiny", PUBLISHED_BACKBONE["vit-b"]),
                                       (rows[2], "vit-s-seed42", "tiny-small",
                                        PUBLISHED_BACKBONE["vit-s"])):
        summary = json.loads((out / "eval" / name / "summary.json").read_text())
        trained = json.loads((out / "train" / name / "run.json").read_text())
        values = [summary["jaccard"], summary["fbeta"], summary["per_class"]["scoop"]["jaccard"],
                  summary["per_class"]["support"]["jaccard"], summary["normals"]["model"]["mean"]]
        measured[name] = values
        assert row[0].endswith(f": {backbone})")
        assert row[1:6] == [f"{v:.2f}" for v in values[:4]] + [f"{values[4]:.2f}°"]
        assert row[6:] == [f"{trained['trained_parameters']:,}", paper.jaccard,
                           {"seed42": "5.6M", "vit-s-seed42": "5.2M"}[name]]
    assert rows[3][0] == "ViT-B minus ViT-S" and rows[3][-2] == "+3.46"
    assert rows[3][1] == f"{measured['seed42'][0] - measured['vit-s-seed42'][0]:+.2f}"
    audit = audit_dataset(scenes, progress=False)  # the defaults: 50 training frames, median 5
    assert json.loads((out / "normals-audit.json").read_text())["result"] == audit
    rows = list(csv.reader((out / "report" / "normals_audit.csv").open()))
    assert rows[1][1:] == [f"{audit['consistency_raw_deg']:.2f}°", "19.2°"]
    assert rows[2][1:] == [f"{audit['consistency_filtered_deg']:.2f}°", "15.5°"]
    assert rows[3][1:] == [f"{audit['raw_vs_filtered_deg']:.2f}°", "—"]
    assert [row[1] for row in rows[4:]] == [f"{audit[k]:.2f}°" for k in ("error_raw_deg",
                                                                        "error_filtered_deg")]
    report = (out / "report" / "REPORT.md").read_text()
    assert PUBLISHED_AUDIT_SOURCE in report and PUBLISHED_BACKBONE["vit-s"].source in report


#: Where the chain of runs below is killed, one kill per run, each just before that write.
KILLS = [
    "train/seed41/epochs/epoch-0002",   # between the two epochs of a training
    "train/seed42/last.safetensors",    # an epoch committed, the run folder not yet refreshed
    "eval/seed41/summary.json",         # the last write of an evaluation
    "evaluated.json",                   # an evaluation done, not yet recorded
    "normals-audit.json",               # the audit done, not yet recorded
    "report/tab3_per_class.csv",        # inside the report
]


def test_kills_anywhere_then_the_same_command_give_the_uninterrupted_outputs(
        reference, scenes, forked, tmp_path):
    """Each run of the same command is killed at the next point of ``KILLS`` (the first write
    there, ``AFFPROBE_FAULT=kill@<path>``) and resumes what the previous one left. The runs
    train two of the seeds and skip the ablations (the DeepLabV3 control is the costly part),
    so their trainings and evaluations are the reference's, and their report is the one
    written from those."""
    out = tmp_path / "run"
    argv = _argv(scenes, out, "--seeds", "41,42", "--skip-ablations")
    for where in KILLS:
        log = tmp_path / f"{where.replace('/', '-')}.log"
        env = {faults.ENV: f"kill@{out / where}", faults.LOG_ENV: str(log)}
        assert forked(main, argv, env=env) == -signal.SIGKILL, where
        assert log.read_text().splitlines()[-1].endswith(f" {out / where}")
    assert forked(main, argv) == 0
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    seeds = ["seed41", "seed42"]
    assert_same(run_outputs(out, seeds), run_outputs(reference, seeds))
    uninterrupted = write_report(
        {"Ours (multi-task, w/ normals)": [reference / "eval" / s for s in seeds]},
        tmp_path / "report", examples_from=reference / "eval" / "seed41",
        normals_audit={**json.loads((reference / "normals-audit.json").read_text())["result"],
                       "normals_source": "file"},  # what the runs trained on (SETTINGS)
        config=ProtocolConfig().report)["REPORT.md"].parent
    assert report_outputs(out / "report") == report_outputs(uninterrupted)


def test_isolation_added_later_evaluates_the_seed42_run_per_regime_into_tab5(
        reference, scenes, tiny_sam, tiny_gdino, segment, tmp_path):
    """The same command with ``--isolation`` (tiny random SAM and Grounding DINO) trains and
    evaluates nothing again, evaluates the seed-42 run once per regime and adds Tab. 5."""
    out = tmp_path / "run"
    shutil.copytree(reference, out, copy_function=os.link)  # a copied run folder resumes
    code, stdout, _ = segment(_argv(scenes, out, "--isolation", ",".join(REGIMES),
                                    "--segmenter", str(tiny_sam), "--detector", str(tiny_gdino)))
    assert code == 0
    assert stdout.count("trained, skipped") == 6 and stdout.count("evaluated, skipped") == 6
    assert stdout.count("audited, skipped") == 1
    rows = list(csv.reader((out / "report" / "tab5_isolation.csv").open()))
    tab2 = list(csv.reader((out / "report" / "tab2_main.csv").open()))
    assert rows[1] == [PUBLISHED_TAB5[None].method, *tab2[-3][1:], "10", "—", "—",
                       PUBLISHED_TAB5[None].jaccard, PUBLISHED_TAB5[None].fbeta]
    weights = json.loads((out / "evaluated.json").read_text())
    for row, regime in zip(rows[2:], REGIMES, strict=True):
        summary = json.loads((out / "eval" / f"seed42-isolation-{regime}" / "summary.json")
                             .read_text())
        assert summary["isolation"]["regime"] == regime
        assert summary["checkpoint"] == str(out / "train" / "seed42")
        assert weights[f"seed42-isolation-{regime}"]["weights"] == weights["seed42"]["weights"]
        published = PUBLISHED_TAB5[regime]
        counts = summary["isolation_frames"]
        assert counts["fallback"] == "raw" and counts["scored"] == counts["frames"] == 10
        assert row == [published.method, f"{summary['jaccard']:.2f}", f"{summary['fbeta']:.2f}",
                       "10 of 10", str(counts["no_box"]), str(counts["empty_mask"]),
                       published.jaccard, published.fbeta]
    assert "**Tab. 5 style: object isolation" in (out / "report" / "REPORT.md").read_text()


def test_isolation_fallback_skip_reaches_the_isolated_evaluations_only(
        reference, scenes, blind_sam, segment, tmp_path):
    """``--isolation-fallback skip`` with a SAM whose every mask is empty: the oracle
    evaluation scores no frame and says so in Tab. 5; the plain evaluations are not redone."""
    out = tmp_path / "run"
    shutil.copytree(reference, out, copy_function=os.link)
    code, stdout, _ = segment(_argv(scenes, out, "--isolation", "oracle", "--segmenter",
                                    str(blind_sam), "--isolation-fallback", "skip"))
    assert code == 0 and stdout.count("evaluated, skipped") == 6
    summary = json.loads((out / "eval" / "seed42-isolation-oracle" / "summary.json").read_text())
    assert summary["isolation_frames"] == {"frames": 10, "no_box": 0, "empty_mask": 10,
                                           "fallback": "skip", "scored": 0}
    row = list(csv.reader((out / "report" / "tab5_isolation.csv").open()))[2]
    assert row[1:6] == ["—", "—", "0 of 10", "0", "10"]
    assert "skip: a frame whose isolation fell back" in (out / "report" / "REPORT.md").read_text()


def test_settings_are_checked_before_anything_is_written(scenes, segment, tmp_path):
    code, _, err = segment(_argv(scenes, tmp_path / "a", "--isolation", "sam"))
    assert code == 2 and "unknown isolation regime sam" in err
    code, _, err = segment(_argv(scenes, tmp_path / "b", "--size", "30"))
    assert code == 2 and "size 30 is not divisible by the backbone patch size 14" in err
    code, _, err = segment(_argv(scenes, tmp_path / "c", "--deeplab-weights", "/no/such.pth"))
    assert code == 2 and "DeepLabV3 weights file /no/such.pth does not exist" in err
    refused = {
        "DINOv2 backbone of the ViT-S ablation": ["--vit-s-backbone", "nobody/no-such-dinov2"],
        "is the main model's --backbone": ["--vit-s-backbone", "tiny"],
        "limit must be >= 0, got -1": ["--audit-limit", "-1"],
    }
    for needle, extra in refused.items():
        code, _, err = segment(_argv(scenes, tmp_path / "d", *extra))
        assert code == 2 and needle in err and err.count("\n") == 1, err
    code, _, err = segment(_argv(scenes, tmp_path / "e", "--backbone", str(tmp_path)))
    assert code == 2 and "give it with --vit-s-backbone NAME, or leave the ablation out" in err
    assert not list(tmp_path.iterdir())
    config = ProtocolConfig(data=str(scenes), out=str(tmp_path), seeds=(1,), skip_ablations=True)
    assert [t.name for t in plan(config)[0]] == ["seed1"]
    config = ProtocolConfig(data=str(scenes), out=str(tmp_path), vit_s=False)
    assert "vit-s-seed42" not in [t.name for t in plan(config)[0]]
