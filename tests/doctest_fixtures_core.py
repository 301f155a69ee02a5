"""Session fixtures for the shared core's docstring examples (see the root ``conftest.py``).

``umd_root``: a small synthetic set in the UMD layout (17 categories, 2 instances, 2 frames,
48x64). ``scratch``: an empty folder.
"""

import pytest

DOCTEST_FIXTURES: tuple[str, ...] = ("umd_root", "scratch")


@pytest.fixture(scope="session")
def umd_root(tmp_path_factory):
    from affprobe.synth import render_dataset

    out = tmp_path_factory.mktemp("doctest-umd") / "synth"
    return render_dataset(out, 2, 2, height=48, width=64, progress=False)


@pytest.fixture()
def scratch(tmp_path):
    return tmp_path
