"""Which rows ``affprobe act-eval`` scores: the router's held-out phrasings, none that it saw.

A router's ``router.json`` records its phrase split (``split``: kind and seed, written by
``probe router``). act-eval shows each phrasing that split holds out
(:func:`prompts.splits.held_out_phrasings` of the recorded seed: 3 of each pair's 10) with frames
of its object. A ``--seed`` whose held-out phrasings include any on the training side of the
router's split (the phrasings it was fitted on, or chose its layer on) is refused: one line names
how many, one of them, the router's seed and the seed given. A router that records no split
(one built in memory) is read as a phrase split of its ``seed``.

Example (a router built in memory: its own seed; another seed's phrasings overlap its training):
    >>> from types import SimpleNamespace
    >>> from prompts import load_instructions
    >>> router = SimpleNamespace(seed=42, details={}, path=None)
    >>> split = router_split(router)
    >>> split.seed, split.source
    (42, 'its seed field (router.json records no split)')
    >>> held = held_out_phrasings(41)
    >>> shown = [i for i in load_instructions() if i.phrasing in held[(i.object, i.affordance)]]
    >>> len(shown), len(seen_by_router(shown, split))
    (102, 81)
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from affprobe.io import shown_path
from prompts.splits import held_out_phrasings

#: What the report says of a router that records no layer choice.
NO_CHOICE = "not recorded (the router records no layer choice)"


@dataclass(frozen=True)
class RouterSplit:
    """The phrase split a router was fitted on: its seed, and where that was read."""

    kind: str
    seed: int
    source: str


def _where(router: Any) -> str:
    path = getattr(router, "path", None)
    return f"the router {path}" if path else "the router"


def router_split(router: Any) -> RouterSplit:
    """The split ``router.json`` records (``details["split"]``), else the router's ``seed``."""
    details = getattr(router, "details", None)
    split = details.get("split") if isinstance(details, dict) else None
    if not isinstance(split, dict) or not isinstance(split.get("seed"), int):
        return RouterSplit("phrase", int(router.seed),
                           "its seed field (router.json records no split)")
    kind = split.get("kind", "phrase")
    if kind != "phrase":
        raise ValueError(f"{_where(router)} was fitted on a {kind!r} split; act-eval scores the "
                         "held-out phrasings of a phrase split (fit it with probe router)")
    return RouterSplit("phrase", split["seed"], "the phrase split router.json records")


def check_seed(seed: Any) -> int:
    """``--seed``: a whole number >= 0 (the phrase split's ``numpy`` seed)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"--seed: expected a whole number >= 0, got {seed!r}")
    return seed


def seen_by_router(instructions: Sequence[Any], split: RouterSplit) -> list[Any]:
    """The instructions on the training side of the router's split (not held out by it)."""
    held = held_out_phrasings(split.seed)
    return [i for i in instructions if i.phrasing not in held[(i.object, i.affordance)]]


def check_unseen(instructions: Sequence[Any], split: RouterSplit, seed: int,
                 router: Any = None) -> None:
    """Refuse, in one line, instructions of ``seed``'s held-out phrasings that the router saw."""
    distinct = list({i.id: i for i in instructions}.values())
    seen = seen_by_router(distinct, split)
    if not seen:
        return
    example = seen[0]
    raise ValueError(
        f"--seed {seed}: {len(seen)} of the {len(distinct)} instructions it holds out (those "
        f"act-eval would show) are phrasings {_where(router)} saw (the training side of its "
        f"phrase split, seed {split.seed}), e.g. {example.text!r} ({example.id}); act-eval "
        f"scores only phrasings the router never saw: leave --seed out or pass --seed "
        f"{split.seed}")


def rows_record(items: Sequence[Any], split: RouterSplit, seed: int, shown: str,
                frames: int) -> dict[str, Any]:
    """What ``summary.json`` says of the rows: whose held-out phrasings, how many of each."""
    return {
        "phrasings": "held out by the router's phrase split (never used to fit it)",
        "split": split.kind, "seed": seed, "router_seed": split.seed,
        "split_source": split.source,
        "instructions": len({i.instruction.id for i in items}),
        "frames": len({i.frame for i in items}), "pairs": len(items),
        "shown_split": shown, "frames_per_object": frames,
    }


def rows_sentence(rows: dict[str, Any], data: str | os.PathLike[str]) -> str:
    """The report's sentence on which rows it scored."""
    return (f"{rows['pairs']} pairs: the router's held-out phrasings of seed {rows['seed']} "
            f"({rows['instructions']} instructions, never used to fit it; the router's seed "
            f"{rows['router_seed']}, read from {rows['split_source']}) x "
            f"{rows['frames_per_object']} {rows['shown_split']} frame(s) of each object of "
            f"`{shown_path(data)}` ({rows['frames']} frames)")


def layer_choice(router: Any) -> dict[str, Any]:
    """The router's layer and what it was chosen on: ``router.json``'s ``layer_choice``
    summary, else its rule (and note)."""
    details = getattr(router, "details", None)
    choice = details.get("layer_choice") if isinstance(details, dict) else None
    text = NO_CHOICE
    if isinstance(choice, dict):
        summary, rule, note = choice.get("summary"), choice.get("rule"), choice.get("note")
        if isinstance(summary, str) and summary.strip():
            text = summary.strip()
        elif isinstance(rule, str) and rule.strip():
            text = rule.strip() + (f" ({note.strip()})" if isinstance(note, str) and
                                   note.strip() else "")
    return {"layer": int(router.layer), "chosen_on": text}
