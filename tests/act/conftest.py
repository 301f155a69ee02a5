"""Fixtures of the act tier: synthetic scenes, routers set by hand or fitted on the tiny store,
and decoder runs whose maps are known.

The VLA is the session's tiny Qwen3-VL (``tiny_model_dir`` / ``tiny_loaded`` of
``tests/doctest_fixtures_probing.py``); the decoder runs are the one-step ``seg_run`` of
``tests/doctest_fixtures_segmentation.py`` and runs built here in the trainer's format with the
affordance head set by hand. Every test runs with ``AFFPROBE_CACHE`` at the segmentation
fixtures' private cache (the tiny DINOv2 is built once) and on one torch thread.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from affprobe.device import torch_threads
from affprobe.taxonomy import AFFORDANCE_IDS, AFFORDANCES
from affprobe.umd import UMDDataset

#: Scenes of two objects whose pairs cover grasp, cut, contain and wrap-grasp.
OBJECTS = ("knife", "mug")


@pytest.fixture(autouse=True)
def _act_env(seg_cache: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setenv("AFFPROBE_CACHE", str(seg_cache))
    with torch_threads(1):
        yield


@pytest.fixture(scope="session")
def act_scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A knife and a mug, 2 instances (train / test) x 1 frame at 64x80."""
    from affprobe.synth import render_dataset

    return render_dataset(tmp_path_factory.mktemp("act-scenes") / "umd", 2, 1, seed=5,
                          height=64, width=80, progress=False, categories=OBJECTS)


@pytest.fixture(scope="session")
def hand_router() -> Callable[..., object]:
    """``hand_router(loaded, routed, layer=2, **fields)``: a linear router whose weights are set
    by hand: coefficients 0, intercept 4 for ``routed`` and 0 elsewhere, so it routes every
    state to ``routed`` with probability ``e^4 / (e^4 + 6)``."""
    from probing.router import Router

    def make(loaded, routed: str, layer: int = 2, **fields):
        intercept = np.zeros(len(AFFORDANCES))
        intercept[AFFORDANCES.index(routed)] = 4.0
        values = dict(classes=AFFORDANCES, class_ids=tuple(AFFORDANCE_IDS.values()),
                      layer=layer, pooling="last", image_transform="native", model=loaded.name,
                      config_hash=loaded.config_hash,
                      weights_fingerprint=loaded.weights_fingerprint, probe="linear",
                      accuracy=0.0, seed=42,
                      weights={"coef": np.zeros((len(AFFORDANCES), loaded.hidden_size)),
                               "intercept": intercept})
        return Router(**{**values, **fields})

    return make


@pytest.fixture(scope="session")
def biased_run(tmp_path_factory: pytest.TempPathFactory, seg_cache: Path,
               act_scenes: Path) -> Callable[[str], Path]:
    """``biased_run(name)``: a narrow run (trainer's format, 56 px crop) whose affordance head
    has zero weights and bias +8 for class ``name``, -8 for the others: that class's map is
    sigmoid(8) > tau on the whole window the decoder sees, every other map sigmoid(-8)."""
    from affprobe.runfolder import mark_folder
    from segmentation.checkpoint import save_weights
    from segmentation.config import TrainConfig
    from segmentation.model import build_model

    def make(name: str) -> Path:
        folder = tmp_path_factory.mktemp(f"biased-{name}") / "run"
        config = TrainConfig(data=str(act_scenes), out=str(folder), crop=56, size=56,
                             normals_source="file", normals_cache="none", backbone="tiny",
                             detail_channels=(4, 4, 4, 4), proj_channels=8, fusion_channels=8,
                             decoder_channels=(8, 8, 8, 8), normal_hidden=4)
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("AFFPROBE_CACHE", str(seg_cache))
            torch.manual_seed(0)
            model = build_model(config)
        with torch.no_grad():
            model.affordance_head.weight.zero_()
            model.affordance_head.bias.fill_(-8.0)
            model.affordance_head.bias[AFFORDANCE_IDS[name] - 1] = 8.0
        mark_folder(folder, "segment train", config)
        save_weights(model, folder / "best.safetensors", config.arch)
        return folder

    return make


@pytest.fixture(scope="session")
def shaded_run(tmp_path_factory, biased_run) -> Path:
    """A decoder whose contain map is sigmoid(-0.4) = 0.40 on its window and whose grasp map is
    sigmoid(-1) = 0.27: contain has a packet at tau 0.3, none at 0.5; grasp none at either."""
    from segmentation.checkpoint import load_run, save_weights

    run = biased_run("contain")
    model, config = load_run(run, "cpu")
    with torch.no_grad():
        model.affordance_head.bias.fill_(-8.0)
        model.affordance_head.bias[AFFORDANCE_IDS["contain"] - 1] = -0.4
        model.affordance_head.bias[AFFORDANCE_IDS["grasp"] - 1] = -1.0
    folder = tmp_path_factory.mktemp("shaded") / "run"
    folder.mkdir()
    for name in ("run.json",):
        (folder / name).write_text((run / name).read_text())
    save_weights(model, folder / "best.safetensors", config.arch)
    return folder


@pytest.fixture(scope="session")
def act_store(tmp_path_factory: pytest.TempPathFactory, tiny_model_dir: Path,
              act_scenes: Path) -> Path:
    """The tiny VLA's ``full`` store of every phrasing of the knife's and the mug's pairs, each
    with the test frame of its object (50 samples), so every phrase split has training rows."""
    from probing.config import ExtractConfig
    from probing.extract import extract_store
    from prompts import load_instructions

    instructions = [i for i in load_instructions() if i.object in OBJECTS]
    images = {c: [f.rgb_path for f in UMDDataset(act_scenes).frames("test", [c])]
              for c in OBJECTS}
    out = tmp_path_factory.mktemp("act-store") / "tiny"
    config = ExtractConfig(model=str(tiny_model_dir), out=str(out), dtype="float32",
                           device="cpu", conditions=("full",))
    with torch_threads(1):
        return extract_store(config, instructions=instructions, images=images, progress=False)
