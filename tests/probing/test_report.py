"""Reports from sweep folders: plots, Tab. 6, best layers, linear vs MLP; the CLI layer."""

import json

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from test_sweep import FAST_MLP, IDENTITY, MERGED, planted_store

from probing.cli import main
from probing.report import report
from probing.sweep import SweepConfig, sweep

CONFIG = dict(
    probes=("linear", "mlp"), seeds=(41, 42), mlp=FAST_MLP, bootstrap=200, permutations=200
)


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    a = planted_store(root / "store_a", model="A")
    b = planted_store(
        root / "store_b", model="B", full={2: IDENTITY, 4: IDENTITY}, text={2: MERGED, 4: IDENTITY}
    )
    sweep([a], root / "sweep_a", SweepConfig(**CONFIG), progress=False)
    sweep([b], root / "sweep_b", SweepConfig(**CONFIG), progress=False)
    path = report([root / "sweep_a", root / "sweep_b"], root / "out", note="synthetic stores")
    return root, path


def test_report_opens_with_its_plots(sweeps):
    root, path = sweeps
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    assert lines[0].startswith("# ")
    assert lines[1] == "![Fig. 5 left: accuracy by layer (linear)](accuracy_by_layer.png)"
    assert lines[2] == "![Fig. 5 right: Delta by layer (linear)](delta_by_layer.png)"
    for name in (
        "accuracy_by_layer",
        "delta_by_layer",
        "accuracy_by_layer_mlp",
        "delta_by_layer_mlp",
    ):
        with Image.open(root / "out" / f"{name}.png") as image:
            assert image.format == "PNG" and min(image.size) > 200
    for table in ("table6", "best_layers", "linear_vs_mlp"):
        for ext in ("md", "csv", "tex"):
            assert (root / "out" / "tables" / f"{table}.{ext}").stat().st_size > 0
    run = json.loads((root / "out" / "run.json").read_text())
    assert run["config"]["note"] == "synthetic stores"


def summary_of(root):
    return pd.concat([pd.read_csv(root / f"sweep_{m}" / "summary.csv") for m in "ab"])


def delta_of(root):
    return pd.concat([pd.read_csv(root / f"sweep_{m}" / "delta.csv") for m in "ab"])


def test_table6_is_the_last_layer_of_each_model(sweeps):
    root, _ = sweeps
    s = summary_of(root)
    s = s[(s.probe == "linear") & (s.metric == "accuracy") & (s.layer == 4)]
    md = (root / "out" / "tables" / "table6.md").read_text()
    assert md.splitlines()[0] == "| condition | A (L4) | B (L4) |"
    for _, row in s.iterrows():
        cell = f"{100 * row['mean']:.1f} ± {100 * row['std']:.1f}"
        line = next(x for x in md.splitlines() if x.startswith(f"| {row['condition']} |"))
        assert cell in line
    d = delta_of(root)
    d = d[(d.probe == "linear") & (d.layer == 4)].set_index("model")["mean"]
    delta_line = md.splitlines()[-1]
    assert delta_line.startswith("| Delta")
    assert f"{100 * d['A']:+.1f}" in delta_line and f"{100 * d['B']:+.1f}" in delta_line
    numbers = pd.read_csv(root / "out" / "tables" / "table6.csv")
    assert set(numbers["row"]) == {"full", "instruction_only", "image_only", "delta"}
    tex = (root / "out" / "tables" / "table6.tex").read_text()
    assert r"\begin{tabular}" in tex and r"instruction\_only" in tex and r"$\pm$" in tex


def test_best_layers_are_the_argmax(sweeps):
    root, _ = sweeps
    s = summary_of(root)
    full = s[(s.condition == "full") & (s.metric == "accuracy")]
    d = delta_of(root)
    best = pd.read_csv(root / "out" / "tables" / "best_layers.csv").set_index(["model", "probe"])
    for (model, probe), group in full.groupby(["model", "probe"]):
        top = group.sort_values("layer")
        assert best.loc[(model, probe), "best_full_layer"] == top.loc[top["mean"].idxmax(), "layer"]
        dd = d[(d.model == model) & (d.probe == probe)].sort_values("layer")
        assert best.loc[(model, probe), "best_delta_layer"] == dd.loc[dd["mean"].idxmax(), "layer"]
    # The planted gaps: model A at layer 3, model B at layer 2 (linear probe).
    assert best.loc[("A", "linear"), "best_delta_layer"] == 3
    assert best.loc[("B", "linear"), "best_delta_layer"] == 2


def test_linear_vs_mlp_pairs_both_probes(sweeps):
    root, _ = sweeps
    s = summary_of(root)
    s = s[(s.metric == "accuracy") & (s.layer == 4)].set_index(["model", "condition", "probe"])
    table = pd.read_csv(root / "out" / "tables" / "linear_vs_mlp.csv")
    assert len(table) == 6
    for _, row in table.iterrows():
        key = (row["model"], row["condition"])
        assert row["linear_mean"] == pytest.approx(s.loc[(*key, "linear"), "mean"])
        assert row["mlp_mean"] == pytest.approx(s.loc[(*key, "mlp"), "mean"])


def test_reports_refuse_mismatched_results(sweeps, tmp_path):
    root, _ = sweeps
    with pytest.raises(ValueError, match="model 'A' appears in both"):
        report([root / "sweep_a", root / "sweep_a"], tmp_path / "x")
    other = tmp_path / "seeds"
    store = planted_store(tmp_path / "store_c", model="C")
    sweep(
        [store],
        other,
        SweepConfig(seeds=(7,), layers="4", bootstrap=0, permutations=0),
        progress=False,
    )
    with pytest.raises(ValueError, match="differ in seeds"):
        report([root / "sweep_a", other], tmp_path / "y")
    with pytest.raises(FileNotFoundError, match="results.csv is missing.*not a sweep output"):
        report([tmp_path / "store_c"], tmp_path / "z")


def test_cli_sweep_and_report(sweeps, tmp_path, capsys):
    root, _ = sweeps
    store = str(root / "store_a")
    out = tmp_path / "cli_sweep"
    assert (
        main(
            [
                "sweep",
                "--store",
                store,
                "--out",
                str(out),
                "--layers",
                "3:4",
                "--seeds",
                "41",
                "--bootstrap",
                "50",
                "--permutations",
                "50",
            ]
        )
        == 0
    )
    results = pd.read_csv(out / "results.csv")
    assert sorted(results["layer"].unique()) == [3, 4] and set(results["seed"]) == {41}
    assert main(["report", "--results", str(out), "--out", str(tmp_path / "cli_report")]) == 0
    assert (tmp_path / "cli_report" / "REPORT.md").exists()
    capsys.readouterr()
    assert main(["sweep", "--store", store, "--out", str(out), "--layers", "7"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "layer 7 is out of range" in err[0]
    np.testing.assert_array_equal(pd.read_csv(out / "results.csv"), results)  # untouched


def test_cli_run_reports_missing_checkpoints_and_bad_controls(tmp_path, capsys):
    out = str(tmp_path / "run")
    missing = str(tmp_path / "no-such-checkpoint")
    assert main(["run", "--model", "tiny", "--checkpoint", missing, "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("probe run: error:") and missing in err[0]
    assert main(["run", "--model", "tiny", "--control", "tiny", "--out", out]) == 2
    assert "control model must differ" in capsys.readouterr().err
