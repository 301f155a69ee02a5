"""Shared pieces of the extraction tests: the tiny model, a few images, a few instructions.

Imported by ``test_extract*.py`` and ``test_models.py`` (each built once per session); holds no
tests itself.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Categories and image sizes of the small image set: two sizes give two image-token counts
#: (640x480 -> 48 tokens, 600x300 -> 36 tokens with the tiny processor).
CATEGORIES = ("bowl", "knife", "mug")
SIZES = ((480, 640), (300, 600))


def write_images(root: Path, categories=CATEGORIES, sizes=SIZES, seed: int = 0) -> dict:
    """Random-noise PNGs, ``len(sizes)`` per category: {category: [paths]}."""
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


def pick_instructions(categories=CATEGORIES, per_category: int = 4) -> list:
    """A few instructions of the packaged prompt set, spread over pairs and phrasings."""
    from prompts import load_instructions

    chosen = []
    for category in categories:
        mine = [i for i in load_instructions() if i.object == category]
        chosen += mine[:: max(1, len(mine) // per_category)][:per_category]
    return chosen


_MEMO: dict[str, object] = {}


def tiny_cache_dir(tmp_path_factory) -> Path:
    """A cache folder holding the registry's ``tiny`` model, built once per test session."""
    from probing.tiny_model import ensure_tiny_model

    if "cache" not in _MEMO:
        cache = tmp_path_factory.mktemp("affprobe-cache")
        ensure_tiny_model("tiny", root=cache / "models")
        _MEMO["cache"] = cache
    return _MEMO["cache"]


def small_image_set(tmp_path_factory) -> tuple[list, dict]:
    """(instructions, images): 12 instructions and 6 images of 3 categories, mixed lengths."""
    if "set" not in _MEMO:
        _MEMO["set"] = (pick_instructions(), write_images(tmp_path_factory.mktemp("images")))
    return _MEMO["set"]
