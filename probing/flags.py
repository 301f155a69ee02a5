"""Command-line parsers and metavars the stage configs share (``affprobe.config.option``).

Each parser checks a flag's text with the check the configs' ``validate()`` uses, and turns its
``ValueError`` into argparse's error (a usage line, exit 2).

Example:
    >>> parse_conditions("full,image_only")
    ('full', 'image_only')
    >>> parse_conditions("full,")
    ('full',)
    >>> parse_conditions(",")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: expected at least one condition
"""

from __future__ import annotations

from affprobe.config import argument_type, split_list
from probing.samples import check_condition
from probing.transforms import check_image_transform

MODEL_METAVAR = "NAME|PATH|HUB_ID"


def _conditions(text: str) -> tuple[str, ...]:
    names = split_list(text)
    if not names:
        raise ValueError("expected at least one condition")
    return tuple(check_condition(name) for name in names)


parse_conditions = argument_type(_conditions)
parse_image_transform = argument_type(check_image_transform)
