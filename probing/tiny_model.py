"""Build a small random Qwen3-VL checkpoint offline, deterministically (tests, demos, benchmarks).

The folder it writes is an ordinary Hugging Face checkpoint (config, safetensors, tokenizer,
processor, chat template), loaded back through ``AutoProcessor`` and
``AutoModelForImageTextToText`` exactly like Psi0 or Qwen3-VL-2B. The tokenizer is a byte-level
BPE trained with ``tokenizers`` on the prompt set, with Qwen's special tokens and a chat template
that renders messages the way Qwen3-VL's does. The same spec and seed give the same bytes.

``ensure_tiny_model("tiny")`` builds the registry's ``tiny`` model once, into
``cache_dir()/models/tiny``, and returns that folder afterwards.

Example:
    >>> path = ensure_tiny_model("tiny", root=tiny_model_dir.parent)     # already built: found
    >>> path == tiny_model_dir, sorted(p.name for p in path.glob("*.safetensors"))
    (True, ['model.safetensors'])
    >>> json.loads((path / RECIPE_FILE).read_text())["spec"]["hidden_size"]
    64
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from collections.abc import Iterable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from affprobe.io import cache_dir, sha256_json
from prompts import load_instructions

#: Qwen's special tokens, in the order they get ids 0.. in the tiny vocabulary.
SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

#: A chat template rendering like Qwen3-VL's (no default system message).
CHAT_TEMPLATE = (
    "{%- for message in messages %}"
    "{{- '<|im_start|>' + message['role'] + '\\n' }}"
    "{%- if message['content'] is string %}{{- message['content'] }}"
    "{%- else %}{%- for item in message['content'] %}"
    "{%- if item['type'] == 'image' %}{{- '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{%- elif item['type'] == 'video' %}{{- '<|vision_start|><|video_pad|><|vision_end|>' }}"
    "{%- elif item['type'] == 'text' %}{{- item['text'] }}"
    "{%- endif %}{%- endfor %}{%- endif %}"
    "{{- '<|im_end|>\\n' }}"
    "{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<|im_start|>assistant\\n' }}{%- endif %}"
)

RECIPE_FILE = "affprobe_tiny.json"

#: The steps of :func:`build_tiny_model`, as its progress bar names them.
BUILD_STEPS = ("tokenizer", "weights", "files")


@dataclass(frozen=True)
class TinySpec:
    """Sizes of a random Qwen3-VL. The defaults make the embedded ``tiny`` model."""

    seed: int = 0
    vocab_size: int = 1024
    hidden_size: int = 64
    intermediate_size: int = 128
    num_layers: int = 4
    num_heads: int = 4
    num_kv_heads: int = 2
    head_dim: int = 16
    mrope_section: tuple[int, int, int] = (2, 3, 3)
    vision_depth: int = 2
    vision_hidden_size: int = 32
    vision_intermediate_size: int = 64
    vision_heads: int = 2
    patch_size: int = 8
    deepstack_visual_indexes: tuple[int, ...] = (0, 1)
    num_position_embeddings: int = 64
    #: The processor resizes images to at most this many pixels (640x480 -> 128x96: 48 tokens).
    max_pixels: int = 128 * 96
    min_pixels: int = 32 * 32


#: The registry's tiny models: name -> spec.
TINY_SPECS: dict[str, TinySpec] = {
    "tiny": TinySpec(seed=0),
    "tiny-control": TinySpec(seed=1),
}


def tokenizer_corpus() -> list[str]:
    """The text the tiny tokenizer is trained on: the prompt set (as the model sees it) and the
    words of the chat template."""
    texts = ["user assistant system", "You are a helpful assistant."]
    for instruction in load_instructions():
        texts += [instruction.text, instruction.text.lower()]
    return texts


def train_tokenizer(corpus: Iterable[str], vocab_size: int):
    """A byte-level BPE of ``vocab_size`` trained on ``corpus``, the Qwen special tokens first."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tokenizer.train_from_iterator(list(corpus), trainer)
    return tokenizer


def _processor(spec: TinySpec, corpus: list[str]):
    from transformers import PreTrainedTokenizerFast, Qwen3VLProcessor
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor
    from transformers.models.qwen3_vl.video_processing_qwen3_vl import Qwen3VLVideoProcessor

    bpe = train_tokenizer(corpus, vocab_size=spec.vocab_size - 24)
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=bpe,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=list(SPECIAL_TOKENS[1:]),
        chat_template=CHAT_TEMPLATE,
    )
    image_processor = Qwen2VLImageProcessor(
        patch_size=spec.patch_size,
        merge_size=2,
        temporal_patch_size=2,
        size={"shortest_edge": spec.min_pixels, "longest_edge": spec.max_pixels},
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
    )
    video_processor = Qwen3VLVideoProcessor(
        patch_size=spec.patch_size, merge_size=2, temporal_patch_size=2
    )
    processor = Qwen3VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=CHAT_TEMPLATE,
    )
    return processor, {token: bpe.token_to_id(token) for token in SPECIAL_TOKENS}


def _config(spec: TinySpec, ids: dict[str, int]):
    from transformers import Qwen3VLConfig

    return Qwen3VLConfig(
        text_config={
            "vocab_size": spec.vocab_size,
            "hidden_size": spec.hidden_size,
            "intermediate_size": spec.intermediate_size,
            "num_hidden_layers": spec.num_layers,
            "num_attention_heads": spec.num_heads,
            "num_key_value_heads": spec.num_kv_heads,
            "head_dim": spec.head_dim,
            "max_position_embeddings": 4096,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 10000.0,
                "mrope_section": list(spec.mrope_section),
                "mrope_interleaved": True,
            },
            "pad_token_id": ids["<|endoftext|>"],
        },
        vision_config={
            "depth": spec.vision_depth,
            "hidden_size": spec.vision_hidden_size,
            "intermediate_size": spec.vision_intermediate_size,
            "num_heads": spec.vision_heads,
            "patch_size": spec.patch_size,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "out_hidden_size": spec.hidden_size,
            "num_position_embeddings": spec.num_position_embeddings,
            "deepstack_visual_indexes": list(spec.deepstack_visual_indexes),
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=True,
    )


def build_tiny_model(
    out_dir: str | os.PathLike[str], spec: TinySpec = TinySpec(), corpus: list[str] | None = None,
    *, progress: bool = False,
) -> Path:
    """Write a random Qwen3-VL checkpoint described by ``spec`` into ``out_dir`` (atomically).

    ``corpus`` (default: :func:`tokenizer_corpus`) is the text the tokenizer is trained on.
    The same spec and corpus give byte-identical files. ``progress`` shows a bar over the
    build's steps (tokenizer, weights, files).
    """
    import torch
    from tqdm.auto import tqdm
    from transformers import Qwen3VLForConditionalGeneration
    from transformers.utils import logging as hf_logging

    out_dir = Path(out_dir)
    steps = tqdm(BUILD_STEPS, desc="build tiny model", unit="step", disable=not progress)
    steps.set_postfix_str(BUILD_STEPS[0])
    corpus = tokenizer_corpus() if corpus is None else list(corpus)
    processor, ids = _processor(spec, corpus)
    steps.update()
    steps.set_postfix_str(BUILD_STEPS[1])
    config = _config(spec, ids)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(spec.seed)
        model = Qwen3VLForConditionalGeneration(config).eval()
    steps.update()
    steps.set_postfix_str(BUILD_STEPS[2])

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        verbosity = hf_logging.get_verbosity()
        hf_logging.set_verbosity_error()
        hf_logging.disable_progress_bar()
        try:
            model.save_pretrained(tmp)
            processor.save_pretrained(tmp)
        finally:
            hf_logging.enable_progress_bar()
            hf_logging.set_verbosity(verbosity)
        recipe = {"spec": asdict(spec), "corpus_sha256": sha256_json(corpus)}
        (tmp / RECIPE_FILE).write_text(json.dumps(recipe, indent=2) + "\n", encoding="utf-8")
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
        steps.update()
    finally:
        steps.close()
        if tmp.exists():
            shutil.rmtree(tmp)
    return out_dir


def build_notice(name: str, folder: str | os.PathLike[str]) -> str:
    """The line :func:`ensure_tiny_model` prints when it starts building ``name`` into
    ``folder``."""
    return f"building the tiny model {name!r} in {folder} (once: later runs reuse it)"


def ensure_tiny_model(name: str = "tiny", root: str | os.PathLike[str] | None = None, *,
                      progress: bool = False) -> Path:
    """The folder of the registry's tiny model ``name``, built on first use.

    ``root`` defaults to ``cache_dir()/models``. The build says so in one line on stderr
    (:func:`build_notice`: the name and the folder); ``progress`` adds a bar over its steps.
    Concurrent first uses (e.g. torchrun ranks) are safe: each builds into its own temporary
    folder and the first rename wins.
    """
    if name not in TINY_SPECS:
        raise ValueError(f"unknown tiny model {name!r}; expected one of {', '.join(TINY_SPECS)}")
    folder = Path(root) if root is not None else cache_dir() / "models"
    target = folder / name
    if (target / RECIPE_FILE).exists():
        return target
    tmp_target = folder / f".{name}.build-{os.getpid()}"
    print(build_notice(name, target), file=sys.stderr, flush=True)
    build_tiny_model(tmp_target, TINY_SPECS[name], progress=progress)
    try:
        os.rename(tmp_target, target)
    except OSError:  # another process finished first: keep its copy
        shutil.rmtree(tmp_target, ignore_errors=True)
        if not (target / RECIPE_FILE).exists():
            raise
    return target


def bench_spec(seed: int = 0) -> TinySpec:
    """A bench-size random Qwen3-VL: 8 layers, hidden 256, 192 image tokens per 640x480 image."""
    return replace(
        TinySpec(seed=seed),
        hidden_size=256,
        intermediate_size=768,
        num_layers=8,
        num_heads=4,
        num_kv_heads=2,
        head_dim=64,
        mrope_section=(8, 12, 12),
        vision_depth=4,
        vision_hidden_size=128,
        vision_intermediate_size=256,
        vision_heads=4,
        patch_size=8,
        num_position_embeddings=256,
        deepstack_visual_indexes=(1, 2, 3),
        max_pixels=256 * 192,
    )
