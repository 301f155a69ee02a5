"""Extraction: stored states equal a plain per-sample Hugging Face forward; the store's format,
deduplication, refusal of incompatible folders, and clear errors on bad input."""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pandas as pd
import pytest
import torch

from affprobe.runfolder import LOCK_FILE
from probing.config import ExtractConfig
from probing.extract import extract_store
from probing.samples import mismatch_map
from probing.store import INDEX_COLUMNS, seal_manifest

CONDITIONS4 = ("full", "instruction_only", "image_only", "mismatched")
TOLERANCE = 1e-5  # relative: max |ours - reference| / max |reference| per (sample, layer)


def extract(out, model="tiny", *, instructions, images, **settings):
    """``extract_store`` of ``model`` into ``out`` with the given extraction settings."""
    config = ExtractConfig(model=str(model), out=str(out), **settings)
    return extract_store(config, instructions=instructions, images=images, progress=False)


def reference_states(model_dir, index: pd.DataFrame, condition: str, pool: str) -> np.ndarray:
    """The naive protocol: per sample, the processor and one unpadded forward (batch 1) with
    ``output_hidden_states=True``, messages built as Psi0 builds them."""
    from PIL import Image
    from transformers import AutoModelForImageTextToText, AutoProcessor

    processor = AutoProcessor.from_pretrained(model_dir)
    model = AutoModelForImageTextToText.from_pretrained(model_dir, dtype=torch.float32).eval()
    rows = []
    for row in index.itertuples():
        content = []
        if condition != "instruction_only":
            content.append({"type": "image"})
        if condition != "image_only":
            content.append({"type": "text", "text": row.instruction.lower()})
        prompt = processor.apply_chat_template(
            [{"role": "user", "content": content}], tokenize=False, add_generation_prompt=True
        )
        kwargs = {}
        if condition != "instruction_only":
            path = row.mismatched_image_path if condition == "mismatched" else row.image_path
            kwargs["images"] = [Image.open(path).convert("RGB")]
        inputs = processor(text=[prompt], return_tensors="pt", **kwargs)
        with torch.no_grad():
            hidden = model(**inputs, output_hidden_states=True).hidden_states
        pooled = [h[0, -1] if pool == "last" else h[0].mean(0) for h in hidden]
        rows.append(torch.stack(pooled).numpy())
    return np.stack(rows)


def relative_error(ours: np.ndarray, reference: np.ndarray) -> float:
    return float((np.abs(ours - reference).max(-1) / np.abs(reference).max(-1)).max())


@pytest.mark.slow
@pytest.mark.parametrize("pool", ["last", "mean"])
def test_states_equal_a_plain_per_sample_forward(
    tmp_path, tiny_env, small_set, one_torch_thread, pool
):
    instructions, images = small_set
    from transformers import AutoProcessor

    tokenizer = AutoProcessor.from_pretrained(tiny_env).tokenizer
    lengths = sorted(len(tokenizer(i.text.lower())["input_ids"]) for i in instructions)
    batches = [lengths[k : k + 3] for k in range(0, len(lengths), 3)]
    assert any(len(set(b)) > 1 for b in batches), "the test needs mixed-length batches"

    store = extract(
        tmp_path / "store",
        conditions=CONDITIONS4,
        images=images,
        instructions=instructions,
        batch_size=3,
        pool=pool,
    )
    assert store.manifest["num_layers"] == 5 and store.manifest["pooling"] == pool
    for condition in CONDITIONS4:
        ours = store.states(condition)
        reference = reference_states(tiny_env, store.index, condition, pool)
        assert ours.shape == reference.shape == (len(instructions) * 2, 5, 64)
        assert relative_error(ours, reference) <= TOLERANCE, condition


@pytest.fixture(scope="module")
def base_store(tmp_path_factory, tiny_cache, small_set):
    """One store of the small set (all four conditions), extracted once for this module."""
    instructions, images = small_set
    out = tmp_path_factory.mktemp("base") / "store"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("AFFPROBE_CACHE", str(tiny_cache))
        extract(out, conditions=CONDITIONS4, images=images, instructions=instructions,
                batch_size=4)
    return out


@pytest.mark.slow
def test_store_is_readable_without_the_package_and_deduplicates(base_store, small_set):
    from safetensors.numpy import load_file

    instructions, images = small_set
    index = pd.read_csv(base_store / "index.csv", keep_default_na=False)
    assert list(index.columns[: len(INDEX_COLUMNS)]) == list(INDEX_COLUMNS)
    # Instruction-major order, every image of the instruction's category.
    assert index["instruction_id"].tolist() == [i.id for i in instructions for _ in range(2)]
    assert all(index["image_path"].map(lambda p: p.startswith("/")))
    for row in index.itertuples():
        assert row.image_path in map(str, images[row.object])
        assert (
            row.affordance_id
            == {"contain": 4, "grasp": 1, "cut": 2, "wrap-grasp": 7}[row.affordance]
        )

    states = {c: load_file(base_store / f"{c}.safetensors")["states"] for c in CONDITIONS4}
    assert all(s.shape == (len(index), 5, 64) and s.dtype == np.float32 for s in states.values())
    # The same input gives the same stored row, bit for bit; different inputs differ.
    for _, group in index.groupby("image_path"):
        rows = states["image_only"][group.index]
        assert (rows == rows[0]).all()
    for _, group in index.groupby("instruction_id"):
        rows = states["instruction_only"][group.index]
        assert (rows == rows[0]).all()
        assert not np.allclose(states["full"][group.index[0]], states["full"][group.index[1]])
    assert not np.allclose(states["full"], states["instruction_only"])
    assert not np.allclose(states["full"], states["mismatched"])
    # Layer 0 of instruction_only is the embedding of the last token: the same for every row.
    assert np.allclose(states["instruction_only"][:, 0], states["instruction_only"][0, 0])

    manifest = json.loads((base_store / "manifest.json").read_text())
    required = {
        "model", "model_path", "config_hash", "weights_fingerprint", "versions",
        "prompt_set_hash", "image_set_hash", "conditions", "pooling", "layer_convention",
        "num_layers", "hidden_size", "dtype", "templates", "created",
    }  # fmt: skip
    assert required <= set(manifest)
    assert manifest["conditions"] == list(CONDITIONS4) and manifest["model"] == "tiny"
    user = "<|im_start|>user\n"
    tail = "<|im_end|>\n<|im_start|>assistant\n"
    image = "<|vision_start|><|image_pad|><|vision_end|>"
    assert manifest["templates"] == {
        "full": f"{user}{image}{{instruction}}{tail}",
        "instruction_only": f"{user}{{instruction}}{tail}",
        "image_only": f"{user}{image}{tail}",
        "mismatched": f"{user}{image}{{instruction}}{tail}",
    }
    from prompts import prompt_set_hash

    assert manifest["prompt_set_hash"] == prompt_set_hash(instructions)
    run = json.loads((base_store / "run.json").read_text())
    assert run["config"]["batch_size"] == 4 and run["kind"] == "probe extract"
    data_files = ["index.csv", *(f"{c}.safetensors" for c in CONDITIONS4)]
    assert sorted(p.name for p in base_store.iterdir()) == sorted(
        [*data_files, "manifest.json", "run.json", LOCK_FILE]
    )
    # The manifest records each data file's size and SHA-256 (computed while it was written).
    for name in data_files:
        data = (base_store / name).read_bytes()
        assert manifest["files"][name] == {"bytes": len(data),
                                           "sha256": hashlib.sha256(data).hexdigest()}


@pytest.mark.slow
def test_mismatched_shows_an_image_of_another_category(base_store, small_set):
    index = pd.read_csv(base_store / "index.csv", keep_default_na=False)
    _, images = small_set
    category_of = {str(p): c for c, paths in images.items() for p in paths}
    shown = index["mismatched_image_path"].map(category_of)
    assert (shown != index["object"]).all()
    # A fixed derangement: each category always borrows from the same other category.
    assert (
        index.groupby("object")["mismatched_image_path"]
        .apply(lambda s: s.map(category_of).nunique())
        .eq(1)
        .all()
    )
    swap = mismatch_map(images)
    assert sorted(swap.values()) == sorted(swap) and all(a != b for a, b in swap.items())
    borrowed = {row.object: category_of[row.mismatched_image_path] for row in index.itertuples()}
    assert borrowed == swap
    # Over the whole taxonomy: a derangement whose image never carries the category's own
    # affordances, except grasp (shared by 14 of the 17 categories, so unavoidable).
    from affprobe.taxonomy import CATEGORIES, CATEGORY_AFFORDANCES

    full = mismatch_map(CATEGORIES)
    assert sorted(full.values()) == sorted(full) == sorted(CATEGORIES)
    for category, other in full.items():
        assert other != category
        assert set(CATEGORY_AFFORDANCES[category]) & set(CATEGORY_AFFORDANCES[other]) <= {"grasp"}


@pytest.mark.slow
def test_rerun_is_a_no_op_and_no_resume_recomputes_the_same_bytes(
    tmp_path, base_store, tiny_env, small_set
):
    instructions, images = small_set
    out = tmp_path / "store"
    shutil.copytree(base_store, out)
    def files():
        return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir()
                if p.name != LOCK_FILE}

    before = files()
    kwargs = dict(images=images, instructions=instructions, batch_size=4)
    extract(out, conditions=CONDITIONS4, **kwargs)
    assert files() == before
    extract(out, conditions=CONDITIONS4, resume=False, **kwargs)
    for name, (mtime, data) in before.items():
        if name.endswith(".safetensors") or name == "index.csv":
            assert (out / name).stat().st_mtime_ns != mtime and (out / name).read_bytes() == data


@pytest.mark.slow
def test_adding_a_condition_keeps_the_existing_files(tmp_path, base_store, tiny_env, small_set):
    instructions, images = small_set
    out = tmp_path / "store"
    shutil.copytree(base_store, out)
    (out / "mismatched.safetensors").unlink()
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["conditions"] = ["full", "instruction_only", "image_only"]
    del manifest["files"]["mismatched.safetensors"]  # the store of a run without mismatched,
    (out / "manifest.json").write_text(json.dumps(seal_manifest(manifest)))  # sealed as one
    kept = {c: (out / f"{c}.safetensors").read_bytes() for c in manifest["conditions"]}
    store = extract(
        out, conditions=("mismatched",), images=images, instructions=instructions, batch_size=4
    )
    assert store.manifest["conditions"] == list(CONDITIONS4)
    assert {c: (out / f"{c}.safetensors").read_bytes() for c in kept} == kept
    # The one-shot store batched these inputs with others: equal within tolerance, not bitwise.
    one_shot = pd.read_csv(base_store / "index.csv", keep_default_na=False)
    assert store.index.equals(one_shot)
    from safetensors.numpy import load_file

    reference = load_file(base_store / "mismatched.safetensors")["states"]
    assert relative_error(store.states("mismatched"), reference) <= TOLERANCE


@pytest.mark.slow
def test_a_store_of_another_model_or_prompt_set_is_refused(
    tmp_path, base_store, tiny_env, small_set
):
    from probing.tiny_model import TinySpec, build_tiny_model, tokenizer_corpus

    instructions, images = small_set
    out = tmp_path / "store"
    shutil.copytree(base_store, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    other = build_tiny_model(tmp_path / "other-model", TinySpec(seed=7), tokenizer_corpus())
    kwargs = dict(images=images, batch_size=4)
    with pytest.raises(ValueError, match="weights_fingerprint") as err:
        extract(out, other, instructions=instructions, **kwargs)
    assert "'tiny'" in str(err.value) and "other-model" in str(err.value)
    with pytest.raises(ValueError, match="prompt_set_hash"):
        extract(out, instructions=instructions[:-1], **kwargs)
    with pytest.raises(ValueError, match="pooling"):
        extract(out, instructions=instructions, pool="mean", **kwargs)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_bad_input_gives_one_clear_error_and_writes_nothing(tmp_path, tiny_env, small_set):
    from affprobe.checkpoints import CheckpointNotFoundError
    from affprobe.errors import FolderOwnershipError

    instructions, images = small_set
    out = tmp_path / "store"
    kwargs = dict(instructions=instructions, images=images)
    with pytest.raises(ValueError, match="unknown condition 'fulll'"):
        extract(out, conditions=("fulll",), **kwargs)
    with pytest.raises(ValueError, match="unknown model 'tinyy'.*tiny, tiny-control, psi0"):
        extract(out, "tinyy", **kwargs)
    with pytest.raises(CheckpointNotFoundError, match="psi-model.*--allow-download"):
        extract(out, "psi0", **kwargs)
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    bad = {**images, "bowl": [corrupt, images["bowl"][1]]}
    with pytest.raises(ValueError, match=f"corrupt image {corrupt}"):
        extract(out, **{**kwargs, "images": bad})
    missing = {**images, "bowl": [tmp_path / "nope.png"]}
    with pytest.raises(FileNotFoundError, match="nope.png not found"):
        extract(out, **{**kwargs, "images": missing})
    with pytest.raises(ValueError, match="no images for categories \\['bowl'\\]"):
        extract(out, **{**kwargs, "images": {c: images[c] for c in ("knife", "mug")}})
    assert not out.exists()
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FolderOwnershipError, match="not empty and was not made by affprobe"):
        extract(out, **kwargs)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_the_protocol_has_1360_samples_and_computes_each_unique_input_once():
    from affprobe.taxonomy import CATEGORIES
    from probing.extract.plan import plan_units
    from probing.samples import build_protocol, input_key

    images = {c: [f"/img/{c}_{k}.png" for k in range(4)] for c in CATEGORIES}
    protocol = build_protocol(None, images, CONDITIONS4)
    samples = protocol.samples
    assert len(samples) == 1360 and protocol.conditions == list(CONDITIONS4)
    assert len(protocol.image_paths) == 68
    counts = {c: len(protocol.inputs([c])) for c in CONDITIONS4}
    assert counts == {"full": 1360, "instruction_only": 340, "image_only": 68, "mismatched": 1360}
    keys = protocol.inputs()
    assert len(keys) == 1360 + 340 + 68 + 1360
    units = plan_units(keys, {k: len(k.instruction) for k in keys}, batch_size=8)
    image_units = [u for u in units if u.image]
    assert len(image_units) == 68  # the vision encoder and the prefix run once per image
    planned = [k for u in units for b in u.batches for k in b]
    assert sorted(planned) == sorted(keys) and all(len(b) <= 8 for u in units for b in u.batches)
    for unit in image_units:
        assert all(k.image == unit.image for b in unit.batches for k in b)
    # Every sample's input under every condition is one of the planned inputs.
    assert {input_key(s, c) for s in samples for c in CONDITIONS4} == set(keys)


@pytest.mark.parametrize(("dtype", "stored"), [("bfloat16", "float32"), ("float16", "float16")])
def test_states_keep_the_model_precision(tmp_path, tiny_env, small_set, dtype, stored):
    instructions, images = small_set
    store = extract(
        tmp_path / "store", conditions=("full",), images=images, instructions=instructions[:4],
        dtype=dtype,
    )
    states = store.states("full")
    assert states.dtype == np.dtype(stored) and store.manifest["dtype"] == stored
    assert store.manifest["model_dtype"] == dtype
    # Every stored value is one the model's dtype can hold: upcast losslessly, never rounded.
    as_model = torch.from_numpy(states.astype(np.float32)).to(getattr(torch, dtype)).float()
    assert torch.equal(as_model, torch.from_numpy(states.astype(np.float32)))


def test_streamed_states_files_are_safetensors_files_and_memory_stays_flat(tmp_path):
    import tracemalloc

    from safetensors.numpy import load_file, save_file

    from probing.store import memmap_states, write_states

    rng = np.random.default_rng(0)
    small = rng.standard_normal((6, 5, 16)).astype(np.float16)
    save_file({"states": small}, str(tmp_path / "reference.safetensors"))
    blocks = (small[i : i + 2] for i in range(0, 6, 2))
    record = write_states(tmp_path / "ours.safetensors", blocks, small.shape, "float16")
    data = (tmp_path / "reference.safetensors").read_bytes()
    assert (tmp_path / "ours.safetensors").read_bytes() == data
    # The size and SHA-256 returned were computed from the bytes as they were written.
    assert record == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}

    shape = (1024, 8, 1024)  # 32 MiB of float32
    source = tmp_path / "source.safetensors"
    rows = (rng.standard_normal((64, *shape[1:]), dtype=np.float32) for _ in range(16))
    write_states(source, rows, shape, "float32", metadata={"keys": "[]"})
    mapped = memmap_states(source)
    tracemalloc.start()
    write_states(tmp_path / "copy.safetensors", (mapped[i : i + 1] for i in range(1024)), shape)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 1 << 20, f"peak {peak} bytes while streaming 32 MiB"
    assert np.array_equal(load_file(tmp_path / "copy.safetensors")["states"], mapped)

    with pytest.raises(ValueError, match="does not fit"):
        write_states(tmp_path / "bad.safetensors", [small[:, :4]], small.shape, "float16")
    with pytest.raises(ValueError, match="got 2 rows, expected 6"):
        write_states(tmp_path / "bad.safetensors", [small[:2]], small.shape, "float16")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith((".", "bad"))]
