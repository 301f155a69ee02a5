"""The prompt set: 340 goal-level instructions (10 per object-affordance pair), its validator
and the phrase-disjoint splits (:mod:`prompts.splits`).

Example:
    >>> from prompts import load_instructions, validate
    >>> instructions = load_instructions()          # the shipped prompts/instructions.v1.jsonl
    >>> stats = validate(instructions)              # raises PromptSetError on any defect
    >>> instructions[0].id, instructions[0].affordance_id
    ('bowl.contain.0', 4)
"""

from prompts.instructions import (
    DEFAULT_PATH,
    PROMPT_SET_VERSION,
    Instruction,
    PromptSetError,
    export,
    load_instructions,
    prompt_set_hash,
)
from prompts.validate import PromptStats, validate

__all__ = [
    "DEFAULT_PATH",
    "PROMPT_SET_VERSION",
    "Instruction",
    "PromptSetError",
    "PromptStats",
    "export",
    "load_instructions",
    "prompt_set_hash",
    "validate",
]
