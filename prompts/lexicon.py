"""The banned lexicon: words that name an affordance or a synonymous verb, and how to spot them.

A goal-level instruction says what the person wants ("get the nail flush with the board"), never
how the tool does it ("hammer the nail"). :func:`find_banned` reports every word of a text that
belongs to any affordance's banned list, in any inflected form. The lists are global: an
instruction for ``knife/grasp`` may not say "slice" either, so no instruction carries another
class's verb as a lexical shortcut.

Three rules, all checkable from the token sequence:

1. **Words.** A token is banned when one of its candidate base forms (:func:`lemma_candidates`:
   the token itself, plural/-ing/-ed/-er stripped with e-restoration and consonant undoubling,
   plus a few irregular forms such as *held*, *struck*, *dug*) is in :data:`BANNED_WORDS`.
   Over-matching is deliberate ("taping" -> "tap"): a false alarm costs a rephrasing, a miss
   would leak the label.
2. **Phrasal verbs.** ``pick ... up`` and ``turn ... over`` (up to 3 words in between) are
   banned although *pick* and *turn* alone are not.
3. **Tool nouns that double as verbs** (*saw, shears, scissors, knife, scoop, spoon, ladle,
   shovel, hammer, mallet, cup*): the bare noun form is allowed only as the object's name, i.e.
   right after a determiner or possessive (:data:`DETERMINERS`), optionally with one adjective
   from :data:`MODIFIERS` in between, and not followed by "of" ("a scoop of rice" is a measure
   that names the action). Any other use ("hammer it in", "spoon the sauce") and every inflected
   verb form ("sawing", "spooned") is banned.

Example:
    >>> [hit.word for hit in find_banned("Hammer the nail, then hand me the hammer.")]
    ['hammer']
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass

from affprobe.taxonomy import CATEGORIES

#: Per affordance: base forms of the affordance's name and of verbs (or nouns) synonymous with it.
BANNED_WORDS: Mapping[str, frozenset[str]] = {
    "grasp": frozenset(
        "grasp grip hold grab clutch seize clasp clench grapple snatch handle wield".split()
    ),
    "cut": frozenset(
        "cut slice chop carve dice mince trim saw snip sever cleave hack hew halve split divide "
        "clip prune lop shave pare slit slash incise bisect dissect julienne shear scissor "
        "knife".split()
    ),
    "scoop": frozenset(
        "scoop spoon ladle shovel dig dip dredge bail spade excavate scoopful spoonful "
        "ladleful shovelful".split()
    ),
    "contain": frozenset("contain hold fill refill pour enclose receptacle vessel".split()),
    "pound": frozenset(
        "pound hammer mallet hit strike smash bash bang knock whack beat tap thump pummel "
        "punch tenderize clobber wallop crush drive".split()
    ),
    "support": frozenset("support lift raise hoist carry bear prop flip brace uphold".split()),
    "wrap-grasp": frozenset(
        "wrap grasp grip hold encircle embrace hug cradle enfold envelop clasp cup".split()
    ),
}

#: Per affordance: phrasal verbs (verb base form, particle) banned as a unit.
BANNED_PHRASES: Mapping[str, tuple[tuple[str, str], ...]] = {
    "grasp": (("pick", "up"),),
    "support": (("turn", "over"),),
}
#: Words allowed between a phrasal verb and its particle ("pick the cup up").
PHRASE_GAP = 3

#: Noun forms of tool names that are also banned verbs; allowed only as the object's name.
TOOL_NOUNS: frozenset[str] = frozenset(
    "saw saws shears scissors knife knives scoop scoops spoon spoons ladle ladles shovel "
    "shovels hammer hammers mallet mallets cup cups".split()
)
DETERMINERS: frozenset[str] = frozenset(
    "the a an this that these those my your our his her their its each every another any".split()
)
#: Adjectives allowed between a determiner and a tool noun ("the wooden spoon").
MODIFIERS: frozenset[str] = frozenset(
    "wooden metal plastic rubber steel garden kitchen big small little large old new spare "
    "heavy long soup serving bread claw snow paper dirty clean empty full".split()
)
#: Category names that are not verbs ("tenderizer" is not "tenderize"); never banned.
OBJECT_NOUNS: frozenset[str] = frozenset(
    form for c in CATEGORIES if c not in TOOL_NOUNS for form in (c, c + "s")
)

_IRREGULAR: Mapping[str, str] = {
    "held": "hold",
    "beaten": "beat",
    "struck": "strike",
    "stricken": "strike",
    "dug": "dig",
    "shorn": "shear",
    "sawn": "saw",
    "hewn": "hew",
    "borne": "bear",
    "knives": "knife",
    "cleft": "cleave",
}
_WORD = re.compile(r"[a-z]+")


def tokenize(text: str) -> list[str]:
    """Lower-cased runs of letters; punctuation, digits, hyphens and apostrophes split words.

    Example:
        >>> tokenize("Don't wrap-grasp it!")
        ['don', 't', 'wrap', 'grasp', 'it']
    """
    return _WORD.findall(text.lower())


def lemma_candidates(token: str) -> frozenset[str]:
    """Every base form ``token`` might inflect: ``"cutting"`` -> {..., ``"cut"``}.

    Example:
        >>> sorted(lemma_candidates("carried"))
        ['carri', 'carrie', 'carried', 'carry']
    """
    forms = {token}
    if token in _IRREGULAR:
        forms.add(_IRREGULAR[token])
    if len(token) > 3 and token.endswith("s") and not token.endswith("ss"):
        forms.add(token[:-1])
        if token.endswith("es"):
            forms.add(token[:-2])
        if token.endswith("ies"):
            forms.add(token[:-3] + "y")
    for form in list(forms):
        for suffix in ("ing", "ed", "er"):
            stem = form[: -len(suffix)]
            if not form.endswith(suffix) or len(stem) < 2:
                continue
            forms.update((stem, stem + "e"))
            if stem[-1] == stem[-2]:
                forms.add(stem[:-1])
            if stem.endswith("i"):
                forms.add(stem[:-1] + "y")
    return frozenset(forms)


@dataclass(frozen=True)
class BannedHit:
    """One banned use in a text: the word as written, its banned base form, whose list it is on."""

    position: int
    word: str
    lemma: str
    affordances: tuple[str, ...]

    def describe(self) -> str:
        owners = ", ".join(self.affordances)
        return f"banned word {self.word!r} ({self.lemma!r} is on the list of {owners})"


_WORD_OWNERS: dict[str, tuple[str, ...]] = {}
for _affordance, _words in BANNED_WORDS.items():
    for _word in _words:
        _WORD_OWNERS[_word] = (*_WORD_OWNERS.get(_word, ()), _affordance)


def _is_object_name(tokens: list[str], i: int) -> bool:
    before = tokens[max(0, i - 2) : i]
    after = tokens[i + 1] if i + 1 < len(tokens) else ""
    if after == "of":
        return False
    if before and before[-1] in DETERMINERS:
        return True
    return len(before) == 2 and before[1] in MODIFIERS and before[0] in DETERMINERS


def find_banned(text: str) -> list[BannedHit]:
    """All banned uses in ``text`` (rules in the module docstring), in reading order."""
    tokens = tokenize(text)
    hits: list[BannedHit] = []
    for i, token in enumerate(tokens):
        if token in OBJECT_NOUNS or (token in TOOL_NOUNS and _is_object_name(tokens, i)):
            continue
        for lemma in sorted(lemma_candidates(token)):
            if lemma in _WORD_OWNERS:
                hits.append(BannedHit(i, token, lemma, _WORD_OWNERS[lemma]))
                break
        for affordance, phrases in BANNED_PHRASES.items():
            for verb, particle in phrases:
                tail = tokens[i + 1 : i + 2 + PHRASE_GAP]
                if verb in lemma_candidates(token) and particle in tail:
                    hits.append(BannedHit(i, f"{token} ... {particle}", f"{verb} {particle}",
                                          (affordance,)))
    return hits
