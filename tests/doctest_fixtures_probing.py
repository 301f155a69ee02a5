"""Session fixtures for the probing half's docstring examples (see the root ``conftest.py``).

``DOCTEST_FIXTURES`` lists the names a doctest may mention:

* ``tiny_model_dir``: the registry's ``tiny`` checkpoint, built once into this session's own
  cache (``tiny_cache``, also used by ``tests/probing``);
* ``tiny_loaded``: that model loaded on CPU in float32;
* ``tiny_instructions``, ``tiny_images``: 6 instructions (2 of each of bowl, knife, mug) and one
  random 640x480 image per category;
* ``tiny_store``: their store (conditions full, instruction_only, image_only);
* ``planted_store``: a synthetic store with the real sample layout (340 instructions x 2 images,
  5 hidden states of width 16), the affordance planted at layer 1 of ``full`` and
  ``instruction_only``;
* ``sweep_result``: a one-seed linear sweep of ``planted_store``, written to a folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

DOCTEST_FIXTURES: tuple[str, ...] = (
    "tiny_model_dir",
    "tiny_loaded",
    "tiny_instructions",
    "tiny_images",
    "tiny_store",
    "planted_store",
    "sweep_result",
)
CATEGORIES = ("bowl", "knife", "mug")


def random_images(root: Path, categories=CATEGORIES, sizes=((480, 640),), seed: int = 0) -> dict:
    """Random-noise PNGs, ``len(sizes)`` per category: ``{category: [paths]}``."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    images = {}
    for category in categories:
        images[category] = []
        for k, (h, w) in enumerate(sizes):
            path = root / f"{category}_{k}.png"
            Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path)
            images[category].append(path)
    return images


def spread_instructions(categories=CATEGORIES, per_category: int = 4) -> list:
    """A few instructions of the packaged prompt set, spread over pairs and phrasings."""
    from prompts import load_instructions

    chosen = []
    for category in categories:
        mine = [i for i in load_instructions() if i.object == category]
        chosen += mine[:: max(1, len(mine) // per_category)][:per_category]
    return chosen


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory) -> Path:
    """A cache folder (for ``AFFPROBE_CACHE``) with the ``tiny`` model, private to the session."""
    from probing.tiny_model import ensure_tiny_model

    cache = tmp_path_factory.mktemp("affprobe-cache")
    ensure_tiny_model("tiny", root=cache / "models")
    return cache


@pytest.fixture(scope="session")
def tiny_model_dir(tiny_cache) -> Path:
    return tiny_cache / "models" / "tiny"


@pytest.fixture(scope="session")
def tiny_loaded(tiny_model_dir):
    from probing.models import load_model

    return load_model(tiny_model_dir, dtype="float32", device="cpu")


@pytest.fixture(scope="session")
def tiny_instructions() -> list:
    return spread_instructions(per_category=2)


@pytest.fixture(scope="session")
def tiny_images(tmp_path_factory) -> dict:
    return random_images(tmp_path_factory.mktemp("doctest-images"))


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory, tiny_model_dir, tiny_instructions, tiny_images):
    from probing.config import ExtractConfig
    from probing.extract import extract_store

    out = tmp_path_factory.mktemp("doctest-store") / "tiny"
    config = ExtractConfig(model=str(tiny_model_dir), out=str(out), dtype="float32", device="cpu")
    return extract_store(config, instructions=tiny_instructions, images=tiny_images,
                         progress=False)


def planted_index(n_images: int = 2, keep=None):
    """The real sample layout: 34 pairs x 10 phrasings x ``n_images`` images (``keep(object,
    affordance, phrasing)`` drops the instructions it is False for)."""
    import pandas as pd

    from affprobe.taxonomy import AFFORDANCE_IDS, PAIRS

    rows = []
    for obj, aff in PAIRS:
        for k in range(10):
            if keep is not None and not keep(obj, aff, k):
                continue
            for im in range(n_images):
                rows.append(
                    dict(
                        sample_id=f"{obj}/{aff}/{k}/{im}",
                        instruction_id=f"{obj}/{aff}/{k}",
                        phrasing=k,
                        object=obj,
                        affordance=aff,
                        affordance_id=AFFORDANCE_IDS[aff],
                        image_path=f"images/{obj}_{im}.png",
                        instruction=f"an instruction about {obj} number {k}",
                    )
                )
    return pd.DataFrame(rows)


def planted_states(index, plan: dict, seed: int, n_states: int = 5, width: int = 16) -> np.ndarray:
    """States ``[N, n_states, width]``: unit noise, except at layer ``l`` the label mapped by
    ``plan[l]`` (affordance name -> code).

    Each code gets a random mean of norm ~6 plus little noise (std 0.05), so the code is linearly
    decodable at that layer and only there, and samples sharing a code are near-duplicates a probe
    cannot tell apart.
    """
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(len(index), n_states, width)).astype(np.float32)
    for layer, mapping in plan.items():
        codes = index["affordance"].map(mapping).to_numpy()
        means = rng.normal(size=(max(mapping.values()) + 1, width)) * 6 / np.sqrt(width)
        states[:, layer] = (means[codes] + 0.05 * states[:, layer]).astype(np.float32)
    return states


@pytest.fixture(scope="session")
def planted_store(tmp_path_factory):
    from affprobe.taxonomy import AFFORDANCE_IDS
    from probing.store import save_store

    index = planted_index()
    signal = {1: dict(AFFORDANCE_IDS)}
    states = {
        "full": planted_states(index, signal, 1),
        "instruction_only": planted_states(index, signal, 2),
        "image_only": planted_states(index, {}, 3),
    }
    manifest = dict(model="planted", prompt_set_hash="p", image_set_hash="i", num_layers=5)
    return save_store(tmp_path_factory.mktemp("doctest-planted") / "store", manifest, index,
                      states)


@pytest.fixture(scope="session")
def sweep_result(tmp_path_factory, planted_store):
    from probing.config import SweepConfig
    from probing.layer_sweep import sweep

    config = SweepConfig(seeds=(41,), bootstrap=100, permutations=100)
    out = tmp_path_factory.mktemp("doctest-sweep") / "sweep"
    return sweep([planted_store], out, config, progress=False)
