"""Fixtures of the probing tier: the tiny model's private cache, a small image set, planted stores,
and tiny random checkpoints of other Hugging Face families (``family_model``).

The session's tiny-model cache (``tiny_cache``) and the builders of synthetic data come from
``tests/doctest_fixtures_probing.py``, shared with the docstring examples, so the tiny model is
built once per session.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from affprobe.taxonomy import AFFORDANCE_IDS
from probing.config import MLPSettings
from tests.doctest_fixtures_probing import (
    planted_index,
    planted_states,
    random_images,
    spread_instructions,
)

#: Two image sizes give two image-token counts (640x480 -> 48 tokens, 600x300 -> 36 with the tiny
#: processor), so the extraction tests see prefixes of different lengths.
SIZES = ((480, 640), (300, 600))
IDENTITY = dict(AFFORDANCE_IDS)
#: scoop and support share one code: a probe can only answer the more frequent (scoop).
MERGED = {**IDENTITY, "support": IDENTITY["scoop"]}


@pytest.fixture
def tiny_env(tiny_cache, monkeypatch):
    """``cache_dir()`` points at the session's cache; returns the tiny model's folder."""
    monkeypatch.setenv("AFFPROBE_CACHE", str(tiny_cache))
    return tiny_cache / "models" / "tiny"


@pytest.fixture(scope="session")
def family_model(tmp_path_factory):
    """``family_model(name)``: the folder of a tiny random checkpoint of a Hugging Face family
    (``probing.tiny_families.FAMILIES``), with its processor, built once per session into a
    private folder."""
    from probing.tiny_families import build_family_model

    root = tmp_path_factory.mktemp("families")
    built = {}

    def get(family: str):
        if family not in built:
            built[family] = build_family_model(family, root / family)
        return built[family]

    return get


@pytest.fixture(scope="session")
def family_set(tmp_path_factory):
    """``(instructions, images)``: 2 instructions of different lengths for each of bowl and knife,
    one image each, of two sizes (two image-token counts where the processor resizes)."""
    categories = ("bowl", "knife")
    images = random_images(tmp_path_factory.mktemp("family-images"), categories=categories,
                           sizes=SIZES[:1])
    images["knife"] = random_images(tmp_path_factory.mktemp("family-images-2"),
                                    categories=("knife",), sizes=SIZES[1:], seed=1)["knife"]
    return spread_instructions(categories, per_category=2), images


@pytest.fixture(scope="session")
def small_set(tmp_path_factory):
    """``(instructions, images)``: 12 instructions and 6 images of 3 categories, two sizes."""
    images = random_images(tmp_path_factory.mktemp("images"), sizes=SIZES)
    return spread_instructions(per_category=4), images


@pytest.fixture
def one_torch_thread():
    """One torch thread: the machine running the suite is shared, and torch's OpenMP threads
    stall when a core is busy; no result depends on it."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def fast_mlp() -> MLPSettings:
    """A small MLP that still finds a planted signal."""
    return MLPSettings(hidden=32, lr=0.01, max_epochs=20)


def _planted_store(path, model="A", full=None, text=None, image=None, **manifest):
    """A store of the real sample layout with labels planted per condition (``{layer: codes}``;
    default: ``full`` at layers 1 and 3, ``instruction_only`` at 1 and, merged, at 3)."""
    from probing.store import save_store

    index = planted_index()
    states = {
        "full": planted_states(index, full if full is not None else {1: IDENTITY, 3: IDENTITY}, 1),
        "instruction_only": planted_states(
            index, text if text is not None else {1: IDENTITY, 3: MERGED}, 2
        ),
        "image_only": planted_states(index, image or {}, 3),
    }
    info = dict(model=model, prompt_set_hash="p1", image_set_hash="i1", num_layers=5)
    return save_store(path, {**info, **manifest}, index, states)


@pytest.fixture(scope="session")
def planted():
    """Builders of synthetic stores with planted signal: ``index``, ``states``, ``store`` and the
    label codes ``IDENTITY`` and ``MERGED``."""
    return SimpleNamespace(
        index=planted_index,
        states=planted_states,
        store=_planted_store,
        IDENTITY=IDENTITY,
        MERGED=MERGED,
    )


@pytest.fixture
def release_holder():
    """``release(holder, fifo)``: let a forked run that blocks writing its fault log to ``fifo``
    (``AFFPROBE_FAULT`` log as a named pipe) go on to its end, and wait for it (exit code 0)."""
    import os
    import threading

    def release(holder, fifo) -> None:
        reader = os.open(fifo, os.O_RDWR)  # now its boundaries get through

        def drain() -> None:
            while not os.read(reader, 1 << 16).endswith(b"\0"):
                pass

        draining = threading.Thread(target=drain)
        draining.start()
        holder.join(120)
        os.write(reader, b"\0")
        draining.join(10)
        os.close(reader)
        assert holder.exitcode == 0

    return release


@pytest.fixture
def causal_keys():
    """``keys(last, layers, seeds, refit)``: every (method, layer, seed, readout, read_layer)
    record of a ``probe causal`` run with LEACE and patching over ``hidden_states`` 0..last,
    written out from the readouts the issue names (``refit``: the refitted probes too)."""

    def keys(last: int, layers, seeds, refit: bool) -> set:
        out = set()
        for seed in seeds:
            for m in range(last + 1):
                out |= {("probe", m, seed, "accuracy", m),
                        ("probe", m, seed, "chance_majority", m)}
            for layer in layers:
                out |= {("leace", layer, seed, name, last)
                        for name in ("kl", "tv", "top1_change")}
                out |= {("leace", layer, seed, "train_cross_cov", layer),
                        ("leace", layer, seed, "rank", layer),
                        ("patch", layer, seed, "pairs", layer)}
                later = range(layer, last + 1)
                out |= {("leace", layer, seed, "probe_accuracy", m) for m in later}
                out |= {("leace", layer, seed, "refit_accuracy", m) for m in later if refit}
                out |= {("patch", layer, seed, "interchange_accuracy", m) for m in later}
                out |= {("patch", layer, seed, name, last)
                        for name in ("kl_to_source", "kl_to_base", "moved_to_source")}
        return out

    return keys
