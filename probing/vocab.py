"""The probing half's vocabulary, each word defined once, and the checks of a setting against it.

A leaf: it imports nothing of the project, so the numerical code (:mod:`probing.probes`,
:mod:`probing.extract`) and the stage configs (:mod:`probing.config`) both import it.

Example:
    >>> check_pool("mean")
    'mean'
    >>> check_probe("svm")
    Traceback (most recent call last):
    ...
    ValueError: unknown probe 'svm'; expected one of linear, mlp
    >>> at_least("mlp hidden", 0, 1)
    Traceback (most recent call last):
    ...
    ValueError: mlp hidden must be >= 1, got 0
"""

from __future__ import annotations

from pathlib import Path

#: How a layer's states are pooled over the prompt: its last token (the paper's) or the mean.
POOLS: tuple[str, ...] = ("last", "mean")
#: The probe kinds: the linear softmax of Eq. 4 and the 512-unit MLP.
PROBES: tuple[str, ...] = ("linear", "mlp")


def check_pool(pool: str) -> str:
    """``pool`` if it is one of :data:`POOLS`, else a ``ValueError`` naming them."""
    if pool not in POOLS:
        raise ValueError(f"unknown pool {pool!r}; expected one of {', '.join(POOLS)}")
    return pool


def check_probe(probe: str) -> str:
    """``probe`` if it is one of :data:`PROBES`, else a ``ValueError`` naming them."""
    if probe not in PROBES:
        raise ValueError(f"unknown probe {probe!r}; expected one of {', '.join(PROBES)}")
    return probe


def at_least(name: str, value: float | None, low: float, *, strict: bool = False) -> None:
    """Raise ``ValueError`` naming ``name`` when ``value`` is below ``low`` (or equal to it, with
    ``strict``); None passes (an unset setting)."""
    if value is None:
        return
    if value < low or (strict and value == low):
        relation = ">" if strict else ">="
        raise ValueError(f"{name} must be {relation} {low}, got {value}")


#: The folder ``probe demo`` writes by default: ``stores/<model>/``, ``sweep/``, ``REPORT.md``.
DEMO_FOLDER = "reports/demo"


def missing_input(path: object, what: str, make: str) -> str:
    """The one line for an input folder ``path`` that does not exist: it holds ``what`` (``an
    activation store``), which the command ``make`` (``probe extract --out``) writes; a path
    inside the demo's folder (:data:`DEMO_FOLDER`) says that ``probe demo`` makes it.

    Example:
        >>> missing_input("runs/a", "activation store", "probe extract --out").split("; ")[0]
        'no activation store at runs/a'
        >>> missing_input("reports/demo/stores/tiny", "sweep folder", "x").split("; ")[1]
        '`probe demo` makes it (the demo writes reports/demo/)'
    """
    parts, demo = Path(str(path)).parts, Path(DEMO_FOLDER).parts
    if any(parts[i:i + len(demo)] == demo for i in range(len(parts))):
        return f"no {what} at {path}; `probe demo` makes it (the demo writes {DEMO_FOLDER}/)"
    return (f"no {what} at {path}; make one with `{make} {path}` (the demo's: `probe demo`, "
            f"into {DEMO_FOLDER}/)")
