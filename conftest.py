"""Fixtures for the docstring examples of the packages (run as doctests by ``make test``).

A doctest names what it needs (``tiny_store``, ``seg_run``, ...); the fixtures of that name in
``tests/doctest_fixtures_*.py`` are built once per session and put into its namespace. Nothing
is downloaded: every fixture is built from tiny random models made locally.
"""

import os

import pytest
from _pytest.doctest import DoctestItem

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

pytest_plugins = (
    "tests.doctest_fixtures_core",
    "tests.doctest_fixtures_probing",
    "tests.doctest_fixtures_segmentation",
)

#: Names a doctest may use; each is a session fixture of one of the plugins above.
DOCTEST_FIXTURES: set[str] = set()


def pytest_configure(config):
    for name in pytest_plugins:
        module = config.pluginmanager.get_plugin(name)
        DOCTEST_FIXTURES.update(getattr(module, "DOCTEST_FIXTURES", ()))


@pytest.fixture(autouse=True)
def _doctest_fixtures(request, doctest_namespace):
    """Give a doctest the fixtures its source mentions (others are not built)."""
    if not isinstance(request.node, DoctestItem):
        return
    source = "".join(example.source for example in request.node.dtest.examples)
    for name in sorted(DOCTEST_FIXTURES):
        if name in source:
            doctest_namespace[name] = request.getfixturevalue(name)
