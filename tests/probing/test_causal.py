"""``probe causal``: each test checks against a reference outside the package's own code.

1. LEACE inside the forward pass: the erased run's states at ``l`` are ``concept-erasure``'s own
   eraser (fitted here on the store's training rows) applied to the stored states; a
   scikit-learn ``LogisticRegression`` on them is at the majority-class rate on those rows (the
   LEACE guarantee); every state before ``l`` is the store's.
2. A planted network whose logits read a known direction at ``l`` gives a KL far above the
   random-subspace control; one that never reads layer ``l`` gives 0, inside the control's
   interval ([0, 0]); one that reads only directions carrying no label gives a KL below it.
3. Patching a sample with its own state changes nothing; patching another sample's state at the
   last layer gives that sample's next-token distribution, as a plain Hugging Face forward
   computes it (fast path and generic path).
4. ``probe causal`` end to end on the tiny model: every record of ``causal.csv``, the store's
   probe rows equal to ``probe sweep``'s accuracies, the report, the resume (a copy of the store
   elsewhere resumes; a store with other contents is refused).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
import torch
from concept_erasure import LeaceFitter
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from probing.causality.config import CausalConfig
from probing.causality.erasure import eraser_rank, fit_eraser, random_erasers
from probing.causality.forward import Runner
from probing.causality.intervene import Erase, Patch, edited
from probing.causality.outputs import COLUMNS, read_table
from probing.causality.readouts import interval, log_probs, next_token_shift
from probing.causality.run import causal
from probing.cli import main
from probing.extract.early_exit import DecoderStack
from probing.layer_sweep import make_splits
from probing.store import open_store
from probing.transforms import PRESETS
from prompts import load_instructions
from tests.doctest_fixtures_probing import random_images

#: Two objects with 5 pairs (grasp, cut, contain, wrap-grasp), all 10 phrasings, one image each:
#: 50 samples, 35 training and 15 test rows per seed, 4 classes (LEACE rank 3).
OBJECTS = ("knife", "mug")
#: States computed in another batch, or through an eraser, agree to this (float32, relative to
#: the largest entry).
TOLERANCE = 1e-5


def relative_error(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


@pytest.fixture(scope="module")
def causal_set(tmp_path_factory):
    images = random_images(tmp_path_factory.mktemp("causal-images"), categories=OBJECTS)
    return [i for i in load_instructions() if i.object in OBJECTS], images


@pytest.fixture(scope="module")
def causal_store(tmp_path_factory, tiny_model_dir, causal_set):
    from probing.config import ExtractConfig
    from probing.extract import extract_store

    instructions, images = causal_set
    out = tmp_path_factory.mktemp("causal-store") / "tiny"
    config = ExtractConfig(model=str(tiny_model_dir), out=str(out), conditions=("full",),
                           dtype="float32", device="cpu")
    return extract_store(config, instructions=instructions, images=images, progress=False)


@pytest.fixture(scope="module")
def qwen2_vl_store(tmp_path_factory, family_model, causal_set):
    """The same samples through a tiny Qwen2-VL: the generic extraction path."""
    from probing.config import ExtractConfig
    from probing.extract import extract_store

    instructions, images = causal_set
    out = tmp_path_factory.mktemp("causal-store") / "qwen2_vl"
    config = ExtractConfig(model=str(family_model("qwen2_vl")), out=str(out),
                           conditions=("full",), dtype="float32", device="cpu")
    return extract_store(config, instructions=instructions, images=images, progress=False)


@pytest.fixture(scope="module")
def gpt2_store(tmp_path_factory, family_model, causal_set):
    """A text-only decoder on ``instruction_only``, two images per object: two rows share each
    model input."""
    from probing.config import ExtractConfig
    from probing.extract import extract_store

    instructions, _ = causal_set
    images = random_images(tmp_path_factory.mktemp("causal-images-2"), categories=OBJECTS,
                           sizes=((48, 64), (30, 60)))
    out = tmp_path_factory.mktemp("causal-store") / "gpt2"
    config = ExtractConfig(model=str(family_model("gpt2")), out=str(out), dtype="float32",
                           device="cpu")
    return extract_store(config, instructions=instructions, images=images, progress=False)


def _split(store, seed):
    ids = store.index["affordance_id"].to_numpy()
    classes = np.unique(ids)
    train, test = make_splits(store.index, [seed], "phrase", classes)
    return np.searchsorted(classes, ids), train[0], test[0], len(classes)


# --- 1. LEACE inside the forward pass -------------------------------------------------------


@pytest.mark.parametrize(("store", "layer", "positions"), [
    ("causal_store", 1, "last"), ("causal_store", 2, "last"), ("causal_store", 4, "last"),
    ("causal_store", 2, "prompt"), ("qwen2_vl_store", 2, "last"),
    ("qwen2_vl_store", 1, "prompt"), ("gpt2_store", 2, "last")])
def test_leace_in_the_forward_is_the_packages_eraser_and_guards_the_label(
        request, tmp_path, store, layer, positions, one_torch_thread):
    causal_store = request.getfixturevalue(store)
    last = causal_store.manifest["num_layers"] - 1
    condition = causal_store.conditions[0]
    config = CausalConfig(store=str(causal_store.path), layers=str(layer), seeds=(41,),
                          controls=1, methods=("leace",), positions=positions, refit=False,
                          save_states=True, device="cpu", condition=condition)
    causal(config, tmp_path / "out", progress=False)
    erased = open_store(tmp_path / "out" / "states" / f"leace-layer{layer}-seed41")
    assert erased.manifest["intervention"]["layer"] == layer
    after, stored = erased.states(condition), causal_store.states(condition)
    y, train, _, n_classes = _split(causal_store, 41)

    # the reference eraser: concept-erasure itself, on the store's training rows at the layer
    x = torch.from_numpy(stored[train, layer]).double()
    z = torch.nn.functional.one_hot(torch.from_numpy(y[train]), n_classes).double()
    reference = LeaceFitter.fit(x, z, shrinkage=True, constrain_cov_trace=False).eraser
    expected = reference(torch.from_numpy(stored[:, layer]).double()).numpy()
    assert relative_error(after[:, layer], expected) <= TOLERANCE

    # the LEACE guarantee on the rows it was fitted on: a linear classifier (standardised
    # features: an affine map keeps the class means equal) does no better than the majority
    # class (within one row); on the unerased states it does much better
    majority = np.bincount(y[train]).max() / train.sum()

    def train_accuracy(states):
        probe = make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=5000))
        fit = probe.fit(states[train], y[train])
        return fit.score(states[train], y[train])

    assert train_accuracy(after[:, layer]) <= majority + 1 / train.sum()
    assert train_accuracy(stored[:, layer]) >= majority + 0.2

    # before the layer nothing changed; after it (the last token) something did
    assert np.abs(after[:, :layer] - stored[:, :layer]).max(initial=0.0) <= 1e-6
    if layer < last:
        assert np.abs(after[:, layer + 1:] - stored[:, layer + 1:]).max() > 1e-4


def test_an_edit_of_the_embeddings_replaces_the_first_layers_input():
    net = Planted(read=torch.eye(4, dtype=torch.float64))
    stack = DecoderStack(layers=net.layers, norm=None, name="planted")
    x = torch.randn(3, 2, 4, dtype=torch.float64)
    with edited(stack, 0, lambda h: 2 * h):
        doubled = net(x)
    assert torch.equal(doubled, 2 * x[:, -1])  # the identity layers carry the doubled input
    with edited(stack, 3, lambda h: h + 1):  # the last layer's output (no final norm)
        shifted = net(x)
    assert torch.equal(shifted, x[:, -1] + 1)


# --- 2. A planted network: read, never read, read elsewhere ----------------------------------


class Planted(torch.nn.Module):
    """``hidden_states``: 0 = the input, 1..3 = three identity layers; the logits read
    ``read @ hidden_states[3]`` (the last token), or, with ``skip``, ``read @ input`` (layer 1
    onwards never read)."""

    def __init__(self, read: torch.Tensor, skip: bool = False):
        super().__init__()
        self.layers = torch.nn.ModuleList([torch.nn.Identity() for _ in range(3)])
        self.read, self.skip = read, skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for layer in self.layers:
            h = layer(h)
        return (x if self.skip else h)[:, -1] @ self.read.T


def _planted_states(n=600, d=32, n_classes=3, seed=0):
    """``x`` ``[n, 2, d]``: unit noise, plus at the last token a class mean (norm 3) in the
    first 8 coordinates; labels ``y``."""
    rng = np.random.default_rng(seed)
    y = rng.integers(0, n_classes, n)
    means = np.zeros((n_classes, d))
    means[:, :8] = rng.normal(size=(n_classes, 8))
    means *= 3 / np.linalg.norm(means, axis=1, keepdims=True)
    x = rng.normal(size=(n, 2, d))
    x[:, -1] += means[y]
    return torch.from_numpy(x), y, torch.from_numpy(means)


def _effects(net, x, y, layer=1, draws=20):
    """Mean KL(original || erased) of LEACE and of each random-subspace control, on the second
    half of the rows, the eraser fitted on the first half's states at ``layer`` (= the input)."""
    half = len(y) // 2
    fitter = fit_eraser(x[:half, -1], y[:half], int(y.max()) + 1)
    stack = DecoderStack(layers=net.layers, norm=None, name="planted")
    original = log_probs(net(x[half:]))

    def kl(eraser):
        with edited(stack, layer, Erase(layer, eraser).batch(np.arange(len(y) - half))):
            return float(next_token_shift(original, log_probs(net(x[half:])))["kl"].mean())

    controls = random_erasers(fitter, eraser_rank(fitter.eraser), draws, seed=1)
    return kl(fitter.eraser), interval([kl(e) for e in controls])


def test_a_read_direction_gives_a_kl_far_above_the_random_subspace_control():
    x, y, means = _planted_states(d=64)
    value, (mean, low, high) = _effects(Planted(read=4 * means), x, y)
    assert value > 10 * high > 0


def test_a_layer_never_read_gives_a_kl_inside_the_controls_interval():
    x, y, means = _planted_states()
    value, (mean, low, high) = _effects(Planted(read=4 * means, skip=True), x, y)
    assert low <= value <= high
    assert value == high == 0.0


def test_directions_without_the_label_read_give_a_kl_below_the_control():
    x, y, _ = _planted_states()
    read = torch.zeros(3, 32, dtype=torch.float64)
    read[:, 16:] = torch.from_numpy(np.random.default_rng(2).normal(size=(3, 16)))
    value, (mean, low, high) = _effects(Planted(read=read), x, y)
    assert value < low and value < 0.1 * mean


# --- 3. Patching ------------------------------------------------------------------------------


def _plain_logprobs(loaded, key, texts, family=False):
    """Next-token log-probabilities of one input by a plain Hugging Face forward (batch 1,
    unpadded, the processor's own inputs)."""
    from PIL import Image

    from probing.extract.formats import prompt_format
    from probing.samples import render_prompt

    image = Image.open(key.image).convert("RGB") if key.image else None
    condition = "full" if key.image else "instruction_only"
    if family:
        fmt = prompt_format(loaded)
        inputs = fmt.encode(loaded, fmt.render(loaded, condition, texts[key.instruction].text),
                            image)
    else:
        kwargs = {"images": [image]} if image is not None else {}
        inputs = loaded.processor(text=[render_prompt(loaded.processor, condition,
                                                      texts[key.instruction].text)],
                                  return_tensors="pt", **kwargs)
    with torch.no_grad():
        logits = loaded.model(**inputs).logits[0, -1]
    return torch.log_softmax(logits.double(), -1).float()


def _patch_checks(loaded, keys, texts, family=False):
    runner = Runner(loaded, PRESETS["native"], texts, batch_size=3)
    original = runner.run(keys, keep_logprobs=True)
    last = loaded.num_layers - 1
    for layer in (1, last):  # own state: nothing changes
        own = runner.run(keys, Patch(layer, torch.from_numpy(original.states[:, layer])),
                         keep_logprobs=True)
        assert np.abs(own.states - original.states).max() <= 1e-6
        assert (own.logprobs - original.logprobs).abs().max() <= 1e-6
    other = np.roll(np.arange(len(keys)), 1)  # item i gets item i-1's last-layer state
    swapped = runner.run(keys, Patch(last, torch.from_numpy(original.states[other, last])),
                         keep_logprobs=True)
    runner.close()
    for i, source in enumerate(other):
        reference = _plain_logprobs(loaded, keys[source], texts, family)
        assert (swapped.logprobs[i] - reference).abs().max() <= 1e-5, (i, source)
        assert (original.logprobs[i] - _plain_logprobs(loaded, keys[i], texts, family)
                ).abs().max() <= 1e-5


def test_patching_own_state_changes_nothing_and_another_last_state_gives_its_distribution(
        tiny_loaded, tiny_instructions, tiny_images, one_torch_thread):
    from probing.samples import InputKey

    texts = {i.id: i for i in tiny_instructions}
    keys = [InputKey(str(tiny_images[i.object][0]), i.id) for i in tiny_instructions]
    keys.append(InputKey("", tiny_instructions[0].id))  # a text-only input in its own batch
    _patch_checks(tiny_loaded, keys, texts)


@pytest.mark.parametrize("family", ["qwen2_vl", "gpt2"])
def test_patching_on_the_generic_path(family_model, family_set, family, one_torch_thread):
    from probing.models import load_model
    from probing.samples import InputKey

    instructions, images = family_set
    loaded = load_model(family_model(family), dtype="float32", device="cpu")
    texts = {i.id: i for i in instructions}
    vision = family != "gpt2"
    keys = [InputKey(str(images[i.object][0]) if vision else "", i.id) for i in instructions]
    _patch_checks(loaded, keys, texts, family=True)


def test_a_text_encoder_is_refused_with_the_reason(family_model):
    from probing.models import load_model

    loaded = load_model(family_model("bert"), dtype="float32", device="cpu")
    with pytest.raises(ValueError, match="text encoder .* no next-token distribution"):
        Runner(loaded, PRESETS["native"], {}, batch_size=2)


def test_fast_action_tokens_are_read_by_name(tiny_model_dir):
    from probing.causality.tokens import FAST_BINS, fast_token_names, vocab_ids
    from probing.models import load_model

    loaded = load_model(tiny_model_dir, dtype="float32", device="cpu")
    tokenizer = loaded.processor.tokenizer
    tokenizer.add_tokens(fast_token_names())
    loaded.model.resize_token_embeddings(len(tokenizer))
    ids, record = vocab_ids(loaded, "auto")
    assert record["kind"] == "fast" and len(ids) == FAST_BINS
    assert ids.tolist() == tokenizer.convert_tokens_to_ids(fast_token_names())
    logits = torch.randn(2, len(tokenizer))
    restricted = log_probs(logits, ids)
    expected = torch.log_softmax(logits[:, ids].double(), -1).float()
    assert torch.allclose(restricted, expected, atol=1e-6)
    assert vocab_ids(loaded, "all")[0] is None


# --- 4. probe causal end to end ---------------------------------------------------------------


def test_probe_causal_end_to_end(causal_store, causal_set, tiny_model_dir, tmp_path, capsys,
                                 causal_keys, one_torch_thread):
    from probing.config import ExtractConfig, SweepConfig
    from probing.extract import extract_store
    from probing.layer_sweep import sweep

    out = tmp_path / "causal"
    argv = ["causal", "--store", str(causal_store.path), "--layers", "1,4", "--seeds", "41",
            "--controls", "2", "--out", str(out), "--no-progress", "--device", "cpu"]
    assert main(argv) == 0
    table = pd.read_csv(out / "causal.csv")
    assert list(table.columns) == list(COLUMNS)
    keys = list(zip(table["method"], table["layer"], table["seed"], table["readout"],
                    table["read_layer"], strict=True))
    assert len(keys) == len(set(keys))
    assert set(keys) == causal_keys(4, (1, 4), (41,), refit=True)
    assert set(table["model"]) == {"tiny"} and set(table["condition"]) == {"full"}

    leace = table[(table["method"] == "leace") & (table["readout"] != "rank")]
    assert (leace["control_low"] <= leace["control_mean"] + 1e-12).all()
    assert (leace["control_mean"] <= leace["control_high"] + 1e-12).all()
    assert (table[table["method"] != "leace"][["control_low", "control_high"]].isna()).all().all()
    fractions = table[table["readout"].isin(["tv", "top1_change", "probe_accuracy",
                                              "refit_accuracy", "interchange_accuracy",
                                              "moved_to_source", "accuracy"])]
    assert fractions["value"].between(0, 1).all()
    assert (table.loc[table["readout"].str.startswith("kl"), "value"] >= 0).all()
    assert (table.loc[table["readout"] == "rank", "value"] == 3).all()  # 4 classes
    cross = table[table["readout"] == "train_cross_cov"]
    assert (cross["value"] < 1e-6).all() and (cross["control_mean"] > 0.5).all()
    # patching at the last layer: the next-token distribution is the source's
    last = table[(table["method"] == "patch") & (table["layer"] == 4)].set_index("readout")
    assert last.loc["kl_to_source", "value"] <= 1e-6 and last.loc["moved_to_source", "value"] == 1

    # the store's own probe rows are probe sweep's accuracies
    swept = sweep([causal_store], None, SweepConfig(seeds=(41,), bootstrap=0, permutations=0),
                  progress=False).results
    swept = swept[(swept["metric"] == "accuracy") & (swept["condition"] == "full")]
    ours = table[(table["method"] == "probe") & (table["readout"] == "accuracy")]
    assert np.array_equal(ours.sort_values("layer")["value"].to_numpy(),
                          swept.sort_values("layer")["value"].to_numpy())

    record = json.loads((out / "run.json").read_text())
    assert record["kind"] == "probe causal" and record["model"]["kind"] == "qwen3-vl"
    assert record["vocab"]["kind"] == "all"
    from probing.store import file_record
    assert record["tables"]["causal.csv"] == file_record(out / "causal.csv")
    report = (out / "REPORT.md").read_text()
    sentences = [line for line in report.splitlines() if line.startswith("- tiny, layer")]
    assert 1 <= len(sentences) <= 2 and "(causal.png)" in report
    assert (out / "causal.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # a rerun with the same settings finds every chunk done; other settings are refused
    before = (out / "causal.csv").read_bytes()
    chunks = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").iterdir()}
    assert main(argv) == 0
    assert (out / "causal.csv").read_bytes() == before
    assert {p.name: p.stat().st_mtime_ns for p in (out / "chunks").iterdir()} == chunks
    # a run killed after some chunks: the rerun computes the missing one only, to the same bytes
    (out / "chunks" / "leace-layer004-seed41.csv").unlink()
    (out / "causal.csv").unlink()
    assert main(argv) == 0
    assert (out / "causal.csv").read_bytes() == before
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.csv")}
    untouched = {k: v for k, v in chunks.items()
                 if k.endswith(".csv") and k != "leace-layer004-seed41.csv"}
    assert {k: kept[k] for k in untouched} == untouched
    capsys.readouterr()
    other = list(argv)
    other[argv.index("--controls") + 1] = "3"
    assert main(other) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "controls" in err[0] and "--no-resume" in err[0]
    assert read_table(out / "causal.csv").shape == table.shape  # the finished run untouched

    # the store is compared by its contents (the manifest's digest), not by its path: a copy
    # elsewhere resumes, with another --threads too; a store with other contents is refused
    copy = tmp_path / "copy"
    shutil.copytree(causal_store.path, copy)
    moved = [*argv, "--threads", "1"]
    moved[moved.index("--store") + 1] = str(copy)
    done = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.csv")}
    assert main(moved) == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.csv")} == done
    assert (out / "causal.csv").read_bytes() == before
    instructions, images = causal_set
    config = ExtractConfig(model=str(tiny_model_dir), out=str(tmp_path / "changed"),
                           conditions=("full", "instruction_only"), dtype="float32",
                           device="cpu")
    changed = extract_store(config, instructions=instructions, images=images, progress=False)
    assert changed.digest != causal_store.digest
    moved[moved.index("--store") + 1] = str(changed.path)
    capsys.readouterr()
    assert main(moved) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "(store differ)" in err[0] and "--no-resume" in err[0], err
