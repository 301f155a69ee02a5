"""Samples (instructions x images), input conditions, and the prompt each condition renders.

A sample pairs an instruction with one image of its object's category: 340 instructions x 4
images = 1360 samples, in instruction order, then image order. Each condition turns a sample into
one model input; inputs shared by several samples (``image_only``: one per image,
``instruction_only``: one per instruction) are computed once and their states repeated.

Messages follow Psi0: no system message, the user turn holds the image then the instruction
(lower-cased), and the prompt ends with the generation prompt.

Example:
    >>> messages("image_only")
    [{'role': 'user', 'content': [{'type': 'image'}]}]
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from affprobe.taxonomy import AFFORDANCES, CATEGORY_AFFORDANCES
from probing.store import CONDITIONS, OPTIONAL_CONDITIONS, check_condition

#: Placeholder standing for the instruction in the rendered templates of the manifest.
INSTRUCTION_PLACEHOLDER = "{instruction}"


@dataclass(frozen=True)
class Sample:
    """One row of the store: an instruction with an image of its category.

    ``mismatched_image`` is the image the ``mismatched`` condition shows instead: the same
    position in the list of images of another category (see :func:`mismatch_map`).
    """

    sample_id: int
    instruction: Any
    image: Path
    mismatched_image: Path | None


class InputKey(NamedTuple):
    """A unique model input: an image (or ``""``) and an instruction id (or ``""``)."""

    image: str
    instruction: str


def condition_has_image(condition: str) -> bool:
    return check_condition(condition) != "instruction_only"


def condition_has_text(condition: str) -> bool:
    return check_condition(condition) != "image_only"


def model_text(instruction_text: str) -> str:
    """The instruction as the model sees it (Psi0 lower-cases instructions)."""
    return instruction_text.lower()


def messages(condition: str, instruction_text: str | None = None) -> list[dict[str, Any]]:
    """The chat messages of one input: no system message; user = [image] then [instruction]."""
    content: list[dict[str, Any]] = []
    if condition_has_image(condition):
        content.append({"type": "image"})
    if condition_has_text(condition):
        if instruction_text is None:
            raise ValueError(f"condition {condition!r} needs an instruction")
        content.append({"type": "text", "text": model_text(instruction_text)})
    return [{"role": "user", "content": content}]


def render_prompt(processor: Any, condition: str, instruction_text: str | None = None) -> str:
    """The prompt text of one input, through the processor's chat template (one image token)."""
    return processor.apply_chat_template(
        messages(condition, instruction_text), tokenize=False, add_generation_prompt=True
    )


def render_templates(processor: Any, conditions: Sequence[str]) -> dict[str, str]:
    """Each condition's prompt with ``{instruction}`` standing for the instruction."""
    return {c: render_prompt(processor, c, INSTRUCTION_PLACEHOLDER) for c in conditions}


def mismatch_map(categories: Sequence[str]) -> dict[str, str]:
    """The fixed derangement of categories used by ``mismatched``: category -> the category whose
    images it is shown.

    Among all derangements, the one sharing the fewest affordances between a category and the
    category it borrows from (an assignment problem over the taxonomy, ties broken by sorted
    order). Over the 17 UMD categories no category borrows images that carry one of its own
    affordances other than grasp, which 14 categories share.
    """
    from scipy.optimize import linear_sum_assignment

    ordered = sorted(set(categories))
    if len(ordered) < 2:
        raise ValueError(
            f"the mismatched condition needs images of at least 2 categories, got {ordered}"
        )
    shared = np.array(
        [
            [len(set(CATEGORY_AFFORDANCES[a]) & set(CATEGORY_AFFORDANCES[b])) for b in ordered]
            for a in ordered
        ],
        dtype=float,
    )
    np.fill_diagonal(shared, len(ordered) * len(AFFORDANCES) + 1)  # never a fixed point
    rows, cols = linear_sum_assignment(shared)
    return {ordered[r]: ordered[c] for r, c in zip(rows, cols, strict=True)}


def build_samples(
    instructions: Sequence[Any], images: Mapping[str, Sequence[str | Path]]
) -> list[Sample]:
    """Pair every instruction with every image of its object's category.

    Args:
        instructions: objects with ``id``, ``object``, ``affordance``, ``phrasing``, ``text``.
        images: category -> image paths (e.g. ``affprobe.umd.pick_images(root)``).
    """
    if not instructions:
        raise ValueError("no instructions given")
    ids = [str(ins.id) for ins in instructions]
    if len(set(ids)) != len(ids):
        duplicated = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"instruction ids are not unique: {duplicated[:5]}")
    needed = sorted({ins.object for ins in instructions})
    missing = [c for c in needed if not images.get(c)]
    if missing:
        raise ValueError(f"no images for categories {missing}; the image set has {sorted(images)}")
    paths = {c: [Path(p).expanduser().resolve() for p in images[c]] for c in needed}
    swap = mismatch_map(needed) if len(needed) > 1 else {}
    samples: list[Sample] = []
    for ins in instructions:
        own = paths[ins.object]
        other = paths.get(swap.get(ins.object, ""), [])
        for k, image in enumerate(own):
            mismatched = other[k % len(other)] if other else None
            samples.append(Sample(len(samples), ins, image, mismatched))
    return samples


def input_key(sample: Sample, condition: str) -> InputKey:
    """The unique model input a sample gives under ``condition``."""
    check_condition(condition)
    if condition == "instruction_only":
        return InputKey("", str(sample.instruction.id))
    if condition == "image_only":
        return InputKey(str(sample.image), "")
    if condition == "mismatched":
        if sample.mismatched_image is None:
            raise ValueError("the mismatched condition needs images of at least 2 categories")
        return InputKey(str(sample.mismatched_image), str(sample.instruction.id))
    return InputKey(str(sample.image), str(sample.instruction.id))


def unique_inputs(samples: Sequence[Sample], conditions: Sequence[str]) -> list[InputKey]:
    """The distinct inputs of ``conditions``, in first-use order."""
    seen: dict[InputKey, None] = {}
    for condition in conditions:
        for sample in samples:
            seen.setdefault(input_key(sample, condition), None)
    return list(seen)


def ordered_conditions(conditions: Sequence[str]) -> list[str]:
    """Validated conditions, deduplicated, in canonical order (full, instruction_only, ...)."""
    for c in conditions:
        check_condition(c)
    return [c for c in CONDITIONS + OPTIONAL_CONDITIONS if c in set(conditions)]


def index_frame(samples: Sequence[Sample]) -> pd.DataFrame:
    """The store's ``index.csv``: one row per sample, absolute image paths."""
    rows = [
        {
            "sample_id": s.sample_id,
            "instruction_id": str(s.instruction.id),
            "phrasing": s.instruction.phrasing,
            "object": s.instruction.object,
            "affordance": s.instruction.affordance,
            "affordance_id": int(s.instruction.affordance_id),
            "image_path": str(s.image),
            "instruction": s.instruction.text,
            "mismatched_image_path": "" if s.mismatched_image is None else str(s.mismatched_image),
        }
        for s in samples
    ]
    return pd.DataFrame(rows)
