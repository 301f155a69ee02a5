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

import argparse
from collections.abc import Callable
from typing import Any

from affprobe.config import split_list
from affprobe.device import check_device
from probing.samples import check_condition
from probing.transforms import check_image_transform

DEVICE_METAVAR = "auto|cpu|cuda[:N]"
MODEL_METAVAR = "NAME|PATH|HUB_ID"


def argument_type(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """``parse`` with its ``ValueError`` turned into argparse's error (a usage line, exit 2)."""

    def wrapped(text: str):
        try:
            return parse(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    wrapped.__name__ = parse.__name__
    return wrapped


def _conditions(text: str) -> tuple[str, ...]:
    names = split_list(text)
    if not names:
        raise ValueError("expected at least one condition")
    return tuple(check_condition(name) for name in names)


parse_conditions = argument_type(_conditions)
parse_device = argument_type(check_device)
parse_image_transform = argument_type(check_image_transform)
