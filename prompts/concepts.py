"""Concept sets: any instructions, any labels, any images, probed with the paper's protocol.

A concept set file (``.csv`` or ``.jsonl``) has one row per instruction and image source:

=============== ==========================================================================
``instruction`` the text the model reads (required)
``label``       the class to decode, any name (required)
``group``       rows that must stay on one side of a split (near-paraphrases, one template
                filled with several objects); default: each instruction is its own group
``image``       an image path (relative paths start at the file's folder), or
``object``      a category of the ``--images`` folder, whose picked images are used
``id``          the instruction's id (default: its order of first appearance, ``"1"``, ...)
=============== ==========================================================================

Every other column is kept, in file order, in the store's ``index.csv``. The concept's name is the
file's stem (``named_object.jsonl`` -> ``named_object``); the index holds the label as the column
``<name>`` and its integer id as ``<name>_id``: the affordance ids of the UMD taxonomy when every
label is an affordance (so a router of the set feeds the segmentation decoder), else ``1..K`` in
sorted label order. The paper's set is the shipped ``affordance.jsonl`` (:data:`SHIPPED`), the
default of ``probe extract``; ``named_object.jsonl`` asks which object an instruction names. Both
are derived from ``instructions.v1.jsonl`` (:func:`derived_rows`) with no new writing.

:func:`concept_problems` lists what would make a split's numbers meaningless, one line per
problem naming its row, before any model loads.

Example:
    >>> concepts = load_concepts(SHIPPED["named_object"])
    >>> concepts.name, len(concepts.items), len(concepts.classes), concepts.classes[:3]
    ('named_object', 340, 17, ('bowl', 'cup', 'hammer'))
    >>> load_concepts(SHIPPED["affordance"]).class_ids["cut"]
    2
"""

from __future__ import annotations

import csv
import json
import os
import re
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from affprobe.io import sha256_json, write_text
from affprobe.taxonomy import AFFORDANCE_IDS
from prompts.instructions import PromptSetError, load_instructions
from prompts.lexicon import lemma_candidates, tokenize

CONCEPT_FOLDER = Path(__file__).with_name("concepts")
#: The shipped concept sets; ``affordance`` is the paper's and ``probe extract``'s default.
SHIPPED: dict[str, Path] = {name: CONCEPT_FOLDER / f"{name}.jsonl"
                            for name in ("affordance", "named_object")}
DEFAULT_CONCEPT = "affordance"
ROLE_COLUMNS: tuple[str, ...] = ("instruction", "label", "group", "image", "object", "id")
#: Index columns a concept's name or extra column may not take.
RESERVED: tuple[str, ...] = ("sample_id", "instruction_id", "image_path", "mismatched_image_path",
                             *ROLE_COLUMNS)
SUFFIXES: tuple[str, ...] = (".csv", ".jsonl")
_NAME = re.compile(r"[a-z][a-z0-9_]*")


class ConceptSetError(PromptSetError):
    """A concept set cannot be probed; ``errors`` lists every problem, one line each."""

    def __str__(self) -> str:
        if len(self.errors) == 1:
            return self.errors[0]
        return f"{len(self.errors)} problems:\n" + "\n".join(f"  {e}" for e in self.errors)


@dataclass(frozen=True)
class ConceptItem:
    """One row of a concept set: an instruction, its label, and where its images come from.

    ``image`` is an absolute path, or None when the row names an ``object`` category whose
    picked images it is paired with. ``row`` is the file's line of the row (for messages).
    """

    id: str
    text: str
    label: str
    object: str = ""
    image: str | None = None
    group: str | None = None
    extras: tuple[tuple[str, Any], ...] = ()
    row: int = 0

    @property
    def group_key(self) -> str:
        """The unit a split keeps whole: the group, else the instruction itself."""
        return self.group if self.group is not None else self.id

    def record(self, name: str) -> dict[str, Any]:
        """The row's content as :func:`concept_set_hash` hashes it (for the paper's set, exactly
        the shipped prompt set's record, so both give one hash)."""
        out: dict[str, Any] = {"id": self.id, "object": self.object, name: self.label,
                               "text": self.text, **dict(self.extras)}
        if self.group is not None:
            out["group"] = self.group
        if self.image is not None:
            out["image"] = self.image
        return out


@dataclass(frozen=True)
class ConceptSet:
    """A concept set: its ``name`` (the label's index column), rows and source file."""

    name: str
    items: tuple[ConceptItem, ...]
    source: str = ""

    @property
    def extra_columns(self) -> tuple[str, ...]:
        """The kept columns, in file order."""
        return tuple(dict.fromkeys(k for item in self.items for k, _ in item.extras))

    @property
    def class_ids(self) -> dict[str, int]:
        """Label -> id: the taxonomy's affordance ids when every label is one, else 1..K."""
        labels = sorted({item.label for item in self.items})
        if all(label in AFFORDANCE_IDS for label in labels):
            return {label: AFFORDANCE_IDS[label] for label in labels}
        return {label: k for k, label in enumerate(labels, start=1)}

    @property
    def classes(self) -> tuple[str, ...]:
        """The labels in id order."""
        ids = self.class_ids
        return tuple(sorted(ids, key=ids.__getitem__))

    @property
    def has_groups(self) -> bool:
        return any(item.group is not None for item in self.items)


def concept_name(path: str | os.PathLike[str]) -> str:
    """The concept's name from its file: the stem, lower-cased, other characters as ``_``."""
    stem = re.sub(r"[^a-z0-9_]", "_", Path(path).stem.lower())
    if not _NAME.fullmatch(stem) or stem in RESERVED:
        raise ConceptSetError([f"{path}: the file's name gives the concept name {stem!r}, which "
                               f"is not a name the index can take (a letter first; not one of "
                               f"{', '.join(RESERVED)}); rename the file"])
    return stem


def _read_records(path: Path) -> list[tuple[int, dict[str, Any]]]:
    """``(line, record)`` of every row of a CSV or JSONL file."""
    try:
        if path.suffix.lower() == ".csv":
            with open(path, newline="", encoding="utf-8") as fh:
                reader = csv.DictReader(fh)
                return [(reader.line_num, dict(row)) for row in reader]
        out = []
        for line_no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError as err:
                raise ConceptSetError([f"{path}:{line_no}: invalid JSON ({err.msg})"]) from None
            if not isinstance(record, dict):
                raise ConceptSetError([f"{path}:{line_no}: expected a JSON object, got "
                                       f"{type(record).__name__}"])
            out.append((line_no, record))
        return out
    except UnicodeDecodeError as err:
        raise ConceptSetError([f"{path}: not UTF-8 text ({err.reason} at byte {err.start})"]) \
            from None


def _text(record: Mapping[str, Any], key: str) -> str:
    value = record.get(key)
    return "" if value is None else str(value).strip()


def _item(path: Path, line: int, record: dict[str, Any],
          ids: dict[str, str]) -> tuple[ConceptItem | None, list[str]]:
    where = f"{path}:{line}"
    errors = [f"{where}: {key!r} is empty; every row needs an instruction and a label"
              for key in ("instruction", "label") if not _text(record, key)]
    image, obj = _text(record, "image"), _text(record, "object")
    if not (image or obj):
        errors.append(f"{where}: neither 'image' nor 'object' is given; each row needs an image "
                      "path or an object category of the --images folder")
    if errors:
        return None, errors
    text = _text(record, "instruction")
    given = _text(record, "id")
    item_id = given or ids.setdefault(text, str(len(ids) + 1))
    if image:
        image = str((path.parent / Path(image).expanduser()).resolve())
    extras = tuple((k, v) for k, v in record.items() if k not in ROLE_COLUMNS)
    group = _text(record, "group") or None
    return ConceptItem(item_id, text, _text(record, "label"), obj, image or None, group, extras,
                       line), []


def _column_errors(path: Path, columns: Iterable[str], name: str) -> list[str]:
    columns = list(columns)
    errors = [f"{path}:1: no {key!r} column; a concept set needs the columns instruction, label "
              "and image or object" for key in ("instruction", "label") if key not in columns]
    if "image" not in columns and "object" not in columns:
        errors.append(f"{path}:1: neither an 'image' nor an 'object' column")
    for column in columns:
        if column in ROLE_COLUMNS:
            continue
        if column in RESERVED or column in (name, f"{name}_id"):
            errors.append(f"{path}:1: column {column!r} would overwrite an index column of the "
                          "store; rename it")
        elif column.endswith("_id") and column.removesuffix("_id") in columns:
            errors.append(f"{path}:1: columns {column.removesuffix('_id')!r} and {column!r} "
                          f"would read as a second label (the label is {name!r}, {name}_id); "
                          "rename one")
    return errors


def load_concepts(path: str | os.PathLike[str]) -> ConceptSet:
    """Read a concept set; format problems are one :class:`ConceptSetError` naming every line.

    Content checks (duplicates, images, split sizes, lexicon) are :func:`concept_problems`'.
    """
    path = Path(path).expanduser()
    if path.suffix.lower() not in SUFFIXES:
        raise ConceptSetError([f"{path}: a concept set is a .csv or .jsonl file, got suffix "
                               f"{path.suffix or '(none)'!r}"])
    if not path.is_file():
        raise FileNotFoundError(f"{path}: concept set file not found")
    name = concept_name(path)
    records = _read_records(path)
    if not records:
        raise ConceptSetError([f"{path}: no rows in file"])
    columns = dict.fromkeys(k for _, record in records for k in record)
    errors = _column_errors(path, columns, name)
    if errors:
        raise ConceptSetError(errors)
    items, ids = [], {}
    for line, record in records:
        item, problems = _item(path, line, record, ids)
        errors += problems
        if item is not None:
            items.append(item)
    if errors:
        raise ConceptSetError(errors)
    return ConceptSet(name, tuple(items), str(path))


def default_concepts() -> ConceptSet:
    """The paper's set: the 340 instructions labelled with their affordance."""
    return load_concepts(SHIPPED[DEFAULT_CONCEPT])


def as_concept_set(instructions: ConceptSet | Iterable[Any] | None) -> ConceptSet:
    """A concept set as given; None: the paper's (:func:`default_concepts`); instructions of
    the prompt set (:class:`prompts.Instruction`): the same set, labelled with their affordance.

    Example:
        >>> from prompts import load_instructions
        >>> as_concept_set(load_instructions()[:2]).items[1].extras
        (('phrasing', 1),)
    """
    if instructions is None:
        return default_concepts()
    if isinstance(instructions, ConceptSet):
        return instructions
    items = tuple(ConceptItem(i.id, i.text, i.affordance, i.object,
                              extras=(("phrasing", i.phrasing),), row=n)
                  for n, i in enumerate(instructions, start=1))
    return ConceptSet(DEFAULT_CONCEPT, items, "the given instructions")


def concept_set_hash(concepts: ConceptSet) -> str:
    """SHA-256 of the set's content, independent of row order: the store's ``prompt_set_hash``
    (for the paper's set, :func:`prompts.prompt_set_hash` of the shipped prompt set)."""
    records = sorted((item.record(concepts.name) for item in concepts.items),
                     key=lambda r: (r["id"], r["text"], r.get("image") or ""))
    return sha256_json(records)


def load_lexicon(path: str | os.PathLike[str], classes: Sequence[str]) -> dict[str, frozenset[str]]:
    """Label -> the words that name it, from a text file of lines ``label: word word ...``
    (commas allowed, ``#`` starts a comment). Each label's own words are on its list too."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: lexicon file not found")
    words = {label: set(tokenize(label)) for label in classes}
    errors = []
    for line_no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        label, sep, rest = line.partition(":")
        label = label.strip()
        if not sep or label not in words:
            errors.append(f"{path}:{line_no}: expected 'label: word word ...' with a label of "
                          f"the concept set ({', '.join(classes)}), got {line!r}")
            continue
        words[label].update(tokenize(rest))
    if errors:
        raise ConceptSetError(errors)
    return {label: frozenset(w) for label, w in words.items()}


def lexicon_problems(concepts: ConceptSet, lexicon: Mapping[str, frozenset[str]]) -> list[str]:
    """A line per row whose instruction holds a word of any label's list, in any inflection:
    the label would leak through the text, as the paper's held-out lexicon guards against."""
    owners: dict[str, list[str]] = defaultdict(list)
    for label, words in lexicon.items():
        for word in words:
            owners[word].append(label)
    problems = []
    for item in concepts.items:
        for token in tokenize(item.text):
            hit = next((w for w in sorted(lemma_candidates(token)) if w in owners), None)
            if hit is not None:
                problems.append(f"{concepts.source}:{item.row}: the instruction {item.text!r} "
                                f"says {token!r}, a word of label(s) "
                                f"{', '.join(sorted(owners[hit]))} in the lexicon: the label "
                                "would be read off the text")
                break
    return problems


def _consistency_problems(concepts: ConceptSet) -> list[str]:
    where = concepts.source
    problems = []
    seen: dict[tuple[str, str], ConceptItem] = {}
    first: dict[str, ConceptItem] = {}
    by_id: dict[str, ConceptItem] = {}
    for item in concepts.items:
        source = item.image or f"object {item.object}"
        key = (item.text, source)
        if key in seen:
            problems.append(f"{where}:{item.row}: duplicate of line {seen[key].row} (the same "
                            f"instruction with {source})")
        seen.setdefault(key, item)
        other = first.setdefault(item.text, item)
        if other.label != item.label:
            problems.append(f"{where}:{item.row}: the instruction {item.text!r} has label "
                            f"{item.label!r} here and {other.label!r} on line {other.row}")
        if other.group_key != item.group_key or other.id != item.id:
            problems.append(f"{where}:{item.row}: the instruction {item.text!r} is in group "
                            f"{item.group_key!r} here and {other.group_key!r} on line "
                            f"{other.row}: a split could put it in both halves; give its rows "
                            "one group and one id")
        same_id = by_id.setdefault(item.id, item)
        if same_id.text != item.text:
            problems.append(f"{where}:{item.row}: id {item.id!r} is also line {same_id.row}'s, "
                            "another instruction")
        if item.image is not None and not Path(item.image).is_file():
            problems.append(f"{where}:{item.row}: image {item.image} not found")
    if len(concepts.class_ids) < 2:
        problems.append(f"{where}: one label only ({', '.join(concepts.class_ids)}); a probe "
                        "needs at least two classes")
    return problems


def cell_of(item: ConceptItem) -> tuple[str, str]:
    """The (object, label) cell a phrase split holds groups out of."""
    return item.object, item.label


def _split_problems(concepts: ConceptSet, split: str, held_out: int) -> list[str]:
    where = concepts.source
    if split == "phrase":
        groups: dict[tuple[str, str], dict[str, int]] = defaultdict(dict)
        for item in concepts.items:
            groups[cell_of(item)].setdefault(item.group_key, item.row)
        return [f"{where}:{min(rows.values())}: label {label!r}"
                + (f" with object {obj!r}" if obj else "")
                + f" has {len(rows)} group(s) (lines {', '.join(map(str, sorted(rows.values())))});"
                f" the phrase split holds out {held_out} of each (object, label) and needs at "
                f"least {held_out + 1} (--held-out-groups)"
                for (obj, label), rows in groups.items() if len(rows) <= held_out]
    if split.startswith("column:"):
        column = split.removeprefix("column:")
        if column == "object":
            values = {item.object for item in concepts.items}
        elif column in concepts.extra_columns:
            values = {str(dict(item.extras).get(column, "")) for item in concepts.items}
        else:
            return [f"{where}: --split {split}: no column {column!r} (columns: object, "
                    f"{', '.join(concepts.extra_columns) or 'no others'})"]
        if len(values) < 2:
            return [f"{where}: --split {split}: the column has one value only; holding it out "
                    "leaves nothing to train on"]
    return []


def concept_problems(concepts: ConceptSet, *, split: str = "phrase", held_out: int = 3,
                     lexicon: Mapping[str, frozenset[str]] | None = None) -> list[str]:
    """Every problem of a concept set for ``split``, one line each naming its file line:
    duplicate rows, an instruction with two labels or in two groups (it could land on both sides
    of a split), missing images, a single class, (object, label) cells with too few groups for
    the phrase split, a ``column:NAME`` split without that column, and with a ``lexicon``,
    label words inside instructions."""
    problems = _consistency_problems(concepts) + _split_problems(concepts, split, held_out)
    if lexicon is not None:
        problems += lexicon_problems(concepts, lexicon)
    return problems


def check_concepts(concepts: ConceptSet, **kwargs: Any) -> ConceptSet:
    """``concepts`` if :func:`concept_problems` finds none, else :class:`ConceptSetError`."""
    problems = concept_problems(concepts, **kwargs)
    if problems:
        raise ConceptSetError(problems)
    return concepts


def derived_rows(name: str) -> list[dict[str, Any]]:
    """The rows of a shipped concept set, derived from the shipped prompt set: ``affordance``
    (the paper's label) or ``named_object`` (the object category the instruction is about)."""
    if name not in SHIPPED:
        raise ValueError(f"unknown shipped concept set {name!r}; expected one of "
                         f"{', '.join(SHIPPED)}")
    rows = []
    for ins in load_instructions():
        label = ins.affordance if name == "affordance" else ins.object
        row = {"instruction": ins.text, "label": label, "object": ins.object, "id": ins.id}
        if name != "affordance":
            row["affordance"] = ins.affordance
        rows.append({**row, "phrasing": ins.phrasing})
    return rows


def write_shipped(folder: str | os.PathLike[str] = CONCEPT_FOLDER) -> list[Path]:
    """Write the shipped concept sets (:func:`derived_rows`) into ``folder``."""
    def jsonl(name: str) -> str:
        return "".join(json.dumps(r, ensure_ascii=False) + "\n" for r in derived_rows(name))

    return [write_text(Path(folder) / f"{name}.jsonl", jsonl(name)) for name in SHIPPED]
