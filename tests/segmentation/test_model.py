"""Backbone taps (Eq. 6), the decoder's forward contract, freezing and parameter counts."""

from __future__ import annotations

import pytest
import torch

from affprobe.checkpoints import CheckpointNotFoundError
from segmentation.backbone import FrozenDinov2, load_backbone, random_backbone, tiny_backbone_dir
from segmentation.config import ModelConfig
from segmentation.model import AffordanceDecoderModel, build_model, trained_parameter_count


def test_taps_are_block_outputs_without_cls_and_registers():
    backbone = load_backbone("tiny", norm=False)
    captured = {}
    hooks = [
        layer.register_forward_hook(lambda _m, _i, out, k=k: captured.__setitem__(k, out))
        for k, layer in enumerate(backbone.model.encoder.layer)
    ]
    x = torch.rand(2, 3, 56, 70)
    try:
        taps = backbone(x)
    finally:
        for h in hooks:
            h.remove()
    assert len(taps) == 4
    for block, tap in zip((2, 5, 8, 11), taps, strict=True):
        out = captured[block][0] if isinstance(captured[block], tuple) else captured[block]
        assert out.shape[1] == 1 + 4 + 4 * 5  # CLS, 4 registers, 4 x 5 patches
        expected = out[:, 5:].transpose(1, 2).reshape(2, 32, 4, 5)
        torch.testing.assert_close(tap, expected, rtol=0, atol=0)
    # row-major patch order: the patch at row 1, column 3 is token 5 + 1 * 5 + 3
    torch.testing.assert_close(taps[0][:, :, 1, 3], captured[2][:, 5 + 8], rtol=0, atol=0)


def test_normed_taps_are_the_final_layernorm_of_the_block_outputs():
    """``tap_norm`` (the default) applies the backbone's final LayerNorm to hidden_states[k + 1],
    as transformers' own Dinov2WithRegistersBackbone does with ``apply_layernorm``."""
    from transformers import Dinov2WithRegistersBackbone, Dinov2WithRegistersModel

    assert ModelConfig().tap_norm and build_model(ModelConfig(backbone="tiny")).backbone.norm
    taps = load_backbone("tiny")(x := torch.rand(2, 3, 56, 70))
    raw = Dinov2WithRegistersModel.from_pretrained(tiny_backbone_dir()).eval()
    with torch.no_grad():
        hidden = raw(pixel_values=x, output_hidden_states=True).hidden_states
        hf = Dinov2WithRegistersBackbone.from_pretrained(
            tiny_backbone_dir(), out_features=[f"stage{k + 1}" for k in (2, 5, 8, 11)],
            apply_layernorm=True, reshape_hidden_states=True).eval()(x).feature_maps
    for k, tap, reference in zip((2, 5, 8, 11), taps, hf, strict=True):
        tokens = torch.nn.functional.layer_norm(hidden[k + 1], (32,), raw.layernorm.weight,
                                                raw.layernorm.bias, raw.config.layer_norm_eps)
        expected = tokens[:, 5:].transpose(1, 2).reshape(2, 32, 4, 5)
        torch.testing.assert_close(tap, expected, rtol=0, atol=1e-6)
        torch.testing.assert_close(tap, reference, rtol=0, atol=1e-6)
        assert not torch.allclose(tap, hidden[k + 1][:, 5:].transpose(1, 2).reshape(2, 32, 4, 5))


def test_backbone_frozen_in_eval_and_without_graph(narrow):
    model = build_model(ModelConfig(**narrow))
    model.train()
    assert not model.backbone.training and model.detail.training
    assert not any(p.requires_grad for p in model.backbone.parameters())
    x = torch.rand(1, 3, 28, 28, requires_grad=True)
    assert not any(t.requires_grad for t in model.backbone(x))
    out = model(torch.rand(2, 3, 28, 28))
    (out["logits"].mean() + out["normals"].mean()).backward()
    assert all(p.grad is None for p in model.backbone.parameters())
    assert all(p.grad is not None for p in model.decoder.parameters())


def test_forward_contract_and_unit_normals(narrow):
    model = build_model(ModelConfig(**narrow)).eval()
    out = model(torch.rand(2, 3, 42, 56))
    assert out["logits"].shape == (2, 7, 42, 56) and out["logits"].dtype == torch.float32
    assert out["normals"].shape == (2, 3, 42, 56)
    torch.testing.assert_close(out["normals"].norm(dim=1), torch.ones(2, 42, 56))
    seg_only = build_model(ModelConfig(**narrow, no_normals=True))
    assert seg_only(torch.rand(1, 3, 28, 28))["normals"] is None
    assert trained_parameter_count(seg_only) < trained_parameter_count(model)


def test_bad_sizes_and_missing_backbone_give_clear_errors(narrow, tmp_path):
    model = build_model(ModelConfig(**narrow))
    with pytest.raises(ValueError, match="not divisible by the backbone patch size 14"):
        model(torch.rand(1, 3, 50, 56))
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        model(torch.rand(3, 28, 28))
    with pytest.raises(CheckpointNotFoundError, match="facebook/dinov2-with-registers-base"):
        build_model(ModelConfig(backbone="dinov2-base"))
    with pytest.raises(CheckpointNotFoundError, match=str(tmp_path / "nope")):
        build_model(ModelConfig(backbone=str(tmp_path / "nope")))
    with pytest.raises(ValueError, match="unknown arch"):
        build_model(ModelConfig(arch="unet"))
    with pytest.raises(ValueError, match="out of range"):
        load_backbone("tiny", taps=(2, 5, 8, 12))


def test_tiny_backbone_is_deterministic(tmp_path, monkeypatch):
    first = load_backbone("tiny").state_dict()
    monkeypatch.setenv("AFFPROBE_CACHE", str(tmp_path / "other"))
    assert tiny_backbone_dir().is_relative_to(tmp_path / "other")
    second = load_backbone("tiny").state_dict()
    assert all(torch.equal(first[k], second[k]) for k in first)


def test_trained_parameter_count_vit_b_and_vit_s():
    """Sec. 4.1: 5.6M trained parameters over ViT-B (6.5% of 86M), 5.2M over ViT-S."""
    counts = {}
    for name in ("dinov2-base", "dinov2-small"):
        with torch.device("meta"):  # shapes only: no memory, no random init
            backbone = random_backbone(name)
            model = AffordanceDecoderModel(backbone, ModelConfig())
        assert isinstance(backbone, FrozenDinov2)
        counts[name] = (
            trained_parameter_count(model),
            sum(p.numel() for p in backbone.parameters()),
        )
    trained_b, frozen_b = counts["dinov2-base"]
    assert abs(trained_b - 5.6e6) <= 0.2e6
    assert abs(counts["dinov2-small"][0] - 5.2e6) <= 0.2e6
    assert 85e6 < frozen_b < 88e6
    assert 0.060 < trained_b / frozen_b < 0.070
