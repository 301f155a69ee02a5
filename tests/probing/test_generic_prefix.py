"""The generic engine's shared prefixes (``probing/extract/prefix.py``): for a tiny checkpoint of
every family, each state of every unique input (conditions full, instruction_only, image_only;
pools last and mean; batches of 4 with mixed lengths, and of 1) equals a per-sample plain forward
of the processor's own inputs (batch 1, unpadded, ``output_hidden_states=True``), computed here
without the engine; the families with a causal prefix run on it, the others (PaliGemma's
prefix-LM, BERT) without, and an input that does not start with the prefix runs whole."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
import transformers

from probing.extract.generic import GenericEngine
from probing.extract.plan import plan_inputs
from probing.extract.protocol import Unit
from probing.families import AUTO_CLASSES, VISION_KINDS, model_kind
from probing.models import load_model
from probing.samples import InputKey, build_protocol, pick_image_set
from probing.tiny_families import FAMILIES, TEXT_FAMILIES, FamilySpec, build_family_model
from probing.transforms import PRESETS

TOLERANCE = 1e-5  # relative: max |ours - reference| / max |reference| per (input, layer)
VISION_CONDITIONS = ("full", "instruction_only", "image_only")
#: A GPT-2 whose tokenizer has a chat template: a text-only model with a template head to share.
GPT2_CHAT = "gpt2-chat"
_CHAT_TEMPLATE = ("{%- for message in messages %}{{- '<|endoftext|>' + message['role'] + ': ' + "
                  "message['content'] + '\\n' }}{%- endfor %}"
                  "{%- if add_generation_prompt %}{{- 'assistant:' }}{%- endif %}")
#: Gemma 3 with 16 image tokens (its prefix, 27 tokens, outgrows the sliding window of 16, so the
#: window's cache is cropped) and 6 layers (5 sliding, 1 full attention).
SPECS = {"gemma3": FamilySpec(image_size=64, num_layers=6)}
#: The families whose inputs run without a shared prefix: PaliGemma's prefix attends both ways
#: over image and instruction, BERT is an encoder, and GPT-2's plain format has no head.
UNSHARED = ("paligemma", "bert", "gpt2")


@pytest.fixture(scope="module")
def checkpoint(family_model, tmp_path_factory):
    """``checkpoint(name)``: the folder of a family's tiny checkpoint (or of :data:`GPT2_CHAT`)."""
    root = tmp_path_factory.mktemp("prefix-families")

    def get(name: str):
        if name == GPT2_CHAT:
            folder = root / name
            if not folder.exists():
                shutil.copytree(family_model("gpt2"), folder)
                tokenizer = transformers.AutoTokenizer.from_pretrained(folder)
                tokenizer.chat_template = _CHAT_TEMPLATE
                tokenizer.save_pretrained(folder)
            return folder
        if name in SPECS:
            folder = root / name
            return folder if folder.exists() else build_family_model(name, folder, SPECS[name])
        return family_model(name)

    return get


def condition_of(key: InputKey) -> str:
    if not key.image:
        return "instruction_only"
    return "full" if key.instruction else "image_only"


def _paligemma_inputs(processor, condition: str, text: str | None, image) -> dict:
    """PaliGemma's processor prepends the image tokens to the text; without an image (which it
    refuses) the input is its prompt for the instruction, the image tokens removed."""
    inputs = processor(text=[text.lower() if text else ""], images=[image], return_tensors="pt")
    inputs.pop("labels", None)
    if condition == "instruction_only":
        keep = inputs["input_ids"][0] != processor.image_token_id
        return {k: inputs[k][:, keep] for k in ("input_ids", "attention_mask", "token_type_ids")}
    return dict(inputs)


def plain_inputs(processor, model_type: str, key: InputKey, texts: dict, images: list) -> dict:
    """One input as the processor (or tokenizer) makes it alone: batch 1, unpadded."""
    from PIL import Image

    condition, text = condition_of(key), texts.get(key.instruction)
    if model_type == "paligemma":
        image = Image.open(key.image or images[0]).convert("RGB")
        return _paligemma_inputs(processor, condition, text, image)
    if not hasattr(processor, "image_processor"):  # a tokenizer: text-only
        if processor.chat_template:
            return processor.apply_chat_template(
                [{"role": "user", "content": text.lower()}], add_generation_prompt=True,
                tokenize=True, return_dict=True, return_tensors="pt")
        return processor(text.lower(), return_tensors="pt")
    content = [{"type": "image", "path": str(key.image)}] if key.image else []
    if text:
        content.append({"type": "text", "text": text.lower()})
    return processor.apply_chat_template([{"role": "user", "content": content}],
                                         add_generation_prompt=True, tokenize=True,
                                         return_dict=True, return_tensors="pt")


def reference(folder, keys, texts: dict, images: list) -> dict:
    """``{(key, pool): [L+1, d]}``: one plain forward per input, ``output_hidden_states=True``."""
    config = transformers.AutoConfig.from_pretrained(folder)
    kind = model_kind(config.to_dict())
    reader = transformers.AutoProcessor if kind in VISION_KINDS else transformers.AutoTokenizer
    processor = reader.from_pretrained(folder)
    model = getattr(transformers, AUTO_CLASSES[kind]).from_pretrained(folder, dtype=torch.float32)
    out = {}
    for key in keys:
        inputs = plain_inputs(processor, config.model_type, key, texts, images)
        with torch.no_grad():
            hidden = model.eval()(**inputs, output_hidden_states=True).hidden_states
        out[key, "last"] = torch.stack([h[0, -1] for h in hidden]).numpy()
        out[key, "mean"] = torch.stack([h[0].mean(0) for h in hidden]).numpy()
    return out


def relative_error(ours: np.ndarray, theirs: np.ndarray) -> float:
    return float((np.abs(ours - theirs).max(-1) / np.abs(theirs).max(-1)).max())


def states_of(engine: GenericEngine, units) -> dict:
    found = {}
    for unit in units:
        keys, states = engine.compute(unit, "float32", lambda n: None)
        found.update(zip(keys, states, strict=True))
    return found


@pytest.mark.slow
@pytest.mark.parametrize("family", [*FAMILIES, GPT2_CHAT])
def test_states_on_a_shared_prefix_equal_a_plain_forward(
    family, checkpoint, family_set, one_torch_thread
):
    instructions, images = family_set
    folder = checkpoint(family)
    text_only = family in TEXT_FAMILIES or family == GPT2_CHAT
    conditions = ("instruction_only",) if text_only else VISION_CONDITIONS
    protocol = build_protocol(instructions, pick_image_set(images, 1), conditions)
    keys = protocol.inputs(conditions)
    texts = {i.id: i.text for i in instructions}
    paths = [p for ps in images.values() for p in ps]
    expected = reference(folder, keys, texts, paths)
    loaded = load_model(str(folder), dtype="float32", device="cpu")
    by_id = {i.id: i for i in instructions}
    for pool in ("last", "mean"):
        for batch_size in (4, 1):
            engine = GenericEngine(loaded, pool, by_id, PRESETS["native"])
            units = plan_inputs(engine, keys, batch_size)
            ours = states_of(engine, units)
            assert set(ours) == set(keys)
            for key in keys:
                error = relative_error(ours[key], expected[key, pool])
                assert error <= TOLERANCE, (family, pool, batch_size, key, error)

    shared = [(unit, engine.shared(unit)) for unit in units]
    if family in UNSHARED:
        assert all(found is None for _, found in shared), family
        return
    image_token = engine.image_token
    for unit, found in shared:
        assert found is not None, (family, unit.uid)
        prefix, suffixes = found
        assert set(suffixes) == {k for batch in unit.batches for k in batch}
        ids = engine.encode(next(iter(suffixes)))["input_ids"][0]
        if unit.image:  # every image token is in the prefix: the vision tower ran once
            assert prefix.length > int(torch.nonzero(ids == image_token).max())
        assert prefix.length >= 2, (family, unit.uid, prefix.length)


@pytest.mark.slow
@pytest.mark.parametrize("family", ["qwen2_vl", "llava"])
def test_an_input_not_starting_with_the_prefix_runs_whole(
    family, checkpoint, family_set, one_torch_thread
):
    """A unit holding an input of another image (its pixels are not the prefix's) runs it in the
    plain forward, in the unit's order beside the inputs on the prefix; every state equals the
    plain forward's."""
    instructions, images = family_set
    folder = checkpoint(family)
    first, other = str(images["bowl"][0]), str(images["knife"][0])
    a, b = instructions[0].id, instructions[2].id
    keys = (InputKey(first, a), InputKey(other, b), InputKey(first, b), InputKey(first, ""))
    loaded = load_model(str(folder), dtype="float32", device="cpu")
    engine = GenericEngine(loaded, "last", {i.id: i for i in instructions}, PRESETS["native"])
    unit = Unit("mixed", first, (keys[:3], keys[3:]))
    image_processor = loaded.processor.image_processor
    _, suffixes = engine.shared(unit)
    assert set(suffixes) == {keys[0], keys[2], keys[3]}
    assert loaded.processor.image_processor is image_processor  # given back after the unit
    ours = states_of(engine, [unit])
    expected = reference(folder, keys, {i.id: i.text for i in instructions}, [first])
    for key in keys:
        assert relative_error(ours[key], expected[key, "last"]) <= TOLERANCE, key


def test_the_prefix_stops_where_a_token_merges_across_the_boundary(checkpoint, family_set):
    """LLaVA's text-only head ``USER: `` ends in a space that the instruction's first word takes
    (``Ġset``): the prefix is the head's tokens but its last."""
    instructions, _ = family_set
    loaded = load_model(str(checkpoint("llava")), dtype="float32", device="cpu")
    engine = GenericEngine(loaded, "last", {i.id: i for i in instructions}, PRESETS["native"])
    keys = tuple(InputKey("", i.id) for i in instructions)
    head = loaded.tokenizer(engine.head(None), add_special_tokens=False)["input_ids"]
    prefix, suffixes = engine.shared(Unit("text", None, (keys,)))
    assert engine.head(None) == "USER: " and prefix.length == len(head) - 1
    for key in keys:
        whole = engine.encode(key)["input_ids"][0]
        assert whole[: prefix.length].tolist() == head[:-1]
        assert torch.equal(suffixes[key], whole[prefix.length :])
