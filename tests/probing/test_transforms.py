"""Image transforms: the pixels the processor receives are Psi0's (its torchvision ops applied
directly), each registry model has its default, and the store records the transform."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from PIL import Image
from torchvision.transforms import InterpolationMode, v2

from affprobe.taxonomy import CATEGORIES
from probing.cli import main
from probing.config import ExtractConfig, RunConfig
from probing.extract import extract_store
from probing.extract.inputs import Inputs
from probing.extract.plan import check_existing
from probing.models import REGISTRY, resolve_model
from probing.pipeline import extract_configs
from probing.router import Router
from probing.samples import InputKey, render_prompt
from probing.transforms import (
    PRESET_SOURCES,
    PRESETS,
    parse_image_transform,
    resolve_image_transform,
)

NEAREST = InterpolationMode.NEAREST
#: Psi0's image ops, built the way its code builds them (src/psi/config/augmentation.py:
#: ``ResizeImage`` = ``v2.Resize(size, interpolation=NEAREST)``, ``CenterCrop`` =
#: ``v2.CenterCrop``), with the sizes its released scripts pass (pretraining:
#: ``Qwen3vlModelTransform``, resize only; post-training and fine-tuning: ``Psi0ModelTransform``,
#: resize then centre crop) and ``Psi0ModelTransform``'s class default.
PSI0_OPS = {
    "psi0-egodex": lambda: [v2.Resize((270, 480), interpolation=NEAREST)],  # pretrain-egodex
    "psi0-he": lambda: [v2.Resize((240, 320), interpolation=NEAREST)],  # pretrain-he
    "psi0-posttrain-he": lambda: [v2.Resize((240, 320), interpolation=NEAREST),  # posttrain-he,
                                  v2.CenterCrop((240, 320))],  # finetune-real
    "psi0-finetune-simple": lambda: [v2.Resize((180, 320), interpolation=NEAREST),
                                     v2.CenterCrop((180, 320))],  # finetune-simple
    "psi0-class-default": lambda: [v2.Resize(224, interpolation=NEAREST), v2.CenterCrop(224)],
    "90x160": lambda: [v2.Resize((90, 160), interpolation=NEAREST)],
    "native": lambda: [],
}
TOLERANCE = 1e-5  # relative: max |ours - reference| / max |reference| per (image, layer)


def psi0_pixels(image: Image.Image, name: str) -> Image.Image:
    for op in PSI0_OPS[name]():
        image = op(image)
    return image


def test_the_processor_receives_psi0s_pixels_for_every_preset(tiny_loaded, tiny_images):
    path = str(tiny_images["mug"][0])  # 640x480 random noise
    key = InputKey(path, "")
    with Image.open(path) as raw:
        image = raw.convert("RGB")
    processor = tiny_loaded.processor.image_processor
    native = processor(images=[image], return_tensors="pt")["pixel_values"]
    sizes = {}
    for name in PSI0_OPS:
        prepared = Inputs(tiny_loaded, {}, parse_image_transform(name)).image_inputs(path, [key])
        reference = processor(images=[psi0_pixels(image, name)], return_tensors="pt")
        assert torch.equal(prepared.pixel_values, reference["pixel_values"]), name
        assert torch.equal(prepared.grid_thw, reference["image_grid_thw"]), name
        sizes[name] = psi0_pixels(image, name).size
        if name != "native":  # the transform changes what the model sees
            same_shape = prepared.pixel_values.shape == native.shape
            assert not same_shape or not torch.equal(prepared.pixel_values, native), name
    assert sizes == {"psi0-egodex": (480, 270), "psi0-he": (320, 240),
                     "psi0-posttrain-he": (320, 240), "psi0-finetune-simple": (320, 180),
                     "psi0-class-default": (224, 224), "90x160": (160, 90),
                     "native": (640, 480)}


def test_each_registry_model_has_its_default_and_bad_names_are_refused():
    defaults = {name: resolve_image_transform(None, spec).name for name, spec in REGISTRY.items()}
    assert defaults["psi0"] == "psi0-he"  # EgoDex 200K, then Humanoid Everyday 30K steps
    assert defaults["psi0-egodex"] == defaults["psi0-ego10"] == "psi0-egodex"
    assert defaults["psi0-he-only"] == "psi0-he"
    assert defaults["qwen3-vl-2b"] == defaults["tiny"] == defaults["tiny-control"] == "native"
    assert resolve_image_transform(None).name == "native"  # a folder outside the registry
    assert resolve_image_transform("psi0-class-default", REGISTRY["psi0"]).name == \
        "psi0-class-default"
    assert parse_image_transform(" 240 x 320 ") == parse_image_transform("240x320")
    assert parse_image_transform("240x320").describe() == PRESETS["psi0-he"].describe()
    with pytest.raises(ValueError, match=r"unknown image transform 'psi0'; expected native, "
                       r"psi0-egodex, psi0-he, psi0-posttrain-he, psi0-finetune-simple, "
                       r"psi0-class-default, or HxW"):
        parse_image_transform("psi0")
    with pytest.raises(ValueError, match="'0x320': height and width must be at least 1"):
        parse_image_transform("0x320")


def test_probe_run_gives_the_control_the_models_image_transform(tiny_env, tmp_path):
    config = RunConfig(model="psi0", checkpoint=str(tiny_env), control=str(tiny_env),
                       out=str(tmp_path))

    def transforms(config):
        resolved = [resolve_model(model, checkpoint) for model, checkpoint in config.models()]
        return [e.image_transform for e in extract_configs(config, resolved, tmp_path)]

    assert transforms(config) == ["psi0-he", "psi0-he"]  # the control is a plain folder
    swapped = dataclasses.replace(config, model=str(tiny_env), checkpoint=None, control="psi0",
                                  control_checkpoint=str(tiny_env))
    assert transforms(swapped) == ["native", "native"]  # the model's default, not the control's
    explicit = dataclasses.replace(
        config, extract=ExtractConfig(image_transform="psi0-finetune-simple"))
    assert transforms(explicit) == ["psi0-finetune-simple", "psi0-finetune-simple"]


def test_each_psi0_preset_cites_its_script_and_the_old_name_is_refused_by_its_new_ones(
        tmp_path, planted):
    """One preset per released script, named for it; ``psi0-post`` (the 224 class default,
    which no released script uses) is refused naming the new names, and what recorded it (a
    store, a partial run, a router) reads as ``psi0-class-default``."""
    scripts = {name: source for name, (_, source) in PRESET_SOURCES.items()}
    assert "pretrain-egodex-psi0-fast.sh" in scripts["psi0-egodex"]
    assert "pretrain-he-psi0-fast.sh" in scripts["psi0-he"]
    assert all(s in scripts["psi0-posttrain-he"]
               for s in ("posttrain-he-psi0.sh", "finetune-real-psi0.sh"))
    assert "finetune-simple-psi0.sh" in scripts["psi0-finetune-simple"]
    assert "class default" in scripts["psi0-class-default"]
    assert set(PRESETS) == set(PSI0_OPS) - {"90x160"}  # each preset's pixels are checked above
    with pytest.raises(ValueError) as error:
        ExtractConfig(model="psi0", out=str(tmp_path / "x"), image_transform="psi0-post").validate()
    message = str(error.value)
    assert "\n" not in message and "'psi0-class-default'" in message
    assert all(n in message for n in ("psi0-posttrain-he", "psi0-finetune-simple"))

    old = {"name": "psi0-post", "ops": PRESETS["psi0-class-default"].describe()}
    store = planted.store(tmp_path / "old", image_transform=old, pooling="last")
    manifest = {**store.manifest, "image_transform": PRESETS["psi0-class-default"].record()}
    assert check_existing(store.path, manifest) == store.conditions  # resumable under the new name
    router = Router(classes=("grasp", "cut"), class_ids=(1, 2), layer=0, pooling="last",
                    image_transform="psi0-post", model="m", config_hash="c",
                    weights_fingerprint="w", probe="linear", accuracy=1.0, seed=42,
                    weights={"coef": np.eye(2), "intercept": np.zeros(2)})
    assert router.image_transform == "psi0-class-default"


def umd_folder(root, seed: int = 0):
    """One random 480x640 frame per UMD category, in the UMD layout."""
    rng = np.random.default_rng(seed)
    for category in CATEGORIES:
        folder = root / "tools" / f"{category}_01"
        folder.mkdir(parents=True)
        pixels = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / f"{category}_01_00000001_rgb.jpg", quality=90)
    return root


def plain_image_states(model_dir, image: Image.Image) -> np.ndarray:
    """``image_only`` the naive way: the processor and one forward with
    ``output_hidden_states=True``; the last token of every layer."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    processor = AutoProcessor.from_pretrained(model_dir)
    model = AutoModelForImageTextToText.from_pretrained(model_dir, dtype=torch.float32).eval()
    prompt = render_prompt(processor, "image_only", None)
    inputs = processor(text=[prompt], images=[image], return_tensors="pt")
    with torch.no_grad():
        hidden = model(**inputs, output_hidden_states=True).hidden_states
    return torch.stack([h[0, -1] for h in hidden]).numpy()


def relative_error(ours: np.ndarray, reference: np.ndarray) -> float:
    return float((np.abs(ours - reference).max(-1) / np.abs(reference).max(-1)).max())


@pytest.mark.slow
def test_probe_extract_psi0_with_psi0_he_feeds_psi0s_pixels(
    tmp_path, tiny_env, one_torch_thread, capsys
):
    images = umd_folder(tmp_path / "umd")
    out = tmp_path / "psi0"
    argv = ["extract", "--model", "psi0", "--checkpoint", str(tiny_env), "--images", str(images),
            "--per-category", "1", "--conditions", "image_only", "--out", str(out)]
    assert main([*argv, "--image-transform", "psi0-he"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["model"] == "psi0"
    assert manifest["image_transform"] == {
        "name": "psi0-he",
        "ops": ["v2.Resize(size=(240, 320), interpolation=InterpolationMode.NEAREST)"],
    }
    assert json.loads((out / "run.json").read_text())["config"]["image_transform"] == "psi0-he"
    store = extract_store(ExtractConfig(model="psi0", checkpoint=str(tiny_env), out=str(out),
                                        images=str(images), per_category=1,
                                        conditions=("image_only",)), progress=False)
    states = store.states("image_only")  # a rerun with the model's default: the same store
    for category in ("knife", "mug"):
        row = int(np.flatnonzero(store.index["object"].to_numpy() == category)[0])
        with Image.open(store.index["image_path"][row]) as raw:
            image = raw.convert("RGB")
        psi0 = plain_image_states(tiny_env, psi0_pixels(image, "psi0-he"))
        assert relative_error(states[row], psi0) <= TOLERANCE, category
        native = plain_image_states(tiny_env, image)
        assert relative_error(states[row], native) > 100 * TOLERANCE, category
    # A store of one transform is not extended or resumed with another.
    capsys.readouterr()
    assert main([*argv, "--image-transform", "native"]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]  # after transformers' progress
    assert error.startswith("probe extract: error:") and "image_transform: {'name': 'psi0-he'" \
        in error and "{'name': 'native', 'ops': []} in this run" in error
