"""The one taxonomy: UMD Part-Affordance label ids, categories and object-affordance pairs.

Both halves import from here; nothing else defines an affordance or a category.

Example:
    >>> from affprobe.taxonomy import AFFORDANCE_IDS, PAIRS
    >>> AFFORDANCE_IDS["cut"], len(PAIRS)
    (2, 34)
"""

from __future__ import annotations

BACKGROUND_ID = 0

#: Affordance names in UMD label-id order (index + 1 is the id in ``gt_label``).
AFFORDANCES: tuple[str, ...] = (
    "grasp",
    "cut",
    "scoop",
    "contain",
    "pound",
    "support",
    "wrap-grasp",
)
AFFORDANCE_IDS: dict[str, int] = {name: i + 1 for i, name in enumerate(AFFORDANCES)}
ID_TO_AFFORDANCE: dict[int, str] = {i: name for name, i in AFFORDANCE_IDS.items()}
NUM_AFFORDANCES = len(AFFORDANCES)

#: The 17 UMD tool categories and the affordances their parts carry.
CATEGORY_AFFORDANCES: dict[str, tuple[str, ...]] = {
    "bowl": ("contain",),
    "cup": ("contain", "wrap-grasp"),
    "hammer": ("grasp", "pound"),
    "knife": ("grasp", "cut"),
    "ladle": ("grasp", "contain"),
    "mallet": ("grasp", "pound"),
    "mug": ("grasp", "contain", "wrap-grasp"),
    "pot": ("contain", "wrap-grasp"),
    "saw": ("grasp", "cut"),
    "scissors": ("grasp", "cut"),
    "scoop": ("grasp", "scoop"),
    "shears": ("grasp", "cut"),
    "shovel": ("grasp", "support"),
    "spoon": ("grasp", "scoop"),
    "tenderizer": ("grasp", "pound"),
    "trowel": ("grasp", "scoop"),
    "turner": ("grasp", "support"),
}
CATEGORIES: tuple[str, ...] = tuple(sorted(CATEGORY_AFFORDANCES))

#: The 34 (category, affordance) pairs, sorted by category then affordance id.
PAIRS: tuple[tuple[str, str], ...] = tuple(
    (category, affordance)
    for category in CATEGORIES
    for affordance in sorted(CATEGORY_AFFORDANCES[category], key=AFFORDANCE_IDS.__getitem__)
)

assert len(CATEGORIES) == 17 and len(PAIRS) == 34


def affordance_id(name: str) -> int:
    """Return the UMD label id of an affordance, with a clear error for unknown names."""
    try:
        return AFFORDANCE_IDS[name]
    except KeyError:
        raise ValueError(
            f"unknown affordance {name!r}; expected one of {', '.join(AFFORDANCES)}"
        ) from None


def check_category(name: str) -> str:
    """Return ``name`` if it is a UMD category, else raise naming the valid ones."""
    if name not in CATEGORY_AFFORDANCES:
        raise ValueError(f"unknown category {name!r}; expected one of {', '.join(CATEGORIES)}")
    return name
