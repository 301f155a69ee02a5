"""The extraction engine's contract: a unit of work, the :class:`Engine` protocol, and the
constructor both engines share.

The planner (:mod:`probing.extract.plan`) asks an engine for token lengths and templates, the
orchestrator (:mod:`probing.extract.orchestrator`) hands it units of work; both know it only
through :class:`Engine`. The two engines, the Qwen3-VL fast path
(:class:`probing.extract.engine.PrefixCacheEngine`) and the generic path
(:class:`probing.extract.generic.GenericEngine`), implement it on :class:`EngineBase`, whose
constructor takes the image transform with no default: whoever builds an engine says what every
image goes through.

Example:
    >>> from probing.extract.engine import make_engine
    >>> from probing.extract.generic import GenericEngine
    >>> from probing.transforms import PRESETS
    >>> engine = make_engine(tiny_loaded, "last", {}, PRESETS["native"])     # a Qwen3-VL model
    >>> type(engine).__name__, isinstance(engine, Engine)
    ('PrefixCacheEngine', True)
    >>> engine.close()
    >>> isinstance(GenericEngine(tiny_loaded, "last", {}, PRESETS["native"]), Engine)
    True
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from probing.models import LoadedModel
from probing.samples import InputKey
from probing.transforms import ImageTransform
from probing.vocab import check_pool


@dataclass(frozen=True)
class Unit:
    """One unit of work: an image with all its suffixes (in batches), or one text batch."""

    uid: str
    image: str | None
    batches: tuple[tuple[InputKey, ...], ...]

    @property
    def size(self) -> int:
        return sum(len(b) for b in self.batches)


@runtime_checkable
class Engine(Protocol):
    """What extraction needs of an engine (made by :func:`probing.extract.engine.make_engine`).

    Attributes:
        name: the path taken (``LoadedModel.engine``), recorded in the manifest.
        prompt_format: the name of the prompt format, recorded in the manifest.
    """

    name: str
    prompt_format: str

    def lengths(self, keys: Sequence[InputKey]) -> list[int]:
        """Token counts of the inputs, for length-sorted batches."""
        ...

    def templates(self, conditions: Sequence[str]) -> dict[str, str]:
        """Each condition's prompt with ``{instruction}`` standing for the instruction."""
        ...

    def compute(self, unit: Unit, dtype: str, tick: Callable[[int], None]
                ) -> tuple[list[InputKey], np.ndarray]:
        """The states of one unit as ``(keys, [n, L+1, d] array of dtype)``; ``tick(n)`` after
        each batch."""
        ...

    def close(self) -> None:
        """Release what the engine holds (hooks)."""
        ...


class EngineBase:
    """The constructor both engines share.

    Args:
        loaded: a model from :func:`probing.models.load_model`.
        pool: ``"last"`` (the last prompt token) or ``"mean"`` (the mean over its tokens).
        instructions: instruction id -> instruction (``.text``).
        image_transform: what every image goes through before the processor sees it (required:
            a forgotten transform would feed Psi0 native-size pixels without a word).
    """

    def __init__(
        self,
        loaded: LoadedModel,
        pool: str,
        instructions: Mapping[str, Any],
        image_transform: ImageTransform,
    ):
        self.loaded = loaded
        self.pool = check_pool(pool)
        self.instructions = instructions
        self.image_transform = image_transform
        self.name = loaded.engine

    def close(self) -> None:
        """Nothing to release by default."""
