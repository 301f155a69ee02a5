"""Test-wide settings: no network.

Tiers: ``tests/core`` (the shared ``affprobe`` package), ``tests/probing`` and
``tests/segmentation``; ``pytest -m "not slow"`` is the fast tier. Fixtures shared by a tier
live in that tier's ``conftest.py``; no test module imports another.
"""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
