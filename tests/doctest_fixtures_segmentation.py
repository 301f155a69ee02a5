"""Session fixtures for the segmentation half's docstring examples (see the root ``conftest.py``).

``DOCTEST_FIXTURES`` lists the names a doctest may mention.
"""

DOCTEST_FIXTURES: tuple[str, ...] = ()
