"""The trained readout R_theta over the frozen backbone (Sec. 4.1, Eq. 6-10, Fig. 1).

``build_model(config)`` returns a module with the forward contract every architecture follows:
``model(images)`` with ``images`` float [B, 3, H, W], RGB in [0, 1] (normalisation happens inside)
returns ``{"logits": [B, 7, H, W], "normals": [B, 3, H, W] unit vectors, or None}``.

Widths (defaults, ViT-B/14 at 448 x 448): spatial-detail encoder sigma 32/64/96/128 channels at
448/224/112/56 (double conv-BN-ReLU per stage, stride 2 from stage 1 on); 1x1 projections rho of the
four 768-channel taps to 256 each; fusion psi 1024 -> 256 at 32 x 32; fusion stages g_1..g_4 to
160/112/64/32 channels at 56/112/224/448; affordance head 1x1 32 -> 7; normal head 3x3 32 -> 32,
ReLU, 1x1 32 -> 3, L2 normalisation. That is 5,541,002 trained parameters with ViT-B and 5,147,786
with ViT-S (the paper: 5.6M and 5.2M).

Example:
    >>> model = build_model(ModelConfig(backbone="tiny"))
    >>> out = model(torch.rand(1, 3, 56, 56))
    >>> out["logits"].shape, out["normals"].shape
    (torch.Size([1, 7, 56, 56]), torch.Size([1, 3, 56, 56]))
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from affprobe.taxonomy import NUM_AFFORDANCES
from segmentation.backbone import IMAGE_MEAN, IMAGE_STD, FrozenDinov2, load_backbone
from segmentation.config import ARCHITECTURES, ModelConfig
from segmentation.deeplab import build_deeplabv3

#: The affordance head's initial probability (its bias is the logit of it).
PRIOR = 0.01


def double_conv(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    """Two 3x3 conv-BN-ReLU; the first may stride."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
        nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


class SpatialDetailEncoder(nn.Module):
    """sigma: a from-scratch CNN giving skips S_0..S_3 at 1, 1/2, 1/4 and 1/8 of the input."""

    def __init__(self, channels: tuple[int, ...] = (32, 64, 96, 128)) -> None:
        super().__init__()
        stages, previous = [], 3
        for j, width in enumerate(channels):
            stages.append(double_conv(previous, width, stride=1 if j == 0 else 2))
            previous = width
        self.stages = nn.ModuleList(stages)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        skips, x = [], image
        for stage in self.stages:
            x = stage(x)
            skips.append(x)
        return skips


class FusionDecoder(nn.Module):
    """rho (1x1 projections), psi (fusion to X_0) and g_1..g_4 (upsample, concat skip, mix)."""

    def __init__(self, tap_channels: int, config: ModelConfig) -> None:
        super().__init__()
        if len(config.decoder_channels) != len(config.detail_channels):
            raise ValueError(
                f"decoder_channels {config.decoder_channels} and detail_channels "
                f"{config.detail_channels} must have the same length (one fusion stage per skip)"
            )
        self.projections = nn.ModuleList(
            nn.Conv2d(tap_channels, config.proj_channels, 1) for _ in config.taps
        )
        self.fuse = double_conv(config.proj_channels * len(config.taps), config.fusion_channels)
        stages, previous = [], config.fusion_channels
        for width, skip in zip(
            config.decoder_channels, reversed(config.detail_channels), strict=True
        ):
            stages.append(double_conv(previous + skip, width))
            previous = width
        self.stages = nn.ModuleList(stages)
        self.out_channels = previous

    def forward(self, taps: list[torch.Tensor], skips: list[torch.Tensor]) -> torch.Tensor:
        x = self.fuse(
            torch.cat([proj(t) for proj, t in zip(self.projections, taps, strict=True)], dim=1)
        )
        for stage, skip in zip(self.stages, reversed(skips), strict=True):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = stage(torch.cat([x, skip], dim=1))
        return x


class NormalHead(nn.Module):
    """conv 3x3, ReLU, conv 1x1, then per-pixel L2 normalisation onto the unit sphere (Eq. 10)."""

    def __init__(self, in_channels: int, hidden: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, 3, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        raw = self.conv2(F.relu(self.conv1(x))).float()
        return F.normalize(raw, dim=1, eps=1e-6)


class AffordanceDecoderModel(nn.Module):
    """Frozen DINOv2 taps + spatial-detail encoder -> 7 affordance logits, a unit normal field."""

    #: State-dict prefixes that are not trained and not saved with a run.
    frozen_prefixes: tuple[str, ...] = ("backbone.",)

    def __init__(self, backbone: FrozenDinov2, config: ModelConfig) -> None:
        super().__init__()
        if tuple(config.taps) != backbone.taps:
            raise ValueError(
                f"config taps {config.taps} differ from the backbone's {backbone.taps}"
            )
        self.backbone = backbone
        self.detail = SpatialDetailEncoder(tuple(config.detail_channels))
        self.decoder = FusionDecoder(backbone.hidden_size, config)
        self.affordance_head = nn.Conv2d(self.decoder.out_channels, NUM_AFFORDANCES, 1)
        # Start at a 1% prior instead of 0.5: every class covers < 1-3% of the pixels.
        nn.init.constant_(self.affordance_head.bias, -math.log((1 - PRIOR) / PRIOR))
        self.normal_head = (
            None
            if config.no_normals
            else NormalHead(self.decoder.out_channels, config.normal_hidden)
        )
        self.register_buffer("mean", torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGE_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor | None]:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be [B, 3, H, W], got {list(images.shape)}")
        self.backbone.check_size(*images.shape[-2:])
        x = (images - self.mean) / self.std
        trunk = self.decoder(self.backbone(x), self.detail(x))
        return {
            "logits": self.affordance_head(trunk).float(),
            "normals": None if self.normal_head is None else self.normal_head(trunk),
        }


def trained_parameter_count(model: nn.Module) -> int:
    """Number of parameters that receive gradients (the readout, not the frozen backbone)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def build_model(config: ModelConfig) -> nn.Module:
    """The model named by ``config.arch``: ``dinov2-decoder`` (default) or ``deeplabv3``."""
    if config.arch == "dinov2-decoder":
        backbone = load_backbone(
            config.backbone, taps=tuple(config.taps), norm=config.tap_norm,
            allow_download=config.allow_download, allow_pickle=config.allow_pickle,
        )
        return AffordanceDecoderModel(backbone, config)
    if config.arch == "deeplabv3":
        return build_deeplabv3(config)
    raise ValueError(f"unknown arch {config.arch!r}; expected one of {', '.join(ARCHITECTURES)}")
