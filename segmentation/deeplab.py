"""The DeepLabV3-ResNet50 control of Sec. 5: torchvision's model, fully fine-tuned, mask only.

It shares the pipeline of the main model (data, loss family, scorer) through the same forward
contract: ``model(images [B, 3, H, W] in [0, 1]) -> {"logits": [B, 7, H, W], "normals": None}``.
Weights start random unless a local file is given; nothing is ever downloaded. A local file may
hold either a whole torchvision DeepLabV3-ResNet50 state dict (e.g. the COCO one; its classifier's
last layer is replaced for the 7 classes) or a ResNet-50 ImageNet state dict (the backbone only).

Example:
    >>> model = build_deeplabv3(None).eval()
    >>> out = model(torch.rand(1, 3, 64, 64))
    >>> out["logits"].shape, out["normals"]
    (torch.Size([1, 7, 64, 64]), None)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from affprobe.taxonomy import NUM_AFFORDANCES
from affprobe.weights import load_pickled, load_safetensors

#: ImageNet statistics, which torchvision's ResNet weights expect.
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
#: The config field naming an optional local weights file.
WEIGHTS_FIELD = "deeplab_weights"


class DeepLabV3Affordance(nn.Module):
    """torchvision DeepLabV3-ResNet50 with 7 affordance logits, behind the toolkit's contract."""

    arch = "deeplabv3"

    def __init__(self) -> None:
        super().__init__()
        from torchvision.models.segmentation import deeplabv3_resnet50

        self.net = deeplabv3_resnet50(
            weights=None, weights_backbone=None, num_classes=NUM_AFFORDANCES, aux_loss=False
        )
        self.register_buffer("mean", torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGE_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor | None]:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images [B, 3, H, W], got {list(images.shape)}")
        x = (images - self.mean) / self.std
        # The image-pooling branch normalises one 1x1 value per image: batch statistics of a
        # single image are undefined, so a 1-image training batch uses the running ones there.
        pool_norm = self.net.classifier[0].convs[-1][2]
        single = self.training and images.shape[0] == 1
        if single:
            pool_norm.eval()
        try:
            logits = self.net(x)["out"]  # already upsampled to H, W
        finally:
            if single:
                pool_norm.train()
        return {"logits": logits, "normals": None}

    def load_local_weights(self, path: str | os.PathLike[str],
                           allow_pickle: bool = False) -> list[str]:
        """Load a local DeepLabV3-ResNet50 or ResNet-50 state dict; return the keys left random.
        A pickled file (``.pth``) loads only with ``allow_pickle`` (affprobe.weights)."""
        path = Path(path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"DeepLabV3 weights file {path} does not exist")
        fix = "restore it, or pass another --deeplab-weights"
        if path.suffix == ".safetensors":
            state = load_safetensors(path, fix=fix)
        else:
            state = load_pickled(path, allow_pickle=allow_pickle, fix=fix)
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        if not isinstance(state, dict) or not state:
            raise ValueError(f"{path}: expected a state dict of tensors")
        if any(k.startswith("backbone.") for k in state):
            target: nn.Module = self.net
            own = self.net.state_dict()
            state = {
                k: v for k, v in state.items() if k in own and own[k].shape == v.shape
            }  # drops aux_classifier and the 21-class last layer
        elif "conv1.weight" in state:
            target = self.net.backbone
            own = target.state_dict()
            state = {k: v for k, v in state.items() if k in own}  # drops fc
        else:
            raise ValueError(
                f"{path}: neither a DeepLabV3-ResNet50 state dict (keys 'backbone.*') nor a "
                "ResNet-50 one (key 'conv1.weight')"
            )
        if not state:
            raise ValueError(f"{path}: no tensor matched the DeepLabV3-ResNet50 layout")
        missing, _ = target.load_state_dict(state, strict=False)
        return list(missing)


def initialisation(config: Any) -> str | None:
    """How a run's DeepLabV3 control started: ``"pretrained"`` (a local weights file) or
    ``"random init"``; None for the decoder over DINOv2."""
    if getattr(config, "arch", None) != DeepLabV3Affordance.arch:
        return None
    return "pretrained" if getattr(config, WEIGHTS_FIELD, None) else "random init"


def build_deeplabv3(config: Any | None = None) -> DeepLabV3Affordance:
    """The control model; ``config.deeplab_weights`` (if set) names a local weights file."""
    model = DeepLabV3Affordance()
    weights = getattr(config, WEIGHTS_FIELD, None) if config is not None else None
    if weights:
        model.load_local_weights(weights, allow_pickle=getattr(config, "allow_pickle", False))
    return model
