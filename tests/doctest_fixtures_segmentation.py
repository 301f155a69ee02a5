"""Session fixtures for the segmentation half's docstring examples (see the root ``conftest.py``).

``DOCTEST_FIXTURES`` lists the names a doctest may mention:

* ``synth_root``: a small synthetic UMD set (5 categories covering the 7 affordances, 64x80);
* ``seg_run``: a run folder trained for one step on it (tiny backbone, narrow decoder);
* ``seg_eval``: the evaluation folder of ``seg_run`` on the test split (with ``examples/``);
* ``seg_out``: an empty folder for the example's own outputs.

Every doctest of ``segmentation/`` runs with ``AFFPROBE_CACHE`` pointing at a private folder of
the session, so the tiny backbone, normals and pixel counts never touch the user's cache.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from _pytest.doctest import DoctestItem

DOCTEST_FIXTURES: tuple[str, ...] = ("synth_root", "seg_run", "seg_eval", "seg_out")
#: Doctests that take seconds (training, a ResNet-50, rendering figures): the fast tier skips them.
SLOW_DOCTESTS = ("segmentation.trainer", "segmentation.deeplab", "segmentation.report")
#: Categories whose parts cover all seven affordances (so every class has training pixels).
CATEGORIES = ("knife", "spoon", "hammer", "turner", "cup")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if isinstance(item, DoctestItem) and item.name in SLOW_DOCTESTS:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def seg_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The private ``AFFPROBE_CACHE`` of the segmentation tests and doctests."""
    return tmp_path_factory.mktemp("segmentation-cache")


@pytest.fixture(autouse=True)
def _segmentation_doctest_env(request: pytest.FixtureRequest) -> Iterator[None]:
    """A segmentation doctest runs on one thread with the private cache."""
    if not (isinstance(request.node, DoctestItem) and request.node.name.startswith("segmentation")):
        yield
        return
    from affprobe.device import torch_threads

    request.getfixturevalue("monkeypatch").setenv(
        "AFFPROBE_CACHE", str(request.getfixturevalue("seg_cache")))
    with torch_threads(1):
        yield


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from affprobe.synth import render_dataset

    return render_dataset(tmp_path_factory.mktemp("doctest-synth") / "umd", 2, 3, seed=0,
                          height=64, width=80, progress=False, categories=CATEGORIES)


@pytest.fixture(scope="session")
def seg_run(tmp_path_factory: pytest.TempPathFactory, seg_cache: Path, synth_root: Path) -> Path:
    from affprobe.device import torch_threads
    from segmentation.config import TrainConfig
    from segmentation.trainer import train

    config = TrainConfig(
        data=str(synth_root), out=str(tmp_path_factory.mktemp("doctest-run") / "run"),
        backbone="tiny", crop=56, size=56, epochs=1, batch_size=32, num_workers=0,
        augment=False, normals_source="file", detail_channels=(4, 4, 4, 4), proj_channels=8,
        fusion_channels=8, decoder_channels=(8, 8, 8, 8), normal_hidden=4, device="cpu",
    )
    with pytest.MonkeyPatch.context() as mp, torch_threads(1):
        mp.setenv("AFFPROBE_CACHE", str(seg_cache))
        return train(config, progress=False)


@pytest.fixture(scope="session")
def seg_eval(tmp_path_factory: pytest.TempPathFactory, seg_cache: Path, seg_run: Path,
             synth_root: Path) -> Path:
    from affprobe.device import torch_threads
    from segmentation.evaluate import evaluate_checkpoint

    out = tmp_path_factory.mktemp("doctest-eval") / "eval-test"
    with pytest.MonkeyPatch.context() as mp, torch_threads(1):
        mp.setenv("AFFPROBE_CACHE", str(seg_cache))
        return evaluate_checkpoint(seg_run, synth_root, out, progress=False, examples=2).out_dir


@pytest.fixture
def seg_out(tmp_path: Path) -> Path:
    return tmp_path
