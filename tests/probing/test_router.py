"""The router: fitted on planted stores, saved and loaded it reproduces the fit exactly and its
recorded accuracy is scikit-learn's on the same split; ``best`` picks the planted layer (ties to
the lower) on validation phrasings carved from the training phrasings, blind to the test rows; a
VLA other than the store's is refused by name; a router set by hand routes as set.
The early exit: a query's state equals a plain Hugging Face forward's ``hidden_states[layer]``
(and the store's row for a store sample), and the layers after the router's never run."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re

import numpy as np
import pytest
import torch
from sklearn.metrics import accuracy_score

from affprobe.config import add_config_arguments, config_fields
from affprobe.errors import CorruptFileError
from affprobe.taxonomy import AFFORDANCE_IDS, AFFORDANCES
from probing.cli import main
from probing.config import RouterConfig, SweepConfig
from probing.extract.early_exit import decoder_stack
from probing.layer_sweep import sweep
from probing.router import (
    ModelMismatchError,
    Router,
    fit_router,
    load_router,
    query_states,
    save_router,
)
from probing.samples import render_prompt
from probing.store import save_store
from prompts.splits import split_samples

TOLERANCE = 1e-5  # relative: max |ours - reference| / max |reference| per query
FINGERPRINTS = dict(config_hash="config-of-A", weights_fingerprint="sha256:weights-of-A",
                    pooling="last")


def relative_error(ours: np.ndarray, reference: np.ndarray) -> float:
    return float((np.abs(ours - reference).max(-1) / np.abs(reference).max(-1)).max())


@pytest.fixture(scope="module")
def planted_a(tmp_path_factory, planted):
    """A store of "VLA A": the affordance planted in ``full`` at layers 2 and 3 (equally well)."""
    ids = planted.IDENTITY
    return planted.store(tmp_path_factory.mktemp("a") / "store", full={2: ids, 3: ids},
                         **FINGERPRINTS)


@pytest.fixture(scope="module")
def sweep_a(tmp_path_factory, planted_a):
    """A ``probe run``-style folder holding the sweep of ``planted_a`` in ``sweep/``."""
    run = tmp_path_factory.mktemp("run")
    config = SweepConfig(seeds=(41, 42), bootstrap=0, permutations=0)
    sweep([planted_a], run / "sweep", config, progress=False)
    return run


def test_a_router_set_by_hand_routes_exactly_as_set(tmp_path):
    """W a scaled permutation, no standardisation: state e_j goes to the class whose row of W
    holds j, with the softmax of the logits W e_j (computed here by hand)."""
    K = len(AFFORDANCES)
    perm = np.roll(np.arange(K), 2)  # class k reads feature perm[k]
    W = np.zeros((K, K))
    W[np.arange(K), perm] = 4.0
    router = Router(classes=AFFORDANCES, class_ids=[AFFORDANCE_IDS[a] for a in AFFORDANCES],
                    layer=3, pooling="last", image_transform="native", model="hand",
                    config_hash="c", weights_fingerprint="w", probe="linear", accuracy=1.0,
                    seed=42, weights={"coef": W, "intercept": np.zeros(K)})
    states = np.eye(K)
    expected = np.full((K, K), 1.0 / (np.e**4 + K - 1))
    for j in range(K):
        expected[j, np.flatnonzero(perm == j)[0]] = np.e**4 / (np.e**4 + K - 1)
    np.testing.assert_allclose(router.predict_proba(states), expected, rtol=1e-12)
    routed = [np.flatnonzero(perm == j)[0] for j in range(K)]
    assert router.predict(states).tolist() == [router.class_ids[k] for k in routed]

    def routed_ids(r: Router) -> list[int]:
        return [r.class_ids[k] for k in routed]

    again = load_router(save_router(router, tmp_path / "hand"))
    assert np.array_equal(again.predict_proba(states), router.predict_proba(states))
    assert json.loads((tmp_path / "hand" / "run.json").read_text())["kind"] == "probe router"
    with pytest.raises(ValueError, match=r"intercept has shape \(6,\); expected \(7,\)"):
        dataclasses.replace(router, weights={"coef": W, "intercept": np.zeros(K - 1)})
    with pytest.raises(ValueError, match=r"class names .* or ids .* repeat"):
        dataclasses.replace(router, classes=("cut", *AFFORDANCES[1:]))
    assert router.routes_affordances
    own = dataclasses.replace(router, classes=tuple(f"scene {k}" for k in range(K)))
    assert not own.routes_affordances and own.predict(states).tolist() == routed_ids(router)


def test_a_saved_router_reproduces_the_fit_and_its_accuracy_is_sklearns(tmp_path, planted_a):
    router = fit_router(planted_a, tmp_path / "router", RouterConfig(layer="2", seed=43))
    states = planted_a.states("full")[:, 2]
    loaded = load_router(tmp_path / "router")
    assert np.array_equal(loaded.predict_proba(states), router.predict_proba(states))
    assert (loaded.classes, loaded.class_ids) == (AFFORDANCES, tuple(range(1, 8)))
    assert (loaded.layer, loaded.seed, loaded.probe, loaded.pooling) == (2, 43, "linear", "last")
    assert loaded.weights_fingerprint == FINGERPRINTS["weights_fingerprint"]
    assert loaded.config_hash == FINGERPRINTS["config_hash"]

    train, test = split_samples(planted_a.index, 43, "phrase")
    labels = planted_a.index["affordance_id"].to_numpy()
    predicted = np.asarray(loaded.class_ids)[loaded.predict_proba(states[test]).argmax(1)]
    assert loaded.accuracy == accuracy_score(labels[test], predicted) > 0.95
    assert loaded.details["split"] == {"kind": "phrase", "seed": 43,
                                       "n_train": int(train.sum()), "n_test": int(test.sum())}
    np.testing.assert_allclose(loaded.mean, states[train].mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(loaded.scale, states[train].std(0), rtol=1e-4)

    record = json.loads((tmp_path / "router" / "run.json").read_text())
    assert record["kind"] == "probe router" and record["config"]["seed"] == 43
    weights = tmp_path / "router" / "weights.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CorruptFileError, match=r"weights.safetensors: its SHA-256 differs"):
        load_router(tmp_path / "router")


@pytest.mark.slow
def test_an_mlp_router_reloads_to_the_same_probabilities(tmp_path, planted_a, fast_mlp):
    config = RouterConfig(layer="3", probe="mlp", mlp=fast_mlp)
    router = fit_router(planted_a, tmp_path / "mlp", config)
    states = planted_a.states("full")[:, 3]
    loaded = load_router(tmp_path / "mlp")
    assert np.array_equal(loaded.predict_proba(states), router.predict_proba(states))
    assert loaded.settings["hidden"] == fast_mlp.hidden and loaded.accuracy > 0.9


@pytest.mark.slow
def test_best_picks_the_planted_layer_with_ties_to_the_lower(tmp_path, planted_a):
    router = fit_router(planted_a, tmp_path / "best", RouterConfig(layer="best"))
    assert router.layer == 2
    recorded = json.loads((tmp_path / "best" / "router.json").read_text())["layer_choice"]
    by_layer = {int(k): v for k, v in recorded["validation_accuracy_by_layer"].items()}
    assert by_layer[2] == by_layer[3] == 1.0 > max(by_layer[0], by_layer[1], by_layer[4])
    assert recorded["layer"] == 2 and "ties to the lower layer" in recorded["rule"]
    validation = recorded["validation"]
    assert validation["seeds"] == [1, 2, 3] and validation["phrasings_per_pair"] == 2
    assert validation["training_phrasings_per_pair"] == 7
    assert validation["n_validation"] == [34 * 2 * 2] * 3  # 2 phrasings x 2 images per pair
    assert recorded["summary"] == (
        "layer 2 chosen on validation phrasings (2 of each pair's 7 training phrasings, seeds "
        f"1, 2, 3); accuracy {router.accuracy:.3f} on the test phrasings (seed 42), unseen by "
        "the choice")
    given = fit_router(planted_a, tmp_path / "given", RouterConfig(layer="3"))
    assert given.details["layer_choice"]["summary"] == (
        f"layer 3 given (--layer); accuracy {given.accuracy:.3f} on the test phrasings (seed 42)")


@pytest.mark.slow
def test_the_layer_is_chosen_without_the_test_phrasings(tmp_path, planted):
    """Scramble every layer of the seed's test rows: the choice and its validation accuracies
    stay exactly the same, only the router's test accuracy falls. (Chosen on the test
    phrasings, as a sweep's accuracies are, layer 2 would lose to layer 3 here.)"""
    ids = planted.IDENTITY
    clean = planted.store(tmp_path / "clean", full={2: ids, 3: ids}, **FINGERPRINTS)
    states = {c: clean.states(c) for c in clean.conditions}
    _, test = split_samples(clean.index, 42, "phrase")
    rng = np.random.default_rng(0)
    states["full"][test, 2] = rng.normal(size=states["full"][test, 2].shape)  # layer 2 only
    manifest = {k: v for k, v in clean.manifest.items() if k not in ("files", "conditions")}
    scrambled = save_store(tmp_path / "scrambled", manifest, clean.index, states)
    a = fit_router(clean, tmp_path / "a", RouterConfig(layer="best"))
    b = fit_router(scrambled, tmp_path / "b", RouterConfig(layer="best"))
    choice_a, choice_b = (r.details["layer_choice"] for r in (a, b))
    assert a.layer == b.layer == 2
    assert choice_a["validation_accuracy_by_layer"] == choice_b["validation_accuracy_by_layer"]
    assert a.accuracy == 1.0 > 0.5 > b.accuracy


@pytest.mark.slow
def test_probe_router_command_and_its_one_line_errors(tmp_path, planted_a, sweep_a, capsys):
    leaves = add_config_arguments(argparse.ArgumentParser(), RouterConfig).leaves
    assert {leaf.path for leaf in leaves} == set(config_fields(RouterConfig))
    assert main(["router", "--store", str(planted_a.path), "--layer", "best",
                 "--out", str(tmp_path / "r"), "--linear-c", "0.5"]) == 0
    printed = capsys.readouterr().out
    assert "at layer 2" in printed and "chosen on validation phrasings" in printed
    assert load_router(tmp_path / "r").settings["C"] == 0.5

    for flags, message in (
        (["--layer", "best", "--sweep", str(sweep_a)], "--sweep is no longer read: --layer "
         "best chooses the layer on validation phrasings"),
        (["--layer", "best", "--validation-phrasings", "7"],
         r"pair \('.*', '.*'\) has 7 training phrasing\(s\); holding out 7"),
        (["--layer", "best", "--validation-seeds", "1,1"], "validation seeds must be distinct"),
        (["--layer", "5"], "layer 5 is out of range: store .* has hidden states 0..4"),
    ):
        out = tmp_path / "bad"
        assert main(["router", "--store", str(planted_a.path), "--out", str(out), *flags]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert re.search(message, err[-1]), err
        assert not out.exists()
    with pytest.raises(SystemExit) as exit_code:
        main(["router", "--store", str(planted_a.path), "--out", str(out), "--layer", "two"])
    assert exit_code.value.code == 2 and not out.exists()
    assert "bad router layer 'two'" in capsys.readouterr().err
    assert main(["router", "--store", str(planted_a.path), "--layer", "1",
                 "--out", str(sweep_a / "sweep")]) == 2
    assert "was made by `probe sweep`" in capsys.readouterr().err


@pytest.mark.slow
def test_a_router_refuses_a_vla_other_than_its_stores(tmp_path, planted_a, tiny_loaded):
    router = fit_router(planted_a, tmp_path / "router", RouterConfig(layer="2"))
    with pytest.raises(ModelMismatchError) as err:
        load_router(tmp_path / "router").check_model(tiny_loaded)
    message = str(err.value)
    assert "\n" not in message and str(tmp_path / "router") in message
    assert FINGERPRINTS["weights_fingerprint"] in message
    assert tiny_loaded.weights_fingerprint in message and "probe router" in message
    same = dataclasses.replace(router, config_hash=tiny_loaded.config_hash,
                               weights_fingerprint=tiny_loaded.weights_fingerprint)
    same.check_model(tiny_loaded)
    with pytest.raises(ModelMismatchError, match="its config hash differs"):
        dataclasses.replace(same, config_hash="another").check_model(tiny_loaded)


# --- The early exit -----------------------------------------------------------------------


def reference_states(loaded, image, text) -> np.ndarray:
    """``[L+1, d]``: the last token of every ``hidden_states`` entry of one plain forward (batch
    1, unpadded, the processor's inputs, ``output_hidden_states=True``)."""
    from PIL import Image

    condition = "instruction_only" if image is None else "full" if text else "image_only"
    kwargs = {} if image is None else {"images": [Image.open(image).convert("RGB")]}
    inputs = loaded.processor(text=[render_prompt(loaded.processor, condition, text)],
                              return_tensors="pt", **kwargs)
    with torch.no_grad():
        hidden = loaded.model(**inputs, output_hidden_states=True).hidden_states
    return torch.stack([h[0, -1] for h in hidden]).numpy()


@pytest.mark.slow
def test_the_early_exit_state_is_the_full_forwards_and_the_stores(
    tiny_loaded, tiny_store, one_torch_thread
):
    index = tiny_store.index
    rows = [0, 3, 4]  # three instructions of two objects, each with its image
    queries = {
        "full": [(index["image_path"][r], index["instruction"][r]) for r in rows],
        "instruction_only": [(None, index["instruction"][r]) for r in rows],
        "image_only": [(index["image_path"][r], None) for r in rows],
    }
    for condition, batch in queries.items():
        reference = np.stack([reference_states(tiny_loaded, *q) for q in batch])
        stored = tiny_store.states(condition)[rows]
        for layer in range(tiny_loaded.num_layers):
            ours = query_states(tiny_loaded, batch, layer, image_transform="native", batch_size=2)
            assert relative_error(ours, reference[:, layer]) <= TOLERANCE, (condition, layer)
            assert relative_error(ours, stored[:, layer]) <= TOLERANCE, (condition, layer)


@pytest.mark.slow
@pytest.mark.parametrize("layer", [0, 2, 4])
def test_the_layers_after_the_routers_never_run(tiny_loaded, tiny_images, layer):
    model = tiny_loaded.model
    stack = decoder_stack(model)
    modules = [*stack.layers, stack.norm, model.lm_head]
    calls = [0] * len(modules)
    handles = [m.register_forward_hook(lambda *_, k=k: calls.__setitem__(k, calls[k] + 1))
               for k, m in enumerate(modules)]
    image = tiny_images["mug"][0]
    try:
        query_states(tiny_loaded, [(image, "Bring me a hot drink."), (None, "Fetch the mug."),
                                   (image, None)], layer, image_transform="native",
                     batch_size=8)
    finally:
        for handle in handles:
            handle.remove()
    n_layers = len(stack.layers)
    ran = [2] * min(layer, n_layers) + [0] * (n_layers - min(layer, n_layers))
    norm = 2 if layer == n_layers else 0  # two batches: with and without an image
    assert calls == [*ran, norm, 0]


@pytest.mark.slow
@pytest.mark.parametrize("family, pool", [("qwen2_vl", "last"), ("gpt2", "last"),
                                          ("bert", "mean")])
def test_the_early_exit_on_the_generic_path(family, pool, family_model, family_set,
                                            one_torch_thread):
    """A VLM (Qwen2-VL), a causal LM with its norm named ``ln_f`` (GPT-2) and an encoder without
    a final norm (BERT, right padding, mean pooling) against a plain forward of the processor's
    (or tokenizer's) own inputs."""
    from probing.models import load_model

    instructions, images = family_set
    loaded = load_model(str(family_model(family)), dtype="float32", device="cpu")
    texts = [i.text for i in instructions[:3]]
    queries = [(None, t) for t in texts]
    if family == "qwen2_vl":
        queries += [(images["bowl"][0], texts[0]), (images["knife"][0], None)]
    reference = []
    for image, text in queries:
        if family == "qwen2_vl":
            content = [] if image is None else [{"type": "image", "path": str(image)}]
            content += [] if text is None else [{"type": "text", "text": text.lower()}]
            inputs = loaded.processor.apply_chat_template(
                [{"role": "user", "content": content}], add_generation_prompt=True,
                tokenize=True, return_dict=True, return_tensors="pt")
        else:
            inputs = loaded.tokenizer(text.lower(), return_tensors="pt")
        with torch.no_grad():
            hidden = loaded.model(**inputs, output_hidden_states=True).hidden_states
        reference.append([h[0, -1] if pool == "last" else h[0].mean(0) for h in hidden])
    for layer in range(loaded.num_layers):
        ours = query_states(loaded, queries, layer, pool=pool, image_transform="native",
                            batch_size=4)
        expected = np.stack([r[layer].numpy() for r in reference])
        assert relative_error(ours, expected) <= TOLERANCE, (family, layer)


def test_a_finished_router_is_replaced_only_with_overwrite(tmp_path, planted_a, capsys):
    out = tmp_path / "router"
    argv = ["router", "--store", str(planted_a.path), "--layer", "2", "--out", str(out)]
    assert main(argv) == 0
    weights = (out / "weights.safetensors").read_bytes()
    capsys.readouterr()
    assert main([*argv, "--linear-c", "0.01"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{out} already holds the outputs of a `probe router` run" in err[0]
    assert "--overwrite" in err[0]
    assert (out / "weights.safetensors").read_bytes() == weights
    assert main([*argv, "--linear-c", "0.01", "--overwrite"]) == 0
    assert load_router(out).settings["C"] == 0.01
    assert (out / "weights.safetensors").read_bytes() != weights
    assert main([*argv, "--overwrite"]) == 0  # the first settings again: the first bytes
    assert (out / "weights.safetensors").read_bytes() == weights


@pytest.mark.parametrize(("flags", "named", "why"), [
    (["--probe", "mlp", "--linear-c", "2"], "--linear-c", "--probe mlp"),
    (["--probe", "mlp", "--linear-c", "1.0"], "--linear-c", "--probe mlp"),  # the default value
    (["--mlp-hidden", "8"], "--mlp-hidden", "--probe linear"),
    (["--no-linear-bf16-warmup", "--probe", "mlp"], "--linear-bf16-warmup", "--probe mlp"),
    (["--layer", "2", "--validation-seeds", "4,5"], "--validation-seeds", "--layer is 2"),
])
def test_a_flag_the_router_does_not_use_is_refused_by_name(tmp_path, planted_a, capsys, flags,
                                                           named, why):
    out = tmp_path / "router"
    argv = ["router", "--store", str(planted_a.path), "--out", str(out), "--layer", "best"]
    assert main([*argv, *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("probe router: error: "), err
    assert named in err[0] and why in err[0], err
    assert not out.exists()


def test_a_bad_router_layer_is_one_line(tmp_path, planted_a, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["router", "--store", str(planted_a.path), "--out", str(tmp_path / "r"),
              "--layer", "-1"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad router layer '-1'" in err[0], err
    assert err[0].endswith("(see probe router --help)") and not (tmp_path / "r").exists()


def test_a_missing_store_says_which_command_makes_it(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a fresh clone: nothing under reports/demo
    for store, maker in (("reports/demo/stores/tiny", "`probe demo` makes it"),
                         ("runs/psi0", "make one with `probe extract --out runs/psi0`")):
        assert main(["router", "--store", store, "--layer", "best", "--out", "r"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"no activation store at {store}; {maker}" in err[0], err
    assert not (tmp_path / "r").exists()
