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
