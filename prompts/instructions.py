"""Instruction records: the data class, reading and writing the set, and its content hash."""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

from affprobe.io import sha256_json, write_text
from affprobe.taxonomy import AFFORDANCE_IDS, affordance_id

PROMPT_SET_VERSION = "v1"
#: The shipped, versioned prompt set.
DEFAULT_PATH = Path(__file__).with_name(f"instructions.{PROMPT_SET_VERSION}.jsonl")
FIELDS: tuple[str, ...] = ("id", "object", "affordance", "phrasing", "text")
CSV_FIELDS: tuple[str, ...] = ("id", "object", "affordance", "affordance_id", "phrasing", "text")
EXPORT_SUFFIXES: tuple[str, ...] = (".csv", ".jsonl")


class PromptSetError(ValueError):
    """The prompt set is malformed; ``errors`` lists every problem, one line each."""

    def __init__(self, errors: list[str]):
        self.errors = list(errors)
        super().__init__("\n".join(self.errors))


@dataclass(frozen=True)
class Instruction:
    """One goal-level instruction for an (object, affordance) pair.

    Example:
        >>> Instruction("knife.cut.0", "knife", "cut", 0, "Prepare the tomato.").affordance_id
        2
    """

    id: str
    object: str
    affordance: str
    phrasing: int
    text: str

    @property
    def affordance_id(self) -> int:
        """UMD label id of the affordance (1..7)."""
        return affordance_id(self.affordance)


def instruction_id(obj: str, affordance: str, phrasing: int) -> str:
    """The id convention ``"{object}.{affordance}.{phrasing}"``, e.g. ``"mug.wrap-grasp.7"``."""
    return f"{obj}.{affordance}.{phrasing}"


def _from_record(record: object, where: str) -> Instruction:
    if not isinstance(record, dict):
        raise PromptSetError([f"{where}: expected a JSON object, got {type(record).__name__}"])
    missing = [f for f in FIELDS if f not in record]
    extra = sorted(set(record) - set(FIELDS))
    if missing or extra:
        raise PromptSetError(
            [f"{where}: fields must be exactly {', '.join(FIELDS)}; "
             f"missing {missing or 'none'}, unexpected {extra or 'none'}"]
        )
    for name in FIELDS:
        expected = int if name == "phrasing" else str
        value = record[name]
        if not isinstance(value, expected) or isinstance(value, bool):
            raise PromptSetError(
                [f"{where}: field {name!r} must be {expected.__name__}, got {value!r}"]
            )
    return Instruction(**{name: record[name] for name in FIELDS})


def _read_jsonl(path: Path) -> list[Instruction]:
    out = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            raise PromptSetError([f"{path}:{lineno}: invalid JSON ({err.msg})"]) from None
        out.append(_from_record(record, f"{path}:{lineno}"))
    return out


def _read_csv(path: Path) -> list[Instruction]:
    out = []
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        header = reader.fieldnames or []
        if set(header) not in (set(FIELDS), set(CSV_FIELDS)):
            raise PromptSetError(
                [f"{path}:1: columns must be {', '.join(CSV_FIELDS)} "
                 f"(affordance_id optional), got {', '.join(header) or 'none'}"]
            )
        for row in reader:
            where = f"{path}:{reader.line_num}"
            try:
                phrasing = int(row["phrasing"])
            except ValueError:
                raise PromptSetError(
                    [f"{where}: field 'phrasing' must be int, got {row['phrasing']!r}"]
                ) from None
            given_id = row.pop("affordance_id", None)
            known_id = AFFORDANCE_IDS.get(row["affordance"])
            if given_id is not None and known_id is not None and given_id != str(known_id):
                raise PromptSetError(
                    [f"{where}: affordance_id {given_id!r} does not match affordance "
                     f"{row['affordance']!r} (id {known_id})"]
                )
            out.append(_from_record({**row, "phrasing": phrasing}, where))
    return out


def load_instructions(path: str | os.PathLike[str] | None = None) -> list[Instruction]:
    """Read a prompt set (``.jsonl`` as shipped, or ``.csv`` as exported); default: the shipped one.

    Only the record format is checked here; :func:`prompts.validate` checks the content.
    Errors name the file and line.

    Example:
        >>> len(load_instructions())
        340
    """
    path = Path(path) if path is not None else DEFAULT_PATH
    if not path.is_file():
        raise FileNotFoundError(f"{path}: prompt set file not found")
    try:
        instructions = _read_csv(path) if path.suffix.lower() == ".csv" else _read_jsonl(path)
    except UnicodeDecodeError as err:
        raise PromptSetError([f"{path}: not UTF-8 text ({err.reason} at byte {err.start}); "
                              "expected a .jsonl or .csv prompt set"]) from None
    if not instructions:
        raise PromptSetError([f"{path}: no instructions in file"])
    return instructions


def render_jsonl(instructions: Iterable[Instruction]) -> str:
    """The JSONL text of a set: one record per line, fields in :data:`FIELDS` order."""
    return "".join(json.dumps(asdict(i), ensure_ascii=False) + "\n" for i in instructions)


def render_csv(instructions: Iterable[Instruction]) -> str:
    """The CSV text of a set, with an ``affordance_id`` column added."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_FIELDS, lineterminator="\n")
    writer.writeheader()
    for i in instructions:
        writer.writerow({**asdict(i), "affordance_id": i.affordance_id})
    return buffer.getvalue()


def export(instructions: Iterable[Instruction], path: str | os.PathLike[str]) -> Path:
    """Write the set atomically as CSV or JSONL, chosen by the file suffix."""
    path = check_export_path(path)
    text = render_csv(instructions) if path.suffix.lower() == ".csv" else render_jsonl(instructions)
    return write_text(path, text)


def check_export_path(path: str | os.PathLike[str]) -> Path:
    """Return ``path`` if :func:`export` can write its suffix, else raise naming the valid ones."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in EXPORT_SUFFIXES:
        raise ValueError(
            f"{path}: cannot export to suffix {suffix or '(none)'!r}; "
            f"expected one of {', '.join(EXPORT_SUFFIXES)}"
        )
    return path


def prompt_set_hash(instructions: Iterable[Instruction]) -> str:
    """SHA-256 of the set's content, independent of record order.

    Stores record it as ``prompt_set_hash`` so a sweep never mixes activations of two sets.
    """
    records = sorted((asdict(i) for i in instructions), key=lambda r: (r["id"], r["text"]))
    return sha256_json(records)
