"""Small random checkpoints of other Hugging Face families, with their processors, built offline.

What the generic extraction path is tested and benchmarked on: for each family a random model
(a few layers) saved with ``save_pretrained`` next to the processor its Hub checkpoints ship
(the family's image processor and processor class, a chat template rendering as the family's
does, or none for PaliGemma), around a byte-level BPE trained with ``tokenizers`` on the prompt
set (as :mod:`probing.tiny_model` does for Qwen3-VL) and the family's special tokens. The
folders load back through ``AutoProcessor`` / ``AutoTokenizer`` and the ``Auto`` model classes
like any Hub checkpoint; the same family, spec and seed give the same bytes.

Example:
    >>> path = build_family_model("gpt2", scratch / "gpt2")
    >>> json.loads((path / "config.json").read_text())["model_type"]
    'gpt2'
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from affprobe.io import sha256_json
from probing.tiny_model import tokenizer_corpus, train_tokenizer

#: The families :func:`build_family_model` builds: Hugging Face ``model_type`` values.
FAMILIES: tuple[str, ...] = (
    "qwen2_vl", "qwen2_5_vl", "llava", "idefics3", "paligemma", "gemma3", "gpt2", "bert",
)
#: The families without an image input (text-only extraction).
TEXT_FAMILIES: tuple[str, ...] = ("gpt2", "bert")
RECIPE_FILE = "affprobe_family.json"

_QWEN_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>",
                "<|vision_end|>", "<|image_pad|>", "<|video_pad|>")
_QWEN_TEMPLATE = (
    "{%- for message in messages %}{{- '<|im_start|>' + message['role'] + '\\n' }}"
    "{%- for item in message['content'] %}"
    "{%- if item['type'] == 'image' %}{{- '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{%- elif item['type'] == 'text' %}{{- item['text'] }}{%- endif %}{%- endfor %}"
    "{{- '<|im_end|>\\n' }}{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<|im_start|>assistant\\n' }}{%- endif %}"
)
#: LLaVA-1.5's conversation format: ``USER: <image>\n... ASSISTANT:``.
_LLAVA_TEMPLATE = (
    "{%- for message in messages %}{{- message['role'] | upper + ': ' }}"
    "{%- for item in message['content'] %}"
    "{%- if item['type'] == 'image' %}{{- '<image>\\n' }}"
    "{%- elif item['type'] == 'text' %}{{- item['text'] }}{%- endif %}{%- endfor %}"
    "{{- ' ' }}{%- endfor %}{%- if add_generation_prompt %}{{- 'ASSISTANT:' }}{%- endif %}"
)
#: Idefics3's (SmolVLM's) template.
_IDEFICS3_TEMPLATE = (
    "<|im_start|>{% for message in messages %}{{ message['role'] | capitalize }}"
    "{% if message['content'][0]['type'] == 'image' %}{{ ':' }}{% else %}{{ ': ' }}{% endif %}"
    "{% for line in message['content'] %}{% if line['type'] == 'text' %}{{ line['text'] }}"
    "{% elif line['type'] == 'image' %}{{ '<image>' }}{% endif %}{% endfor %}"
    "<end_of_utterance>\n{% endfor %}{% if add_generation_prompt %}{{ 'Assistant:' }}{% endif %}"
)
#: Gemma 3's template (its ``<bos>`` is part of the rendered text).
_GEMMA3_TEMPLATE = (
    "{{ bos_token }}{%- for message in messages %}"
    "{{- '<start_of_turn>' + ('model' if message['role'] == 'assistant' else message['role'])"
    " + '\\n' }}{%- for item in message['content'] %}"
    "{%- if item['type'] == 'image' %}{{- '<start_of_image>' }}"
    "{%- elif item['type'] == 'text' %}{{- item['text'] }}{%- endif %}{%- endfor %}"
    "{{- '<end_of_turn>\\n' }}{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<start_of_turn>model\\n' }}{%- endif %}"
)


@dataclass(frozen=True)
class FamilySpec:
    """Sizes of a random family checkpoint. The defaults make the test-size models."""

    seed: int = 0
    hidden_size: int = 64
    intermediate_size: int = 128
    num_layers: int = 3
    num_heads: int = 4
    num_kv_heads: int = 2
    vision_hidden_size: int = 32
    vision_layers: int = 2
    vision_heads: int = 2
    patch_size: int = 8
    #: The side of the square image the fixed-size vision towers (LLaVA, PaliGemma, Gemma 3,
    #: Idefics3's tiles) see; Qwen2-VL resizes within ``max_pixels`` instead.
    image_size: int = 32
    max_pixels: int = 128 * 96


def bench_family_spec(seed: int = 0) -> FamilySpec:
    """A bench-size spec: 6 layers, hidden 256; a vision tower of 4 layers, hidden 128, on
    64-pixel images (tiles for Idefics3) or up to 256x192 pixels (Qwen2-VL)."""
    return replace(
        FamilySpec(seed=seed), hidden_size=256, intermediate_size=768, num_layers=6,
        num_heads=4, num_kv_heads=2, vision_hidden_size=128, vision_layers=4, vision_heads=4,
        patch_size=8, image_size=64, max_pixels=256 * 192,
    )


def _corpus() -> list[str]:
    return tokenizer_corpus() + ["USER ASSISTANT User Assistant model"]


def _tokenizer(specials: tuple[str, ...], vocab: int, **kwargs: Any):
    """A byte-level BPE over the prompt set with ``specials`` first, as a fast tokenizer."""
    from transformers import PreTrainedTokenizerFast

    bpe = train_tokenizer(_corpus(), vocab_size=vocab)
    bpe.add_special_tokens(list(specials))
    return PreTrainedTokenizerFast(tokenizer_object=bpe, **kwargs)


def _text(spec: FamilySpec, **extra: Any) -> dict[str, Any]:
    """The decoder's sizes in the names most configs use."""
    return dict(
        vocab_size=1024, hidden_size=spec.hidden_size, intermediate_size=spec.intermediate_size,
        num_hidden_layers=spec.num_layers, num_attention_heads=spec.num_heads,
        num_key_value_heads=spec.num_kv_heads, max_position_embeddings=2048, **extra,
    )


def _ids(tokenizer: Any, *tokens: str) -> list[int]:
    return [tokenizer.convert_tokens_to_ids(t) for t in tokens]


def _qwen(spec: FamilySpec, version: str):
    from transformers import (
        Qwen2_5_VLConfig,
        Qwen2_5_VLForConditionalGeneration,
        Qwen2_5_VLProcessor,
        Qwen2VLConfig,
        Qwen2VLForConditionalGeneration,
        Qwen2VLProcessor,
    )
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor
    from transformers.models.qwen2_vl.video_processing_qwen2_vl import Qwen2VLVideoProcessor

    tokenizer = _tokenizer(_QWEN_TOKENS, 1000, eos_token="<|im_end|>", pad_token="<|endoftext|>",
                           chat_template=_QWEN_TEMPLATE)
    image_processor = Qwen2VLImageProcessor(
        patch_size=spec.patch_size, merge_size=2, temporal_patch_size=2,
        size={"shortest_edge": 32 * 32, "longest_edge": spec.max_pixels},
        image_mean=[0.5] * 3, image_std=[0.5] * 3,
    )
    video_processor = Qwen2VLVideoProcessor(patch_size=spec.patch_size, merge_size=2,
                                            temporal_patch_size=2)
    head_dim = spec.hidden_size // spec.num_heads
    quarter = head_dim // 8
    section = [head_dim // 2 - 2 * (3 * quarter // 2), 3 * quarter // 2, 3 * quarter // 2]
    pad, eos = _ids(tokenizer, "<|endoftext|>", "<|im_end|>")
    text = _text(spec, rope_parameters={"rope_type": "default", "rope_theta": 10000.0,
                                         "mrope_section": section},
                 pad_token_id=pad, bos_token_id=pad, eos_token_id=eos)
    image, video, start, end = _ids(tokenizer, "<|image_pad|>", "<|video_pad|>",
                                    "<|vision_start|>", "<|vision_end|>")
    tokens = dict(image_token_id=image, video_token_id=video, vision_start_token_id=start,
                  vision_end_token_id=end)
    vision = dict(depth=spec.vision_layers, hidden_size=spec.hidden_size,
                  num_heads=spec.vision_heads, patch_size=spec.patch_size,
                  spatial_merge_size=2, temporal_patch_size=2)
    if version == "qwen2_vl":
        vision.update(embed_dim=spec.vision_hidden_size, mlp_ratio=2)
        config = Qwen2VLConfig(text_config=text, vision_config=vision, **tokens)
        network, processor_class = Qwen2VLForConditionalGeneration, Qwen2VLProcessor
    else:
        vision.update(hidden_size=spec.vision_hidden_size, out_hidden_size=spec.hidden_size,
                      intermediate_size=2 * spec.vision_hidden_size, window_size=32,
                      fullatt_block_indexes=[spec.vision_layers - 1])
        config = Qwen2_5_VLConfig(text_config=text, vision_config=vision, **tokens)
        network, processor_class = Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor
    processor = processor_class(image_processor=image_processor, tokenizer=tokenizer,
                                video_processor=video_processor, chat_template=_QWEN_TEMPLATE)
    return network(config), processor


def _llava(spec: FamilySpec):
    from transformers import (
        CLIPImageProcessor,
        LlavaConfig,
        LlavaForConditionalGeneration,
        LlavaProcessor,
    )

    tokenizer = _tokenizer(("<unk>", "<s>", "</s>", "<image>"), 1000, bos_token="<s>",
                           eos_token="</s>", unk_token="<unk>", pad_token="<unk>")
    side = spec.image_size
    image_processor = CLIPImageProcessor(size={"shortest_edge": side},
                                         crop_size={"height": side, "width": side})
    processor = LlavaProcessor(
        image_processor=image_processor, tokenizer=tokenizer, patch_size=spec.patch_size,
        vision_feature_select_strategy="default", num_additional_image_tokens=1,
        chat_template=_LLAVA_TEMPLATE,
    )
    config = LlavaConfig(
        text_config={"model_type": "llama", **_text(spec, pad_token_id=0)},
        vision_config={
            "model_type": "clip_vision_model", "hidden_size": spec.vision_hidden_size,
            "intermediate_size": 2 * spec.vision_hidden_size,
            "num_hidden_layers": spec.vision_layers, "num_attention_heads": spec.vision_heads,
            "image_size": side, "patch_size": spec.patch_size, "projection_dim": spec.hidden_size,
        },
        image_token_id=_ids(tokenizer, "<image>")[0],
        vision_feature_select_strategy="default", vision_feature_layer=-2,
    )
    return LlavaForConditionalGeneration(config), processor


def _idefics3(spec: FamilySpec):
    from transformers import (
        Idefics3Config,
        Idefics3ForConditionalGeneration,
        Idefics3ImageProcessor,
        Idefics3Processor,
    )

    tiles = tuple(f"<row_{i + 1}_col_{j + 1}>" for i in range(6) for j in range(6))
    tokenizer = _tokenizer(
        ("<|endoftext|>", "<|im_start|>", "<end_of_utterance>", "<fake_token_around_image>",
         "<image>", "<global-img>", *tiles),
        1000, eos_token="<end_of_utterance>", pad_token="<|endoftext|>",
    )
    side = spec.image_size
    scale = 2
    image_processor = Idefics3ImageProcessor(
        size={"longest_edge": 2 * side}, max_image_size={"longest_edge": side},
        do_image_splitting=True, image_mean=[0.5] * 3, image_std=[0.5] * 3,
    )
    per_tile = (side // spec.patch_size) ** 2 // scale**2
    processor = Idefics3Processor(image_processor=image_processor, tokenizer=tokenizer,
                                  image_seq_len=per_tile, chat_template=_IDEFICS3_TEMPLATE)
    config = Idefics3Config(
        text_config={"model_type": "llama", **_text(spec, pad_token_id=0)},
        vision_config={
            "hidden_size": spec.vision_hidden_size,
            "intermediate_size": 2 * spec.vision_hidden_size,
            "num_hidden_layers": spec.vision_layers, "num_attention_heads": spec.vision_heads,
            "image_size": side, "patch_size": spec.patch_size,
        },
        scale_factor=scale, image_token_id=_ids(tokenizer, "<image>")[0],
    )
    return Idefics3ForConditionalGeneration(config), processor


def _siglip(spec: FamilySpec) -> dict[str, Any]:
    return {
        "model_type": "siglip_vision_model", "hidden_size": spec.vision_hidden_size,
        "intermediate_size": 2 * spec.vision_hidden_size, "num_hidden_layers": spec.vision_layers,
        "num_attention_heads": spec.vision_heads, "image_size": spec.image_size,
        "patch_size": spec.patch_size,
    }


def _paligemma(spec: FamilySpec):
    from transformers import (
        PaliGemmaConfig,
        PaliGemmaForConditionalGeneration,
        PaliGemmaProcessor,
        SiglipImageProcessor,
    )

    tokenizer = _tokenizer(("<pad>", "<eos>", "<bos>", "<image>"), 1000, bos_token="<bos>",
                           eos_token="<eos>", pad_token="<pad>")
    side = spec.image_size
    image_processor = SiglipImageProcessor(size={"height": side, "width": side})
    image_processor.image_seq_length = (side // spec.patch_size) ** 2
    processor = PaliGemmaProcessor(image_processor=image_processor, tokenizer=tokenizer)
    head_dim = spec.hidden_size // spec.num_heads
    config = PaliGemmaConfig(
        text_config={"model_type": "gemma", "head_dim": head_dim, **_text(spec, pad_token_id=0)},
        vision_config=_siglip(spec),
        projection_dim=spec.hidden_size, image_token_id=_ids(tokenizer, "<image>")[0],
    )
    config.text_config.vocab_size = 1024
    return PaliGemmaForConditionalGeneration(config), processor


def _gemma3(spec: FamilySpec):
    from transformers import (
        Gemma3Config,
        Gemma3ForConditionalGeneration,
        Gemma3ImageProcessor,
        Gemma3Processor,
    )

    specials = ("<pad>", "<eos>", "<bos>", "<start_of_turn>", "<end_of_turn>",
                "<start_of_image>", "<end_of_image>", "<image_soft_token>")
    tokenizer = _tokenizer(
        specials, 1000, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
        extra_special_tokens={"image_token": "<image_soft_token>",
                              "boi_token": "<start_of_image>", "eoi_token": "<end_of_image>"},
    )
    side = spec.image_size
    image_processor = Gemma3ImageProcessor(size={"height": side, "width": side},
                                           image_mean=[0.5] * 3, image_std=[0.5] * 3)
    per_side = side // spec.patch_size // 2
    processor = Gemma3Processor(image_processor=image_processor, tokenizer=tokenizer,
                                image_seq_length=per_side**2, chat_template=_GEMMA3_TEMPLATE)
    boi, eoi, image = _ids(tokenizer, "<start_of_image>", "<end_of_image>", "<image_soft_token>")
    config = Gemma3Config(
        text_config=_text(spec, head_dim=spec.hidden_size // spec.num_heads, sliding_window=16,
                          pad_token_id=0),
        vision_config=_siglip(spec), mm_tokens_per_image=per_side**2,
        boi_token_index=boi, eoi_token_index=eoi, image_token_index=image,
    )
    return Gemma3ForConditionalGeneration(config), processor


def _gpt2(spec: FamilySpec):
    from transformers import GPT2Config, GPT2LMHeadModel

    tokenizer = _tokenizer(("<|endoftext|>",), 1000, bos_token="<|endoftext|>",
                           eos_token="<|endoftext|>")
    config = GPT2Config(vocab_size=1024, n_embd=spec.hidden_size, n_layer=spec.num_layers,
                        n_head=spec.num_heads, n_positions=512, bos_token_id=0, eos_token_id=0)
    return GPT2LMHeadModel(config), tokenizer


def _bert(spec: FamilySpec):
    from tokenizers import processors
    from transformers import BertConfig, BertModel

    specials = ("[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]")
    tokenizer = _tokenizer(specials, 1000, pad_token="[PAD]", unk_token="[UNK]",
                           cls_token="[CLS]", sep_token="[SEP]", mask_token="[MASK]")
    cls, sep = _ids(tokenizer, "[CLS]", "[SEP]")
    tokenizer._tokenizer.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", special_tokens=[("[CLS]", cls), ("[SEP]", sep)]
    )
    config = BertConfig(vocab_size=1024, hidden_size=spec.hidden_size,
                        intermediate_size=spec.intermediate_size,
                        num_hidden_layers=spec.num_layers, num_attention_heads=spec.num_heads,
                        max_position_embeddings=512, pad_token_id=0)
    return BertModel(config), tokenizer


_BUILDERS: dict[str, Callable[[FamilySpec], tuple[Any, Any]]] = {
    "qwen2_vl": lambda spec: _qwen(spec, "qwen2_vl"),
    "qwen2_5_vl": lambda spec: _qwen(spec, "qwen2_5_vl"),
    "llava": _llava,
    "idefics3": _idefics3,
    "paligemma": _paligemma,
    "gemma3": _gemma3,
    "gpt2": _gpt2,
    "bert": _bert,
}


def build_family_model(
    family: str, out_dir: str | os.PathLike[str], spec: FamilySpec = FamilySpec()
) -> Path:
    """Write a random checkpoint of ``family`` (one of :data:`FAMILIES`) with its processor (or
    tokenizer) into ``out_dir``, atomically; returns the folder."""
    import torch
    from transformers.utils import logging as hf_logging

    if family not in _BUILDERS:
        raise ValueError(f"unknown family {family!r}; expected one of {', '.join(FAMILIES)}")
    out_dir = Path(out_dir)
    verbosity = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    tmp = None
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(spec.seed)
            model, processor = _BUILDERS[family](spec)
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
        model.eval().save_pretrained(tmp)
        processor.save_pretrained(tmp)
        recipe = {"family": family, "spec": asdict(spec), "corpus_sha256": sha256_json(_corpus())}
        (tmp / RECIPE_FILE).write_text(json.dumps(recipe, indent=2) + "\n", encoding="utf-8")
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    finally:
        hf_logging.enable_progress_bar()
        hf_logging.set_verbosity(verbosity)
        if tmp is not None and tmp.exists():
            shutil.rmtree(tmp)
    return out_dir
