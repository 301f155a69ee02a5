"""Reports from sweeps (folders or results in memory): plots, Tab. 6, best layers, linear vs
MLP; the CLI layer."""

import json
import re

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from probing.cli import main
from probing.config import ReportConfig, SweepConfig
from probing.layer_sweep import sweep
from probing.plots import plot_accuracy_by_layer, plot_delta_by_layer
from probing.reports import report
from probing.results import load_sweep


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory, planted, fast_mlp):
    root = tmp_path_factory.mktemp("report")
    a = planted.store(root / "store_a", model="A")
    identity, merged = planted.IDENTITY, planted.MERGED
    b = planted.store(
        root / "store_b", model="B", full={2: identity, 4: identity}, text={2: merged, 4: identity}
    )
    config = SweepConfig(
        probes=("linear", "mlp"), seeds=(41, 42), mlp=fast_mlp, bootstrap=200, permutations=200
    )
    results = [sweep([a], root / "sweep_a", config, progress=False),
               sweep([b], root / "sweep_b", config, progress=False)]
    path = report([root / "sweep_a", root / "sweep_b"], root / "out",
                  ReportConfig(note="synthetic stores"))
    return root, path, results


@pytest.mark.slow
def test_report_opens_with_its_plots(sweeps):
    root, path, _ = sweeps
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


@pytest.mark.slow
def test_table6_is_the_last_layer_of_each_model(sweeps):
    root, _, _ = sweeps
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
    delta_line = [line for line in md.splitlines() if line.startswith("| ")][-1]
    assert delta_line.startswith("| Delta")
    assert f"{100 * d['A']:+.1f}" in delta_line and f"{100 * d['B']:+.1f}" in delta_line
    numbers = pd.read_csv(root / "out" / "tables" / "table6.csv")
    assert set(numbers["row"]) == {"full", "instruction_only", "image_only", "delta"}
    tex = (root / "out" / "tables" / "table6.tex").read_text()
    assert r"\begin{tabular}" in tex and r"instruction\_only" in tex and r"$\pm$" in tex


@pytest.mark.slow
def test_the_control_comes_first_and_every_table_states_its_std(sweeps, tmp_path):
    root, _, results = sweeps
    s = summary_of(root)
    acc = s[(s.probe == "linear") & (s.metric == "accuracy") & (s.layer == 4)]
    full = acc[acc.condition == "full"].set_index("model")
    # The std the tables show is the sample std over the seeds (ddof 1), not the population's.
    seeds = full[["seed_41", "seed_42"]].to_numpy()
    np.testing.assert_allclose(full["std"], seeds.std(axis=1, ddof=1), rtol=1e-6)
    report(results, tmp_path / "ordered", ReportConfig(control="B"))
    tables = tmp_path / "ordered" / "tables"
    md = (tables / "table6.md").read_text().splitlines()
    assert md[0] == "| condition | B (L4) | A (L4) |"  # as the paper's Qwen3-VL-2B, Psi0
    row = next(line for line in md if line.startswith("| full |"))
    cells = [f"{100 * full.loc[m, 'mean']:.1f} ± {100 * full.loc[m, 'std']:.1f}" for m in "BA"]
    assert row == f"| full | {cells[0]} | {cells[1]} |"
    assert (tables / "best_layers.md").read_text().index("| B |") < \
        (tables / "best_layers.md").read_text().index("| A |")
    note = "Mean ± sample std (ddof 1) over 2 seeds."
    for name in ("table6", "best_layers", "linear_vs_mlp"):
        assert (tables / f"{name}.md").read_text().splitlines()[-1] == note
        caption = next(line for line in (tables / f"{name}.tex").read_text().splitlines()
                       if line.startswith(r"\caption{"))
        assert caption.endswith(r"Mean $\pm$ sample std (ddof 1) over 2 seeds.}")
    text = (tmp_path / "ordered" / "REPORT.md").read_text()
    assert text.count(note) == 3
    with pytest.raises(ValueError, match="control model 'C' is not in"):
        report(results, tmp_path / "bad", ReportConfig(control="C"))


@pytest.mark.slow
def test_a_text_only_model_gets_its_own_row_panel_and_no_delta(sweeps, tmp_path, planted):
    """A store of only instruction_only (a sentence encoder's) beside a VLA's."""
    from probing.store import save_store

    root, _, _ = sweeps
    index = planted.index()
    states = {"instruction_only": planted.states(index, {5: planted.IDENTITY}, 9, n_states=7)}
    manifest = dict(model="encoder", prompt_set_hash="p1", image_set_hash="i1", num_layers=7)
    text = save_store(tmp_path / "encoder", manifest, index, states)
    config = SweepConfig(seeds=(41, 42), bootstrap=50, permutations=50)
    result = sweep([root / "store_a", text], tmp_path / "sweep", config, progress=False)
    report(result, tmp_path / "out")
    tables = tmp_path / "out" / "tables"
    assert "encoder" not in (tables / "table6.md").read_text()
    baseline = pd.read_csv(tables / "text_baseline.csv").set_index("model")
    assert list(baseline.index) == ["encoder", "A"] and list(baseline["text_only"]) == [True, False]
    s = result.summary
    for model, last in (("encoder", 6), ("A", 4)):
        mine = s[(s.model == model) & (s.condition == "instruction_only")
                 & (s.metric == "accuracy")].sort_values("layer")
        top = mine.loc[mine["mean"].idxmax()]
        assert baseline.loc[model, "best_layer"] == top["layer"]
        assert baseline.loc[model, "best_mean"] == pytest.approx(top["mean"])
        assert baseline.loc[model, "last_layer"] == last
    assert baseline.loc["encoder", "best_layer"] == 5  # where the label is planted
    md = (tables / "text_baseline.md").read_text()
    assert "| encoder | text only | L5: 100.0 ± 0.0 |" in md
    assert md.splitlines()[-1] == "Mean ± sample std (ddof 1) over 2 seeds."
    report_md = (tmp_path / "out" / "REPORT.md").read_text()
    assert report_md.index("## Table 6") < report_md.index("## Text-only baseline") \
        < report_md.index("## Best layers")
    fig = plot_accuracy_by_layer(result)
    assert [ax.get_title() for ax in fig.axes] == ["A (linear probe)",
                                                   "encoder (linear probe, text only)"]
    fig = plot_delta_by_layer(result)
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == ["A"]


@pytest.mark.slow
def test_best_layers_are_the_argmax(sweeps):
    root, _, _ = sweeps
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


@pytest.mark.slow
def test_linear_vs_mlp_pairs_both_probes(sweeps):
    root, _, _ = sweeps
    s = summary_of(root)
    s = s[(s.metric == "accuracy") & (s.layer == 4)].set_index(["model", "condition", "probe"])
    table = pd.read_csv(root / "out" / "tables" / "linear_vs_mlp.csv")
    assert len(table) == 6
    for _, row in table.iterrows():
        key = (row["model"], row["condition"])
        assert row["linear_mean"] == pytest.approx(s.loc[(*key, "linear"), "mean"])
        assert row["mlp_mean"] == pytest.approx(s.loc[(*key, "mlp"), "mean"])


@pytest.mark.slow
def test_reports_refuse_mismatched_results(sweeps, tmp_path, planted):
    root, _, _ = sweeps
    with pytest.raises(ValueError, match="model 'A' appears in both"):
        report([root / "sweep_a", root / "sweep_a"], tmp_path / "x")
    other = tmp_path / "seeds"
    store = planted.store(tmp_path / "store_c", model="C")
    sweep([store], other, SweepConfig(seeds=(7,), layers="4", bootstrap=0, permutations=0),
          progress=False)
    with pytest.raises(ValueError, match="differ in seeds"):
        report([root / "sweep_a", other], tmp_path / "y")
    with pytest.raises(FileNotFoundError, match="run.json is missing.*not a sweep output"):
        report([tmp_path / "store_c"], tmp_path / "z")
    assert not (tmp_path / "z").exists()


@pytest.mark.slow
def test_a_report_of_results_in_memory_equals_the_report_of_their_folders(sweeps, tmp_path):
    root, _, results = sweeps
    report(results, tmp_path / "memory", ReportConfig(note="synthetic stores"))
    for table in ("table6", "best_layers", "linear_vs_mlp"):
        for ext in ("md", "csv", "tex"):
            name = f"tables/{table}.{ext}"
            assert (tmp_path / "memory" / name).read_bytes() == (root / "out" / name).read_bytes()
    # The setup lines name the same sweep folders, wherever the results came from.
    def sweeps_named(folder):
        lines = (folder / "REPORT.md").read_text().splitlines()
        shown = [line.split("`")[1] for line in lines if line.startswith("- sweep `")]
        return [(folder / path).resolve() for path in shown]

    named = [(root / name).resolve() for name in ("sweep_a", "sweep_b")]
    assert sweeps_named(tmp_path / "memory") == sweeps_named(root / "out") == named
    assert load_sweep([root / "sweep_a", results[1]]).models == ["A", "B"]


def test_plots_draw_into_a_given_axes_and_return_its_figure(sweep_result):
    from affprobe.figures import new_figure

    fig, (ax,) = new_figure()
    assert plot_delta_by_layer(sweep_result, ax=ax) is fig
    assert ax.get_title().endswith("(linear)") and len(ax.lines) == 2  # the model, the zero line
    expected = 100 * sweep_result.delta.sort_values("layer")["mean"].to_numpy()
    np.testing.assert_allclose(ax.lines[0].get_ydata(), expected)
    fig, axes = new_figure(ncols=2)
    with pytest.raises(ValueError, match="1 panel"):
        plot_accuracy_by_layer(sweep_result.summary, ax=axes)
    assert plot_accuracy_by_layer(sweep_result.summary, ax=axes[1]) is fig
    assert axes[1].get_title() == "planted (linear probe)" and not axes[0].lines
    full = sweep_result.summary.query("metric == 'accuracy' and condition == 'full'")
    np.testing.assert_allclose(axes[1].lines[0].get_ydata(),
                               100 * full.sort_values("layer")["mean"].to_numpy())


@pytest.mark.slow
def test_cli_sweep_and_report(sweeps, tmp_path, capsys):
    from probing.config import LinearSettings, MLPSettings

    root, _, _ = sweeps
    store = str(root / "store_a")
    out = tmp_path / "cli_sweep"
    argv = ["sweep", "--store", store, "--out", str(out), "--layers", "3:4", "--seeds", "41",
            "--bootstrap", "50", "--permutations", "50", "--probes", "linear,mlp",
            "--linear-c", "0.5", "--mlp-hidden", "8", "--mlp-max-epochs", "3",
            "--mlp-patience", "1"]
    assert main(argv) == 0
    results = pd.read_csv(out / "results.csv")
    assert sorted(results["layer"].unique()) == [3, 4] and set(results["seed"]) == {41}
    # The flags build the config the Python API takes: the same config gives the same bytes.
    config = SweepConfig(layers="3:4", seeds=(41,), bootstrap=50, permutations=50,
                         probes=("linear", "mlp"), linear=LinearSettings(C=0.5),
                         mlp=MLPSettings(hidden=8, max_epochs=3, n_iter_no_change=1))
    api = sweep([store], tmp_path / "api", config, progress=False)
    assert (api.out / "results.csv").read_bytes() == (out / "results.csv").read_bytes()
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["mlp"]["hidden"] == 8 and run["config"]["linear"]["C"] == 0.5
    assert run["iterations"]["A/full/mlp"]["max"] <= 3
    argv = ["report", "--results", str(out), "--out", str(tmp_path / "cli_report"),
            "--probe", "mlp", "--title", "MLP first"]
    assert main(argv) == 0
    lines = (tmp_path / "cli_report" / "REPORT.md").read_text().splitlines()
    assert lines[0] == "# MLP first" and lines[2].endswith("(accuracy_by_layer.png)")
    assert "(mlp)" in lines[2]
    capsys.readouterr()
    assert main(["sweep", "--store", store, "--out", str(out), "--layers", "7",
                 "--overwrite"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "layer 7 is out of range" in err[0]
    np.testing.assert_array_equal(pd.read_csv(out / "results.csv"), results)  # untouched


PSI0_HE = {"name": "psi0-he",
           "ops": ["v2.Resize(size=(240, 320), interpolation=InterpolationMode.NEAREST)"]}


@pytest.mark.slow
def test_stores_extracted_differently_are_refused_unless_allowed_then_noted_everywhere(
        sweeps, tmp_path, planted, fast_mlp, capsys):
    """Two sweeps, each of one model, combine in a report only if their stores were extracted
    alike; with --allow-mixed every table and figure carries the difference."""
    root, _, _ = sweeps
    psi0 = planted.store(tmp_path / "psi0", model="P", image_transform=PSI0_HE, pooling="last")
    config = SweepConfig(probes=("linear", "mlp"), seeds=(41, 42), mlp=fast_mlp, bootstrap=50,
                         permutations=50)
    sweep([psi0], tmp_path / "sweep_p", config, progress=False)
    sources = [root / "sweep_a", tmp_path / "sweep_p"]  # A: no transform recorded, i.e. native
    with pytest.raises(ValueError) as error:
        report(sources, tmp_path / "refused")
    message = str(error.value)
    assert "\n" not in message and "--allow-mixed" in message
    assert not (tmp_path / "refused").exists()
    line = (f"image_transform: native (no ops) in {root / 'store_a'} (A); psi0-he "
            f"({PSI0_HE['ops'][0]}) in {psi0.path} (P)")
    assert line in message and "(and 1 more: pooling)" in message
    assert main(["report", "--results", str(sources[0]), "--results", str(sources[1]),
                 "--out", str(tmp_path / "cli")]) == 2
    assert "image_transform: native" in capsys.readouterr().err

    out = tmp_path / "mixed"
    report(sources, out, ReportConfig(allow_mixed=True))
    tables = out / "tables"
    for name in ("table6", "best_layers", "linear_vs_mlp"):
        assert line in (tables / f"{name}.md").read_text(), name
        caption = next(x for x in (tables / f"{name}.tex").read_text().splitlines()
                       if x.startswith(r"\caption{"))
        assert "Mixed extraction" in caption and "psi0-he" in caption, name
    text = (out / "REPORT.md").read_text()
    assert text.count(line) >= 5  # under the figures (twice) and the three tables
    for png in ("accuracy_by_layer.png", "delta_by_layer.png", "accuracy_by_layer_mlp.png"):
        with Image.open(out / png) as mixed, Image.open(root / "out" / png) as plain:
            assert mixed.size[1] > plain.size[1], png  # the footnote under the axes
    fig = plot_accuracy_by_layer(load_sweep(sources).summary, note="a footnote")
    assert [t.get_text() for t in fig.texts] == ["a footnote"]
    assert json.loads((out / "run.json").read_text())["config"]["allow_mixed"] is True


@pytest.mark.slow
def test_table6_states_the_image_only_ceiling_of_the_split(sweeps):
    """Under the phrase split the image alone cannot tell apart one object's affordances: the
    planted set (17 categories, 2 images) allows at most 17 x 6 / 204 = 50% image_only."""
    root, _, _ = sweeps
    md = (root / "out" / "tables" / "table6.md").read_text()
    ceiling = next(x for x in md.splitlines() if x.startswith("Ceiling:"))
    assert ceiling.startswith("Ceiling: image_only can reach at most 50.0% under this phrase "
                              "split (seeds 41, 42)")
    assert ceiling in (root / "out" / "REPORT.md").read_text()
    assert r"at most 50.0\%" in (root / "out" / "tables" / "table6.tex").read_text()


def _refused(capsys, folder) -> str:
    """The one line a command printed refusing its own finished ``folder``."""
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert f"{folder} already holds the outputs of" in err[0] and "--overwrite" in err[0], err
    return err[0]


def test_a_finished_sweep_or_report_is_replaced_only_with_overwrite(sweeps, tmp_path, capsys):
    """Run again into its finished folder, `probe sweep` (or `probe report`) refuses in one line
    naming --overwrite and leaves the folder as it was; with --overwrite it writes it again, the
    same bytes for the same settings."""
    root, _, _ = sweeps
    out, report_out = tmp_path / "sweep", tmp_path / "report"
    argv = ["sweep", "--store", str(root / "store_a"), "--out", str(out), "--layers", "1:2",
            "--seeds", "41", "--bootstrap", "0", "--permutations", "0", "--no-progress"]
    assert main(argv) == 0
    first = {p.name: p.read_bytes() for p in out.iterdir() if p.suffix in (".csv", ".json")}
    capsys.readouterr()
    assert main([*argv[:-1], "--layers", "3"]) == 2  # other settings: refused all the same
    assert "sweep" in _refused(capsys, out)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name in first} == first
    assert main([*argv, "--overwrite"]) == 0
    again = {p.name: p.read_bytes() for p in out.iterdir() if p.name in first}
    assert {k: v for k, v in again.items() if k != "run.json"} == {
        k: v for k, v in first.items() if k != "run.json"}

    def settings(record: bytes) -> dict:  # run.json but its time of writing (and its seal)
        return {k: v for k, v in json.loads(record).items()
                if k not in ("created", "record_sha256")}

    assert settings(again["run.json"]) == settings(first["run.json"])

    report_argv = ["report", "--results", str(out), "--out", str(report_out)]
    assert main(report_argv) == 0
    written = (report_out / "REPORT.md").read_text()
    capsys.readouterr()
    assert main([*report_argv, "--title", "Another"]) == 2
    _refused(capsys, report_out)
    assert (report_out / "REPORT.md").read_text() == written
    assert main([*report_argv, "--title", "Another", "--overwrite"]) == 0
    assert (report_out / "REPORT.md").read_text().splitlines()[0] == "# Another"


# --- probe report --causal --------------------------------------------------------------------

#: A sentence of the section "Decodable versus used", its numbers as printed.
SENTENCE = re.compile(
    r"^- (?P<model>\S+), layers? (?P<where>[\d, -]+): .*\(probe accuracy (?P<accuracy>[^,]+), "
    r"chance (?P<chance>[^)]+)\), and erasing it \(LEACE\) changes the next-token distribution "
    r"(?P<effect>more|no more) than .* \(KL (?P<kl>[^;]+); control mean (?P<control>[^,]+), "
    r"95% upper bound (?P<high>[^)]+)\): .*\.$")


def _span(text: str) -> tuple[float, float]:
    """A printed value (``0.5``) or range (``0.4 to 0.5``) as ``(low, high)``."""
    low, _, high = text.partition(" to ")
    return float(low), float(high or low)


def _layers(where: str, intervened: list[int]) -> list[int]:
    if "-" in where:
        first, last = (int(x) for x in where.split("-"))
        return [layer for layer in intervened if first <= layer <= last]
    return [int(x) for x in where.split(",")]


@pytest.fixture(scope="module")
def causal_folder(tmp_path_factory, tiny_store):
    """A `probe causal` folder of the tiny model's store, and a sweep of that store."""
    from probing.causality import CausalConfig, causal

    root = tmp_path_factory.mktemp("report-causal")
    config = CausalConfig(store=str(tiny_store.path), layers="1,3", seeds=(41,), controls=3,
                          methods=("leace",), device="cpu", dtype="float32", threads=1)
    causal(config, root / "causal", progress=False)
    sweep([tiny_store], root / "sweep", SweepConfig(seeds=(41,), bootstrap=0, permutations=0),
          progress=False)
    return root


def test_report_causal_shows_the_section_whose_sentences_are_causal_csv(causal_folder,
                                                                      tmp_path, capsys):
    """`probe report --causal`: REPORT.md gets the section "Decodable versus used" before the
    setup, each printed number (mean over seeds at the sentence's layers) is causal.csv's to the
    printed precision (.3f: 5e-4; .3g: 0.5% relative), every intervened layer has one sentence,
    "more" exactly where the KL is above the control's 97.5th percentile; the figure is drawn
    into the report folder; run.json records the causal run's config."""
    out = tmp_path / "report"
    argv = ["report", "--results", str(causal_folder / "sweep"), "--causal",
            str(causal_folder / "causal"), "--out", str(out)]
    assert main(argv) == 0
    text = (out / "REPORT.md").read_text()
    assert text.index("## Decodable versus used (probe causal)") < text.index("## Setup")
    assert "![decodable vs used](causal.png)" in text
    with Image.open(out / "causal.png") as image:
        assert image.format == "PNG" and min(image.size) > 200
    table = pd.read_csv(causal_folder / "causal" / "causal.csv")

    def mean(method, readout, column="value"):
        rows = table[(table["method"] == method) & (table["readout"] == readout)]
        return rows.groupby("layer")[column].mean()

    expected = {"accuracy": mean("probe", "accuracy"), "chance": mean("probe", "chance_majority"),
                "kl": mean("leace", "kl"), "control": mean("leace", "kl", "control_mean"),
                "high": mean("leace", "kl", "control_high")}
    intervened = sorted(set(table.loc[table["method"] == "leace", "layer"]))
    assert intervened == [1, 3]
    seen = []
    sentences = [SENTENCE.match(line) for line in text.splitlines() if line.startswith("- tiny")]
    assert sentences and all(sentences), text
    for match in sentences:
        layers = _layers(match["where"], intervened)
        seen += layers
        for name, values in expected.items():
            low, high = _span(match[name])
            picked = values.loc[layers]
            if name in ("accuracy", "chance"):
                assert low == pytest.approx(picked.min(), abs=5e-4), name
                assert high == pytest.approx(picked.max(), abs=5e-4), name
            else:
                assert low == pytest.approx(picked.min(), rel=5e-3), name
                assert high == pytest.approx(picked.max(), rel=5e-3), name
        used = {bool(expected["kl"][m] > expected["high"][m]) for m in layers}
        assert used == {match["effect"] == "more"}
    assert sorted(seen) == intervened
    record = json.loads((out / "run.json").read_text())
    causal_run = json.loads((causal_folder / "causal" / "run.json").read_text())
    assert [c["config"] for c in record["causal"]] == [causal_run["config"]]
    assert record["causal"][0]["config"]["layers"] == "1,3"
    assert record["causal"][0]["tables"] == causal_run["tables"]


def test_report_causal_refuses_a_folder_that_is_not_a_finished_probe_causal_run(
        causal_folder, tmp_path, capsys):
    """A sweep folder, a missing folder, and a causal folder whose causal.csv was altered: one
    line each naming the folder, and no report folder left."""
    import shutil

    sweep_folder = str(causal_folder / "sweep")
    altered = tmp_path / "altered"
    shutil.copytree(causal_folder / "causal", altered)
    with open(altered / "causal.csv", "a") as fh:
        fh.write("tiny,full,1,41,leace,kl,4,9,9,9,9\n")
    for folder, words in ((sweep_folder, "made by `probe sweep`: not a `probe causal`"),
                          (str(tmp_path / "none"), "is not a folder"),
                          (str(altered), "differs from the size and SHA-256")):
        capsys.readouterr()
        out = tmp_path / "refused"
        assert main(["report", "--results", sweep_folder, "--causal", folder,
                     "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and folder in err[0] and words in err[0], err
        assert not out.exists()
