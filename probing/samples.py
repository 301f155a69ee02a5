"""Samples (instructions x images), input conditions, and the prompt each condition renders.

A sample pairs an instruction with one image of its object's category: 340 instructions x 4
images = 1360 samples, in instruction order, then image order (a concept set's row that gives its
own image is one sample: :mod:`prompts.concepts`). Each condition turns a sample into
one model input; inputs shared by several samples (``image_only``: one per image,
``instruction_only``: one per instruction) are computed once and their states repeated.

Messages follow Psi0: no system message, the user turn holds the image then the instruction
(lower-cased), and the prompt ends with the generation prompt.

``build_protocol`` assembles the whole protocol of one extraction: the instructions, the images
picked per category, the samples pairing them, and the conditions.

Example:
    >>> messages("image_only")
    [{'role': 'user', 'content': [{'type': 'image'}]}]
    >>> from prompts import load_instructions
    >>> images = {c: [f"/img/{c}_{k}.png" for k in range(4)] for c in ("bowl", "knife", "mug")}
    >>> few = [i for i in load_instructions() if i.object in images]
    >>> protocol = build_protocol(few, images, ["image_only", "full"])
    >>> len(few), len(protocol.samples), protocol.conditions, len(protocol.image_paths)
    (60, 240, ['full', 'image_only'], 12)
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from affprobe.synth import default_image_root
from affprobe.taxonomy import AFFORDANCES, CATEGORY_AFFORDANCES
from affprobe.umd import pick_images
from prompts.concepts import ConceptSet, as_concept_set

#: The paper's input conditions (Sec. 3.2), extracted by default.
CONDITIONS: tuple[str, ...] = ("full", "instruction_only", "image_only")
#: Conditions extracted on request: ``mismatched`` shows an image of another category.
OPTIONAL_CONDITIONS: tuple[str, ...] = ("mismatched",)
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

    @property
    def condition(self) -> str:
        """The condition whose prompt this input uses (:func:`input_condition`)."""
        return input_condition(bool(self.image), bool(self.instruction))


def input_condition(image: bool, instruction: bool) -> str:
    """The condition whose prompt an input showing an ``image`` and/or an ``instruction`` uses:
    ``full``, ``instruction_only`` or ``image_only`` (a ``mismatched`` input writes as ``full``).

    The one rule for a store's inputs (:attr:`InputKey.condition`) and a single query's
    (:func:`probing.extract.query.query_states`).

    Example:
        >>> input_condition(image=True, instruction=False), InputKey("", "mug.grasp.0").condition
        ('image_only', 'instruction_only')
    """
    if not (image or instruction):
        raise ValueError("an input needs an image, an instruction, or both")
    if not image:
        return "instruction_only"
    return "full" if instruction else "image_only"


def check_condition(name: str) -> str:
    """Return ``name`` if it is a known condition, else raise naming the valid ones."""
    if name not in CONDITIONS + OPTIONAL_CONDITIONS:
        valid = ", ".join(CONDITIONS + OPTIONAL_CONDITIONS)
        raise ValueError(f"unknown condition {name!r}; expected one of {valid}")
    return name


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
    order; a category outside the taxonomy shares none). Over the 17 UMD categories no category
    borrows images that carry one of its own affordances other than grasp, which 14 categories
    share.
    """
    from scipy.optimize import linear_sum_assignment

    ordered = sorted(set(categories))
    if len(ordered) < 2:
        raise ValueError(
            f"the mismatched condition needs images of at least 2 categories, got {ordered}"
        )
    shared = np.array(
        [
            [len(set(CATEGORY_AFFORDANCES.get(a, ())) & set(CATEGORY_AFFORDANCES.get(b, ())))
             for b in ordered]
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
    """Pair every row with its image, or with every image of its object's category.

    Args:
        instructions: concept rows (:class:`prompts.concepts.ConceptItem`: ``id``, ``text``,
            ``object``, ``image``); an instruction's id may recur only with the same text.
        images: category -> image paths (e.g. ``affprobe.umd.pick_images(root)``) for the rows
            without an image of their own.
    """
    if not instructions:
        raise ValueError("no instructions given")
    texts: dict[str, str] = {}
    clashing = sorted({str(i.id) for i in instructions
                       if texts.setdefault(str(i.id), i.text) != i.text})
    if clashing:
        raise ValueError(f"instruction ids are not unique: {clashing[:5]}")
    needed = sorted({ins.object for ins in instructions if _own_image(ins) is None})
    missing = [c for c in needed if not images.get(c)]
    if missing:
        raise ValueError(f"no images for categories {missing}; the image set has {sorted(images)}")
    paths = {c: [Path(p).expanduser().resolve() for p in images[c]] for c in needed}
    swap = mismatch_map(needed) if len(needed) > 1 else {}
    samples: list[Sample] = []
    for ins in instructions:
        own = _own_image(ins)
        if own is not None:
            samples.append(Sample(len(samples), ins, Path(own), None))
            continue
        other = paths.get(swap.get(ins.object, ""), [])
        for k, image in enumerate(paths[ins.object]):
            mismatched = other[k % len(other)] if other else None
            samples.append(Sample(len(samples), ins, image, mismatched))
    return samples


def _own_image(instruction: Any) -> str | None:
    return getattr(instruction, "image", None)


def input_key(sample: Sample, condition: str) -> InputKey:
    """The unique model input a sample gives under ``condition``."""
    check_condition(condition)
    if condition == "instruction_only":
        return InputKey("", str(sample.instruction.id))
    if condition == "image_only":
        return InputKey(str(sample.image), "")
    if condition == "mismatched":
        if sample.mismatched_image is None:
            raise ValueError("the mismatched condition needs images of at least 2 categories, "
                             "and rows that name an object rather than an image")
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


def index_frame(samples: Sequence[Sample], concept: str = "affordance") -> pd.DataFrame:
    """The store's ``index.csv``: one row per sample, absolute image paths.

    Columns: ``sample_id``, ``instruction_id``, the rows' kept columns (``phrasing`` on the
    paper's set), ``object``, the label ``<concept>`` and its id ``<concept>_id``,
    ``image_path``, ``instruction``, ``group`` when the set has groups, and
    ``mismatched_image_path``: on the paper's set exactly :data:`probing.store.INDEX_COLUMNS`.
    """
    items = [s.instruction for s in samples]
    concepts = ConceptSet(concept, tuple(items))
    class_ids, groups = concepts.class_ids, concepts.has_groups
    rows = []
    for s in samples:
        item = s.instruction
        row = {"sample_id": s.sample_id, "instruction_id": str(item.id), **dict(item.extras),
               "object": item.object, concept: item.label,
               f"{concept}_id": int(class_ids[item.label]), "image_path": str(s.image),
               "instruction": item.text}
        if groups:
            row["group"] = item.group_key
        row["mismatched_image_path"] = ("" if s.mismatched_image is None
                                        else str(s.mismatched_image))
        rows.append(row)
    return pd.DataFrame(rows)


@dataclass
class SampleProtocol:
    """The sample protocol of one extraction: instructions x images, under ``conditions``.

    Attributes:
        instructions: the concept set's rows, in order.
        samples: every row with its image or every image of its category (:func:`build_samples`).
        conditions: validated, in canonical order (:func:`ordered_conditions`).
        concepts: the concept set (its name is the index's label column).
    """

    instructions: list[Any]
    samples: list[Sample]
    conditions: list[str]
    concepts: ConceptSet

    @property
    def image_paths(self) -> list[Path]:
        """The distinct images, category by category (the order ``image_set_hash`` uses)."""
        by_category = sorted(self.samples, key=lambda s: s.instruction.object)
        return list(dict.fromkeys(s.image for s in by_category))

    @property
    def by_id(self) -> dict[str, Any]:
        """Instruction id -> instruction."""
        return {str(ins.id): ins for ins in self.instructions}

    def inputs(self, conditions: Sequence[str] | None = None) -> list[InputKey]:
        """The distinct model inputs of ``conditions`` (default: all of the protocol's)."""
        return unique_inputs(self.samples, self.conditions if conditions is None else conditions)


def pick_image_set(
    images: str | os.PathLike[str] | Mapping[str, Sequence[Any]] | None, per_category: int = 4,
    *, progress: bool = False,
) -> dict[str, list[Path]]:
    """``{category: [paths]}``: a ready mapping as given, ``per_category`` images of every
    category picked from a UMD-layout folder, or from the embedded synthetic set for None
    (:func:`affprobe.synth.default_image_root`: rendered on first use, saying so, with a bar
    if ``progress``)."""
    if isinstance(images, Mapping):
        return {c: [Path(p) for p in paths] for c, paths in images.items()}
    if images is None:
        return pick_images(default_image_root(progress), per_category=per_category, seed=0)
    root = Path(images).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"image folder {root} not found")
    return pick_images(root, per_category=per_category, seed=0)


def build_protocol(
    instructions: ConceptSet | Sequence[Any] | None,
    images: Mapping[str, Sequence[str | Path]],
    conditions: Sequence[str],
) -> SampleProtocol:
    """The protocol of a concept set (or instructions of the prompt set; None: the paper's set,
    :func:`prompts.concepts.as_concept_set`) x ``images``, under ``conditions``."""
    ordered = ordered_conditions(conditions)
    if not ordered:
        raise ValueError("no conditions given")
    concepts = as_concept_set(instructions)
    chosen = list(concepts.items)
    return SampleProtocol(chosen, build_samples(chosen, images), ordered, concepts)
