"""Package roots that export their main names on first use, so ``import probing`` stays light.

A package's ``__init__`` keeps a table of public name -> defining module and hands it to
:func:`lazy_exports`, which gives the module-level ``__getattr__`` and ``__dir__`` (PEP 562).

Example:
    >>> getattr_, dir_ = lazy_exports("affprobe", {"AFFORDANCES": "affprobe.taxonomy"})
    >>> getattr_("AFFORDANCES")[:2]
    ('grasp', 'cut')
    >>> getattr_("nothing")
    Traceback (most recent call last):
    ...
    AttributeError: module 'affprobe' has no attribute 'nothing'
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping
from typing import Any


def lazy_exports(package: str, exports: Mapping[str, str]
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: a name of ``exports`` is imported from its
    module when first asked for, then kept in the package's namespace."""

    def __getattr__(name: str) -> Any:
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(exports[name]), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return __getattr__, __dir__
