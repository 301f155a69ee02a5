"""The sweep on synthetic stores with planted signal; statistics against scipy; bad input."""

import dataclasses
import itertools

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps
from sklearn.metrics import f1_score

from probing.cli import main
from probing.config import SweepConfig, parse_layers
from probing.layer_sweep import _load_layers, sweep
from probing.results import load_sweep
from probing.stats import (
    control_labels,
    image_only_ceiling,
    macro_f1,
    paired_bootstrap_ci,
    paired_permutation_pvalue,
)
from probing.store import open_store, save_store
from prompts.splits import held_out_phrasings, split_samples


@pytest.fixture(scope="module")
def store_a(tmp_path_factory, planted):
    return planted.store(tmp_path_factory.mktemp("a"))


@pytest.fixture(scope="module")
def swept(store_a, tmp_path_factory, fast_mlp):
    out = tmp_path_factory.mktemp("sweep")
    config = SweepConfig(
        probes=("linear", "mlp"), seeds=(41, 42), mlp=fast_mlp, bootstrap=300, permutations=300
    )
    return sweep([store_a], out, config, progress=False), store_a


def accuracy(summary, condition, probe="linear"):
    rows = summary[
        (summary.condition == condition) & (summary.probe == probe) & (summary.metric == "accuracy")
    ]
    return rows.set_index("layer")["mean"]


@pytest.mark.slow
def test_sweep_finds_exactly_the_planted_layers(swept):
    result, _ = swept
    for probe in ("linear", "mlp"):
        acc = accuracy(result.summary, "full", probe)
        majority = result.summary.query("metric == 'chance_majority'")["mean"].max()
        found = set(acc[acc > majority + 0.2].index)
        assert found == {1, 3}, (probe, acc.to_dict())
        assert acc[[1, 3]].min() > 0.95
        assert acc[[0, 2, 4]].max() < majority + 0.1
        image = accuracy(result.summary, "image_only", probe)
        assert image.max() < majority + 0.1


@pytest.mark.slow
def test_delta_sign_and_size_follow_the_planted_difference(swept):
    result, store = swept
    index = store.index
    delta = result.delta[result.delta.probe == "linear"].set_index("layer")
    # Layer 3: instruction_only cannot tell support from scoop, so it misses exactly the test
    # items labelled support; Delta is their share of the test set (per seed, then averaged).
    expected = np.mean([support_share(index, seed) for seed in (41, 42)])
    assert delta.loc[3, "mean"] == pytest.approx(expected, abs=0.005)  # 1 test item = 0.0049
    assert delta.loc[3, "ci_low"] > 0 and delta.loc[3, "p_value"] < 0.01
    # Layer 1 carries the same signal in both conditions: no difference.
    assert (
        abs(delta.loc[1, "mean"]) < 0.015 and delta.loc[1, "ci_low"] <= 0 <= delta.loc[1, "ci_high"]
    )


def support_share(index, seed):
    """Share of the seed's test items (held-out phrasings, computed here) labelled support."""
    held = held_out_phrasings(seed)
    keys = index[["object", "affordance", "phrasing"]].itertuples(index=False)
    test = np.array([k in held[(o, a)] for o, a, k in keys])
    return np.mean(index["affordance"].to_numpy()[test] == "support")


def test_negative_delta_when_instruction_beats_full(tmp_path, planted):
    store = planted.store(tmp_path / "neg", full={3: planted.MERGED}, text={3: planted.IDENTITY})
    result = sweep(
        [store],
        None,
        SweepConfig(seeds=(41,), layers="3", bootstrap=200, permutations=200),
        progress=False,
    )
    row = result.delta.iloc[0]
    assert row["mean"] == pytest.approx(-support_share(store.index, 41), abs=0.005)
    assert row["ci_high"] < 0


@pytest.mark.slow
def test_tables_are_consistent_and_byte_identical(swept, tmp_path, fast_mlp):
    result, store = swept
    res = result.results
    assert list(res.columns) == ["model", "condition", "layer", "probe", "seed", "metric", "value"]
    assert set(res.metric) == {
        "accuracy",
        "macro_f1",
        "n_train",
        "n_test",
        "chance_uniform",
        "chance_majority",
    }
    n = res[res.metric.isin(["n_train", "n_test"])].pivot_table(
        index=["condition", "layer", "probe", "seed"], columns="metric", values="value"
    )
    assert set(n["n_train"]) == {476} and set(n["n_test"]) == {204}  # 7 of 10 phrasings train
    # summary: mean and sample std over seeds, every seed kept (the tables hold 8 significant
    # digits, so a mean of rounded values differs from the rounded mean by up to 1e-8).
    acc = res[res.metric == "accuracy"]
    ref = acc.groupby(["condition", "layer", "probe"])["value"].agg(["mean", "std"])
    mine = result.summary[result.summary.metric == "accuracy"].set_index(
        ["condition", "layer", "probe"]
    )
    np.testing.assert_allclose(mine.loc[ref.index, "mean"], ref["mean"], atol=2e-8)
    np.testing.assert_allclose(mine.loc[ref.index, "std"], ref["std"], atol=2e-8)
    assert {"seed_41", "seed_42"} <= set(mine.columns)
    # delta = full - instruction_only, per seed.
    wide = acc.pivot_table(index=["probe", "layer", "seed"], columns="condition", values="value")
    d = result.delta.set_index(["probe", "layer"])
    for (probe, layer, seed), row in wide.iterrows():
        assert d.loc[(probe, layer), f"seed_{seed}"] == pytest.approx(
            row["full"] - row["instruction_only"], abs=2e-8
        )
    # Same inputs and seeds: byte-identical CSVs.
    config = SweepConfig(
        probes=("linear", "mlp"), seeds=(41, 42), mlp=fast_mlp, bootstrap=300, permutations=300
    )
    again = sweep([store], tmp_path, config, progress=False)
    for name in ("results.csv", "summary.csv", "delta.csv"):
        assert (again.out / name).read_bytes() == (result.out / name).read_bytes(), name
    run = (result.out / "run.json").read_text()
    assert '"split": "phrase"' in run and '"prompt_set_hash": "p1"' in run
    # The result in memory is what its folder holds, read back.
    loaded = load_sweep(result.out)
    for name in ("results", "summary", "delta"):
        pd.testing.assert_frame_equal(getattr(loaded, name), getattr(result, name))
    assert loaded.runs == result.runs and loaded.folders == result.folders


def test_seed_changes_the_split(store_a):
    a = sweep(
        [store_a],
        None,
        SweepConfig(seeds=(41,), layers="0", bootstrap=0, permutations=0),
        progress=False,
    )
    b = sweep(
        [store_a],
        None,
        SweepConfig(seeds=(7,), layers="0", bootstrap=0, permutations=0),
        progress=False,
    )
    assert a.results["value"].tolist() != b.results["value"].tolist()


def test_instance_split_holds_out_images(store_a):
    result = sweep(
        [store_a],
        None,
        SweepConfig(split="instance", seeds=(41,), layers="1", bootstrap=0, permutations=0),
        progress=False,
    )
    sizes = result.results.set_index("metric")["value"]
    assert sizes["n_train"].iloc[0] == 340 and sizes["n_test"].iloc[0] == 340  # 1 of 2 images


@pytest.mark.slow
def test_two_models_and_control_task(store_a, tmp_path, planted):
    identity = {2: planted.IDENTITY}
    b = planted.store(tmp_path / "b", model="B", full=identity, text=identity)
    result = sweep(
        [store_a, b],
        None,
        SweepConfig(seeds=(41,), layers="2:3", control_task=True, bootstrap=0, permutations=0),
        progress=False,
    )
    acc = result.summary[
        (result.summary.metric == "accuracy") & (result.summary.condition == "full")
    ]
    assert acc.set_index(["model", "layer"])["mean"].loc[("B", 2)] > 0.95
    assert acc.set_index(["model", "layer"])["mean"].loc[("A", 3)] > 0.95
    assert result.delta["p_value"].isna().all()  # permutations=0 skips the test
    res = result.results.set_index(["model", "condition", "layer", "probe", "seed", "metric"])
    sel = res.xs("selectivity", level="metric")["value"]
    acc_all = res.xs("accuracy", level="metric")["value"]
    ctrl = res.xs("control_accuracy", level="metric")["value"]
    np.testing.assert_allclose(sel, acc_all - ctrl, atol=2e-8)  # the tables: 8 digits
    # Phrase split: test instructions are unseen, so their random labels cannot be learned.
    majority = res.xs("chance_majority", level="metric")["value"]
    assert (ctrl <= majority + 0.15).all()


def test_control_labels_are_a_fixed_random_relabelling_of_instructions(planted):
    index = planted.index()
    y = index["affordance_id"].to_numpy()
    c = control_labels(index, y, seed=41)
    per_instruction = pd.Series(c).groupby(index["instruction_id"]).nunique()
    assert (per_instruction == 1).all()
    first = index.drop_duplicates("instruction_id").index
    assert sorted(c[first]) == sorted(y[first])  # same label frequencies over instructions
    assert np.mean(c == y) < 0.6
    assert not np.array_equal(c, control_labels(index, y, seed=42))


def test_bootstrap_interval_matches_scipy():
    rng = np.random.default_rng(0)
    d = rng.choice([-1.0, 0.0, 0.0, 1.0, 1.0], size=300)
    low, high = paired_bootstrap_ci([d[None]], 4000, np.random.default_rng(1))
    ref = sps.bootstrap(
        (d,), np.mean, n_resamples=4000, method="percentile", random_state=np.random.default_rng(2)
    ).confidence_interval
    assert low[0] == pytest.approx(ref.low, abs=0.01)
    assert high[0] == pytest.approx(ref.high, abs=0.01)


def test_permutation_pvalue_matches_the_exact_sign_flip_test():
    d = np.array([1.0, 1.0, 0.0, 1.0, -1.0, 1.0, 1.0, 0.0, 1.0, 1.0, -1.0, 1.0])
    exact = np.mean(
        [
            abs(np.mean(d * s)) >= abs(d.mean()) - 1e-12
            for s in itertools.product([-1, 1], repeat=len(d))
        ]
    )
    ref = sps.permutation_test((d,), np.mean, permutation_type="samples", n_resamples=np.inf).pvalue
    assert exact == pytest.approx(ref)
    p = paired_permutation_pvalue([d[None]], 20000, np.random.default_rng(0))
    assert p[0] == pytest.approx(exact, abs=0.01)


def test_parse_layers():
    assert parse_layers("all", 5) == [0, 1, 2, 3, 4]
    assert parse_layers("last", 5) == [4]
    assert parse_layers("3,0,3", 5) == [0, 3]
    assert parse_layers("1:3", 5) == [1, 2, 3]
    with pytest.raises(ValueError, match="layer 5 is out of range.*0..4"):
        parse_layers("0,5", 5)
    with pytest.raises(ValueError, match="empty layer range"):
        parse_layers("3:1", 5)
    with pytest.raises(ValueError, match="bad layer spec"):
        parse_layers("top", 5)


def test_mixed_stores_are_refused(store_a, tmp_path, planted):
    config = SweepConfig(seeds=(41,), layers="1")
    other_prompts = planted.store(tmp_path / "p", model="B", prompt_set_hash="p2")
    with pytest.raises(ValueError, match="different prompt sets"):
        sweep([store_a, other_prompts], None, config, progress=False)
    other_images = planted.store(tmp_path / "i", model="C", image_set_hash="i2")
    with pytest.raises(ValueError, match="different image sets"):
        sweep([store_a, other_images], None, config, progress=False)
    same_model = planted.store(tmp_path / "m", model="A")
    with pytest.raises(ValueError, match="both of model 'A'"):
        sweep([store_a, same_model], None, config, progress=False)


def test_bad_states_layers_and_splits_are_refused(store_a, tmp_path, planted):
    index = planted.index()
    bad = planted.states(index, {}, 0)
    bad[7, 2, 3] = np.nan
    info = dict(model="nan", prompt_set_hash="p1", image_set_hash="i1")
    save_store(tmp_path / "nan", info, index, {"full": bad})
    with pytest.raises(ValueError, match=r"full.safetensors has NaN or infinite.*layer 2"):
        sweep([tmp_path / "nan"], None, SweepConfig(seeds=(41,)), progress=False)
    bad[7, 2, 3] = np.inf
    save_store(tmp_path / "inf", info, index, {"full": bad})
    with pytest.raises(ValueError, match="NaN or infinite"):
        sweep([tmp_path / "inf"], None, SweepConfig(seeds=(41,)), progress=False)
    # Huge but finite states (their squares overflow float32) are read as they are and probed.
    bad[:, 2, :] = 3e38
    bad[::2, 2, 0] = -3e38
    save_store(tmp_path / "huge", info, index, {"full": bad})
    X = _load_layers(open_store(tmp_path / "huge"), "full", [0, 2, 4])
    np.testing.assert_array_equal(X.numpy(), bad[:, [0, 2, 4]].transpose(1, 0, 2))
    config = SweepConfig(seeds=(41,), layers="2", probes=("linear",))
    huge = sweep([tmp_path / "huge"], None, config, progress=False).results.set_index("metric")
    # Only feature 0 varies, and not with the label: the probe falls back to the majority class.
    assert huge.loc["accuracy", "value"] == pytest.approx(huge.loc["chance_majority", "value"])
    # One huge value among ordinary ones (on a test row, outside the frame's sample) overflows
    # float32 once standardised: refused, by name.
    bad = planted.states(index, {}, 0)
    bad[np.flatnonzero(split_samples(index, 41, "phrase")[1])[0], 2, 3] = 3e38
    save_store(tmp_path / "spike", info, index, {"full": bad})
    with pytest.raises(ValueError, match=r"spike/full.safetensors has states too large .* layer 2"):
        sweep([tmp_path / "spike"], None, config, progress=False)
    with pytest.raises(ValueError, match="layer 9 is out of range"):
        sweep([store_a], None, SweepConfig(layers="9"), progress=False)
    # Keep, for the two support pairs, only the phrasings seed 41 holds out: no training rows.
    held = held_out_phrasings(41)
    index = planted.index(keep=lambda o, a, k: a != "support" or k in held[(o, a)])
    save_store(tmp_path / "split", info, index, {"full": planted.states(index, {}, 0)})
    with pytest.raises(ValueError, match="support.*without training samples"):
        sweep([tmp_path / "split"], None, SweepConfig(seeds=(41,)), progress=False)


def test_macro_f1_is_sklearns():
    rng = np.random.default_rng(3)
    for _ in range(20):
        y = rng.integers(0, 7, 60)
        p = np.where(rng.random(60) < 0.5, y, rng.integers(0, 6, 60))
        assert macro_f1(y, p) == pytest.approx(f1_score(y, p, average="macro", zero_division=0))


PSI0_HE = {"name": "psi0-he",
           "ops": ["v2.Resize(size=(240, 320), interpolation=InterpolationMode.NEAREST)"]}
NATIVE = {"name": "native", "ops": []}
EXTRACTION = dict(pooling="last", dtype="float32", model_dtype="float32",
                  prompt_format="chat-template", layer_convention="hidden_states: 0 = embeddings",
                  instruction_transform="lower-cased")


def test_stores_extracted_differently_are_refused_by_field_unless_allowed(tmp_path, planted,
                                                                          capsys):
    """The registry defaults (psi0: psi0-he, qwen3-vl-2b: native) give stores of the same
    prompts and images whose states differ for another reason than the model: refused in one
    line naming the stores, the field and the values; with --allow-mixed the difference is
    recorded in run.json. ``240x320`` is ``psi0-he`` (the same ops)."""
    config = SweepConfig(seeds=(41,), layers="1", bootstrap=0, permutations=0)
    psi0 = planted.store(tmp_path / "psi0", model="psi0", image_transform=PSI0_HE, **EXTRACTION)
    qwen = planted.store(tmp_path / "qwen", model="qwen", image_transform=NATIVE, **EXTRACTION)
    with pytest.raises(ValueError) as error:
        sweep([psi0, qwen], None, config, progress=False)
    message = str(error.value)
    assert "\n" not in message and "--allow-mixed" in message
    assert (f"image_transform: psi0-he ({PSI0_HE['ops'][0]}) in {psi0.path} (psi0); native "
            f"(no ops) in {qwen.path} (qwen)") in message
    for field, value in (("pooling", "mean"), ("dtype", "float16"), ("model_dtype", "bfloat16"),
                         ("prompt_format", "plain"), ("layer_convention", "another"),
                         ("instruction_transform", "as written"),
                         ("templates", {"full": "<image>{instruction}"})):
        other = planted.store(tmp_path / field, model=field,
                              **{**EXTRACTION, "image_transform": PSI0_HE, field: value})
        with pytest.raises(ValueError, match=rf"extracted differently.*: {field}(\[full\])?: "):
            sweep([psi0, other], None, config, progress=False)
    same = planted.store(tmp_path / "same", model="same", **EXTRACTION,
                         image_transform={**PSI0_HE, "name": "240x320"})
    assert sweep([psi0, same], None, config, progress=False).runs[0]["mixed_extraction"] == []

    mixed = sweep([psi0, qwen], None, dataclasses.replace(config, allow_mixed=True),
                  progress=False)
    assert mixed.runs[0]["mixed_extraction"] == [message.split("changes their states: ")[1]
                                                 .split("; extract them")[0]]
    assert mixed.runs[0]["stores"][1]["extraction"]["image_transform"] == NATIVE
    argv = ["sweep", "--store", str(psi0.path), "--store", str(qwen.path), "--seeds", "41",
            "--layers", "1", "--bootstrap", "0", "--permutations", "0"]
    assert main([*argv, "--out", str(tmp_path / "refused")]) == 2
    assert "image_transform: psi0-he" in capsys.readouterr().err
    assert main([*argv, "--out", str(tmp_path / "allowed"), "--allow-mixed"]) == 0


def test_a_text_only_store_is_not_compared(tmp_path, planted):
    """The text-only baseline (instruction_only alone) has its own pooling by design."""
    vla = planted.store(tmp_path / "vla", model="vla", image_transform=PSI0_HE, **EXTRACTION)
    index = planted.index()
    states = {"instruction_only": planted.states(index, {1: planted.IDENTITY}, 9)}
    manifest = dict(model="encoder", prompt_set_hash="p1", image_set_hash="i1", num_layers=5,
                    pooling="mean", prompt_format="plain", layer_convention="encoder")
    text = save_store(tmp_path / "encoder", manifest, index, states)
    config = SweepConfig(seeds=(41,), layers="1", bootstrap=0, permutations=0)
    assert sweep([vla, text], None, config, progress=False).runs[0]["mixed_extraction"] == []


def test_the_image_only_ceiling_is_the_per_image_majority_of_the_test_rows(planted):
    """Under the phrase split an image_only probe sees one state per image, so it can at best
    answer each image's most frequent test affordance: exactly 17 x 12 / 408 = 50% on the
    paper's set (340 instructions x 4 images), whatever the seed; a hand count on a small set."""
    paper = planted.index(n_images=4)
    for seed in (0, 41, 42, 43):
        train, test = split_samples(paper, seed, "phrase")
        assert int(test.sum()) == 408
        assert image_only_ceiling(paper, test) == 0.5
    rows = [("mug_0", 1, True), ("mug_0", 1, True), ("mug_0", 1, True), ("mug_0", 4, True),
            ("mug_0", 4, False), ("mug_1", 1, True), ("mug_1", 4, True), ("mug_1", 4, True),
            ("knife_0", 2, True), ("knife_0", 2, True), ("knife_0", 1, False)]
    made_up = pd.DataFrame(rows, columns=["image_path", "affordance_id", "test"])
    # mug_0: 3 grasp of 4 test rows; mug_1: 2 contain of 3; knife_0: 2 cut of 2 -> 7 of 9
    assert image_only_ceiling(made_up, made_up["test"].to_numpy()) == pytest.approx(7 / 9)
    with pytest.raises(ValueError, match="no test rows"):
        image_only_ceiling(made_up, np.zeros(len(made_up), dtype=bool))


def test_the_sweep_records_the_image_only_ceiling_of_its_split(swept):
    result, _ = swept
    record = result.runs[0]["image_only_ceiling"]
    assert record["by_seed"] == {"41": 0.5, "42": 0.5} and "most frequent" in record["rule"]


@pytest.mark.parametrize(("flags", "named", "fix"), [
    (["--mlp-hidden", "8"], "--mlp-hidden", "add mlp to --probes"),
    (["--mlp-layers", "last"], "--mlp-layers", "add mlp to --probes"),
    (["--probes", "mlp", "--linear-c", "1.0"], "--linear-c", "add linear to --probes"),
])
def test_a_flag_of_a_probe_the_sweep_does_not_fit_is_refused_by_name(store_a, tmp_path, capsys,
                                                                     flags, named, fix):
    out = tmp_path / "sweep"
    assert main(["sweep", "--store", str(store_a.path), "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"probe sweep: error: {named} is a setting of "), err
    assert fix in err[0] and not out.exists()


def test_the_sweep_and_the_router_fit_where_auto_says_by_default(capsys):
    for command in ("sweep", "router"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        shown = " ".join(capsys.readouterr().out.split())
        assert "--device auto|cpu|cuda[:N]" in shown
        assert "else CPU (default: auto)" in shown, command
    assert SweepConfig().device == "auto"
