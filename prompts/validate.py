"""The prompt-set validator: fails loudly on any defect, else reports the set's statistics."""

from __future__ import annotations

import itertools
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from affprobe.taxonomy import AFFORDANCES, CATEGORIES, CATEGORY_AFFORDANCES, PAIRS
from prompts.instructions import Instruction, PromptSetError, instruction_id, prompt_set_hash
from prompts.lexicon import find_banned, tokenize

PHRASINGS_PER_PAIR = 10
#: Two instructions of one pair whose token Jaccard overlap exceeds this are near-duplicates.
MAX_PAIR_OVERLAP = 0.5
#: Word forms that name a category (singular, plural).
_NOUN_FORMS: dict[str, frozenset[str]] = {
    **{c: frozenset((c, c + "s", c + "es")) for c in CATEGORIES},
    "knife": frozenset(("knife", "knives")),
}


def token_overlap(a: str, b: str) -> float:
    """Jaccard overlap of the two texts' word sets (:func:`prompts.lexicon.tokenize`)."""
    sa, sb = set(tokenize(a)), set(tokenize(b))
    return len(sa & sb) / len(sa | sb) if sa | sb else 1.0


@dataclass(frozen=True)
class PromptStats:
    """Statistics of a valid prompt set."""

    n_instructions: int
    n_pairs: int
    per_affordance: Mapping[str, int]
    per_category: Mapping[str, int]
    #: Mean token Jaccard overlap over all within-pair instruction pairs (45 per pair).
    mean_pair_overlap: float
    max_pair_overlap: float
    most_similar: tuple[str, str]
    vocabulary: int
    mean_words: float
    #: Fraction of instructions whose text names their object's category noun.
    names_object: float
    opening_words: int
    hash: str

    def summary(self) -> str:
        """Human-readable report (what ``probe prompts`` prints)."""
        lines = [
            f"instructions: {self.n_instructions} in {self.n_pairs} object-affordance pairs",
            "per affordance: " + ", ".join(f"{k} {v}" for k, v in self.per_affordance.items()),
            "per category:   " + ", ".join(f"{k} {v}" for k, v in self.per_category.items()),
            f"within-pair token overlap (Jaccard): mean {self.mean_pair_overlap:.3f}, "
            f"max {self.max_pair_overlap:.3f} ({self.most_similar[0]} vs {self.most_similar[1]})",
            f"vocabulary: {self.vocabulary} words; mean length {self.mean_words:.1f} words; "
            f"{self.opening_words} distinct opening words",
            f"instructions naming their object: {100 * self.names_object:.1f}%",
            f"prompt_set_hash: {self.hash}",
        ]
        return "\n".join(lines)


def _record_errors(ins: Instruction) -> list[str]:
    errors = []
    if ins.object not in CATEGORY_AFFORDANCES:
        errors.append(f"{ins.id}: category {ins.object!r} is not in the taxonomy "
                      f"(expected one of {', '.join(CATEGORIES)})")
    if ins.affordance not in AFFORDANCES:
        errors.append(f"{ins.id}: affordance {ins.affordance!r} is not in the taxonomy "
                      f"(expected one of {', '.join(AFFORDANCES)})")
    elif ins.object in CATEGORY_AFFORDANCES and (ins.object, ins.affordance) not in PAIRS:
        errors.append(f"{ins.id}: pair ({ins.object}, {ins.affordance}) is not in the taxonomy; "
                      f"{ins.object} affords {', '.join(CATEGORY_AFFORDANCES[ins.object])}")
    if not 0 <= ins.phrasing < PHRASINGS_PER_PAIR:
        errors.append(f"{ins.id}: phrasing {ins.phrasing} is outside 0..{PHRASINGS_PER_PAIR - 1}")
    expected = instruction_id(ins.object, ins.affordance, ins.phrasing)
    if ins.id != expected:
        errors.append(f"{ins.id}: id does not match its fields (expected {expected!r})")
    if not ins.text.strip() or ins.text != ins.text.strip() or "\n" in ins.text:
        errors.append(f"{ins.id}: text must be one non-empty line without surrounding "
                      f"whitespace, got {ins.text!r}")
    for hit in find_banned(ins.text):
        errors.append(f"{ins.id}: {hit.describe()} in {ins.text!r}")
    return errors


def _set_errors(instructions: Sequence[Instruction], max_overlap: float) -> list[str]:
    errors = []
    for ident, n in Counter(i.id for i in instructions).items():
        if n > 1:
            errors.append(f"{ident}: id appears {n} times")
    first_with_text: dict[str, str] = {}
    for ins in instructions:
        key = " ".join(tokenize(ins.text))
        if key in first_with_text:
            errors.append(f"{ins.id}: duplicate text of {first_with_text[key]}: {ins.text!r}")
        else:
            first_with_text[key] = ins.id
    by_pair: dict[tuple[str, str], list[Instruction]] = defaultdict(list)
    for ins in instructions:
        by_pair[(ins.object, ins.affordance)].append(ins)
    for pair in PAIRS:
        group = by_pair.get(pair, [])
        if len(group) != PHRASINGS_PER_PAIR:
            have = sorted(i.phrasing for i in group)
            errors.append(f"pair ({pair[0]}, {pair[1]}): {len(group)} instructions, expected "
                          f"{PHRASINGS_PER_PAIR} (phrasings present: {have})")
    for group in by_pair.values():
        for a, b in itertools.combinations(group, 2):
            overlap = token_overlap(a.text, b.text)
            if overlap > max_overlap:
                shared = sorted(set(tokenize(a.text)) & set(tokenize(b.text)))
                errors.append(f"{a.id} and {b.id}: near-duplicates (token overlap {overlap:.2f} "
                              f"> {max_overlap:.2f}), shared words {', '.join(shared)}")
    return errors


def prompt_stats(instructions: Sequence[Instruction]) -> PromptStats:
    """Counts, diversity and hash of a set (assumed valid; :func:`validate` checks first)."""
    by_pair: dict[tuple[str, str], list[Instruction]] = defaultdict(list)
    for ins in instructions:
        by_pair[(ins.object, ins.affordance)].append(ins)
    overlaps = [
        (token_overlap(a.text, b.text), a.id, b.id)
        for group in by_pair.values()
        for a, b in itertools.combinations(group, 2)
    ]
    best = max(overlaps) if overlaps else (0.0, "", "")
    tokens = [tokenize(i.text) for i in instructions]
    per_affordance = Counter(i.affordance for i in instructions)
    per_category = Counter(i.object for i in instructions)
    return PromptStats(
        n_instructions=len(instructions),
        n_pairs=len(by_pair),
        per_affordance={a: per_affordance[a] for a in AFFORDANCES},
        per_category={c: per_category[c] for c in CATEGORIES},
        mean_pair_overlap=sum(o for o, _, _ in overlaps) / len(overlaps) if overlaps else 0.0,
        max_pair_overlap=best[0],
        most_similar=(best[1], best[2]),
        vocabulary=len({t for ts in tokens for t in ts}),
        mean_words=sum(map(len, tokens)) / len(tokens),
        names_object=sum(
            bool(_NOUN_FORMS.get(i.object, frozenset()) & set(ts))
            for i, ts in zip(instructions, tokens, strict=True)
        ) / len(instructions),
        opening_words=len({ts[0] for ts in tokens if ts}),
        hash=prompt_set_hash(instructions),
    )


def validate(
    instructions: Sequence[Instruction], *, max_overlap: float = MAX_PAIR_OVERLAP
) -> PromptStats:
    """Check a prompt set; return its statistics or raise :class:`PromptSetError` listing all
    defects, each naming the instruction id and the offending word or value.

    Checked: taxonomy membership of category, affordance and pair; phrasing in 0..9; ids of the
    form ``object.affordance.phrasing`` and unique; one-line texts; banned words
    (:mod:`prompts.lexicon`); duplicate texts (case and punctuation ignored); exactly 10
    instructions for each of the 34 pairs; near-duplicates within a pair (token overlap above
    ``max_overlap``).

    Example:
        >>> from prompts import load_instructions
        >>> validate(load_instructions()).n_instructions
        340
    """
    if not instructions:
        raise PromptSetError(["the prompt set is empty"])
    errors = [e for ins in instructions for e in _record_errors(ins)]
    errors += _set_errors(instructions, max_overlap)
    if errors:
        raise PromptSetError(errors)
    return prompt_stats(instructions)
