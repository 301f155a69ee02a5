"""The DeepLabV3-ResNet50 control: the forward contract, full fine-tuning, the same evaluation,
and local weights (nothing is downloaded)."""

from __future__ import annotations

import pytest
import torch

from segmentation.checkpoint import load_run
from segmentation.deeplab import DeepLabV3Affordance, build_deeplabv3
from segmentation.evaluate import evaluate_checkpoint


@pytest.mark.slow
def test_deeplabv3_control_runs_through_the_same_evaluation(eval_scenes, make_run, tmp_path):
    run = make_run(tmp_path / "dl", eval_scenes, arch="deeplabv3")
    model, config = load_run(run)
    assert isinstance(model, DeepLabV3Affordance) and config.arch == "deeplabv3"
    out = model(torch.rand(2, 3, 56, 56))
    assert out["logits"].shape == (2, 7, 56, 56) and out["normals"] is None
    # Fully fine-tuned: every parameter trains, even from a 1-image batch (ASPP pooling).
    model.train()
    model(torch.rand(1, 3, 56, 56))["logits"].sum().backward()
    assert all(p.requires_grad and p.grad is not None for p in model.parameters())
    model.eval()
    result = evaluate_checkpoint(run, eval_scenes, tmp_path / "ev", progress=False)
    assert result.summary["normals"] is None and result.summary["arch"] == "deeplabv3"
    assert result.summary["images"] == 2


@pytest.mark.slow
def test_deeplabv3_local_weights_load_exactly_and_nothing_is_downloaded(tmp_path):
    torch.manual_seed(1)
    source = build_deeplabv3(None).eval()
    torch.save(source.net.state_dict(), tmp_path / "full.pth")
    torch.save(source.net.backbone.state_dict(), tmp_path / "backbone.pth")
    x = torch.rand(1, 3, 64, 64)

    class Config:
        deeplab_weights = str(tmp_path / "full.pth")
        allow_pickle = True  # a .pth is a pickle: read only with --allow-pickle

    torch.manual_seed(2)
    loaded = build_deeplabv3(Config()).eval()
    torch.testing.assert_close(loaded(x)["logits"], source(x)["logits"])
    torch.manual_seed(3)
    backbone_only = build_deeplabv3(None)
    assert backbone_only.load_local_weights(tmp_path / "backbone.pth", allow_pickle=True) == []
    for key, value in source.net.backbone.state_dict().items():
        torch.testing.assert_close(backbone_only.net.backbone.state_dict()[key], value)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        backbone_only.load_local_weights(tmp_path / "absent.pth")
