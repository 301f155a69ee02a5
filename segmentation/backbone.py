"""The frozen DINOv2-with-registers encoder and its four patch-token taps (Sec. 4.1, Eq. 6).

Registry names: ``dinov2-base`` (facebook/dinov2-with-registers-base, ViT-B/14, the paper's),
``dinov2-small`` (ViT-S/14, the ablation), ``tiny`` (a random 12-block DINOv2 with registers,
hidden size 32, built deterministically into ``cache_dir()/models/dinov2-tiny`` on first use, for
tests and demos) and ``tiny-small`` (its ViT-S counterpart for the demo's backbone ablation:
hidden size 16, one head, into ``cache_dir()/models/dinov2-tiny-small``). Anything else is a
local folder or a Hugging Face id, resolved offline unless ``allow_download``.

Example:
    >>> backbone = load_backbone("tiny")
    >>> [tuple(tap.shape) for tap in backbone(torch.rand(1, 3, 56, 70))]
    [(1, 32, 4, 5), (1, 32, 4, 5), (1, 32, 4, 5), (1, 32, 4, 5)]
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import nn

from affprobe.checkpoints import resolve_checkpoint
from affprobe.io import cache_dir, read_json
from affprobe.weights import loading_weights, weight_files
from segmentation.config import BACKBONE_BLOCKS, BACKBONE_PATCH_SIZE, BACKBONES, DEFAULT_TAPS

#: ImageNet statistics, as in the DINOv2 image processor.
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)

_TINY_CONFIG = dict(
    hidden_size=32,
    num_hidden_layers=BACKBONE_BLOCKS,
    num_attention_heads=2,
    mlp_ratio=2,
    patch_size=BACKBONE_PATCH_SIZE,
    image_size=112,
    num_register_tokens=4,
)
_TINY_SEED = 0
#: The random backbones built locally: registry name -> (cache folder name, config). The
#: ``-small`` one halves the width as ViT-S/14 halves ViT-B/14's (384 vs 768).
_TINY_BACKBONES = {
    "tiny": ("dinov2-tiny", _TINY_CONFIG),
    "tiny-small": ("dinov2-tiny-small", {**_TINY_CONFIG, "hidden_size": 16,
                                         "num_attention_heads": 1}),
}


@contextlib.contextmanager
def _quiet_transformers() -> Iterator[None]:
    """Hide transformers' per-file loading / saving bars (a backbone loads in about a second)."""
    from transformers.utils import logging as hf_logging

    enabled = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        if enabled:
            hf_logging.enable_progress_bar()


def tiny_backbone_dir(name: str = "tiny") -> Path:
    """Build (once) and return the folder of a tiny random DINOv2-with-registers checkpoint
    (``tiny`` or ``tiny-small``)."""
    folder, settings = _TINY_BACKBONES[name]
    target = cache_dir() / "models" / folder
    if (target / "config.json").is_file():
        return target
    from safetensors.torch import save_file
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(_TINY_SEED)
        model = Dinov2WithRegistersModel(Dinov2WithRegistersConfig(**settings))
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder}.", dir=target.parent))
    try:
        # Not save_pretrained: under torchrun it writes nothing on the ranks other than 0.
        model.config.to_json_file(tmp / "config.json")
        save_file(model.state_dict(), str(tmp / "model.safetensors"), metadata={"format": "pt"})
        try:
            os.rename(tmp, target)
        except OSError:  # another process built it first
            if not (target / "config.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def resolve_backbone(name_or_path: str, allow_download: bool = False) -> Path:
    """Local folder of a backbone: registry name, folder or hub id (offline by default)."""
    if name_or_path in _TINY_BACKBONES:
        return tiny_backbone_dir(name_or_path)
    source = BACKBONES.get(name_or_path) or name_or_path
    return resolve_checkpoint(
        source, allow_download=allow_download, what="DINOv2 backbone", flag="--allow-download"
    )


class FrozenDinov2(nn.Module):
    """A DINOv2-with-registers model that returns patch-token grids of the tapped blocks.

    It is frozen (no parameter requires grad), always in eval mode, and runs under
    ``torch.no_grad`` so no activations are kept for backward. Input: normalised images
    [B, 3, H, W] with H and W multiples of the patch size; output: one [B, d, H/p, W/p] map per tap
    (CLS and register tokens dropped): ``hidden_states[k + 1]``, the output of block k, passed
    through the model's final LayerNorm when ``norm`` (as DINOv2's
    ``get_intermediate_layers(..., norm=True)``).
    """

    def __init__(self, model: nn.Module, taps: tuple[int, ...] = DEFAULT_TAPS,
                 norm: bool = True) -> None:
        super().__init__()
        config = model.config
        if getattr(config, "model_type", None) != "dinov2_with_registers":
            raise ValueError(
                f"backbone must be a DINOv2 with registers (model_type 'dinov2_with_registers'), "
                f"got {getattr(config, 'model_type', None)!r}"
            )
        bad = [t for t in taps if not 0 <= t < config.num_hidden_layers]
        if bad:
            raise ValueError(
                f"taps {bad} out of range: the backbone has blocks "
                f"0..{config.num_hidden_layers - 1}"
            )
        self.model = model
        self.taps = tuple(taps)
        self.norm = bool(norm)
        self.hidden_size = int(config.hidden_size)
        self.patch_size = int(config.patch_size)
        self.num_prefix_tokens = 1 + int(config.num_register_tokens)
        self.requires_grad_(False)
        super().train(False)

    def train(self, mode: bool = True) -> FrozenDinov2:
        """Stay in eval mode whatever the parent module asks (the backbone is a fixed prior)."""
        return super().train(False)

    def check_size(self, height: int, width: int) -> None:
        """Raise ``ValueError`` unless the patch size divides both sides."""
        if height % self.patch_size or width % self.patch_size:
            raise ValueError(
                f"input size {height}x{width} is not divisible by the backbone patch size "
                f"{self.patch_size}; use e.g. {self.patch_size * max(1, height // self.patch_size)}"
            )

    def forward(self, pixel_values: torch.Tensor) -> list[torch.Tensor]:
        batch, _, height, width = pixel_values.shape
        self.check_size(height, width)
        grid = (height // self.patch_size, width // self.patch_size)
        with torch.no_grad():
            out = self.model(pixel_values=pixel_values, output_hidden_states=True)
            maps = []
            for block in self.taps:
                tokens = out.hidden_states[block + 1]
                if self.norm:
                    tokens = self.model.layernorm(tokens)
                tokens = tokens[:, self.num_prefix_tokens :]
                maps.append(tokens.transpose(1, 2).reshape(batch, self.hidden_size, *grid))
        return maps


def load_backbone(
    name_or_path: str = "dinov2-base",
    *,
    taps: tuple[int, ...] = DEFAULT_TAPS,
    norm: bool = True,
    allow_download: bool = False,
    allow_pickle: bool = False,
) -> FrozenDinov2:
    """Load a frozen DINOv2-with-registers backbone by registry name, folder or hub id
    (``norm``: the final LayerNorm on the taps). A folder holding only pickled weights
    (``pytorch_model.bin``) loads only with ``allow_pickle`` (``affprobe.weights.weight_files``).
    """
    from transformers import Dinov2WithRegistersModel

    folder = resolve_backbone(name_or_path, allow_download=allow_download)
    fix = ("delete the folder; it is rebuilt on the next use" if name_or_path in _TINY_BACKBONES
           else "restore the backbone's checkpoint folder")
    read_json(folder / "config.json", fix=fix)  # a missing or corrupt config, named
    files = weight_files(folder, allow_pickle)  # pickled weights only with allow_pickle
    safe = files[0].suffix == ".safetensors"
    where = files[0] if len(files) == 1 else folder
    with loading_weights(where, "the DINOv2 backbone", fix), _quiet_transformers():
        model = Dinov2WithRegistersModel.from_pretrained(folder, dtype=torch.float32,
                                                         use_safetensors=safe)
    return FrozenDinov2(model, taps, norm)


def random_backbone(
    name: str = "dinov2-base", *, taps: tuple[int, ...] = DEFAULT_TAPS
) -> FrozenDinov2:
    """A randomly initialised backbone with the architecture of ``name`` (for benchmarks only).

    ``dinov2-base`` / ``dinov2-small`` use the published ViT-B/14 and ViT-S/14 shapes; nothing is
    downloaded.
    """
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    shapes = {
        "dinov2-base": dict(hidden_size=768, num_attention_heads=12),
        "dinov2-small": dict(hidden_size=384, num_attention_heads=6),
        "tiny": dict(_TINY_CONFIG),
    }
    if name not in shapes:
        raise ValueError(f"unknown backbone shape {name!r}; expected one of {', '.join(shapes)}")
    config = dict(num_hidden_layers=BACKBONE_BLOCKS, patch_size=BACKBONE_PATCH_SIZE,
                  image_size=518, num_register_tokens=4)
    config.update(shapes[name])
    return FrozenDinov2(Dinov2WithRegistersModel(Dinov2WithRegistersConfig(**config)), taps)
