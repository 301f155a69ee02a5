"""Fixtures shared by the segmentation tests: a private cache, synthetic scenes, tiny runs.

Every test runs with ``AFFPROBE_CACHE`` pointing at the session's private cache (``seg_cache``,
shared with the doctests, so the tiny random DINOv2 is built once) and on one torch thread (the
test machines have few cores, shared with other jobs). Runs are tiny: the tiny backbone under
a narrow decoder, trained here or saved untrained in the trainer's run format. The isolation
models are tiny random SAM and Grounding DINO checkpoints saved with their processors, as on
the hub (the detector's BERT vocabulary is written here).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from affprobe.device import torch_threads
from affprobe.runfolder import mark_folder
from affprobe.synth import render_dataset
from affprobe.taxonomy import CATEGORIES as UMD_CATEGORIES
from segmentation.checkpoint import save_weights
from segmentation.config import TrainConfig
from segmentation.model import build_model

#: Five categories whose parts cover all seven affordances.
CATEGORIES = ("knife", "spoon", "hammer", "turner", "cup")
#: A narrow decoder for runs whose quality does not matter.
NARROW = dict(
    backbone="tiny",
    detail_channels=(4, 4, 4, 4),
    proj_channels=8,
    fusion_channels=8,
    decoder_channels=(8, 8, 8, 8),
    normal_hidden=4,
)
#: The decoder of the learning tests: small, but wide enough to learn the synthetic scenes.
SMALL = dict(
    detail_channels=(16, 32, 32, 48),
    proj_channels=16,
    fusion_channels=48,
    decoder_channels=(48, 32, 32, 16),
    normal_hidden=8,
)


@pytest.fixture(autouse=True)
def _segmentation_env(seg_cache: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setenv("AFFPROBE_CACHE", str(seg_cache))
    with torch_threads(1):
        yield


def _render(folder: Path, instances: int, frames: int, **kwargs) -> Path:
    return render_dataset(folder / "umd", instances, frames, progress=False, **kwargs)


@pytest.fixture(scope="session")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """5 categories x 2 instances x 2 frames at 96x128 (7 train / 3 val / 10 test frames)."""
    return _render(tmp_path_factory.mktemp("scenes"), 2, 2, height=96, width=128,
                   categories=CATEGORIES)


@pytest.fixture(scope="session")
def training_scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """5 categories x 2 instances x 10 frames at 96x128 (35 train / 15 val frames)."""
    return _render(tmp_path_factory.mktemp("training-scenes"), 2, 10, height=96, width=128,
                   categories=CATEGORIES)


@pytest.fixture(scope="session")
def eval_scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A knife and a mug, 2 instances x 1 frame at 64x80 (2 test frames)."""
    return _render(tmp_path_factory.mktemp("eval-scenes"), 2, 1, seed=3, height=64, width=80,
                   categories=["knife", "mug"])


@pytest.fixture(scope="session")
def narrow() -> dict:
    """The settings of a narrow decoder over the tiny backbone (``ModelConfig(**narrow)``)."""
    return dict(NARROW)


@pytest.fixture(scope="session")
def make_run(seg_cache: Path) -> Callable[..., Path]:
    """``make_run(folder, data, **settings)``: an untrained narrow run in the trainer's format
    (56 px crop, exact synthetic normals)."""

    def make(folder: Path, data: Path, **settings) -> Path:
        config = TrainConfig(data=str(data), out=str(folder), crop=56, size=56,
                             normals_source="file", normals_cache="none",
                             **{**NARROW, **settings})
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("AFFPROBE_CACHE", str(seg_cache))
            torch.manual_seed(0)
            model = build_model(config)
        mark_folder(folder, "segment train", config)
        save_weights(model, folder / "best.safetensors", config.arch)
        return folder

    return make


@pytest.fixture(scope="session")
def narrow_run(tmp_path_factory: pytest.TempPathFactory, make_run, eval_scenes: Path) -> Path:
    """An untrained narrow run over the tiny backbone, for ``eval_scenes``."""
    return make_run(tmp_path_factory.mktemp("narrow") / "run", eval_scenes)


@pytest.fixture
def train_config(training_scenes: Path) -> Callable[..., TrainConfig]:
    """``train_config(out, **settings)``: the learning tests' config (84 px, 2 per batch)."""

    def make(out: Path, **settings) -> TrainConfig:
        base = dict(data=str(training_scenes), out=str(out), backbone="tiny", crop=84, size=84,
                    batch_size=2, num_workers=0, augment=False, lr=5e-3, warmup_epochs=0.5,
                    **SMALL)
        return TrainConfig(**{**base, **settings})

    return make


@pytest.fixture
def segment(capsys: pytest.CaptureFixture) -> Callable[[list[str]], tuple[int, str, str]]:
    """``segment(argv)`` runs the command line: ``(exit code, stdout, stderr)``."""
    from segmentation.cli import main

    def run(argv: list[str]) -> tuple[int, str, str]:
        code = main(argv)
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    return run


@pytest.fixture(scope="session")
def write_pairs() -> Callable[[Path, list[str], list[np.ndarray]], Path]:
    """``write_pairs(folder, names, label_maps)``: label PNGs as the evaluation reads them."""
    from segmentation.evaluate import write_label_png

    def write(folder: Path, names: list[str], maps: list[np.ndarray]) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        for name, labels in zip(names, maps, strict=True):
            write_label_png(folder / name, labels)
        return folder

    return write


@pytest.fixture(scope="session")
def tiny_sam(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random SAM (64 px input, 16 px patches, 16 px low-resolution masks) and its processor."""
    from transformers import SamConfig, SamImageProcessor, SamModel, SamProcessor

    folder = tmp_path_factory.mktemp("tiny-sam")
    config = SamConfig(
        vision_config=dict(hidden_size=16, num_hidden_layers=2, num_attention_heads=2,
                           image_size=64, patch_size=16, output_channels=16, window_size=2,
                           global_attn_indexes=[1], num_pos_feats=8, mlp_dim=32,
                           initializer_range=0.02),
        prompt_encoder_config=dict(hidden_size=16, image_size=64, patch_size=16,
                                   mask_input_channels=4),
        mask_decoder_config=dict(hidden_size=16, mlp_dim=32, num_hidden_layers=2,
                                 num_attention_heads=2, iou_head_hidden_dim=16),
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        SamModel(config).save_pretrained(folder)
    SamProcessor(SamImageProcessor(
        size={"longest_edge": 64}, pad_size={"height": 64, "width": 64},
        mask_size={"longest_edge": 16}, mask_pad_size={"height": 16, "width": 16},
    )).save_pretrained(folder)
    return folder


@pytest.fixture(scope="session")
def blind_sam(tiny_sam: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny SAM with its mask decoder's last upscaling layer zeroed: every mask logit is
    exactly 0, so every box gets an empty mask (thresholded at logit > 0), as a real SAM can."""
    from transformers import SamModel, SamProcessor

    folder = tmp_path_factory.mktemp("blind-sam")
    model = SamModel.from_pretrained(tiny_sam)
    with torch.no_grad():
        model.mask_decoder.upscale_conv2.weight.zero_()
        model.mask_decoder.upscale_conv2.bias.zero_()
    model.save_pretrained(folder)
    SamProcessor.from_pretrained(tiny_sam).save_pretrained(folder)
    return folder


def _bert_vocab(path: Path, words: list[str]) -> Path:
    """A BERT vocabulary whose special ids are bert-base-uncased's: Grounding DINO hard-codes
    [CLS] 101, [SEP] 102, '.' 1012 and '?' 1029 to split the prompt into phrases."""
    vocab = ["[PAD]", *(f"[unused{i}]" for i in range(99)), "[UNK]", "[CLS]", "[SEP]", "[MASK]"]
    for token, index in ((".", 1012), ("?", 1029)):
        vocab += [f"[unused{i}]" for i in range(len(vocab), index)] + [token]
    path.write_text("\n".join(vocab + words) + "\n", encoding="utf-8")
    return path


@pytest.fixture(scope="session")
def tiny_gdino(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random Grounding DINO (Swin with 8 channels, a 1-layer BERT, 10 queries) and its
    processor (shortest side 64, longest 100), with a local vocabulary of the prompts' words."""
    from transformers import (
        BertTokenizer,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
    )

    folder = tmp_path_factory.mktemp("tiny-gdino")
    words = ["a", "an", "handheld", "tool", "utensil", "implement", *UMD_CATEGORIES]
    tokenizer = BertTokenizer(str(_bert_vocab(folder / "vocab.txt", words)), do_lower_case=True)
    config = GroundingDinoConfig(
        backbone_config=dict(model_type="swin", embed_dim=8, depths=[1, 1, 1, 1],
                             num_heads=[1, 1, 1, 1], window_size=4, image_size=64,
                             out_features=["stage2", "stage3", "stage4"], out_indices=[2, 3, 4]),
        text_config=dict(model_type="bert", vocab_size=1030 + len(words), hidden_size=16,
                         num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                         max_position_embeddings=64),
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_ffn_dim=16, decoder_ffn_dim=16,
        encoder_attention_heads=2, decoder_attention_heads=2, num_queries=10, max_text_len=32,
        encoder_n_points=1, decoder_n_points=1,
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        GroundingDinoForObjectDetection(config).save_pretrained(folder)
    processor = GroundingDinoProcessor(
        GroundingDinoImageProcessor(size={"shortest_edge": 64, "longest_edge": 100}), tokenizer)
    processor.save_pretrained(folder)
    return folder
