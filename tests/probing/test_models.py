"""The model registry, offline resolution and loading, and the deterministic tiny Qwen3-VL."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from affprobe.checkpoints import CheckpointNotFoundError
from affprobe.io import sha256_file
from probing.models import (
    REGISTRY,
    config_hash,
    load_model,
    num_hidden_states,
    resolve_dtype,
    resolve_model,
    weights_fingerprint,
)


@pytest.fixture(scope="module")
def tiny_dir(tiny_model_dir):
    return tiny_model_dir


@pytest.fixture
def empty_hub_cache(tmp_path, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    return tmp_path / "hub"


def test_unknown_or_absent_models_give_one_clear_error(tmp_path, empty_hub_cache):
    with pytest.raises(ValueError, match="unknown model 'qwen'.*tiny, tiny-control, psi0"):
        resolve_model("qwen")
    with pytest.raises(CheckpointNotFoundError) as err:
        resolve_model("psi0")
    message = str(err.value)
    for part in ("USC-PSI-Lab/psi-model", "ckpt.ego200k.he30k", str(empty_hub_cache), "--allow"):
        assert part in message
    with pytest.raises(CheckpointNotFoundError, match="owner/name"):
        resolve_model(str(tmp_path / "no" / "such" / "folder"))
    assert not empty_hub_cache.exists() or not any(empty_hub_cache.rglob("*.safetensors"))


def test_checkpoint_overrides_where_a_registry_model_is_read(tmp_path):
    inner = tmp_path / "snap" / REGISTRY["psi0"].subfolder
    inner.mkdir(parents=True)
    assert resolve_model("psi0", checkpoint=tmp_path / "snap") == ("psi0", inner, REGISTRY["psi0"])
    assert resolve_model("psi0", checkpoint=inner)[1] == inner
    assert resolve_model(str(inner))[:2] == (inner.name, inner)


def test_tiny_model_round_trips_through_the_auto_classes(tiny_dir):
    from PIL import Image

    resolved = resolve_model(tiny_dir)
    assert resolved == (tiny_dir.name, tiny_dir, None)
    loaded = load_model(resolved, dtype="auto", device="cpu")
    # The number of hidden states read from config.json alone is the model's own count.
    inputs = loaded.processor.tokenizer(["hi"], return_tensors="pt")
    with torch.no_grad():
        hidden = loaded.model(**inputs, output_hidden_states=True).hidden_states
    assert num_hidden_states(tiny_dir) == len(hidden) == loaded.num_layers
    assert type(loaded.model).__name__ == "Qwen3VLForConditionalGeneration"
    assert (loaded.num_layers, loaded.hidden_size, loaded.dtype) == (5, 64, torch.float32)
    processor, config = loaded.processor, loaded.model.config
    tokenizer = processor.tokenizer
    for token, attr in [
        ("<|image_pad|>", "image_token_id"),
        ("<|vision_end|>", "vision_end_token_id"),
    ]:
        assert tokenizer.convert_tokens_to_ids(token) == getattr(config, attr)
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "hi"}]}]
    text = processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    assert text == (
        "<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>hi<|im_end|>\n"
        "<|im_start|>assistant\n"
    )
    inputs = processor(text=[text], images=[Image.new("RGB", (640, 480))], return_tensors="pt")
    assert int((inputs["input_ids"] == config.image_token_id).sum()) == 48
    assert tokenizer.decode(tokenizer("prepare the tomato")["input_ids"]) == "prepare the tomato"
    assert loaded.weights_fingerprint == weights_fingerprint([tiny_dir / "model.safetensors"])


def test_tiny_builds_are_byte_identical(tmp_path):
    from probing.tiny_model import TINY_SPECS, build_tiny_model, tokenizer_corpus

    corpus = tokenizer_corpus()
    a = build_tiny_model(tmp_path / "a", TINY_SPECS["tiny"], corpus)
    b = build_tiny_model(tmp_path / "b", TINY_SPECS["tiny"], corpus)
    names = sorted(p.name for p in a.iterdir())
    assert "model.safetensors" in names and names == sorted(p.name for p in b.iterdir())
    assert {n: sha256_file(a / n) for n in names} == {n: sha256_file(b / n) for n in names}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_pickled_weights_need_the_explicit_flag(tmp_path, tiny_dir):
    from safetensors.torch import load_file

    folder = tmp_path / "pickled"
    shutil.copytree(tiny_dir, folder)
    state = load_file(folder / "model.safetensors")
    (folder / "model.safetensors").unlink()
    torch.save(state, folder / "pytorch_model.bin")
    with pytest.raises(ValueError, match="pytorch_model.bin.*--allow-pickle"):
        load_model(folder, device="cpu")
    loaded = load_model(folder, device="cpu", allow_pickle=True)
    for name, tensor in loaded.model.state_dict().items():
        if name in state:
            assert torch.equal(tensor, state[name]), name


def test_unsupported_or_incomplete_folders_are_refused(tmp_path, tiny_dir):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        load_model(empty, device="cpu")
    with pytest.raises(FileNotFoundError, match="no config.json"):
        num_hidden_states(empty)
    other = tmp_path / "other"
    shutil.copytree(tiny_dir, other)
    config = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**config, "model_type": "wav2vec2"}))
    with pytest.raises(ValueError, match="model_type 'wav2vec2' is not supported"):
        load_model(other, device="cpu")
    with pytest.raises(ValueError, match="unknown dtype 'fp8'"):
        load_model(tiny_dir, dtype="fp8")
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        load_model(tiny_dir, device="tpu")


def test_fingerprints_follow_content_not_location(tmp_path, tiny_dir):
    copy = tmp_path / "copy"
    shutil.copytree(tiny_dir, copy)
    weights = copy / "model.safetensors"
    small = dict(window=4096, windows=4)  # forces the sampled mode on the tiny file
    assert weights_fingerprint([weights]) == weights_fingerprint([tiny_dir / "model.safetensors"])
    assert weights_fingerprint([weights], **small) == weights_fingerprint(
        [tiny_dir / "model.safetensors"], **small
    )
    before = (weights_fingerprint([weights]), weights_fingerprint([weights], **small))
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF  # the last byte of the last tensor
    weights.write_bytes(bytes(data))
    after = (weights_fingerprint([weights]), weights_fingerprint([weights], **small))
    assert before[0] != after[0] and before[1] != after[1]

    config = json.loads((copy / "config.json").read_text())
    base = config_hash(copy)
    (copy / "config.json").write_text(json.dumps({**config, "transformers_version": "0.0"}))
    assert config_hash(copy) == base
    config["text_config"]["rms_norm_eps"] = 1e-5
    (copy / "config.json").write_text(json.dumps(config))
    assert config_hash(copy) != base


def test_auto_dtype_is_float32_on_cpu_and_the_checkpoint_dtype_on_gpu():
    from types import SimpleNamespace

    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    config = SimpleNamespace(dtype=torch.bfloat16)
    assert resolve_dtype("auto", cpu, config) == torch.float32
    assert resolve_dtype("auto", gpu, config) == torch.bfloat16
    assert resolve_dtype("float16", cpu, config) == torch.float16
